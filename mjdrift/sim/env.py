"""The drift testbed as a dm_control environment.

The split is dm_control's suite's: :class:`~mjdrift.sim.physics.CarPhysics` is the car,
:class:`DriftTask` the episode (start state, the target circle, the drift errors, termination,
reward and observation), and ``control.Environment`` steps them at the control period
(``params.toml [sim] control_dt``, 10 ms). What the task does not decide reaches it through
small interfaces, given by whoever builds the environment (:func:`make_environment`; the
project's composition is :func:`mjdrift.control.environment.load`): a :class:`Schedule` of
the target, a :data:`DriftStart`, a :class:`~mjdrift.sim.recorder.Recorder` and the sensor's
:data:`~mjdrift.sim.estimation.EstimatorFactory`.

Action: ``(delta, omega)``, front wheel angle (rad, + left) and wheel rotational speed (rad/s),
within the actuator limits; values outside them are saturated as the servo and ESC would.

Observation (what a controller may use; the true state only without ``noise``):

- ``state`` (6,): (x, y, psi, xdot, ydot, psidot), world frame, CoM; under a pose sensing
  profile the estimate from its noisy motion-capture poses and IMU (as on the paper's car);
- ``reduced`` (3,): (r, beta, V) of ``state``;
- ``errors`` (3,): (e_slip, e_pos, e_dir) of ``state`` against the current target circle;
- ``target`` (4,): the target circle's centre x, y (m), radius (m) and reference sideslip
  (rad, signed: < 0 counter-clockwise);
- ``target_index`` (): index of the target in the task's circle list;
- ``time`` (): simulated time (s).

The target: a controller that plans its own switches (the primitive planner, the baselines)
names its target (:func:`mjdrift.analysis.runner.run` passes it on with :meth:`DriftTask.report`);
otherwise the task's :class:`Schedule` moves it on (none: circle 0). Reward per step:
``metrics.toml [reward]``. The episode ends with discount 0 when the simulation fails (NaN,
MuJoCo warning, blow-up, roll-over) or the action is not finite, with discount 1 when the
requested laps are done (counted by the recorder) or the time limit passes (a run judges that
as a failure: the laps were not done).
"""

from __future__ import annotations

import collections
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Protocol

import numpy as np
from dm_control.rl import control
from dm_env import specs

from mjdrift.geometry import drift_errors_on, wrap_angle
from mjdrift.params import Params, load_params
from mjdrift.run_settings import MetricsConfig, load_metrics_config
from mjdrift.sensing import SensingProfile, resolve
from mjdrift.sim.car import Car, StartState
from mjdrift.sim.estimation import EstimatorFactory, Sensor
from mjdrift.sim.physics import SCENE_FILE, CarPhysics, Perturbation, SimulationError
from mjdrift.sim.recorder import LapCounter, Recorder
from mjdrift.tasks import Task, load_task

START_MODES = ("rest", "drift")
NOMINAL = Perturbation()  # frozen: safe to share as a default


class Schedule(Protocol):
    """The task's own mode and target for a controller that names neither; ``update`` gets
    the observed full state (world frame) of each sample and its time (s)."""

    mode: str
    target: int

    def update(self, state: Sequence[float], t: float) -> None: ...


# A new episode's schedule; its argument says whether the episode starts in the drift.
ScheduleFactory = Callable[[bool], Schedule]
# Leaves the car in the settled sustained drift on circle 0 of start="drift".
DriftStart = Callable[[Car], None]


