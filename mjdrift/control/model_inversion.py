"""Path-following drift by nonlinear inversion of the bicycle model (a baseline in the spirit of
Goh, Goel and Gerdes 2020, "Toward automated vehicle control beyond the stability limits:
drifting along a general path").

Goh et al. track the path with the rotation rate of the velocity vector (the course rate
chi_dot = r + beta_dot), stabilise the sideslip with the yaw acceleration, and invert a
vehicle model for the inputs that produce the required state derivatives. On this car (4WD,
locked differential, all four tyres sliding in a drift) the course rate cannot be commanded
through the inputs: the total tyre force is pinned at about mu m g, so chi_dot = a_perp / V
with a_perp nearly fixed, and the model's sensitivity of beta_dot to (delta, omega) at the
drift equilibrium is ~0.03 against ~16 for r_dot (see :func:`mjdrift.design.bicycle.linearize`).
The path is therefore followed through the speed, which is what the course-rate law becomes
when the force is saturated (kappa = a_perp / V^2), and the inversion solves the model's r_dot
and V_dot rows for (delta, omega):

- path loop (errors against the target circle, written for counter-clockwise):
  ``kappa_des = 1/R + pos_kp e_pos - dir_kd e_dir + int(pos_ki e_pos)`` and
  ``V_des = sqrt(a_ref / kappa_des)``, with ``a_ref = V_eq^2 / R`` from the model's drift
  equilibrium at (beta_ref, R) (:func:`mjdrift.design.bicycle.drift_equilibrium`);
  ``Vdot_des = speed_k (V_des - V)``;
- sideslip loop through the yaw rate (beta_dot = chi_dot - r):
  ``betadot_des = -beta_k e_beta - int(beta_ki e_beta)``,
  ``r_des = chi_dot_est - betadot_des`` with ``chi_dot_est`` a blend of the model's course rate
  ``r + f_beta(x, u_prev)`` and the path's ``V kappa_des``; ``rdot_des = yaw_k (r_des - r)``;
- inversion: (delta, omega) minimises the weighted squared residual of the model's
  (r_dot, beta_dot, V_dot) against the desired values plus a penalty on the change from the
  previous command, inside the actuator box, by a few Gauss-Newton steps on the exact CasADi
  Jacobian (:func:`solve_inputs`).

A change of circle (:meth:`ModelInversionController.set_target`) flips the sign of the
sideslip reference. With ``flip_time`` > 0 the reference then follows a transition profile,
as Goh et al.'s references along a path do: the sideslip ramps linearly from the measured
value to the new reference over ``flip_time`` s, with its own speed reference
(``flip_speed``) and wheel-speed floor (``flip_omega_min``) meanwhile.

The controller is written for a counter-clockwise drift (beta < 0, r > 0); a clockwise circle
is handled by mirroring (beta, r, e_dir, delta -> their negatives), which the bicycle model is
symmetric under. Gains: ``config/baselines.toml`` [model_inversion] (:class:`InversionGains`).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from mjdrift.design.bicycle import (
    BicycleParams,
    NoEquilibriumError,
    drift_equilibrium,
    reduced_dynamics,
)
from mjdrift.geometry import Circle, drift_errors, wrap_angle
from mjdrift.params import ParameterError, Params


@dataclass(frozen=True)
class InversionGains:
    """Gains of :class:`ModelInversionController` (``baselines.toml`` [model_inversion]).

    Units: see the TOML file; all loops are written for counter-clockwise drift.
    """

    beta_k: float  # 1/s, desired sideslip rate per rad of sideslip error
    beta_ki: float  # 1/s^2, integral of the sideslip error
    beta_int_limit: float  # rad/s, bound of the sideslip integral term
    beta_int_window: float  # rad, integrate only while |e_slip| is below this
    betadot_max: float  # rad/s, bound of the desired sideslip rate
    yaw_k: float  # 1/s, desired yaw acceleration per rad/s of yaw-rate error
    rdot_max: float  # rad/s^2, bound of the desired yaw acceleration
    course_model_weight: float  # -, 0..1: chi_dot from the model (1) or from V kappa_des (0)
    pos_kp: float  # 1/m^2, curvature per metre of position error
    dir_kd: float  # 1/(m rad), curvature per rad of direction error
    pos_ki: float  # 1/(m^2 s), integral of the position error
    pos_int_limit: float  # 1/m, bound of the curvature integral term
    pos_int_window: float  # m, integrate only while |e_pos| is below this
    approach_angle: float  # rad, largest inward approach angle of the guidance (0 = linear law)
    curvature_min: float  # 1/m
    curvature_max: float  # 1/m
    speed_k: float  # 1/s, desired acceleration per m/s of speed error
    vdot_max: float  # m/s^2, bound of the desired acceleration
    weight_rdot: float  # s^2/rad, weight of the yaw-acceleration residual
    weight_betadot: float  # s/rad, weight of the sideslip-rate residual
    weight_vdot: float  # s^2/m, weight of the acceleration residual
    reg_delta: float  # rad, a steering change this large costs one weighted residual unit
    reg_omega: float  # rad/s, likewise for the wheel speed
    omega_min: float  # rad/s, lowest wheel speed commanded (keeps the rear sliding)
    iterations: float  # Gauss-Newton steps per control step (whole number >= 1)
    flip_time: float  # s, ramp of the sideslip reference after a change of circle (0 = step)
    flip_speed: float  # m/s, speed reference during that ramp (0 = the path loop's)
    flip_omega_min: float  # rad/s, lowest wheel speed during the ramp

    def validate(self, where: str) -> None:
        positive = ("betadot_max", "rdot_max", "curvature_min", "curvature_max", "vdot_max",
                    "reg_delta", "reg_omega", "yaw_k", "speed_k", "beta_int_window",
                    "pos_int_window")
        for name in positive:
            if getattr(self, name) <= 0:
                raise ParameterError(f"{where}.{name}: must be > 0, got {getattr(self, name)}")
        non_negative = ("beta_k", "beta_ki", "beta_int_limit", "pos_kp", "dir_kd", "pos_ki",
                        "pos_int_limit", "weight_rdot", "weight_betadot", "weight_vdot",
                        "omega_min", "flip_time", "flip_speed", "flip_omega_min",
                        "approach_angle")
        for name in non_negative:
            if getattr(self, name) < 0:
                raise ParameterError(f"{where}.{name}: must be >= 0, got {getattr(self, name)}")
        if self.approach_angle >= math.pi / 2:
            raise ParameterError(f"{where}.approach_angle: must be below pi/2 rad, got "
                                 f"{self.approach_angle}")
        if not 0.0 <= self.course_model_weight <= 1.0:
            raise ParameterError(f"{where}.course_model_weight: must be in [0, 1], got "
                                 f"{self.course_model_weight}")
        if self.curvature_min >= self.curvature_max:
            raise ParameterError(f"{where}: curvature_min ({self.curvature_min}) must be below "
                                 f"curvature_max ({self.curvature_max})")
        if self.iterations != int(self.iterations) or not 1 <= self.iterations <= 20:
            raise ParameterError(f"{where}.iterations: must be a whole number from 1 to 20, "
                                 f"got {self.iterations}")
        if self.weight_rdot + self.weight_betadot + self.weight_vdot <= 0:
            raise ParameterError(f"{where}: at least one of weight_rdot, weight_betadot, "
                                 f"weight_vdot must be > 0")


# --- the inversion -------------------------------------------------------------------------

@functools.lru_cache(maxsize=8)
def model_function(bike: BicycleParams) -> ca.Function:
    """CasADi function (x (r, beta, V), u (delta, omega)) -> (f(x, u), df/du): the reduced
    dynamics of eq. rbV (rad/s^2, rad/s, m/s^2) and their 3x2 input Jacobian."""
    x = ca.SX.sym("x", 3)
    u = ca.SX.sym("u", 2)
    f = reduced_dynamics(x, u, bike)
    return ca.Function("rbv_inv", [x, u], [f, ca.jacobian(f, u)])


def _box_lsq2(a: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """argmin ||a z - b||^2 over the box lo <= z <= hi for two unknowns (a: n x 2, full rank).

    A convex quadratic's minimum over a rectangle is the free minimum, or the minimum along one
    edge (one variable at a bound, the other clipped), or a corner: try them all.
    """
    candidates = []
    free = np.linalg.lstsq(a, b, rcond=None)[0]
    if np.all(free >= lo) and np.all(free <= hi):
        return free
    for i in (0, 1):
        j = 1 - i
        col = a[:, j]
        den = float(col @ col)
        for bound in (lo[i], hi[i]):
            z = np.empty(2)
            z[i] = bound
            z[j] = float(col @ (b - a[:, i] * bound)) / den if den > 0 else 0.0
            z[j] = min(max(z[j], lo[j]), hi[j])
            candidates.append(z)
    costs = [float(np.sum((a @ z - b) ** 2)) for z in candidates]
    return candidates[int(np.argmin(costs))]


def solve_inputs(fn: ca.Function, state: np.ndarray, desired: np.ndarray, weights: np.ndarray,
                 u_prev: np.ndarray, reg: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                 iterations: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Inputs (delta [rad], omega [rad/s]) whose model derivatives match ``desired``.

    Minimises ``sum_i (w_i (f_i(x, u) - d_i))^2 + sum_j ((u_j - u_prev_j) / reg_j)^2`` over
    ``lo <= u <= hi`` by ``iterations`` Gauss-Newton steps from ``u_prev``, each a box-
    constrained linear least-squares problem on the exact Jacobian. ``state`` is (r [rad/s],
    beta [rad], V [m/s]); ``desired`` (r_dot, beta_dot, V_dot) in rad/s^2, rad/s, m/s^2;
    ``fn`` from :func:`model_function`. Returns (u, f(x, u)).
    """
    u = np.clip(np.asarray(u_prev, float), lo, hi)
    u_prev = np.asarray(u_prev, float)
    w = np.asarray(weights, float)
    reg_rows = np.diag(1.0 / np.asarray(reg, float))
    for _ in range(iterations):
        f, jac = (np.asarray(m, float) for m in fn(state, u))
        f = f.ravel()
        a = np.vstack([w[:, None] * jac, reg_rows])
        b = np.concatenate([-w * (f - desired), -(u - u_prev) / reg])
        u = u + _box_lsq2(a, b, lo - u, hi - u)
    f = np.asarray(fn(state, u)[0], float).ravel()
    return u, f


