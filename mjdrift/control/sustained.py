"""Sustained drift around a target circle.

Structure (after Yang et al. 2022, with our own gains and an adaptive speed reference):

- inner loop, steering holds the sideslip: ``delta = ff + kp e + ki int(e) - kr (r - V kappa)``
  with ``e = beta - beta_ref``;
- outer loop, curvature feedback on the circle errors, ``kappa = 1/R + kp_pos e_pos -
  kd_dir e_dir`` (written for counter-clockwise, where e_dir > 0 points inward), realised through
  the speed: with all four tyres sliding, ``V^2 kappa`` equals the lateral acceleration the
  friction allows, which is estimated on line, so ``V_ref = sqrt(a_lat / kappa)``;
- speed loop on wheel speed: ``omega = V_ref * slip_ratio(beta_ref) / r_wheel + PI(V_ref - V)
  + k (|beta_ref| - |beta|)``: missing sideslip calls for faster-spinning wheels.

The controller is written for a counter-clockwise drift (beta < 0, r > 0); a clockwise circle
is handled by mirroring the measurements (beta, r, e_dir -> their negatives) and the steering
command. It is never told the friction: the lateral-acceleration estimate adapts to it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mjdrift.geometry import TWO_PI, Circle, drift_errors_on
from mjdrift.params import Params


def _clip(x: float, lo: float, hi: float) -> float:
    """``min(max(x, lo), hi)`` without the two builtin calls (which cost several times the
    comparisons on every control step); the same result, NaN included."""
    if lo > x:
        x = lo
    if hi < x:
        x = hi
    return x


@dataclass
class SustainedStatus:
    """Diagnostics of the last control step (normalised to counter-clockwise)."""

    e_slip: float = 0.0
    e_pos: float = 0.0
    e_dir: float = 0.0
    curvature: float = 0.0
    speed_ref: float = 0.0
    alat: float = 0.0


class SustainedDriftController:
    """Holds a drift at ``beta_ref`` on ``circle``; ``__call__(state) -> (delta, omega)``.

    ``state`` is the full state (x, y, psi, xdot, ydot, psidot) the controller sees (true or
    estimated), world frame, SI units.
    """

    def __init__(self, params: Params, circle: Circle, beta_ref: float = 1.0,
                 wheel_radius: float = 0.05):
        self.gains = params.sustained
        self.dt = params.sim.control_dt
        self.max_steer = params.steering.max_angle
        self.omega_max = params.drive.omega_max
        self.wheel_radius = wheel_radius
        self.status = SustainedStatus()
        self.alat = self.gains.alat_init
        self.set_target(circle, beta_ref)
        self.reset()

    def set_target(self, circle: Circle, beta_ref: float = 1.0) -> None:
        """Change the target circle; ``beta_ref`` is a magnitude, signed by the direction."""
        if not (math.isfinite(beta_ref) and 0.0 < abs(beta_ref) < math.pi / 2):
            raise ValueError(f"beta_ref magnitude must be in (0, pi/2) rad, got {beta_ref}")
        self.circle = circle
        self.beta_ref = circle.beta_ref(abs(beta_ref))
        self.mirror = float(circle.beta_sign)  # +1 flips a clockwise drift to counter-clockwise
        self._errors = drift_errors_on(circle, self.beta_ref)
        g = self.gains
        self._slip_ratio = g.slip_ratio + g.slip_ratio_slope * (abs(self.beta_ref) - 1.0)

    def reset(self, alat: float | None = None) -> None:
        """Clear integrators; keep (or set) the lateral-acceleration estimate."""
        self.beta_int = 0.0
        self.speed_int = 0.0
        if alat is not None:
            self.alat = alat

    def steady_start(self, speed: float) -> tuple[tuple[float, float, float],
                                                  tuple[float, float, float], float,
                                                  tuple[float, float]]:
        """A start in the steady drift this controller holds on its circle at ``speed`` m/s:
        (pose, world velocity, wheel speed, command) at bearing 0 of the circle, (xc + R, yc),
        moving along the tangent in the circle's sense at the reference sideslip."""
        circle = self.circle
        heading = circle.yaw_rate_sign * math.pi / 2  # direction of travel at (R, 0)
        omega = self.feedforward_omega(speed)
        steer = -circle.beta_sign * self.gains.steer_ff
        pose = (circle.center[0] + circle.radius, circle.center[1], heading - self.beta_ref)
        velocity = (speed * math.cos(heading), speed * math.sin(heading),
                    circle.yaw_rate_sign * speed / circle.radius)
        return pose, velocity, omega, (steer, omega)

    def feedforward_omega(self, speed: float) -> float:
        """Wheel speed (rad/s) that holds ``speed`` (m/s) at the reference sideslip."""
        return speed * self._slip_ratio / self.wheel_radius

    def __call__(self, state: np.ndarray) -> tuple[float, float]:
        g = self.gains
        # Python floats: the same IEEE arithmetic as numpy scalars, several times faster.
        x, y, psi, xdot, ydot, psidot = (state.tolist() if isinstance(state, np.ndarray)
                                         else [float(v) for v in state])
        speed = math.hypot(xdot, ydot)
        beta = math.remainder(math.atan2(ydot, xdot) - psi, TWO_PI)
        e_slip, e_pos, e_dir = self._errors(x, y, psi, beta)
        m = self.mirror
        # Normalised (counter-clockwise) quantities: beta < 0, r > 0, e_dir > 0 inward.
        e_n = -m * e_slip
        r_n = -m * psidot
        dir_n = -m * e_dir

        radius = self.circle.radius
        kappa = 1.0 / radius + g.pos_kp * e_pos - g.dir_kd * dir_n
        kappa = _clip(kappa, g.curvature_min, g.curvature_max)

        # Lateral acceleration actually achieved; only trusted while really drifting.
        if speed > 0.5 and abs(e_slip) < 0.3:
            alpha = self.dt / g.alat_tau
            self.alat += alpha * (speed * abs(psidot) - self.alat)
        speed_ref = math.sqrt(self.alat / kappa)

        # Steering: sideslip loop with anti-windup.
        self.beta_int = _clip(self.beta_int + g.beta_ki * e_n * self.dt, -g.beta_int_limit,
                              g.beta_int_limit)
        delta_n = g.steer_ff + g.beta_kp * e_n + self.beta_int - g.yaw_kr * (r_n - speed * kappa)
        # Steering demand beyond the lock cannot add sideslip; the wheels must (below).
        excess = delta_n - self.max_steer
        overdrive = excess if excess > 0.0 else 0.0  # max(0.0, excess)
        delta = -m * _clip(delta_n, -self.max_steer, self.max_steer)

        # Wheel speed: feedforward plus PI on speed, integral clamped.
        e_v = speed_ref - speed
        self.speed_int = _clip(self.speed_int + g.speed_ki * e_v * self.dt,
                               -g.speed_int_limit, g.speed_int_limit)
        # Missing sideslip calls for faster wheels (as in the paper's tracking law).
        omega = (speed_ref * self._slip_ratio / self.wheel_radius  # feedforward_omega
                 + g.speed_kp * e_v + self.speed_int
                 + g.beta_omega_k * e_n + g.lock_omega_k * overdrive)
        omega = _clip(omega, 0.0, self.omega_max)

        self.status = SustainedStatus(e_slip, e_pos, e_dir, kappa, speed_ref, self.alat)
        return delta, omega
