"""When is a sustained drift settled? Errors inside thresholds for a hold time.

The errors judged are those the controller sees (true or estimated state). With pose noise the
Kalman velocity estimate puts short spikes on e_slip and e_dir, so the errors may be low-pass
filtered first (time constant ``filter_tau`` s; 0 = raw).
"""

from __future__ import annotations

import math

import numpy as np

from mjdrift.geometry import Circle, drift_errors_on, wrap_angle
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
        self.inside_since: float | None = None
        self.settled = False
        self._drift_errors = drift_errors_on(circle, beta_ref)
        self._errors: tuple[float, float, float] | None = None

    @property
    def errors(self) -> np.ndarray | None:
        """The last (filtered) (e_slip, e_pos, e_dir); None before the first update."""
        return None if self._errors is None else np.array(self._errors)

    def update(self, state: np.ndarray, t: float) -> bool:
        # Python floats: this runs every control step (the same IEEE arithmetic as numpy's
        # on 3-vectors, without the array overhead).
        x, y, psi, xdot, ydot, _ = (state.tolist() if isinstance(state, np.ndarray)
                                    else [float(v) for v in state])
        beta = wrap_angle(math.atan2(ydot, xdot) - psi)
        e_slip, e_pos, e_dir = self._drift_errors(x, y, psi, beta)
        previous = self._errors
        if previous is not None and self.filter_tau > 0:
            alpha = min(1.0, self.dt / self.filter_tau)
            f_slip, f_pos, f_dir = previous
            e_slip = f_slip + alpha * (e_slip - f_slip)
            e_pos = f_pos + alpha * (e_pos - f_pos)
            # e_dir lives on the circle: no mean of +pi and -pi.
            e_dir = wrap_angle(f_dir + alpha * wrap_angle(e_dir - f_dir))
        self._errors = (e_slip, e_pos, e_dir)
        s = self.thresholds
        if abs(e_slip) <= s.e_slip and abs(e_pos) <= s.e_pos and abs(e_dir) <= s.e_dir:
            if self.inside_since is None:
                self.inside_since = t
            if t - self.inside_since >= s.hold - 1e-9:
                self.settled = True
        else:
            self.inside_since = None
        return self.settled