def check_episode(start: str | StartState, laps: int | None, max_time: float | None,
                  drift_start: bool = True) -> None:
    """ValueError naming a bad start (or "drift" without a ``drift_start``), number of laps or
    time limit (s) of an episode."""
    if not isinstance(start, StartState) and start not in START_MODES:
        raise ValueError(f"start must be one of {', '.join(START_MODES)} or a StartState, "
                         f"got {start!r}")
    if start == "drift" and not drift_start:
        raise ValueError("start='drift' needs a drift start (mjdrift.load has one)")
    if laps is not None and (isinstance(laps, bool) or not isinstance(laps, int) or laps < 1):
        raise ValueError(f"laps must be a whole number >= 1, got {laps!r}")
    if max_time is not None and not (math.isfinite(max_time) and max_time > 0):
        raise ValueError(f"max_time must be a positive number of seconds, got {max_time!r}")


def per_target(task: Task) -> tuple[list, list[np.ndarray], list[np.ndarray]]:
    """Per target circle: the drift errors' function and the observation's ``target`` and
    ``target_index`` entries (copied into each observation)."""
    circles = list(enumerate(task.circles))
    return ([drift_errors_on(c, task.beta_ref_of(i)) for i, c in circles],
            [np.array([*c.center, c.radius, task.beta_ref_of(i)]) for i, c in circles],
            [np.array(i, dtype=np.int64) for i, _ in circles])


def observation_spec(circles: int) -> collections.OrderedDict:
    """The observation's spec on a task of ``circles`` circles (the module docstring)."""
    shapes = {"state": 6, "reduced": 3, "errors": 3, "target": 4}
    spec = collections.OrderedDict(
        (name, specs.Array((n,), np.float64, name=name)) for name, n in shapes.items())
    spec["target_index"] = specs.BoundedArray((), np.int64, 0, circles - 1, name="target_index")
    spec["time"] = specs.Array((), np.float64, name="time")
    return spec


def time_limit_reason(max_time: float, laps: int | None, counted: LapCounter | None) -> str:
    """The failure of an episode that reached its time limit ``max_time`` (s), ``laps``
    requested, with the recorder's lap count ``counted`` (None: no recorder)."""
    if counted is None:
        return f"time limit {max_time:g} s reached"
    of = f" of {laps}" if laps is not None else ""
    where = f"after {counted.completed}{of} laps" if counted.started \
        else "before the entry settled"
    return f"time limit {max_time:g} s reached {where}"


