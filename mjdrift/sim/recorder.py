"""What an episode leaves behind: the log (one row per control step, the true state), the
MuJoCo qpos at the video rate and the laps.

A :class:`Recorder` is attached to a :class:`~mjdrift.sim.env.DriftTask` (``task.recorder``,
by :func:`mjdrift.analysis.runner.run`); a task without one records nothing.
"""

from __future__ import annotations

import math
from array import array
from dataclasses import dataclass, field

import numpy as np

from mjdrift.geometry import drift_errors_many, wrap_angle
from mjdrift.tasks import Task

# Columns of the episode log, in order, with units.
LOG_COLUMNS = {
    "t": "s", "x": "m", "y": "m", "psi": "rad", "r": "rad/s", "beta": "rad", "V": "m/s",
    "delta": "rad", "omega": "rad/s", "mode": "entry|sustained|inertia",
    "target": "index into task circles", "e_slip": "rad", "e_pos": "m", "e_dir": "rad",
    "lap": "lap in progress, 0 = not counted yet",
}
STATE_SIZE = 6  # floats of a full state (x, y, psi, xdot, ydot, psidot)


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


@dataclass
class EpisodeRecord:
    """The samples of one episode (one row per control step).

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


class Recorder:
    """Records the episodes of ``task``: :attr:`record` (None before the first) and
    :attr:`laps`, both new at each :meth:`begin`; with ``frame_dt`` (s) also qpos at that
    period (the video's frames)."""

    def __init__(self, task: Task, frame_dt: float | None = None):
        self.task = task
        self.frame_dt = frame_dt
        self.record: EpisodeRecord | None = None
        self.laps = LapCounter(task)

    def begin(self) -> None:
        """A new episode: empty records, no lap counted."""
        self.record = EpisodeRecord()
        self.laps = LapCounter(self.task)

    def sample(self, data, state: tuple[float, ...], delta: float, omega: float, mode: str,
               target: int) -> None:
        """The sample a command was chosen on: ``data`` the mjData (time, qpos), ``state``
        the true full state, (delta, omega) the command before saturation, the task's mode
        and target; counts the laps."""
        rec = self.record
        t = data.time
        if self.frame_dt is not None and t >= len(rec.frames) * self.frame_dt - 1e-9:
            rec.frame_times.append(t)
            rec.frames.append(data.qpos.copy())
        rec.times.append(t)
        rec.states.extend(state)
        rec.deltas.append(delta)
        rec.omegas.append(omega)
        rec.modes.append(mode)
        rec.targets.append(target)
        counter = self.laps
        done = False
        if mode != "entry" or counter.started:
            done = counter.update(state[0], state[1], target)
        # The sample that closes a lap belongs to that lap, not to the next one.
        rec.laps.append(counter.completed + (not done) if counter.started else 0)

    def log(self) -> dict[str, np.ndarray]:
        """The log columns of :data:`LOG_COLUMNS` from the records so far (true state)."""
        rec = self.record if self.record is not None else EpisodeRecord()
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
