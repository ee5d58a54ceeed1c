"""The drift testbed as a dm_control environment: ``load(task) -> control.Environment``.

The split is dm_control's suite's: :class:`~mjdrift.sim.physics.CarPhysics` is the car,
:class:`DriftTask` owns the episode (start state, the target circle, laps, the drift errors,
the log, termination, reward and observation), and ``control.Environment`` steps them at the
control period (``params.toml [sim] control_dt``, 10 ms).

Action: ``(delta, omega)``, front wheel angle (rad, + left) and wheel rotational speed (rad/s),
within the actuator limits; values outside them are saturated as the servo and ESC would.

Observation (what a controller may use; the true state only without ``noise``):

- ``state`` (6,): (x, y, psi, xdot, ydot, psidot), world frame, CoM; under ``noise`` the
  Kalman-filter estimate from noisy motion-capture poses (as on the paper's car);
- ``reduced`` (3,): (r, beta, V) of ``state``;
- ``errors`` (3,): (e_slip, e_pos, e_dir) of ``state`` against the current target circle;
- ``target`` (4,): the target circle's centre x, y (m), radius (m) and reference sideslip
  (rad, signed: < 0 counter-clockwise);
- ``target_index`` (): index of the target in the task's circle list;
- ``time`` (): simulated time (s).

The target: a controller that plans its own switches (the primitive planner, the baselines)
names its target (:func:`mjdrift.analysis.runner.run` passes it on with :meth:`DriftTask.report`);
otherwise the task moves the target on at each tangency point after ``metrics.toml
[targets] dwell`` revolutions. Reward per step: ``metrics.toml [reward]``. The episode ends
with discount 0 when the simulation fails (NaN, MuJoCo warning, blow-up, roll-over) or the
action is not finite, with discount 1 when the requested laps are done or the time limit
passes (a run judges that as a failure: the laps were not done).
"""

from __future__ import annotations

import collections
import math
from array import array
from dataclasses import dataclass, field

import numpy as np
from dm_control.rl import control
from dm_env import specs

from mjdrift.control.settle import SettleMonitor
from mjdrift.control.sustained import SustainedDriftController
from mjdrift.geometry import drift_errors_many, drift_errors_on, wrap_angle
from mjdrift.params import Params, load_params
from mjdrift.run_settings import MetricsConfig, load_metrics_config
from mjdrift.sim.physics import CarPhysics, Perturbation, SimulationError
from mjdrift.tasks import Task, load_task, task_crossings

START_MODES = ("rest", "drift")
NOMINAL = Perturbation()  # frozen: safe to share as a default
# Rounding margin of the per-step pre-tests of the motion checks (squared speed, tilt cosine):
# they may fire a little early, never late; the exact test decides.
_PRETEST_MARGIN = 1e-12

# Columns of the episode log, in order, with units.
LOG_COLUMNS = {
    "t": "s", "x": "m", "y": "m", "psi": "rad", "r": "rad/s", "beta": "rad", "V": "m/s",
    "delta": "rad", "omega": "rad/s", "mode": "entry|sustained|inertia",
    "target": "index into task circles", "e_slip": "rad", "e_pos": "m", "e_dir": "rad",
    "lap": "lap in progress, 0 = not counted yet",
}


@dataclass(frozen=True)
class StartState:
    """An explicit start: CoM pose (x, y, psi) and world velocity (xdot, ydot, psidot);
    ``wheel_speed`` (rad/s) defaults to rolling without slip, ``command`` (delta, omega) to
    (0, wheel_speed), held long enough to fill the actuator filters and delays."""

    pose: tuple[float, float, float]
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    wheel_speed: float | None = None
    command: tuple[float, float] | None = None


class LapCounter:
    """Counts laps once started (when the entry has settled).

    One circle: the car's bearing around the centre, accumulated in the circle's direction;
    one lap per 2 pi. Several circles: one lap per pass through the list, i.e. each time the
    target comes back from the last circle to the first.
    """

    def __init__(self, task: Task):
        self.task = task
        self._circles = len(task.circles)
        self.started = False
        self.completed = 0
        self.angle = 0.0  # rad travelled around the circle since the start (single circle)
        self._bearing = 0.0
        self._target = 0

    def update(self, x: float, y: float, target: int) -> bool:
        """Feed one sample (true position in m, current target); True when a lap was just
        completed."""
        if self._circles > 1:
            done = self.started and self._target == self._circles - 1 and target == 0
            self._target = target
            self.started = True
            self.completed += done
            return done
        c = self.task.circles[0]
        bearing = math.atan2(y - c.center[1], x - c.center[0])
        if not self.started:
            self.started, self._bearing = True, bearing
            return False
        self.angle += c.yaw_rate_sign * wrap_angle(bearing - self._bearing)
        self._bearing = bearing
        if self.angle >= 2.0 * math.pi * (self.completed + 1):
            self.completed += 1
            return True
        return False


