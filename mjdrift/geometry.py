"""Planar geometry of drifting: angle wrapping, target circles, the sustained-drift errors,
body-frame placement of primitives and mirroring.

Conventions (shared with the rest of mjdrift):

- World frame: x, y in metres, yaw ``psi`` in rad, counter-clockwise positive from +x.
- Body frame: ``x_b`` forward along the heading ``psi``, ``y_b`` to the left.
- Sideslip ``beta = atan2(ydot, xdot) - psi`` (rad), so the velocity direction is ``psi + beta``.
  The paper's convention: ``beta < 0`` on a counter-clockwise circle, ``beta > 0`` clockwise.
- A pose is ``(x, y, psi)``; a primitive's displacement is ``(dx_b, dy_b, dpsi)``.

Every function accepts scalars or numpy arrays (broadcast together); scalar inputs give Python
floats back, so the results can go straight into logs and summaries.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

TWO_PI = 2.0 * math.pi
# Scalars that take the math path (np.float64 is a float subclass); everything else (arrays,
# 0-d arrays, float32) goes through numpy.
_SCALAR = (float, int)
DIRECTIONS = ("ccw", "cw")

Pose = tuple[float, float, float]


def _wrap_scalar(a: float) -> float:
    """:func:`wrap_angle` of a Python float, with float arithmetic: Python's ``%`` on floats
    is C ``fmod`` plus the sign fix-up of ``np.mod``, so the result is bit for bit the same."""
    w = -((math.pi - a) % TWO_PI - math.pi)
    if w <= -math.pi:
        w += TWO_PI
    return w + 0.0


def _out(value: Any) -> Any:
    """A 0-d result as a Python float, anything else as an ndarray."""
    arr = np.asarray(value, dtype=float)
    return float(arr) if arr.ndim == 0 else arr


def wrap_angle(a: Any) -> Any:
    """Wrap angle(s) ``a`` (rad) to the half-open interval (-pi, pi].

    ``+pi`` stays ``+pi`` and ``-pi`` maps to ``+pi``. Works on scalars and arrays.
    """
    if isinstance(a, _SCALAR):  # Python or numpy float, int, bool: no array round trip
        return _wrap_scalar(float(a))
    a = np.asarray(a, dtype=float)
    # np.mod lands in [0, 2 pi); negating around it turns that into (-pi, pi].
    w = -(np.mod(math.pi - a, TWO_PI) - math.pi)
    # Rounding can give mod == 2 pi for tiny negative arguments, i.e. w == -pi: fold it back.
    w = np.where(w <= -math.pi, w + TWO_PI, w) + 0.0  # + 0.0 turns -0.0 into 0.0
    return _out(w)


@dataclass(frozen=True)
class Circle:
    """A target circle in the world frame.

    ``center`` (x, y) in m, ``radius`` in m, ``direction`` ``"ccw"`` (drift with beta < 0)
    or ``"cw"`` (beta > 0).

    Derived (read-only, like the fields): ``beta_sign``, the sign of the sideslip on this
    circle, -1 for ccw and +1 for cw (the paper's convention); ``yaw_rate_sign``, the sign of
    the yaw rate r while circling, +1 for ccw and -1 for cw.
    """

    center: tuple[float, float]
    radius: float
    direction: str

    def __post_init__(self) -> None:
        center = tuple(float(c) for c in self.center)
        if len(center) != 2 or not all(math.isfinite(c) for c in center):
            raise ValueError(f"Circle center must be two finite numbers, got {self.center!r}")
        if not (math.isfinite(self.radius) and self.radius > 0):
            raise ValueError(f"Circle radius must be finite and > 0, got {self.radius!r}")
        if self.direction not in DIRECTIONS:
            raise ValueError(f"Circle direction must be 'ccw' or 'cw', got {self.direction!r}")
        object.__setattr__(self, "center", center)
        object.__setattr__(self, "radius", float(self.radius))
        # The signs as plain attributes, not properties: the controllers read them on every
        # control step. Not fields: equality, hashing and the dict form stay the fields'.
        beta_sign = -1 if self.direction == "ccw" else 1
        object.__setattr__(self, "beta_sign", beta_sign)
        object.__setattr__(self, "yaw_rate_sign", -beta_sign)

    def beta_ref(self, magnitude: float = 1.0) -> float:
        """Reference sideslip (rad) on this circle for a given positive ``magnitude``."""
        return self.beta_sign * abs(float(magnitude))

    def tangent_heading(self, x: Any, y: Any) -> Any:
        """Desired velocity direction (rad, world) at world point(s) (x, y): the tangent of
        the circle through the car's bearing from the centre, pointing in ``direction``."""
        bearing = np.arctan2(np.asarray(y, float) - self.center[1],
                             np.asarray(x, float) - self.center[0])
        # ccw: bearing + pi/2; cw: bearing - pi/2.
        return wrap_angle(bearing - self.beta_sign * math.pi / 2.0)

    def point_at(self, bearing: float) -> tuple[float, float]:
        """World point (m) on the circle at ``bearing`` (rad) seen from the centre."""
        return (self.center[0] + self.radius * math.cos(bearing),
                self.center[1] + self.radius * math.sin(bearing))

    def distance_to(self, other: Circle) -> float:
        """Centre-to-centre distance (m)."""
        return math.hypot(other.center[0] - self.center[0], other.center[1] - self.center[1])

    def transformed(self, rotation_rad: float, translation: tuple[float, float]) -> Circle:
        """This circle rotated by ``rotation_rad`` about the world origin, then translated."""
        x, y, _ = transform_pose((*self.center, 0.0), rotation_rad, translation)
        return Circle((x, y), self.radius, self.direction)

    def mirrored(self) -> Circle:
        """Reflection about the world x axis; a reflection reverses the sense of travel."""
        return Circle((self.center[0], -self.center[1]), self.radius,
                      "cw" if self.direction == "ccw" else "ccw")


def _sign(v: float) -> float:
    """``np.sign`` of a float: -1.0, 0.0, +1.0, or NaN for NaN."""
    return 1.0 if v > 0.0 else (-1.0 if v < 0.0 else (0.0 if v == 0.0 else math.nan))


def _dir_errors_scalar(x: float, y: float, psi: float, beta: float, xc: float, yc: float,
                       radius: float, beta_ref: float, sign: float) -> tuple[float, float, float]:
    """:func:`_dir_errors` of floats with ``math`` (the control loop's path: an array round
    trip costs ~20 us). ``sign`` = sgn(beta_ref), non-zero. Same formulas; ``math.hypot`` and
    ``math.atan2`` may differ from numpy's in the last bit."""
    e_pos = math.hypot(x - xc, y - yc) - radius
    e_dir = _wrap_scalar(psi + beta - math.atan2(yc - y, xc - x) - sign * math.pi / 2.0)
    return beta - beta_ref, e_pos, e_dir


def _dir_errors(x, y, psi, beta, xc, yc, radius, beta_ref):
    if (isinstance(x, _SCALAR) and isinstance(y, _SCALAR) and isinstance(psi, _SCALAR)
            and isinstance(beta, _SCALAR) and isinstance(xc, _SCALAR)
            and isinstance(yc, _SCALAR) and isinstance(radius, _SCALAR)
            and isinstance(beta_ref, _SCALAR)):
        sign = _sign(float(beta_ref))
        if sign == 0.0:
            raise ValueError("beta_ref must be non-zero: its sign selects the circle's "
                             "direction")
        return _dir_errors_scalar(float(x), float(y), float(psi), float(beta), float(xc),
                                  float(yc), float(radius), float(beta_ref), sign)
    x, y, psi, beta, xc, yc, radius, beta_ref = (
        np.asarray(v, dtype=float) for v in (x, y, psi, beta, xc, yc, radius, beta_ref)
    )
    sign = np.sign(beta_ref)
    if np.any(sign == 0):
        raise ValueError("beta_ref must be non-zero: its sign selects the circle's direction")
    e_slip = beta - beta_ref
    e_pos = np.hypot(x - xc, y - yc) - radius
    # -sgn(beta_ref) pi/2, not the paper's printed +sgn(beta) pi/2 (which is +-pi on the circle
    # with the paper's own conventions); the reference's sign never flips during a transient.
    e_dir = wrap_angle(psi + beta - np.arctan2(yc - y, xc - x) - sign * math.pi / 2.0)
    return _out(e_slip), _out(e_pos), _out(e_dir)


def drift_errors(x: Any, y: Any, psi: Any, beta: Any, circle: Circle,
                 beta_ref: Any = None) -> tuple[Any, Any, Any]:
    """Sustained-drift errors ``(e_slip, e_pos, e_dir)`` against ``circle`` (paper eq. error).

    Inputs: world position x, y (m), yaw psi (rad), sideslip beta (rad), reference sideslip
    ``beta_ref`` (rad; default ``circle.beta_ref(1.0)``). Scalars or broadcastable arrays.

    - ``e_slip = beta - beta_ref`` (rad).
    - ``e_pos = |p - c| - R`` (m): signed, positive outside the circle.
    - ``e_dir = wrap(psi + beta - atan2(yc - y, xc - x) - sgn(beta_ref) pi/2)`` (rad), in
      (-pi, pi]: the velocity direction minus the tangent direction (the direction
      perpendicular to the bearing centre -> car, pointing along the circle's sense). It is 0
      when the velocity is tangent and in the right sense, +-pi when circling the wrong way.
      Positive is a counter-clockwise rotation of the velocity away from the tangent, so
      ``sgn(beta_ref) * e_dir > 0`` means the velocity points *outward* of the circle
      (for ccw: e_dir > 0 inward; for cw: e_dir > 0 outward).

    The sign in the ``pi/2`` term is the reference's (the circle's direction), not the measured
    beta's, so e_dir does not jump by pi while beta crosses zero during an inertia drift.
    The paper prints ``+sgn(beta) pi/2``, which with its own conventions is +-pi on a perfect
    circle; ``-sgn(.) pi/2`` is the intended error.
    """
    if beta_ref is None:
        beta_ref = circle.beta_ref(1.0)
    if (isinstance(x, _SCALAR) and isinstance(y, _SCALAR) and isinstance(psi, _SCALAR)
            and isinstance(beta, _SCALAR) and isinstance(beta_ref, _SCALAR)):
        # Scalars (every control step): the same checks and formulas without numpy.
        sign = _sign(float(beta_ref))
        if sign != circle.beta_sign:  # also NaN and 0, as np.sign(...) != beta_sign is
            raise ValueError(
                f"beta_ref {beta_ref!r} has the wrong sign for a {circle.direction} circle "
                f"(expected sign {circle.beta_sign:+d})"
            )
        center = circle.center
        return _dir_errors_scalar(float(x), float(y), float(psi), float(beta), center[0],
                                  center[1], circle.radius, float(beta_ref), sign)
    if np.any(np.sign(np.asarray(beta_ref, float)) != circle.beta_sign):
        raise ValueError(
            f"beta_ref {beta_ref!r} has the wrong sign for a {circle.direction} circle "
            f"(expected sign {circle.beta_sign:+d})"
        )
    return _dir_errors(x, y, psi, beta, circle.center[0], circle.center[1], circle.radius,
                       beta_ref)


def drift_errors_on(circle: Circle, beta_ref: Any = None) -> Callable[..., tuple]:
    """:func:`drift_errors` against one fixed ``circle`` and ``beta_ref``, checked once: a
    function ``(x, y, psi, beta) -> (e_slip, e_pos, e_dir)`` of Python floats.

    For the controllers and monitors that judge every control step against the same circle;
    the same formulas as the scalar path of :func:`drift_errors`, so the same bits."""
    if beta_ref is None:
        beta_ref = circle.beta_ref(1.0)
    beta_ref = float(beta_ref)
    sign = _sign(beta_ref)
    if sign != circle.beta_sign:
        raise ValueError(
            f"beta_ref {beta_ref!r} has the wrong sign for a {circle.direction} circle "
            f"(expected sign {circle.beta_sign:+d})"
        )
    xc, yc = circle.center
    radius = circle.radius
    quarter_turn = sign * math.pi / 2.0
    hypot, atan2, pi = math.hypot, math.atan2, math.pi

    def errors(x: float, y: float, psi: float, beta: float) -> tuple[float, float, float]:
        # _dir_errors_scalar with _wrap_scalar, inlined: two calls less per step.
        e_dir = -((pi - (psi + beta - atan2(yc - y, xc - x) - quarter_turn)) % TWO_PI - pi)
        if e_dir <= -pi:
            e_dir += TWO_PI
        return beta - beta_ref, hypot(x - xc, y - yc) - radius, e_dir + 0.0

    return errors


def drift_errors_many(x: Any, y: Any, psi: Any, beta: Any, xc: Any, yc: Any, radius: Any,
                      beta_ref: Any) -> tuple[Any, Any, Any]:
    """Vectorised :func:`drift_errors` with a per-sample circle (for logs that switch circles).

    All arguments broadcast together: pose (m, m, rad), sideslip (rad), circle centre (m),
    radius (m) and a non-zero reference sideslip (rad) whose sign gives each sample's direction.
    Returns arrays ``(e_slip, e_pos, e_dir)`` with the same conventions as :func:`drift_errors`.
    """
    return _dir_errors(x, y, psi, beta, xc, yc, radius, beta_ref)


# --- poses and body-frame displacements ---------------------------------------------------

def body_to_world(pose: Any, dx_b: Any, dy_b: Any, dpsi: Any) -> tuple[Any, Any, Any]:
    """End pose of a displacement measured in the start body frame.

    ``pose = (x, y, psi)`` (m, m, rad, world); ``dx_b`` forward, ``dy_b`` left (m, start body
    frame); ``dpsi`` the yaw change (rad). The end yaw is ``psi + dpsi`` *unwrapped*: a
    primitive's yaw change is continuous and the caller decides when to wrap.
    """
    x, y, psi = pose
    if (isinstance(x, _SCALAR) and isinstance(y, _SCALAR) and isinstance(psi, _SCALAR)
            and isinstance(dx_b, _SCALAR) and isinstance(dy_b, _SCALAR)
            and isinstance(dpsi, _SCALAR)):
        # Converted one by one: a generator over the six costs more than the arithmetic.
        x, y, psi, dx_b, dy_b, dpsi = (float(x), float(y), float(psi), float(dx_b),
                                       float(dy_b), float(dpsi))
        c, s = math.cos(psi), math.sin(psi)
        return x + c * dx_b - s * dy_b, y + s * dx_b + c * dy_b, psi + dpsi
    x, y, psi = (np.asarray(v, dtype=float) for v in pose)
    c, s = np.cos(psi), np.sin(psi)
    dx_b, dy_b, dpsi = (np.asarray(v, dtype=float) for v in (dx_b, dy_b, dpsi))
    return _out(x + c * dx_b - s * dy_b), _out(y + s * dx_b + c * dy_b), _out(psi + dpsi)


def world_to_body(start_pose: Any, end_pose: Any) -> tuple[Any, Any, Any]:
    """Displacement ``(dx_b, dy_b, dpsi)`` from ``start_pose`` to ``end_pose`` (both world
    (x, y, psi)), position in the start body frame (m). ``dpsi`` is the *wrapped* yaw
    difference in (-pi, pi]: two poses cannot tell how many turns lie between them; a
    primitive's true yaw change comes from integrating its trajectory.
    """
    x0, y0, psi0 = (np.asarray(v, dtype=float) for v in start_pose)
    x1, y1, psi1 = (np.asarray(v, dtype=float) for v in end_pose)
    c, s = np.cos(psi0), np.sin(psi0)
    dx, dy = x1 - x0, y1 - y0
    return _out(c * dx + s * dy), _out(-s * dx + c * dy), wrap_angle(psi1 - psi0)


def transform_pose(pose: Any, rotation_rad: float,
                   translation: tuple[float, float]) -> tuple[Any, Any, Any]:
    """World pose rotated by ``rotation_rad`` about the world origin, then translated (m)."""
    x, y, psi = (np.asarray(v, dtype=float) for v in pose)
    c, s = math.cos(rotation_rad), math.sin(rotation_rad)
    return (_out(c * x - s * y + translation[0]), _out(s * x + c * y + translation[1]),
            _out(psi + rotation_rad))


# --- mirroring (reflection about the x axis: ccw <-> cw) ------------------------------------

def mirror_pose(pose: Any) -> tuple[Any, Any, Any]:
    """World pose reflected about the world x axis: (x, y, psi) -> (x, -y, -psi)."""
    x, y, psi = (np.asarray(v, dtype=float) for v in pose)
    return _out(x), _out(-y), _out(-psi)


def mirror_displacement(dx_b: Any, dy_b: Any, dpsi: Any) -> tuple[Any, Any, Any]:
    """Body-frame displacement of the mirrored primitive: (dx, dy, dpsi) -> (dx, -dy, -dpsi)."""
    return _out(dx_b), _out(-np.asarray(dy_b, float)), _out(-np.asarray(dpsi, float))


def mirror_reduced_state(r: Any, beta: Any, v: Any) -> tuple[Any, Any, Any]:
    """Reduced state of the mirrored motion: (r, beta, V) -> (-r, -beta, V) (rad/s, rad, m/s)."""
    return _out(-np.asarray(r, float)), _out(-np.asarray(beta, float)), _out(v)


def mirror_inputs(delta: Any, omega: Any) -> tuple[Any, Any]:
    """Inputs of the mirrored motion: (delta, omega) -> (-delta, omega) (rad, rad/s)."""
    return _out(-np.asarray(delta, float)), _out(omega)


def lateral_acceleration(state: Any) -> float:
    """V |r| (m/s^2) of a full state (x, y, psi, xdot, ydot, psidot): the centripetal
    acceleration of steady motion on a circle, the sustained-drift controller's speed law."""
    return float(math.hypot(state[3], state[4]) * abs(state[5]))