@functools.lru_cache(maxsize=32)
def reference_drift(bike: BicycleParams, beta_ref: float, radius: float) -> tuple[float, float]:
    """(V_eq [m/s], a_ref = V_eq^2 / R [m/s^2]) of the model's steady drift at ``beta_ref``
    (rad, counter-clockwise sign) on a circle of ``radius`` (m)."""
    try:
        eq = drift_equilibrium(bike, -abs(beta_ref), R=radius)
    except NoEquilibriumError as exc:
        raise ValueError(f"model inversion: the bicycle model has no steady drift at "
                         f"|beta| {abs(beta_ref):g} rad on R {radius:g} m: {exc}") from None
    return eq.V, eq.V ** 2 / radius


# --- the controller ------------------------------------------------------------------------

@dataclass
class InversionStatus:
    """Diagnostics of the last control step (normalised to counter-clockwise; SI units)."""

    e_slip: float = 0.0
    e_pos: float = 0.0
    e_dir: float = 0.0
    beta_ref: float = 0.0  # rad, the (possibly ramping) reference in use
    curvature: float = 0.0  # 1/m, kappa_des
    speed_ref: float = 0.0  # m/s, V_des
    r_des: float = 0.0  # rad/s
    desired: tuple = (0.0, 0.0, 0.0)  # (r_dot, beta_dot, V_dot) asked of the model
    achieved: tuple = (0.0, 0.0, 0.0)  # what the model predicts for the solved inputs


