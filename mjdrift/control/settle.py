"""When is a sustained drift settled? Errors inside thresholds for a hold time.

The errors judged are those the controller sees (true or estimated state). With pose noise the
Kalman velocity estimate puts short spikes on e_slip and e_dir, so the errors may be low-pass
filtered first (time constant ``filter_tau`` s; 0 = raw).
"""

from __future__ import annotations

import math

import numpy as np

from mjdrift.geometry import Circle, drift_errors, wrap_angle
from mjdrift.params import SettleParams


class SettleMonitor:
    """``update(state, t) -> bool``: True once the drift on ``circle`` has settled.

    ``state`` is the full state (x, y, psi, xdot, ydot, psidot), world frame; ``beta_ref`` the
    signed reference sideslip (rad). ``errors`` holds the last (filtered) (e_slip, e_pos, e_dir).
    """

    def __init__(self, circle: Circle, beta_ref: float, thresholds: SettleParams, dt: float,
                 filter_tau: float = 0.0):
        self.circle = circle
        self.beta_ref = beta_ref
        self.thresholds = thresholds
        self.dt = dt
        self.filter_tau = filter_tau
        self.errors: np.ndarray | None = None
        self.inside_since: float | None = None
        self.settled = False

    def update(self, state: np.ndarray, t: float) -> bool:
        x, y, psi, xdot, ydot, _ = state
        beta = wrap_angle(math.atan2(ydot, xdot) - psi)
        errors = np.array(drift_errors(x, y, psi, beta, self.circle, self.beta_ref))
        if self.errors is None or self.filter_tau <= 0:
            self.errors = errors
        else:
            alpha = min(1.0, self.dt / self.filter_tau)
            step = errors - self.errors
            step[2] = wrap_angle(step[2])  # e_dir lives on the circle: no mean of +pi and -pi
            self.errors = self.errors + alpha * step
            self.errors[2] = wrap_angle(self.errors[2])
        e_slip, e_pos, e_dir = np.abs(self.errors)
        s = self.thresholds
        if e_slip <= s.e_slip and e_pos <= s.e_pos and e_dir <= s.e_dir:
            if self.inside_since is None:
                self.inside_since = t
            if t - self.inside_since >= s.hold - 1e-9:
                self.settled = True
        else:
            self.inside_since = None
        return self.settled