STATE_SIZE = 6  # floats of a full state (x, y, psi, xdot, ydot, psidot)


@dataclass
class EpisodeRecord:
    """What :class:`DriftTask` records during an episode (one row per control step).

    ``states`` holds the true full states back to back, :data:`STATE_SIZE` floats a sample:
    a flat buffer of doubles adds no object per step for the garbage collector to count
    (tens of ms when a full collection falls inside a run)."""

    times: list[float] = field(default_factory=list)
    states: array = field(default_factory=lambda: array("d"))
    deltas: list[float] = field(default_factory=list)
    omegas: list[float] = field(default_factory=list)
    modes: list[str] = field(default_factory=list)
    targets: list[int] = field(default_factory=list)
    laps: list[int] = field(default_factory=list)
    frame_times: list[float] = field(default_factory=list)
    frames: list[np.ndarray] = field(default_factory=list)  # qpos at the video rate

    def truncate(self) -> None:
        """Cut the per-step lists to the samples all of them have (and the frames to their
        times): an exception or interrupt in the middle of logging a step may leave one
        list a sample longer than the others."""
        per_step = (self.times, self.deltas, self.omegas, self.modes, self.targets, self.laps)
        n = min(min(map(len, per_step)), len(self.states) // STATE_SIZE)
        for values in per_step:
            del values[n:]
        del self.states[n * STATE_SIZE:]
        m = min(len(self.frame_times), len(self.frames))
        del self.frame_times[m:]
        del self.frames[m:]


class _OwnSchedule:
    """The task's target and mode for a controller that names neither: "entry" until the
    drift on circle 0 has settled ([settle] on the errors the controller sees), then
    "sustained", the target passing on at each tangency point after the dwell."""

    def __init__(self, task: Task, params: Params, settings: MetricsConfig, started: bool):
        self.task = task
        self.targets = settings.targets
        self.crossings = task_crossings(task)
        self.monitor = SettleMonitor(task.circles[0], task.beta_ref_of(0), params.settle,
                                     params.sim.control_dt, settings.window.settle_filter)
        self.mode = "sustained" if started else "entry"
        self.target = 0
        self._revolutions = 0.0
        self._bearing: float | None = None
        self._prev_xy: tuple[float, float] | None = None

    def update(self, state: np.ndarray, t: float) -> None:
        x, y = float(state[0]), float(state[1])
        if self.mode == "entry":
            if self.monitor.update(state, t):
                self.mode = "sustained"
            self._prev_xy = (x, y)
            return
        circle = self.task.circles[self.target]
        bearing = math.atan2(y - circle.center[1], x - circle.center[0])
        if self._bearing is not None:
            self._revolutions += circle.yaw_rate_sign * wrap_angle(bearing - self._bearing) \
                / (2.0 * math.pi)
        self._bearing = bearing
        if (self.crossings and self._prev_xy is not None
                and self._revolutions >= self.targets.dwell
                and self.crossings[self.target].passed(self._prev_xy, (x, y),
                                                       self.targets.gate)):
            self.target = self.task.next_index(self.target)
            self._revolutions, self._bearing = 0.0, None
        self._prev_xy = (x, y)


class DriftTask(control.Task):
    """Consecutive drift on the circles of ``task`` (see the module docstring).

    ``laps`` (None: unlimited) ends the episode once that many laps are done (and the
    controller is not busy with a transition); ``max_time`` (s, None: none) ends it as a
    failure. ``start`` is "rest" (the task's start pose at rest), "drift" (already in a
    settled sustained drift on circle 0) or a :class:`StartState`. ``record_frames`` logs
    qpos at the video rate (``metrics.toml [video] fps``).
    """

    def __init__(self, task: Task, params: Params, settings: MetricsConfig, *,
                 noise: bool = False, seed: int = 0, start: str | StartState = "rest",
                 laps: int | None = None, max_time: float | None = None,
                 record_frames: bool = False):
        super().__init__()
        if not isinstance(start, StartState) and start not in START_MODES:
            raise ValueError(f"start must be one of {', '.join(START_MODES)} or a StartState, "
                             f"got {start!r}")
        if laps is not None and (isinstance(laps, bool) or not isinstance(laps, int)
                                 or laps < 1):
            raise ValueError(f"laps must be a whole number >= 1, got {laps!r}")
        if max_time is not None and not (math.isfinite(max_time) and max_time > 0):
            raise ValueError(f"max_time must be a positive number of seconds, got {max_time!r}")
        self.task, self.params, self.settings = task, params, settings
        self.noise, self.seed, self.start = noise, seed, start
        self.laps, self.max_time, self.record_frames = laps, max_time, record_frames
        self._noise_model = self._estimator = None
        self.reseed(seed)
        st, dr, checks = params.steering, params.drive, params.checks
        self._max_angle, self._omega_max = st.max_angle, dr.omega_max
        self._max_speed, self._max_tilt = checks.max_speed, checks.max_tilt
        # The motion checks of every step as cheap pre-tests (squared speed, cosine of the
        # tilt); _check_motion decides and words the error when one fires.
        self._max_speed_squared = self._max_speed ** 2 * (1.0 - _PRETEST_MARGIN)
        self._min_tilt_cosine = math.cos(self._max_tilt) + _PRETEST_MARGIN
        self._errors_on = [drift_errors_on(c, task.beta_ref_of(i))
                           for i, c in enumerate(task.circles)]
        # The observation's per-target entries, copied into each observation.
        self._target_rows = [np.array([*c.center, c.radius, task.beta_ref_of(i)])
                             for i, c in enumerate(task.circles)]
        self._target_indices = [np.array(i, dtype=np.int64) for i in range(len(task.circles))]
        self._frame_dt = 1.0 / settings.video.fps
        self.logging = True  # off: no log, laps or schedule (mjdrift.sim.simulator.Simulator)
        self._drift_start = None  # cached settled drift (start="drift")

    def reseed(self, seed: int) -> None:
        """Restart the pose noise from ``seed`` (the next episode's noise is reproducible)."""
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        if self.noise:
            from mjdrift.sim.estimation import PoseKalmanFilter, PoseNoise

            self._noise_model = PoseNoise(self.params.estimation, self.rng)
            self._estimator = PoseKalmanFilter(self.params.estimation,
                                               self.params.sim.control_dt)

    # --- episode state -------------------------------------------------------------------
    def initialize_episode(self, physics: CarPhysics) -> None:
        self.record = EpisodeRecord()
        self.counter = LapCounter(self.task)
        self.failure: str | None = None
        self.error: SimulationError | None = None  # the simulation's failure, if that ended it
        self.finished = False  # the requested laps are done
        self.timed_out = False  # the time limit ended the episode (a failure, truncated)
        self.t0 = 0.0  # s, the episode's start time (a drift start begins later)
        if self.start == "drift":
            self._start_in_drift(physics)
            self.t0 = physics.time_s
        else:
            start = self.start if isinstance(self.start, StartState) else StartState(
                self.task.start)
            self._place(physics, start)
        self._schedule = _OwnSchedule(self.task, self.params, self.settings,
                                      started=self.start == "drift")
        self.mode, self.target, self.busy = self._schedule.mode, 0, False
        self._reported = False

    def _place(self, physics: CarPhysics, start: StartState) -> None:
        state = np.array([*start.pose, *start.velocity], dtype=float)
        if state.shape != (6,) or not np.all(np.isfinite(state)):
            raise ValueError(f"start state must be finite, got pose={start.pose} "
                             f"velocity={start.velocity}")
        psi = state[2]
        v_forward = state[3] * math.cos(psi) + state[4] * math.sin(psi)
        wheel_speed = start.wheel_speed
        if wheel_speed is None:
            wheel_speed = max(0.0, v_forward / physics.wheel_radius)
        command = start.command if start.command is not None else (0.0, wheel_speed)
        delta, omega = self.saturate(*command)
        physics.set_state(state, wheel_speed, delta)
        physics.hold_command(delta, omega)
        self._began(physics, (delta, omega))

    def _began(self, physics: CarPhysics, command: tuple[float, float]) -> None:
        data = physics.raw_data
        self._warnings = data.warning.number.copy()
        self._warning_counts = data.warning.number  # a view into mjData
        self._warnings_bytes = self._warnings.tobytes()
        self._qpos, self._qvel = data.qpos, data.qvel  # views into mjData, like the warnings
        self.command = command
        self._set_true(physics.com_state(data.qpos.tolist(), data.qvel.tolist()))
        if self._estimator is not None:
            self._estimator.reset(self._true[:3], self._true[3:])
            self._estimate = self.true.copy()
        else:
            self._estimate = None
        self._version, self._sensed_for = 0, None  # _version counts the sensed states

    def _set_true(self, state: tuple[float, ...]) -> None:
        """Hold the true full state of a new sample (six floats); :attr:`true` makes its
        array at the first read."""
        self._true, self._true_array = state, None

    @property
    def true(self) -> np.ndarray:
        """The true full state (x, y, psi, xdot, ydot, psidot) of the last sample: CoM, world
        frame. One array per sample, made when first read: the control loop reads the floats
        (log, laps, sensing) and needs none."""
        if self._true_array is None:
            self._true_array = np.array(self._true)
        return self._true_array

    @property
    def measured(self) -> np.ndarray:
        """The full state the controller sees: :attr:`true`, or the Kalman estimate under
        ``noise``."""
        return self.true if self._estimate is None else self._estimate

    def _start_in_drift(self, physics: CarPhysics) -> None:
        """Reset into a sustained drift on circle 0 and hold it with the sustained-drift
        controller until it has settled ([settle]); the state reached is cached and every
        later episode starts from it."""
        import mujoco

        spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        if self._drift_start is None:
            circle, p = self.task.circles[0], self.params
            # Speed from the point-mass rule of a sliding car, V^2 / R = mu g.
            mu_g = p.tyre.friction * physics.perturbation.friction_scale * p.sim.gravity
            controller = SustainedDriftController(p, circle, self.task.beta_ref,
                                                  physics.wheel_radius)
            controller.reset(alat=mu_g)
            pose, velocity, wheel_speed, command = controller.steady_start(
                math.sqrt(mu_g * circle.radius))
            self._place(physics, StartState(pose, velocity, wheel_speed, command))
            monitor = SettleMonitor(circle, self.task.beta_ref_of(0), p.settle,
                                    p.sim.control_dt)
            limit = int(round(self.settings.episode.max_time_base / p.sim.control_dt))
            for _ in range(limit):
                if monitor.update(self._true, physics.time_s):
                    break
                # The true state, no sensing: the noise stream is the episode's alone.
                self.logging, logging = False, self.logging
                self.before_step(controller(self._true), physics)
                self.logging = logging
                physics.step(p.sim.substeps)
                self._set_true(self._checked_state(physics))
            else:
                raise SimulationError(
                    f"drift start: the sustained drift on circle 0 did not settle within "
                    f"{limit * p.sim.control_dt:g} s", physics.time_s, "start")
            state = np.empty(mujoco.mj_stateSize(physics.raw_model, spec))
            mujoco.mj_getState(physics.raw_model, physics.raw_data, state, spec)
            self._drift_start = (state, self.command)
        state, command = self._drift_start
        mujoco.mj_resetData(physics.raw_model, physics.raw_data)
        mujoco.mj_setState(physics.raw_model, physics.raw_data, state, spec)
        mujoco.mj_forward(physics.raw_model, physics.raw_data)
        self._began(physics, command)

    def saturate(self, delta: float, omega: float) -> tuple[float, float]:
        """(delta, omega) clipped to the actuator limits, as floats; ValueError if not finite."""
        delta, omega = float(delta), float(omega)
        if not (math.isfinite(delta) and math.isfinite(omega)):
            raise ValueError(f"command must be finite, got delta={delta}, omega={omega}")
        max_angle = self._max_angle
        return (min(max(delta, -max_angle), max_angle), min(max(omega, 0.0), self._omega_max))

    def report(self, mode: str, target: int, busy: bool = False) -> None:
        """A controller that plans its own switches names its mode ("entry", "sustained",
        "inertia"), its target circle and whether a transition is still being judged; it
        applies to the step about to be taken (else the task's own schedule decides)."""
        self.mode, self.target, self.busy = mode, target, busy
        self._reported = True

    def fail(self, reason: str) -> None:
        """End the episode as failed (e.g. the controller gave up), with ``reason``."""
        if self.failure is None:
            self.failure = reason

    # --- dm_control Task -----------------------------------------------------------------
    def action_spec(self, physics: CarPhysics) -> specs.BoundedArray:
        return specs.BoundedArray((2,), np.float64, minimum=[-self._max_angle, 0.0],
                                  maximum=[self._max_angle, self._omega_max],
                                  name="delta_rad,omega_rad_per_s")

    def before_step(self, action, physics: CarPhysics) -> None:
        """Log the sample the action was chosen on, count laps, then hold the action."""
        delta, omega = float(action[0]), float(action[1])
        if not (math.isfinite(delta) and math.isfinite(omega)):
            self.fail(f"controller gave a non-finite command (delta={delta}, omega={omega})")
            delta, omega = self.command  # hold the last one for the final step
        if self.logging:
            self._log(physics, delta, omega)
        # The clip of saturate(), with comparisons instead of min/max calls (the same
        # results for finite numbers; this runs every control step).
        max_angle, omega_max = self._max_angle, self._omega_max
        if delta > max_angle:
            delta = max_angle
        elif delta < -max_angle:
            delta = -max_angle
        if omega < 0.0:
            omega = 0.0
        elif omega > omega_max:
            omega = omega_max
        ctrl = physics.raw_data.ctrl
        ctrl[physics.steering_id] = delta
        ctrl[physics.drive_id] = omega
        self.command = (delta, omega)

    def _log(self, physics: CarPhysics, delta: float, omega: float) -> None:
        rec, true = self.record, self._true
        t = physics.raw_data.time
        if self.record_frames and t >= len(rec.frames) * self._frame_dt - 1e-9:
            rec.frame_times.append(t)
            rec.frames.append(physics.raw_data.qpos.copy())
        if not self._reported:
            self._schedule.update(self._true if self._estimate is None else self._estimate, t)
            self.mode, self.target = self._schedule.mode, self._schedule.target
        self._reported = False
        mode, target = self.mode, self.target
        rec.times.append(t)
        rec.states.extend(true)
        rec.deltas.append(delta)
        rec.omegas.append(omega)
        rec.modes.append(mode)
        rec.targets.append(target)
        counter = self.counter
        done = False
        if mode != "entry" or counter.started:
            done = counter.update(true[0], true[1], target)
        # The sample that closes a lap belongs to that lap, not to the next one.
        rec.laps.append(counter.completed + (not done) if counter.started else 0)
        if self.failure is not None or self.finished:
            return
        # The last lap ends as the final inertia drift starts: run on until its hand-over
        # has been judged, so every transition of the run has an outcome.
        if self.laps is not None and counter.completed >= self.laps and not self.busy:
            self.finished = True
        elif self.max_time is not None and t - self.t0 >= self.max_time - 1e-9:
            of = f" of {self.laps}" if self.laps is not None else ""
            where = (f"after {counter.completed}{of} laps" if counter.started
                     else "before the entry settled")
            self.failure = f"time limit {self.max_time:g} s reached {where}"
            self.timed_out = True

    def after_step(self, physics: CarPhysics) -> None:
        """Check the new state (a failure ends the episode) and sense it."""
        if self.failure is not None or self.finished:
            return  # the episode is over: the step after its last sample is not judged
        try:
            self._set_true(self._checked_state(physics))
        except SimulationError as exc:
            self.error = exc
            self.failure = f"simulation failed ({exc.kind}): {exc}"
            return
        if self._estimator is not None:
            noisy_pose = self._noise_model.measure(self._true[:3])
            self._estimate = np.asarray(self._estimator.update(noisy_pose), dtype=float)
        self._version += 1

    def _checked_state(self, physics: CarPhysics) -> tuple[float, ...]:
        """The CoM full state after a step, as floats; :class:`SimulationError` on a MuJoCo
        warning, a non-finite state, a blow-up or a roll-over."""
        data = physics.raw_data
        if self._warning_counts.tobytes() != self._warnings_bytes:
            self._check_warnings(data)
        qpos, qvel = self._qpos.tolist(), self._qvel.tolist()
        # A NaN or inf anywhere makes a sum non-finite.
        if not (math.isfinite(sum(qpos)) and math.isfinite(sum(qvel))):
            raise SimulationError("state became NaN/inf", float(data.time), "nan")
        i, j = physics.root_qpos, physics.root_qvel
        vx, vy, vz = qvel[j : j + 3]
        a, b = qpos[i + 4], qpos[i + 5]  # quaternion x, y
        if (vx * vx + vy * vy + vz * vz > self._max_speed_squared
                or 1.0 - 2.0 * (a * a + b * b) < self._min_tilt_cosine):
            self._check_motion(data, qpos, qvel, i, j)  # near a limit: the exact test
        return physics.com_state(qpos, qvel)

    def _check_warnings(self, data) -> None:
        """Raise on any MuJoCo warning counted since the reset."""
        import mujoco

        counts = self._warning_counts
        if np.any(counts > self._warnings):
            i = int(np.argmax(counts > self._warnings))
            name = mujoco.mjtWarning(i).name
            info = data.warning[i].lastinfo
            raise SimulationError(f"MuJoCo warning {name} (info {info})", float(data.time),
                                  "warning")

    def _check_motion(self, data, qpos: list[float], qvel: list[float], i: int,
                      j: int) -> None:
        """Blow-up and roll-over of the state read as lists of floats."""
        vx, vy, vz = qvel[j : j + 3]
        a, b = qpos[i + 4], qpos[i + 5]
        speed = math.sqrt(vx ** 2 + vy ** 2 + vz ** 2)
        if speed > self._max_speed:
            raise SimulationError(f"chassis speed {speed:.1f} m/s exceeds checks.max_speed",
                                  float(data.time), "blowup")
        tilt = math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * (a * a + b * b))))
        if tilt > self._max_tilt:
            raise SimulationError(f"car rolled over (tilt {tilt:.2f} rad)", float(data.time),
                                  "rollover")

    def _sensed(self) -> tuple[list[float], tuple[float, float, float]]:
        """(r, beta, V) and (e_slip, e_pos, e_dir) of the observed state against the current
        target, computed once per state and target (reward and observation share them)."""
        key = (self._version, self.target)
        if self._sensed_for != key:
            estimate = self._estimate
            x, y, psi, xdot, ydot, psidot = self._true if estimate is None \
                else estimate.tolist()
            beta = wrap_angle(math.atan2(ydot, xdot) - psi)
            self._sensed_values = ([psidot, beta, math.hypot(xdot, ydot)],
                                   self._errors_on[self.target](x, y, psi, beta))
            self._sensed_for = key
        return self._sensed_values

    def current_errors(self) -> tuple[float, float, float]:
        """(e_slip, e_pos, e_dir) of the observed state against the current target."""
        return self._sensed()[1]

    def get_observation(self, physics: CarPhysics) -> collections.OrderedDict:
        reduced, errors = self._sensed()
        k = self.target
        # New arrays every step: a controller may keep or change what it was given.
        return collections.OrderedDict(
            state=np.array(self._true) if self._estimate is None else self._estimate.copy(),
            reduced=np.array(reduced),
            errors=np.array(errors),
            target=self._target_rows[k].copy(),
            target_index=self._target_indices[k].copy(),
            time=np.array(physics.raw_data.time),
        )

    def observation_spec(self, physics: CarPhysics) -> collections.OrderedDict:
        shapes = {"state": 6, "reduced": 3, "errors": 3, "target": 4}
        spec = collections.OrderedDict(
            (name, specs.Array((n,), np.float64, name=name)) for name, n in shapes.items())
        spec["target_index"] = specs.BoundedArray((), np.int64, 0, len(self.task.circles) - 1,
                                                  name="target_index")
        spec["time"] = specs.Array((), np.float64, name="time")
        return spec

    def get_reward(self, physics: CarPhysics) -> float:
        w = self.settings.reward
        e_slip, e_pos, e_dir = self.current_errors()
        return -(w.e_pos * abs(e_pos) + w.e_slip * abs(e_slip) + w.e_dir * abs(e_dir)) \
            * self.params.sim.control_dt

    def get_termination(self, physics: CarPhysics) -> float | None:
        if self.timed_out:
            return 1.0  # truncated: the state itself is not terminal
        if self.failure is not None:
            return 0.0
        if self.finished:
            return 1.0
        return None

    # --- the episode's log ---------------------------------------------------------------
    def log(self) -> dict[str, np.ndarray]:
        """The log columns of :data:`LOG_COLUMNS` from the records so far (true state)."""
        rec = self.record
        k = len(rec.times)
        t = np.array(rec.times, dtype=float)
        states = np.array(rec.states, dtype=float).reshape(k, STATE_SIZE)
        targets = np.array(rec.targets, dtype=int)
        x, y, psi, xdot, ydot, psidot = states.T
        beta = np.asarray(wrap_angle(np.arctan2(ydot, xdot) - psi)) if k else np.zeros(0)
        task = self.task
        centres = np.array([c.center for c in task.circles]).reshape(-1, 2)[targets]
        beta_ref = np.array([task.beta_ref_of(i) for i in range(len(task.circles))])[targets]
        if k:
            e_slip, e_pos, e_dir = drift_errors_many(x, y, psi, beta, centres[:, 0],
                                                     centres[:, 1], task.radius, beta_ref)
        else:
            e_slip = e_pos = e_dir = np.zeros(0)
        return {
            "t": t, "x": x, "y": y, "psi": psi, "r": psidot, "beta": beta,
            "V": np.hypot(xdot, ydot), "delta": np.array(rec.deltas, dtype=float),
            "omega": np.array(rec.omegas, dtype=float), "mode": np.array(rec.modes, dtype=str),
            "target": targets, "e_slip": np.atleast_1d(e_slip),
            "e_pos": np.atleast_1d(e_pos), "e_dir": np.atleast_1d(e_dir),
            "lap": np.array(rec.laps, dtype=int),
        }


