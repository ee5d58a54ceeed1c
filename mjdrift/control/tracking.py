"""Feedforward/feedback tracking of an inertia-drift primitive (paper section IV-B).

At control step k (period ``primitive.dt``, the control period) with reference sample
``(r_bar, beta_bar, V_bar, omega_bar, delta_bar)``::

    omega = omega_bar - k_V (V - V_bar) - k_beta (|beta| - |beta_bar|)
    delta = delta_bar - k_r (r - r_bar) - k_psi (psi_travel - psi_bar_travel)

The last term (optional, ``yaw_gain``; the planner uses it, calibration does not) feeds back
the yaw the car has turned since the switch against the reference's (the trapezoidal integral
of r_bar): the yaw-rate term alone lets a small yaw-rate deficit add up to a heading error,
which moves where the manoeuvre ends. With ``error_filter`` (s; the planner's, calibration has
none) the three errors r - r_bar, |beta| - |beta_bar|, V - V_bar pass a first-order low-pass
before the gains: the estimator's noise is filtered while the flip's fast motion, which the
reference carries, is not delayed; the feedback on the deviation is, which actuator delay
makes costly (the planner leaves it off by default).

Units: r in rad/s, beta in rad, V in m/s, omega in rad/s (wheel speed), delta in rad (front
wheel angle, + left). The law is mirror-invariant (|beta|, and r with delta change sign
together), so one set of gains serves both directions.

Signs that make sense for this car (all gains >= 0), measured in MuJoCo by
``tests/test_tracking.py``: a recorded 1.5 s manoeuvre re-tracked from six perturbed starts,
mean scaled error over the last 0.5 s (open loop, all gains 0: 0.61; shipped gains: 0.36):

- ``k_beta > 0``: too much |beta| -> less wheel speed (spinning rear wheels lose lateral grip,
  so wheel speed sets the sideslip; the sustained-drift controller uses the same sign).
  Alone: +100 -> 0.58, -100 -> 4.06 (diverges).
- ``k_r > 0``: too much yaw rate -> steer less into the turn (the front lateral force sets the
  yaw moment; its direction follows delta even while the front tyres slide).
  Alone: +0.3 -> 0.46, -0.3 -> 1.38.
- ``k_V > 0``: too fast -> less wheel speed. Weak and not usable alone (+40 -> 1.20, -40 ->
  1.29, both worse than open loop: in a drift wheel speed mainly moves the sideslip and the
  speed follows from friction), but with the other two terms +40 -> 0.36 against -40 -> 1.33.

Time alignment: the actuators have a transport delay (10 ms) and a first-order lag (30 ms
steering, 50 ms drive), so the feedforward may be read ``feedforward_advance`` seconds ahead
of the feedback reference (rounded to samples, held at the last sample at the end). Measured on
the calibration references (bicycle-model optima): 0.04 s and 0.08 s *raised* the terminal
error (2.7 -> 3.2 -> 3.4), so the shipped value is 0.

Saturation: the command is clipped to the actuator limits of ``params.toml``
(|delta| <= steering.max_angle, 0 <= omega <= drive.omega_max), the same clip the simulator
applies, so the recorded command is the one the car received; ``status`` tells when it bit.
The law has no integrator, so clipping needs no anti-windup.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mjdrift.params import CONFIG_DIR, ParameterError, Params, build_section, read_toml
from mjdrift.primitives.primitive import Primitive

CALIBRATION_FILE = CONFIG_DIR / "calibration.toml"


@dataclass(frozen=True)
class TrackingGains:
    """Gains of the tracking law (``calibration.toml`` [tracking])."""

    k_V: float  # (rad/s) of wheel speed per m/s of speed excess
    k_beta: float  # (rad/s) of wheel speed per rad of |beta| excess
    k_r: float  # rad of steering per rad/s of yaw-rate excess
    feedforward_advance: float  # s, the feedforward is read this far ahead (actuator lag)

    def validate(self, where: str) -> None:
        if self.feedforward_advance < 0 or self.feedforward_advance > 0.5:
            raise ParameterError(f"{where}.feedforward_advance: must be in [0, 0.5] s, got "
                                 f"{self.feedforward_advance}")


def load_tracking_gains(path: str | Path | None = None) -> TrackingGains:
    """The [tracking] table of ``calibration.toml`` (or of ``path``), validated."""
    path = Path(path) if path is not None else CALIBRATION_FILE
    data = read_toml(path)
    if "tracking" not in data:
        raise ParameterError(f"{path}: missing section [tracking]")
    return build_section(TrackingGains, data["tracking"], f"{path}[tracking]")


@dataclass
class TrackingStatus:
    """Diagnostics of the last command: errors (measured - reference, as the law used them:
    low-passed with an error filter) and saturation."""

    k: int = 0
    e_r: float = 0.0  # rad/s
    e_beta: float = 0.0  # rad, |beta| - |beta_bar|
    e_V: float = 0.0  # m/s
    delta_saturated: bool = False
    omega_saturated: bool = False


class PrimitiveTracker:
    """Tracks ``primitive`` sample by sample; ``__call__(state, k) -> (delta, omega)``.

    ``state`` is the full state (x, y, psi, xdot, ydot, psidot) the controller sees (world
    frame, SI units); ``k`` is the sample index since the switch onto the primitive (0 at the
    switch; the command returned for k is held from sample k to k + 1). ``done`` becomes True
    once the command for the last interval (k = T - 2) has been issued: the reference is
    exhausted when the car reaches sample T - 1. Calls beyond that hold the last sample.
    """

    def __init__(self, params: Params, gains: TrackingGains, primitive: Primitive,
                 yaw_gain: float = 0.0, error_filter: float = 0.0):
        if abs(primitive.dt - params.sim.control_dt) > 1e-9:
            raise ValueError(f"primitive dt {primitive.dt} s differs from the control period "
                             f"{params.sim.control_dt} s: resample it first")
        self.gains = gains
        self.primitive = primitive
        self.max_steer = params.steering.max_angle
        self.omega_max = params.drive.omega_max
        self.advance = int(round(gains.feedforward_advance / primitive.dt))
        tau = primitive.tau
        self._r, self._beta, self._v = tau[:, 0], np.abs(tau[:, 1]), tau[:, 2]
        self._omega, self._delta = tau[:, 3], tau[:, 4]
        # The same samples as Python lists for the per-step law (indexing a list and float
        # arithmetic are several times faster than on numpy scalars; same values).
        self._r_l, self._beta_l, self._v_l = (self._r.tolist(), self._beta.tolist(),
                                              self._v.tolist())
        self._omega_l, self._delta_l = self._omega.tolist(), self._delta.tolist()
        self._last = primitive.T - 1
        self.status = TrackingStatus()
        self._last_k = -1
        if not (math.isfinite(yaw_gain) and yaw_gain >= 0):
            raise ValueError(f"yaw_gain must be a number >= 0 (rad/rad), got {yaw_gain}")
        self.yaw_gain = float(yaw_gain)
        if not (math.isfinite(error_filter) and error_filter >= 0):
            raise ValueError(f"error_filter must be a time constant >= 0 s, got {error_filter}")
        # First-order low-pass of the (r, |beta|, V) tracking errors, per control step: the
        # reference carries the flip's fast motion, so what is filtered is the slow deviation
        # from it, and the estimator's noise in it (0: the errors as measured).
        self._alpha = primitive.dt / (error_filter + primitive.dt)
        self._errors: tuple[float, float, float] | None = None
        # Reference yaw turned since the switch (rad), and the car's, accumulated per call
        # (the car's is also what the planner records as the manoeuvre's dpsi).
        r = self._r
        self._yaw_ref_l = np.concatenate(
            [[0.0], np.cumsum(0.5 * (r[1:] + r[:-1]) * primitive.dt)]).tolist()
        self._yaw_travel = 0.0
        self._last_psi: float | None = None

    @property
    def yaw_travel(self) -> float:
        """Yaw (rad, counter-clockwise +) the car has turned since the first call."""
        return self._yaw_travel

    @property
    def steps(self) -> int:
        """Number of control steps the reference spans (T - 1)."""
        return self._last

    @property
    def done(self) -> bool:
        return self._last_k >= self._last - 1

    def reference(self, k: int) -> np.ndarray:
        """Reference sample (r, beta, V, omega, delta) at index k (held beyond the end)."""
        return self.primitive.tau[min(max(int(k), 0), self.primitive.T - 1)].copy()

    def __call__(self, state: Any, k: int) -> tuple[float, float]:
        g = self.gains
        last = self._last
        j = min(max(int(k), 0), last)
        j_ff = min(j + self.advance, last)
        _, _, psi, xdot, ydot, psidot = (state.tolist() if isinstance(state, np.ndarray)
                                         else [float(s) for s in state])
        speed = math.hypot(xdot, ydot)
        beta = math.remainder(math.atan2(ydot, xdot) - psi, 2.0 * math.pi)
        e_r = psidot - self._r_l[j]
        e_beta = abs(beta) - self._beta_l[j]
        e_v = speed - self._v_l[j]
        if self._alpha < 1.0:
            if self._errors is not None:
                a, (f_r, f_beta, f_v) = self._alpha, self._errors
                e_r, e_beta, e_v = (f_r + a * (e_r - f_r), f_beta + a * (e_beta - f_beta),
                                    f_v + a * (e_v - f_v))
            self._errors = (e_r, e_beta, e_v)
        omega = self._omega_l[j_ff] - g.k_V * e_v - g.k_beta * e_beta
        delta = self._delta_l[j_ff] - g.k_r * e_r
        if self._last_psi is not None:
            self._yaw_travel += math.remainder(psi - self._last_psi, 2.0 * math.pi)
        self._last_psi = psi
        if self.yaw_gain:
            delta -= self.yaw_gain * (self._yaw_travel - self._yaw_ref_l[j])
        omega_c = min(max(omega, 0.0), self.omega_max)
        delta_c = min(max(delta, -self.max_steer), self.max_steer)
        self.status = TrackingStatus(j, e_r, e_beta, e_v, delta_c != delta, omega_c != omega)
        self._last_k = max(self._last_k, int(k))
        return delta_c, omega_c