class DriftTask(control.Task):
    """Consecutive drift on the circles of ``task`` (the module docstring). ``laps`` (None:
    unlimited) ends the episode once the recorder counted that many (and the controller is not
    busy with a transition); ``max_time`` (s, None: none) ends it as a failure. ``start``:
    "rest" (the task's start pose), "drift" (``drift_start`` brings the car there) or a
    :class:`~mjdrift.sim.car.StartState`. :attr:`sensor` has the true and observed states."""

    def __init__(self, task: Task, params: Params, settings: MetricsConfig, *,
                 noise: bool = False, seed: int = 0, start: str | StartState = "rest",
                 laps: int | None = None, max_time: float | None = None,
                 sensing: str | SensingProfile | None = None,
                 schedule: ScheduleFactory | None = None,
                 drift_start: DriftStart | None = None, recorder: Recorder | None = None,
                 estimator: EstimatorFactory | None = None):
        super().__init__()
        check_episode(start, laps, max_time, drift_start is not None)
        self.task, self.params, self.settings = task, params, settings
        self.sensor = Sensor(params.estimation, params.sim.control_dt, noise, seed, sensing,
                             estimator)
        self.noise, self.start, self.laps, self.max_time = self.sensor.noise, start, laps, \
            max_time
        self.schedule, self.drift_start, self.recorder = schedule, drift_start, recorder
        self.car: Car | None = None
        self._errors_on, self._target_rows, self._target_indices = per_target(task)

    def reseed(self, seed: int) -> None:
        """Restart the pose noise from ``seed`` (the next episode's noise is reproducible)."""
        self.sensor.reseed(seed)

    def initialize_episode(self, physics: CarPhysics) -> None:
        recorder = self.recorder  # attached before the reset, kept for the episode
        if recorder is not None:
            recorder.begin()
        self._record = recorder.sample if recorder is not None else None
        self._laps = recorder.laps if recorder is not None else None
        self.failure: str | None = None
        self.error: SimulationError | None = None  # the simulation's failure, if that ended it
        self.finished = False  # the requested laps are done
        self.timed_out = False  # the time limit ended the episode (a failure, truncated)
        self.t0 = 0.0  # s, the episode's start time (a drift start begins later)
        if self.car is None or self.car.physics is not physics:
            self.car = Car(physics, self.params)
        car, drift = self.car, self.start == "drift"
        if drift:
            self.drift_start(car)
            self.t0 = physics.time_s
        else:
            car.place(self.start if isinstance(self.start, StartState)
                      else StartState(self.task.start))
        self.sensor.attach(physics)
        self.sensor.reset(car.state, car.command)
        # Bound once: they run every control step.
        self._hold, self._checked, self._sense = car.hold, car.checked_state, self.sensor.update
        self._send = self.sensor.send
        self._version, self._sensed_for = 0, None  # _version counts the sensed states
        self._schedule = self.schedule(drift) if self.schedule is not None else None
        self.mode = self._schedule.mode if self._schedule is not None else "entry"
        self.target, self.busy, self._reported = 0, False, False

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
        limit, omega_max = self.params.steering.max_angle, self.params.drive.omega_max
        return specs.BoundedArray((2,), np.float64, minimum=[-limit, 0.0],
                                  maximum=[limit, omega_max], name="delta_rad,omega_rad_per_s")

    def before_step(self, action, physics: CarPhysics) -> None:
        """Record the sample the action was chosen on, judge the episode, hold the action."""
        delta, omega = float(action[0]), float(action[1])
        if not (math.isfinite(delta) and math.isfinite(omega)):
            self.fail(f"controller gave a non-finite command (delta={delta}, omega={omega})")
            delta, omega = self.car.command  # hold the last one for the final step
        data = physics.raw_data
        t = data.time
        schedule = self._schedule
        if not self._reported and schedule is not None:
            estimate = self.sensor.estimate
            schedule.update(self.sensor.state if estimate is None else estimate, t)
            self.mode, self.target = schedule.mode, schedule.target
        self._reported = False
        if self._record is not None:
            self._record(data, self.sensor.state, delta, omega, self.mode, self.target)
        if self.failure is None and not self.finished:
            laps = self._laps
            # The last lap ends as the final inertia drift starts: run on until its hand-over
            # has been judged, so every transition of the run has an outcome.
            if self.laps is not None and laps is not None and laps.completed >= self.laps \
                    and not self.busy:
                self.finished = True
            elif self.max_time is not None and t - self.t0 >= self.max_time - 1e-9:
                self.failure = time_limit_reason(self.max_time, self.laps, laps)
                self.timed_out = True
        self._hold(delta, omega)
        self._send(self.car.command)  # the estimator's model input: the command as held

    def after_step(self, physics: CarPhysics) -> None:
        """Check the new state (a failure ends the episode) and sense it."""
        if self.failure is not None or self.finished:
            return  # the episode is over: the step after its last sample is not judged
        try:
            self._sense(self._checked())
        except SimulationError as exc:
            self.error = exc
            self.failure = f"simulation failed ({exc.kind}): {exc}"
            return
        self._version += 1

    def _sensed(self) -> tuple[list[float], tuple[float, float, float]]:
        """(r, beta, V) and (e_slip, e_pos, e_dir) of the observed state against the current
        target, computed once per state and target (reward and observation share them)."""
        key = (self._version, self.target)
        if self._sensed_for != key:
            estimate = self.sensor.estimate
            x, y, psi, xdot, ydot, psidot = self.sensor.state if estimate is None \
                else estimate.tolist()
            beta = wrap_angle(math.atan2(ydot, xdot) - psi)
            self._sensed_values = ([psidot, beta, math.hypot(xdot, ydot)],
                                   self._errors_on[self.target](x, y, psi, beta))
            self._sensed_for = key
        return self._sensed_values

    def get_observation(self, physics: CarPhysics) -> collections.OrderedDict:
        (reduced, errors), k, estimate = self._sensed(), self.target, self.sensor.estimate
        # New arrays every step: a controller may keep or change what it was given.
        return collections.OrderedDict(
            state=np.array(self.sensor.state) if estimate is None else estimate.copy(),
            reduced=np.array(reduced), errors=np.array(errors),
            target=self._target_rows[k].copy(), target_index=self._target_indices[k].copy(),
            time=np.array(physics.raw_data.time))

    def observation_spec(self, physics: CarPhysics) -> collections.OrderedDict:
        return observation_spec(len(self.task.circles))

    def get_reward(self, physics: CarPhysics) -> float:
        w = self.settings.reward
        e_slip, e_pos, e_dir = self._sensed()[1]
        return -(w.e_pos * abs(e_pos) + w.e_slip * abs(e_slip) + w.e_dir * abs(e_dir)) \
            * self.params.sim.control_dt

    def get_termination(self, physics: CarPhysics) -> float | None:
        if self.timed_out:
            return 1.0  # truncated: the state itself is not terminal
        if self.failure is not None:
            return 0.0
        return 1.0 if self.finished else None