class ModelInversionController:
    """Holds a drift at ``beta_ref`` on ``circle`` by model inversion;
    ``__call__(state) -> (delta [rad], omega [rad/s])``.

    ``state`` is the full state (x, y, psi, xdot, ydot, psidot) the controller sees, world
    frame, SI units; ``bike`` the design model that is inverted.
    """

    def __init__(self, params: Params, bike: BicycleParams, gains: InversionGains,
                 circle: Circle, beta_ref: float = 1.0):
        self.gains = gains
        self.bike = bike
        self.dt = params.sim.control_dt
        self.max_steer = min(params.steering.max_angle, bike.max_steer)
        self.omega_max = min(params.drive.omega_max, bike.omega_max)
        self.fn = model_function(bike)
        self.status = InversionStatus()
        # Normalised (counter-clockwise) previous command: the warm start and the
        # regularisation's anchor.
        self.u_prev = np.array([0.0, 0.0])
        self.beta_int = 0.0
        self.pos_int = 0.0
        self._ramp_from: float | None = None
        self._ramp_steps = 0
        self.set_target(circle, beta_ref)

    def set_target(self, circle: Circle, beta_ref: float = 1.0) -> None:
        """Change the target circle; ``beta_ref`` is a magnitude, signed by the direction.

        With ``flip_time`` > 0 the sideslip reference then ramps from the measured sideslip to
        the new one over ``flip_time`` s (started by the next call); else it steps.
        """
        if not (math.isfinite(beta_ref) and 0.0 < abs(beta_ref) < math.pi / 2):
            raise ValueError(f"beta_ref magnitude must be in (0, pi/2) rad, got {beta_ref}")
        old = getattr(self, "circle", None)
        self.circle = circle
        self.beta_ref = circle.beta_ref(abs(beta_ref))
        self.beta_ref_n = -abs(beta_ref)
        self.mirror = float(circle.beta_sign)  # +1 flips a clockwise drift to counter-clockwise
        self.v_eq, self.a_ref = reference_drift(self.bike, abs(beta_ref), circle.radius)
        if old is not None and old.direction != circle.direction:
            # The normalised frame flips with the direction: mirror the previous command too.
            self.u_prev = self.u_prev * np.array([-1.0, 1.0])
            if self.gains.flip_time > 0:
                self._ramp_from, self._ramp_steps = math.nan, 0  # measured on the next call

    def start(self, delta: float, omega: float) -> None:
        """Take over from another controller whose last command was (delta, omega) (rad,
        rad/s): warm start there and clear the integrators."""
        self.u_prev = np.array([-self.mirror * delta, omega], dtype=float)
        self.beta_int = 0.0
        self.pos_int = 0.0
        self._ramp_from = None

    def _reference_sideslip(self, beta_n: float) -> float:
        g = self.gains
        if self._ramp_from is None:
            return self.beta_ref_n
        if math.isnan(self._ramp_from):
            self._ramp_from = beta_n
        self._ramp_steps += 1
        frac = min(1.0, self._ramp_steps * self.dt / g.flip_time)
        if frac >= 1.0:
            self._ramp_from = None
        return self._ramp_from + frac * (self.beta_ref_n - self._ramp_from) if frac < 1.0 \
            else self.beta_ref_n

    def _path_curvature(self, e_pos: float, dir_n: float) -> float:
        """Curvature (1/m) the path loop asks for, before the integral and the limits.

        ``approach_angle`` = 0: the linear law ``1/R + pos_kp e_pos - dir_kd e_dir``. Else a
        vector field with the same slopes on the circle: the velocity should point inward by
        ``theta_d = approach_angle tanh(e_pos / l)``, and the curvature is the one that keeps
        the current angle to the bearing, ``cos(e_dir) / d``, plus ``dir_kd (theta_d -
        e_dir)``; l is set so that d(kappa)/d(e_pos) on the circle equals ``pos_kp``. Far
        from the circle the position term saturates instead of pinning the curvature at its
        limit, so the car turns towards the circle rather than looping.
        """
        g = self.gains
        radius = self.circle.radius
        if g.approach_angle <= 0 or g.dir_kd <= 0:
            return 1.0 / radius + g.pos_kp * e_pos - g.dir_kd * dir_n
        slope = (g.pos_kp + 1.0 / radius ** 2) / g.dir_kd  # rad of approach per m of error
        theta_d = g.approach_angle * math.tanh(slope * e_pos / g.approach_angle)
        distance = max(radius + e_pos, 0.25 * radius)
        return math.cos(dir_n) / distance + g.dir_kd * (theta_d - dir_n)

    def __call__(self, state: np.ndarray) -> tuple[float, float]:
        g = self.gains
        x, y, psi, xdot, ydot, psidot = state
        speed = max(math.hypot(xdot, ydot), 0.2)  # the model needs V > 0
        beta = wrap_angle(math.atan2(ydot, xdot) - psi)
        e_slip, e_pos, e_dir = drift_errors(x, y, psi, beta, self.circle, self.beta_ref)
        m = self.mirror
        beta_n, r_n, dir_n = -m * beta, -m * psidot, -m * e_dir
        x_n = np.array([r_n, beta_n, speed])

        # Path loop: the curvature the path needs, realised through the speed.
        if abs(e_pos) < g.pos_int_window and abs(e_slip) < g.beta_int_window:
            self.pos_int = min(max(self.pos_int + g.pos_ki * e_pos * self.dt,
                                   -g.pos_int_limit), g.pos_int_limit)
        kappa = self._path_curvature(e_pos, dir_n) + self.pos_int
        kappa = min(max(kappa, g.curvature_min), g.curvature_max)
        speed_ref = math.sqrt(self.a_ref / kappa)
        # Sideslip loop through the yaw rate (beta_dot = chi_dot - r).
        flipping = self._ramp_from is not None
        beta_ref_n = self._reference_sideslip(beta_n)
        if flipping and g.flip_speed > 0:
            speed_ref = g.flip_speed
        vdot_des = min(max(g.speed_k * (speed_ref - speed), -g.vdot_max), g.vdot_max)

        e_beta = beta_n - beta_ref_n
        if abs(e_beta) < g.beta_int_window:
            self.beta_int = min(max(self.beta_int + g.beta_ki * e_beta * self.dt,
                                    -g.beta_int_limit), g.beta_int_limit)
        betadot_des = min(max(-g.beta_k * e_beta - self.beta_int, -g.betadot_max),
                          g.betadot_max)
        f_prev = np.asarray(self.fn(x_n, self.u_prev)[0], float).ravel()
        chi_model = r_n + f_prev[1]
        # The path's course rate, but no more than the friction allows (V chi_dot <= a_ref):
        # beyond that it only winds the yaw rate up into a spin.
        chi_path = min(speed * kappa, self.a_ref / speed)
        chi_dot = g.course_model_weight * chi_model + (1.0 - g.course_model_weight) * chi_path
        r_des = chi_dot - betadot_des
        rdot_des = min(max(g.yaw_k * (r_des - r_n), -g.rdot_max), g.rdot_max)

        desired = np.array([rdot_des, betadot_des, vdot_des])
        weights = np.array([g.weight_rdot, g.weight_betadot, g.weight_vdot])
        omega_min = g.flip_omega_min if flipping else g.omega_min
        lo = np.array([-self.max_steer, min(omega_min, self.omega_max)])
        hi = np.array([self.max_steer, self.omega_max])
        u, achieved = solve_inputs(self.fn, x_n, desired, weights, self.u_prev,
                                   np.array([g.reg_delta, g.reg_omega]), lo, hi,
                                   int(g.iterations))
        self.u_prev = u
        self.status = InversionStatus(e_slip, e_pos, e_dir, beta_ref_n, kappa, speed_ref, r_des,
                                      tuple(desired), tuple(achieved))
        return float(-m * u[0]), float(u[1])
