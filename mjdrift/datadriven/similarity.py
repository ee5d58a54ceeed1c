"""The library used on a car of other grip: the similarity of drifts on the same circles.

A car with g times the grip of the library's design (:mod:`mjdrift.control.grip`) drives the
same circles sqrt(g) times faster and everything happens 1/sqrt(g) times sooner. So a car's
reduced state (r rad/s, beta rad, V m/s) is looked up as (r / sqrt(g), beta, V / sqrt(g)); the
prediction made there holds for the car with T / sqrt(g) samples and terminal (r, V) x
sqrt(g), the displacement unchanged (same circles); the tracked reference is resampled to
1/sqrt(g) of its duration with r, V and the wheel speed x sqrt(g), beta and steering as they
are. ``root`` below is sqrt(g).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from mjdrift.datadriven.reference import Prediction
from mjdrift.primitives.primitive import Primitive


def library_state(state, root: float) -> tuple[float, float, float]:
    """The library state equivalent to the car's reduced ``state``: (r, V) / root."""
    r, beta, v = (float(x) for x in state)
    return (r / root, beta, v / root)


def car_state(state, root: float) -> tuple[float, float, float]:
    """The inverse of :func:`library_state`: (r, V) x root."""
    r, beta, v = (float(x) for x in state)
    return (r * root, beta, v * root)


def prediction_for_car(pred: Prediction, root: float, grip: float | None = None
                       ) -> Prediction:
    """A library prediction made at the library state, for the car: T / root samples,
    terminal (r, V) x root; the displacement is the library's. ``grip``: the ratio to record
    in it (``Prediction.grip``), None to leave it."""
    if root == 1.0:
        return pred
    r, beta, v = pred.terminal.tolist()
    changes = {"T": max(2, int(round(pred.T / root))),
               "terminal": np.array((r * root, beta, v * root))}
    if grip is not None:
        changes["grip"] = grip
    return dataclasses.replace(pred, **changes)


def trajectory_for_car(tau: np.ndarray, root: float) -> np.ndarray:
    """A library trajectory (T x 5: r, beta, V, omega, delta per control step) for the car:
    resampled at the control period to 1/root of its duration (first and last sample kept),
    r, V and omega x root. A new array, also for root 1."""
    if root == 1.0:
        return tau.copy()
    T = len(tau)
    n = max(2, int(round((T - 1) / root)) + 1)
    u = np.linspace(0.0, T - 1.0, n)
    grid = np.arange(T, dtype=float)
    out = np.column_stack([np.interp(u, grid, tau[:, c]) for c in range(tau.shape[1])])
    out[:, (0, 2, 3)] *= root
    return out


class GripSimilarity:
    """A primitive set (:class:`~mjdrift.datadriven.reference.PrimitiveSet`) seen from a car
    of grip ratio ``grip`` (:meth:`set_grip`; 1: the library as it is).

    A prediction remembers the ratio it was made for (``Prediction.grip``), and the reference
    of a prediction is stretched with that ratio: the manoeuvre tracked is the one predicted,
    even when the estimate has moved since (and a reference made ready a step early is the
    one the switch would make). Everything else is the wrapped set's."""

    def __init__(self, base):
        self.base = base
        self.grip = 1.0
        self._root = 1.0

    def set_grip(self, ratio: float) -> None:
        self.grip = float(ratio)
        self._root = math.sqrt(self.grip)

    def __getattr__(self, name):  # primitives, table, method, solvers, ...
        return getattr(self.base, name)

    def library_state(self, state) -> tuple[float, float, float]:
        """The library state equivalent to the car's ``state`` at the current ratio."""
        return library_state(state, self._root)

    def car_state(self, state) -> tuple[float, float, float]:
        """The car's state equivalent to a library ``state`` at the current ratio."""
        return car_state(state, self._root)

    def prediction_for_car(self, pred: Prediction) -> Prediction:
        """A library prediction for the car at the current ratio (recorded in it)."""
        return prediction_for_car(pred, self._root, self.grip)

    def predict(self, direction: str, state) -> Prediction:
        return self.prediction_for_car(self.base.predict(direction, self.library_state(state)))

    def reference(self, direction: str, state, prediction: Prediction | None = None
                  ) -> Primitive:
        root = math.sqrt(prediction.grip) if prediction is not None else self._root
        ref = self.base.reference(direction, library_state(state, root), prediction)
        if root == 1.0:
            return ref
        return dataclasses.replace(ref, tau=trajectory_for_car(ref.tau, root))
