"""The project's target schedule for a controller that names no target (the task's own,
:class:`mjdrift.sim.env.Schedule`): "entry" until the drift on circle 0 has settled
(``params.toml [settle]`` on the errors the controller sees), then "sustained", the target
passing on at each tangency point after ``metrics.toml [targets] dwell`` revolutions.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from mjdrift.control.settle import SettleMonitor
from mjdrift.geometry import wrap_angle
from mjdrift.params import Params
from mjdrift.run_settings import MetricsConfig
from mjdrift.tasks import Task, task_crossings


class TargetSchedule:
    """The schedule of one episode on ``task``; ``started``: the episode starts in the
    settled drift (no entry)."""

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

    def update(self, state: Sequence[float], t: float) -> None:
        """Feed the observed full state (x, y, psi, xdot, ydot, psidot; world frame) of a
        sample at time ``t`` (s)."""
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


def target_schedule(task: Task, params: Params, settings: MetricsConfig):
    """The factory of :class:`TargetSchedule` for ``task`` (what
    :class:`~mjdrift.sim.env.DriftTask` takes as ``schedule``)."""

    def schedule(started: bool) -> TargetSchedule:
        return TargetSchedule(task, params, settings, started)

    return schedule
