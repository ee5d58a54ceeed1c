"""What drives the car through a task: the driver interface shared by the single-circle
driver, the primitive planner and the baselines.

A *driver* maps the state it sees to a command, ``driver(measured_state, t) -> (delta,
omega)`` (world-frame full state (x, y, psi, xdot, ydot, psidot) in SI units; t in s;
steering angle in rad, wheel speed in rad/s), and exposes what it is doing: ``mode``
("entry", "sustained" or "inertia"), ``target_index`` (index into ``task.circles`` of the
circle it currently targets) and ``events`` (its switches, :class:`ModeEvent`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class ModeEvent:
    """A switch of a driver: at time ``t`` (s) it entered ``mode`` on circle ``target``, for
    ``reason``; ``data`` holds what it predicted or measured there (JSON-ready)."""

    t: float
    mode: str
    target: int
    reason: str
    data: dict = field(default_factory=dict)


class Driver(Protocol):
    """What :func:`mjdrift.analysis.runner.run_episode` drives the car with (see the module
    docstring)."""

    mode: str
    target_index: int
    events: list[ModeEvent]

    def __call__(self, state: np.ndarray, t: float) -> tuple[float, float]: ...

    def begin_in_drift(self, state: np.ndarray, t: float,
                       command: tuple[float, float]) -> None:
        """Start in the settled sustained drift on circle 0 the car is in (the environment's
        ``start="drift"``), holding ``command``, instead of with the entry from rest."""
