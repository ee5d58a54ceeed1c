"""The car's grip relative to the library's design, estimated from its sustained drift.

g = a / a_t: a = V |r| (m/s^2) is the lateral acceleration of the car's sustained drift,
low-passed over ``[grip] time_constant``; a_t = V_t |r_t| that of the library's target drift
(1.9 x 1.9 m/s^2 for the nominal library). On a circle of the same radius a car with g times
the grip drives sqrt(g) times faster, which is how the library is used on it
(:mod:`mjdrift.datadriven.similarity`). Measured: g 0.805 on the x0.8 car, 1.205 on x1.2,
1.006 on the nominal one (docs/adaptation.md).
"""

from __future__ import annotations

import math

from mjdrift.params import GripParams

# s: consecutive sustained-drift samples further apart than this were split by the entry or
# an inertia drift, after which the drift is settling again.
_GAP = 0.05


class GripEstimate:
    """``observe(state, t)`` on every sustained-drift step; ``ratio`` is g (1 until then).

    ``target_acceleration``: a_t (m/s^2); ``dt``: the control period (s); ``start``: a ratio
    to start from (e.g. an overlay's), None for none."""

    def __init__(self, params: GripParams, target_acceleration: float, dt: float,
                 start: float | None = None):
        if not (math.isfinite(target_acceleration) and target_acceleration > 0):
            raise ValueError(f"target lateral acceleration must be > 0 m/s^2, got "
                             f"{target_acceleration}")
        self.params = params
        self.target_acceleration = float(target_acceleration)
        self.dt = float(dt)
        self.ratio = 1.0
        self._a_mean: float | None = None
        self._count_from = -math.inf
        self._t_last: float | None = None
        if start is not None:
            self._a_mean = float(start) * self.target_acceleration
            self.ratio = self._clip(float(start))

    def _clip(self, g: float) -> float:
        return min(max(g, self.params.min_ratio), self.params.max_ratio)

    def observe(self, state, t: float) -> float:
        """A sustained-drift step (full state x, y, psi, xdot, ydot, psidot as the controller
        sees it, world frame; time s): updates and returns the ratio (a few float operations)."""
        p = self.params
        if self._t_last is None or t - self._t_last > _GAP:
            self._count_from = t + p.settle_time
        self._t_last = t
        if t < self._count_from:
            return self.ratio
        a = math.hypot(float(state[3]), float(state[4])) * abs(float(state[5]))
        if self._a_mean is None:
            self._a_mean = a
        else:
            self._a_mean += min(1.0, self.dt / p.time_constant) * (a - self._a_mean)
        self.ratio = self._clip(self._a_mean / self.target_acceleration)
        return self.ratio


def target_lateral_acceleration(target) -> float:
    """a_t = V_t |r_t| (m/s^2) of a target drift (r rad/s, beta rad, V m/s)."""
    r, _, v = (float(x) for x in target)
    return abs(r) * v