def recorder_for(task: Task, settings: MetricsConfig, frames: bool = False) -> Recorder:
    """A recorder of ``task``'s episodes, with ``frames`` at the video rate
    (``metrics.toml [video] fps``)."""
    return Recorder(task, 1.0 / settings.video.fps if frames else None)


def make_environment(task: str | Task, perturbation: Perturbation = NOMINAL, *,
                     noise: bool = False, seed: int | None = None,
                     start: str | StartState = "rest", time_limit: float | None = None,
                     laps: int | None = None, params: Params | None = None,
                     settings: MetricsConfig | None = None,
                     sensing: str | SensingProfile | None = None,
                     schedule: ScheduleFactory | None = None,
                     drift_start: DriftStart | None = None, record_frames: bool = False,
                     scene: Path = SCENE_FILE,
                     estimator: EstimatorFactory | None = None) -> control.Environment:
    """The environment of ``task`` (a built-in name, a task file or a
    :class:`~mjdrift.tasks.Task`) on the car of ``params`` (default: the packaged
    ``params.toml``) with ``perturbation`` (delay in s) and the task's ``schedule`` and
    ``drift_start`` (see :class:`DriftTask`), ``estimator`` the sensor's (see
    :class:`~mjdrift.sim.estimation.Sensor`). With ``laps`` or ``record_frames`` the task
    gets a recorder (:func:`mjdrift.run` attaches its own): it counts the laps and with
    ``record_frames`` keeps qpos at the video rate. ``time_limit`` (s) ends an episode (None:
    unlimited).
    """
    task = task if isinstance(task, Task) else load_task(task)
    params = params if params is not None else load_params()
    settings = settings if settings is not None else load_metrics_config()
    if time_limit is not None and not (math.isfinite(time_limit) and time_limit > 0):
        raise ValueError(f"time_limit must be a positive number of seconds, got {time_limit!r}")
    sensing = resolve(sensing, noise)
    physics = CarPhysics.build(params, perturbation, scene, imu=sensing.imu)
    drift_task = DriftTask(task, params, settings, noise=noise,
                           seed=0 if seed is None else seed, start=start, laps=laps,
                           max_time=time_limit, sensing=sensing, schedule=schedule,
                           drift_start=drift_start, estimator=estimator,
                           recorder=recorder_for(task, settings, record_frames)
                           if laps is not None or record_frames else None)
    # The task's time limit judges the episode (a failure with its reason); the
    # environment's is off so both never race.
    return control.Environment(physics, drift_task, n_sub_steps=params.sim.substeps,
                               legacy_step=False)