def physics_command(physics: CarPhysics) -> tuple[float, float]:
    """The (delta, omega) held by the actuators now."""
    ctrl = physics.raw_data.ctrl
    return float(ctrl[physics.steering_id]), float(ctrl[physics.drive_id])


def load(task: str | Task = "figure8", *, friction_scale: float = 1.0,
         delay_ms: float | None = None, noise: bool = False, seed: int | None = None,
         start: str | StartState = "rest", time_limit: float | None = None,
         laps: int | None = None, params: Params | None = None,
         settings: MetricsConfig | None = None,
         record_frames: bool = False) -> control.Environment:
    """The drift environment of ``task`` (a built-in name, a task file or a
    :class:`~mjdrift.tasks.Task`) on the car of ``params`` (default: the packaged
    ``params.toml``).

    ``friction_scale`` multiplies the tyre friction; ``delay_ms`` replaces both actuators'
    transport delay; ``noise`` gives the controller a Kalman estimate from noisy poses
    (``seed``: its generator, None = 0); ``start`` "rest" or "drift" (see
    :class:`DriftTask`); ``time_limit`` (s) ends an episode (None: unlimited); ``laps`` ends
    it when done.
    """
    perturbation = Perturbation(friction_scale=friction_scale,
                                delay=None if delay_ms is None else delay_ms / 1000.0)
    return make_environment(task, perturbation, noise=noise, seed=seed, start=start,
                            time_limit=time_limit, laps=laps, params=params,
                            settings=settings, record_frames=record_frames)


def make_environment(task: str | Task, perturbation: Perturbation = NOMINAL, *,
                     noise: bool = False, seed: int | None = None,
                     start: str | StartState = "rest", time_limit: float | None = None,
                     laps: int | None = None, params: Params | None = None,
                     settings: MetricsConfig | None = None,
                     record_frames: bool = False) -> control.Environment:
    """:func:`load` with the platform perturbation given as a
    :class:`~mjdrift.sim.physics.Perturbation` (delay in s)."""
    task = task if isinstance(task, Task) else load_task(task)
    params = params if params is not None else load_params()
    settings = settings if settings is not None else load_metrics_config()
    if time_limit is not None and not (math.isfinite(time_limit) and time_limit > 0):
        raise ValueError(f"time_limit must be a positive number of seconds, got {time_limit!r}")
    physics = CarPhysics.build(params, perturbation)
    drift_task = DriftTask(task, params, settings, noise=noise,
                           seed=0 if seed is None else seed, start=start, laps=laps,
                           max_time=time_limit, record_frames=record_frames)
    # The task's time limit judges the episode (a failure with its reason); the
    # environment's is off so both never race.
    return control.Environment(physics, drift_task, n_sub_steps=params.sim.substeps,
                               legacy_step=False)
