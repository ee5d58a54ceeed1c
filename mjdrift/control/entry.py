"""Entry from rest: the guide manoeuvre that brings a standing car into sustained drift.

Phases: ``runup`` (accelerate along the straight line from the start pose to the first
circle's tangent point, steering onto that line), ``kick`` (full lock into the turn and
spinning wheels just before the tangent point: the rear steps out) and ``drift`` (the
sustained-drift controller takes over once |beta| reaches ``handover_beta``). Gains in
params.toml [entry].
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from mjdrift.control.sustained import SustainedDriftController
from mjdrift.geometry import Circle, wrap_angle
from mjdrift.params import Params

if TYPE_CHECKING:
    from mjdrift.tasks import Task


class EntryError(RuntimeError):
    """The entry manoeuvre did not reach a drift in time."""


class EntryManoeuvre:
    """Drives from a rest pose into drift on ``circle``; ``__call__(state, t) -> (delta, omega)``.

    ``start`` is the rest pose (x, y, psi) in the world frame; the run-up line goes from there
    along psi. ``phase`` is "runup", "kick" or "drift"; ``handover_time`` is when the
    sustained-drift controller took over (None before).
    """

    @classmethod
    def for_task(cls, task: Task, params: Params, wheel_radius: float) -> EntryManoeuvre:
        """The entry onto ``task``'s first circle, handing over to a new sustained-drift
        controller on that circle at the task's sideslip (``.sustained``), as every driver
        starts."""
        circle = task.circles[0]
        sustained = SustainedDriftController(params, circle, task.beta_ref, wheel_radius)
        return cls(params, circle, task.start, sustained, wheel_radius)

    def __init__(self, params: Params, circle: Circle, start: tuple[float, float, float],
                 sustained: SustainedDriftController, wheel_radius: float):
        self.p = params.entry
        self.circle = circle
        self.start = np.asarray(start, dtype=float)
        self.sustained = sustained
        self.wheel_radius = wheel_radius
        self.phase = "runup"
        self.handover_time: float | None = None
        self._heading = float(self.start[2])
        self._dir = np.array([math.cos(self._heading), math.sin(self._heading)])
        # Where the run-up line meets the circle tangentially (or passes closest to it).
        to_centre = np.asarray(circle.center) - self.start[:2]
        along = float(to_centre @ self._dir)
        self._kick_at = along  # distance along the run-up line to the tangent point

    def __call__(self, state: np.ndarray, t: float) -> tuple[float, float]:
        if self.phase == "drift":  # most calls: straight to the controller
            return self.sustained(state)
        p = self.p
        x, y, psi, xdot, ydot, _ = state
        speed = math.hypot(xdot, ydot)
        if t > p.timeout:
            raise EntryError(
                f"entry manoeuvre did not reach |beta| >= {p.handover_beta} rad within "
                f"{p.timeout} s (phase {self.phase!r}, speed {speed:.2f} m/s)"
            )
        rel = np.array([x, y]) - self.start[:2]
        along = float(rel @ self._dir)
        if self.phase == "runup":
            lateral = float(self._dir[0] * rel[1] - self._dir[1] * rel[0])
            delta = p.heading_kp * wrap_angle(self._heading - psi) - p.lateral_kp * lateral
            omega = min(p.speed, 0.3 + p.accel * t) / self.wheel_radius
            if along >= self._kick_at - p.kick_lead * max(speed, 0.1):
                self.phase = "kick"
            return delta, omega
        beta = math.remainder(math.atan2(ydot, xdot) - psi, 2 * math.pi)
        if abs(beta) >= p.handover_beta:
            self.phase = "drift"
            self.handover_time = t
            self.sustained.reset()
            return self.sustained(state)
        return -self.circle.beta_sign * p.kick_steer, p.kick_omega
