"""Entry manoeuvre from rest, then sustained drift on a task's only circle (a driver: see
:class:`mjdrift.control.controllers.Driver`)."""

from __future__ import annotations

import numpy as np

from mjdrift.control.controllers import ModeEvent
from mjdrift.control.entry import EntryManoeuvre
from mjdrift.control.settle import SettleMonitor
from mjdrift.geometry import lateral_acceleration
from mjdrift.params import Params
from mjdrift.tasks import Task


class SingleCircleDriver:
    """Entry manoeuvre, then sustained drift on the task's only circle.

    ``mode`` is "entry" until the entry has *settled* (:class:`SettleMonitor`: the errors the
    driver sees, low-pass filtered with time constant ``settle_filter`` s, inside the
    ``[settle]`` thresholds for ``hold`` s on end). The switch labels the run (it starts lap
    counting and the settled window); the command is the same.
    """

    def __init__(self, task: Task, params: Params, wheel_radius: float,
                 settle_filter: float = 0.0):
        if len(task.circles) != 1:
            raise ValueError(f"{task.name}: SingleCircleDriver drives one circle, the task "
                             f"has {len(task.circles)}")
        self.circle = task.circles[0]
        self.settle = params.settle
        self.monitor = SettleMonitor(self.circle, task.beta_ref_of(0), params.settle,
                                     params.sim.control_dt, settle_filter)
        self.entry = EntryManoeuvre.for_task(task, params, wheel_radius)
        self.sustained = self.entry.sustained
        self.mode = "entry"
        self.target_index = 0
        self.events = [ModeEvent(0.0, "entry", 0, "start: run-up from rest")]
        self._phase = self.entry.phase

    def begin_in_drift(self, state: np.ndarray, t: float, command: tuple[float, float]) -> None:
        """Start in the sustained drift the car is already in (no entry)."""
        self.sustained.reset(alat=lateral_acceleration(state))
        self.mode = "sustained"
        self.events.append(ModeEvent(t, "sustained", 0, "drift start"))

    def __call__(self, state: np.ndarray, t: float) -> tuple[float, float]:
        if self.mode == "sustained":
            return self.sustained(state)
        command = self.entry(state, t)
        if self.entry.phase != self._phase:
            self._phase = self.entry.phase
            self.events.append(ModeEvent(t, "entry", 0, f"entry phase {self._phase}"))
        if self._phase == "drift" and self.monitor.update(state, t):
            self.mode = "sustained"
            self.events.append(ModeEvent(
                t, "sustained", 0, f"entry settled (inside [settle] for {self.settle.hold:g} s)"))
        return command
