"""The primitive-based planner: the finite-state machine of the paper's Fig. 4.

Modes (the driver interface of :class:`mjdrift.control.controllers.Driver`):

- ``entry``: the guide manoeuvre from rest onto circle 0, until the drift there has settled;
- ``sustained`` on circle k: the sustained-drift controller. Once the car has done ``dwell``
  revolutions of it and its errors are below eps_init, the *approach* ramps the sideslip
  reference up by a learned offset (where an inertia drift lands depends mostly on the
  sideslip it starts from; each landing error updates the offset); then every control step
  evaluates the
  averaged primitive for the current reduced state (weights and linear averages only), places
  its end pose (dx_b, dy_b, dpsi) from the current pose and computes the predicted terminal
  error e_hat against circle k+1 (eq. error, with the primitive's terminal (r, beta, V)),
  scaled to one number. The switch happens at the best moment: the first local minimum of
  e_hat below eps_end (one control step after it, when e_hat starts rising again), or with
  ``switch_at_minimum`` off at the first e_hat within eps_end (the paper's rule; the additions
  and their switches: :mod:`mjdrift.control.planner_variants`);
- ``inertia`` towards circle k+1: the averaged primitive (by the reference method of the
  :class:`PrimitiveSet`) tracked with the feedforward/feedback law (yaw-rate gain scaled by
  ``tracking_rate_scale``, speed gain by ``tracking_speed_scale``, its errors low-passed over
  ``tracking_error_filter``) plus yaw feedback (``tracking_yaw_gain``); it ends when |e_slip|
  against circle k+1 is below eps_slip (after a minimum fraction of the primitive) or when the
  primitive is exhausted, and the sustained-drift controller takes over on circle k+1.

With ``landing_bias_gain`` > 0 each hand-over's e_pos and e_dir miss of its prediction is
learned per direction (:class:`~mjdrift.control.landing_bias.LandingBias`) and added to the
predicted errors: the car tracking the averaged primitive does not land where the library's
end poses say, and this lets the switch be chosen on where it really lands.

With ``grip_similarity`` the library is used through the grip the car shows on the circles
(:class:`~mjdrift.control.grip.GripEstimate` on every sustained-drift step,
:class:`~mjdrift.datadriven.similarity.GripSimilarity`): a car with g times the library's
grip is predicted and driven as the library's flips sqrt(g) times faster (docs/tuning.md).

Every switch is logged (``events``) with its predicted errors and, at the hand-over, the
actual ones. A hand-over *succeeded* when the drift on the new circle then settles (errors
below eps_init for the ``[settle]`` hold time) before the next switch.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from mjdrift.control.controllers import ModeEvent
from mjdrift.control.entry import EntryManoeuvre
from mjdrift.control.grip import GripEstimate, target_lateral_acceleration
from mjdrift.control.landing_bias import LandingBias
from mjdrift.control.settle import SettleMonitor
from mjdrift.control.tracking import PrimitiveTracker, TrackingGains
from mjdrift.datadriven.reference import PrimitiveSet
from mjdrift.datadriven.similarity import GripSimilarity
from mjdrift.geometry import body_to_world, drift_errors_on, lateral_acceleration, wrap_angle
from mjdrift.params import Params, SettleParams
from mjdrift.primitives.target import load_primitive_target
from mjdrift.tasks import Task


class PlannerDriver:
    """Consecutive drift over the circles of ``task``; ``__call__(state, t) -> (delta, omega)``.

    ``state`` is the full state the controller sees (x, y, psi, xdot, ydot, psidot), world
    frame, SI units.
    """

    def __init__(self, task: Task, params: Params, wheel_radius: float,
                 primitives: PrimitiveSet, gains: TrackingGains, settle_filter: float = 0.0):
        self.task = task
        self.params = params
        self.p = params.planner
        self.library_set = primitives  # the library's set; ``primitives`` is what predicts
        self.primitives = primitives
        # [planner] grip_similarity: the library seen through the grip the car shows on the
        # circles (mjdrift.control.grip, mjdrift.datadriven.similarity).
        self.grip: GripEstimate | None = None
        if self.p.grip_similarity:
            target = getattr(primitives, "target", None) or load_primitive_target().target
            self.grip = GripEstimate(params.grip, target_lateral_acceleration(target),
                                     params.sim.control_dt)
            self.primitives = GripSimilarity(primitives)
        self.gains = gains
        # The planner's tracker: calibration's law with its yaw-rate and speed gains scaled
        # ([planner] tracking_rate_scale, tracking_speed_scale), its errors low-passed
        # (tracking_error_filter) and yaw feedback added (tracking_yaw_gain).
        self._tracking_gains = dataclasses.replace(
            gains, k_r=gains.k_r * self.p.tracking_rate_scale,
            k_V=gains.k_V * self.p.tracking_speed_scale)
        self.dt = params.sim.control_dt
        self.settle_filter = settle_filter
        self.entry = EntryManoeuvre.for_task(task, params, wheel_radius)
        self.sustained = self.entry.sustained
        self.mode = "entry"
        self.target_index = 0
        self.events: list[ModeEvent] = [ModeEvent(0.0, "entry", 0, "start: run-up")]
        self.monitor = self._monitor(0, params.settle)
        self.transitions: list[dict] = []
        # The drift errors against each circle of the task at its reference sideslip (checked
        # once; the inertia drift and the prediction judge them every control step).
        self._errors_on = [drift_errors_on(c, task.beta_ref_of(i))
                           for i, c in enumerate(task.circles)]
        self.references: list = []  # the averaged primitive tracked in each transition
        self._revolutions = 0.0
        self._bearing: float | None = None
        self._armed = False
        # Fallback bookkeeping: revolutions watched with a prediction since the watched
        # revolution began (steps that are not calm do not count), the revolutions at the
        # previous step's prediction (None: that step made none), the best prediction of the
        # watched revolution so far and the best of the previous one.
        self._watched, self._rev_last = 0.0, None
        self._best_seen, self._best_last = math.inf, math.inf
        self._e_prev = math.inf
        self._tracker: PrimitiveTracker | None = None
        self._k = 0
        self._pending: dict | None = None  # the last hand-over, until its drift settles
        self._reduced_mean: np.ndarray | None = None
        self._prev_prediction: tuple = ()
        # (prediction, reference) made ready on the step before a possible switch: a table
        # blend costs ~0.3 ms, which the switch step (also building the tracker) cannot spare
        # within 1 ms; the reference of a table prediction does not depend on the state.
        self._ready: tuple | None = None
        # The approach: the sideslip magnitude offset (rad) held on the last stretch before
        # an inertia drift, per direction, learned from the landings (see _approach_step).
        self._offset = {d: params.planner.approach_offset for d in ("ccw_to_cw", "cw_to_ccw")}
        # The landing's learned miss of its prediction (mjdrift.control.landing_bias).
        self.landing_bias = LandingBias(self.p.landing_bias_gain, self.p.landing_bias_max,
                                        self.p.landing_bias_max_dir)
        self._approach_since: float | None = None  # time the offset was applied
        self._approach_calm = False  # calm at least once since the ramp ended
        self._approach_ramped = False  # the full offset is in the reference
        # --adapt: mjdrift.control.adaptation.Adapter (records the flips, corrects the lookup)
        self.adapter = None

    @property
    def busy(self) -> bool:
        """An inertia drift is under way or its hand-over has not been judged yet."""
        return self.mode == "inertia" or self._pending is not None

    # --- helpers ---------------------------------------------------------------------------
    def _monitor(self, index: int, thresholds: SettleParams) -> SettleMonitor:
        return SettleMonitor(self.task.circles[index], self.task.beta_ref_of(index), thresholds,
                             self.dt, self.settle_filter)

    def _init_thresholds(self) -> SettleParams:
        p = self.p
        return SettleParams(p.init_e_pos, p.init_e_slip, p.init_e_dir, self.params.settle.hold)

    def direction(self) -> str:
        """Direction of the next inertia drift, from the current circle's sense."""
        return "ccw_to_cw" if self.task.circles[self.target_index].direction == "ccw" \
            else "cw_to_ccw"

    def predicted_error(self, state: np.ndarray) -> tuple[float, tuple[float, float, float],
                                                            object]:
        """Scaled predicted terminal error against the next circle, its components and the
        prediction it came from."""
        # Python floats: this runs every control step, and numpy costs more than it saves on
        # 3-vectors (the prediction itself takes a numpy state).
        x, y, psi = (float(state[0]), float(state[1]), float(state[2]))
        if self._reduced_mean is None:
            self._filter_reduced(state)
        direction = self.direction()
        pred = self.primitives.predict(direction, self._reduced_mean)
        dx, dy, dpsi = pred.displacement
        xe, ye, psie = body_to_world((x, y, psi), dx, dy, dpsi)
        nxt = self.task.next_index(self.target_index)
        e_slip, e_pos, e_dir = self._errors_on[nxt](xe, ye, psie, float(pred.terminal[1]))
        e_pos = self.landing_bias.corrected(direction, e_pos)
        e_dir = self.landing_bias.corrected_dir(direction, e_dir)
        p = self.p
        e_hat = math.sqrt((e_slip / p.scale_e_slip) ** 2 + (e_pos / p.scale_e_pos) ** 2
                          + (e_dir / p.scale_e_dir) ** 2)
        return e_hat, (e_slip, e_pos, e_dir), pred

    def _filter_reduced(self, state: np.ndarray) -> None:
        """Update the short-time mean of the reduced state (r, beta, V) predictions use.

        The yaw rate of a sliding car jitters by a few hundredths (by tenths with pose noise,
        from the velocity estimate); the primitives' displacements differ by metres across
        the grid, so the weights would amplify that jitter into a jumping prediction."""
        x, y, psi, xdot, ydot, psidot = (state.tolist() if isinstance(state, np.ndarray)
                                         else [float(v) for v in state])
        reduced = (psidot, wrap_angle(math.atan2(ydot, xdot) - psi), math.hypot(xdot, ydot))
        if self._reduced_mean is None:
            self._reduced_mean = np.array(reduced)
            return
        alpha = min(1.0, self.dt / self.p.state_filter) if self.p.state_filter > 0 else 1.0
        mean = self._reduced_mean.tolist()
        self._reduced_mean = np.array([m + alpha * (r - m)
                                       for m, r in zip(mean, reduced, strict=True)])

    def _advance_revolutions(self, state: np.ndarray) -> None:
        circle = self.task.circles[self.target_index]
        x, y = float(state[0]), float(state[1])
        bearing = math.atan2(y - circle.center[1], x - circle.center[0])
        if self._bearing is not None:
            step = circle.yaw_rate_sign * wrap_angle(bearing - self._bearing)
            self._revolutions += step / (2.0 * math.pi)
        self._bearing = bearing

    def begin_in_drift(self, state: np.ndarray, t: float, command: tuple[float, float]) -> None:
        """Start in the sustained drift on circle 0 the car is already in (no entry)."""
        self.sustained.reset(alat=lateral_acceleration(state))
        self._enter_sustained(t, "drift start")

    # --- the state machine -------------------------------------------------------------------
    def __call__(self, state: np.ndarray, t: float) -> tuple[float, float]:
        if self.mode == "entry":
            command = self.entry(state, t)
            if self.entry.phase == "drift" and self.monitor.update(state, t):
                self._enter_sustained(t, "entry settled")
            return command
        if self.mode == "sustained":
            if self.adapter is not None:
                self.adapter.work(state, t)
            elif self.grip is not None:
                self.primitives.set_grip(self.grip.observe(state, t))
            return self._sustained(state, t)
        return self._inertia(state, t)

    def _enter_sustained(self, t: float, reason: str, data: dict | None = None) -> None:
        self.mode = "sustained"
        self._revolutions, self._bearing = 0.0, None
        self._armed, self._e_prev = False, math.inf
        self._reduced_mean = None
        self.events.append(ModeEvent(t, "sustained", self.target_index, reason, data or {}))

    def _sustained(self, state: np.ndarray, t: float) -> tuple[float, float]:
        command = self.sustained(state)
        self._advance_revolutions(state)
        if self._pending is not None:
            waited = t - self._pending["t_handover"]
            if self._pending_monitor.update(state, t):
                self._pending["settled"] = True
                self._pending["settled_after_s"] = waited
                self._pending = None
            elif waited > self.p.settle_timeout:
                self._pending["failure"] = f"did not settle within {self.p.settle_timeout:g} s"
                self._pending = None
        st = self.sustained.status
        calm = (abs(st.e_pos) <= self.p.init_e_pos and abs(st.e_slip) <= self.p.init_e_slip
                and abs(st.e_dir) <= self.p.init_e_dir)
        # Leave only a drift that has settled: the last hand-over is judged first.
        waiting = self.p.wait_for_settled and self._pending is not None
        if self._approach_since is None and (self._revolutions < self.p.dwell or not calm
                                             or waiting):
            self._armed, self._e_prev, self._reduced_mean = False, math.inf, None
            return command
        if self._approach_since is None:
            self._approach(t)
        if not self._approach_ready(t, calm):
            # Still ramping: nothing is watched yet. Not calm after the ramp (with pose noise
            # one step in ten): no switch from this step, but the state filter and the
            # revolution watched for the fallback go on, or noise would restart them for ever.
            if not self._approach_ramped:
                self._armed, self._reduced_mean = False, None
            elif self._armed:
                self._filter_reduced(state)
            self._e_prev, self._rev_last = math.inf, None
            return command
        self._filter_reduced(state)
        e_hat, errors, pred = self.predicted_error(state)
        if not self._armed:
            self._watched, self._best_seen, self._best_last = 0.0, math.inf, math.inf
        elif self._rev_last is not None:
            self._watched += self._revolutions - self._rev_last
        self._rev_last = self._revolutions
        if self._watched >= 1.0:
            # A revolution watched: its best becomes the bar of the next one.
            self._watched -= 1.0
            self._best_last, self._best_seen = self._best_seen, math.inf
        if self.p.switch_at_minimum:
            if self._armed and self._e_prev <= self._threshold() and e_hat > self._e_prev:
                # The previous step was the minimum; switch now with what was predicted there.
                self._switch(state, t, self._e_prev, *self._prev_prediction)
                return self._inertia(state, t)
        elif e_hat <= self._threshold():
            # The paper's rule: switch at the first prediction within eps_end.
            self._switch(state, t, e_hat, errors, pred)
            return self._inertia(state, t)
        self._best_seen = min(self._best_seen, e_hat)
        self._armed, self._e_prev = True, e_hat
        self._prev_prediction = (errors, pred)
        # Not while adapting: the grip estimate moves every step, so a reference made one step
        # early is not the one the switch step would make (runs with --adapt would change).
        if (self.p.switch_at_minimum and self.adapter is None and e_hat <= self._threshold()
                and getattr(pred, "query", None) is not None):
            # The next step may switch on this prediction: its reference, now.
            # (A table prediction's reference is its query's blend: the state is not used.)
            self._ready = (pred, self.primitives.reference(self.direction(), pred.query, pred))
        return command

    def _threshold(self) -> float:
        """The predicted error a local minimum must not exceed to trigger the switch.

        eps_end, unless a whole revolution has been watched without any prediction below it
        (e.g. on a car whose grip differs from the library's): the best minimum of the circle
        then recurs once per revolution, and waiting longer cannot beat it, so accept one
        within ``fallback_margin`` of the previous revolution's best rather than drift on the
        circle for ever (the previous revolution's, so that one jittery prediction cannot set
        the bar for good). Only steps with a prediction count towards the revolution: with
        pose noise, a revolution whose steps were mostly not calm has a best that is no bar."""
        if not self.p.fallback or not math.isfinite(self._best_last):
            return self.p.end_error
        return max(self.p.end_error, (1.0 + self.p.fallback_margin) * self._best_last)

    def _switch(self, state, t, e_hat, errors, pred) -> None:
        x, y, psi, xdot, ydot, psidot = state
        reduced = (psidot, wrap_angle(math.atan2(ydot, xdot) - psi), math.hypot(xdot, ydot))
        direction = self.direction()
        ready, self._ready = self._ready, None
        if ready is not None and ready[0] is pred:
            reference = ready[1]
        else:
            reference = self.primitives.reference(direction, reduced, pred)
        self._tracker = PrimitiveTracker(self.params, self._tracking_gains, reference,
                                         self.p.tracking_yaw_gain, self.p.tracking_error_filter)
        self.references.append(reference)
        if self.adapter is not None:
            self.adapter.on_switch(direction, reduced, pred, self._reduced_mean, t)
        self._k = 0
        origin = self.target_index
        self.target_index = self.task.next_index(origin)
        record = {
            "t_switch": t, "from": origin, "to": self.target_index, "direction": direction,
            "state": [float(v) for v in reduced], "predicted_error": e_hat,
            "predicted": {"e_slip": float(errors[0]), "e_pos": float(errors[1]),
                          "e_dir": float(errors[2])},
            "projected": bool(pred.projected), "hull_distance": float(pred.distance),
            "pose": [float(x), float(y), float(psi)],
            "predicted_displacement": [float(v) for v in pred.displacement],
            "threshold": self._threshold(),
            "T": reference.T, "settled": False,
        }
        if self.grip is not None:
            record["grip_ratio"] = float(pred.grip)
        if self.landing_bias.gain > 0:
            record["landing_bias"] = self.landing_bias.bias[direction]
            record["landing_bias_e_dir"] = self.landing_bias.dir_bias[direction]
        self.transitions.append(record)
        record["approach_offset"] = self._offset[direction]
        self._approach_since = None
        self.mode = "inertia"
        self.events.append(ModeEvent(t, "inertia", self.target_index,
                                        f"switch {direction}, predicted error {e_hat:.2f}",
                                        dict(record["predicted"])))

    def _inertia(self, state: np.ndarray, t: float) -> tuple[float, float]:
        tracker = self._tracker
        command = tracker(state, self._k)
        self._k += 1
        if self.adapter is not None:
            self.adapter.on_step(state, command, tracker.yaw_travel)
        x, y, psi, xdot, ydot, _ = (state.tolist() if isinstance(state, np.ndarray)
                                    else [float(v) for v in state])
        beta = wrap_angle(math.atan2(ydot, xdot) - psi)
        circle = self.task.circles[self.target_index]
        e_slip, e_pos, e_dir = self._errors_on[self.target_index](x, y, psi, beta)
        long_enough = self._k >= self.p.handover_min_fraction * tracker.steps
        if (long_enough and abs(e_slip) <= self.p.handover_e_slip) or tracker.done:
            record = self.transitions[-1]
            by_slip = long_enough and abs(e_slip) <= self.p.handover_e_slip
            record.update({"t_handover": t,
                           "actual": {"e_slip": e_slip, "e_pos": e_pos, "e_dir": e_dir},
                           "ended_by": "sideslip reached" if by_slip else "primitive end"})
            record["actual_displacement"] = self._displacement(record["pose"], x, y,
                                                               tracker.yaw_travel)
            self._learn_offset(record["direction"], e_pos)
            self.landing_bias.learn(record["direction"], record["predicted"]["e_pos"], e_pos)
            self.landing_bias.learn_dir(record["direction"], record["predicted"]["e_dir"], e_dir)
            if self.adapter is not None:
                self.adapter.on_handover(record)
            self.sustained.set_target(circle, self.task.beta_ref)
            self.sustained.reset()
            self._pending = record
            self._pending_monitor = self._monitor(self.target_index, self._init_thresholds())
            self._enter_sustained(t, "hand-over from inertia drift", dict(record["actual"]))
        return command

    def _displacement(self, start_pose, x: float, y: float, yaw_travel: float) -> list[float]:
        """Where the inertia drift has taken the car: (dx_b, dy_b, dpsi) (m, m, rad) in the
        body frame of the switch, comparable with ``predicted_displacement``."""
        x0, y0, psi0 = start_pose
        c, s = math.cos(psi0), math.sin(psi0)
        return [c * (x - x0) + s * (y - y0), -s * (x - x0) + c * (y - y0), yaw_travel]

    def _approach(self, t: float) -> None:
        """Start the approach: hold the sideslip ``approach_offset`` (learned) above the
        task's on the rest of this circle, then predict and switch as usual.

        Where an inertia drift lands depends strongly on the sideslip it starts from (on the
        8-shape: 0.7 m outside the next circle from |beta| 0.85, 0.45 m from 1.0, 0.25 m
        from 1.15, measured), far more than on the choice of moment, which only turns the
        landing around the circle. So the sideslip of the approach is the planner's handle
        on the landing distance; it is learned because the library's prediction of that
        distance is biased (see the note of issue 6)."""
        offset = self._offset[self.direction()]
        self._approach_since, self._approach_calm, self._approach_ramped = t, False, False
        self.events.append(ModeEvent(t, "sustained", self.target_index,
                                        f"approach at |beta| {self.task.beta_ref + offset:.3f}",
                                        {"approach_offset": offset}))

    def _approach_ready(self, t: float, calm: bool) -> bool:
        """Ramp the approach's sideslip in; True once it is complete and the drift is calm."""
        waited = t - self._approach_since
        if not self._approach_ramped:
            # A ramped change of the reference: a step makes the sideslip loop overshoot.
            ramp = min(1.0, waited / self.p.approach_time) if self.p.approach_time > 0 else 1.0
            self.sustained.set_target(self.task.circles[self.target_index],
                                      self.task.beta_ref + ramp * self._offset[self.direction()])
            self._approach_ramped = ramp >= 1.0
            if not self._approach_ramped:
                return False
        if calm:
            self._approach_calm = True
        elif not self._approach_calm and waited > self.p.approach_time + self.p.approach_patience:
            # Not one calm step at this sideslip (e.g. a car with more grip): halve the
            # offset and approach again rather than circle for ever. (Noisy errors that are
            # calm now and then are not this case: the switch just waits for a calm step.)
            self._offset[self.direction()] *= 0.5
            self._approach(t)
        return calm

    def _learn_offset(self, direction: str, landing_e_pos: float) -> None:
        """Landing outside the next circle (e_pos > 0) asks for more sideslip next time."""
        p = self.p
        offset = self._offset[direction] + p.approach_gain * landing_e_pos
        self._offset[direction] = min(max(offset, -p.approach_max), p.approach_max)
