"""Bicycle design model with a Pacejka combined-slip tyre (paper section III, eqs. rbV, xypsi).

The model is written once against a tiny backend dispatch (:func:`_ops`): every function takes
numpy floats/arrays *or* CasADi symbols (SX/MX/DM) and returns the same kind, so the trajectory
optimiser differentiates exactly the code that the numpy simulations run.

Conventions (shared with :mod:`mjdrift.geometry`):

- World frame: ``x, y`` (m), yaw ``psi`` (rad, counter-clockwise positive from +x).
- Body frame: ``x_b`` forward along the heading, ``y_b`` to the left; wheel frames the same,
  the front one turned by the steering angle ``delta`` (rad, positive to the left).
- Full state ``X = (x, y, psi, xdot, ydot, psidot)`` (world frame), input ``U = (delta, omega)``
  with ``omega`` (rad/s) the common speed of all four wheels (4WD, locked differential).
- Reduced state ``(r, beta, V)``: yaw rate (rad/s), sideslip ``beta = atan2(ydot, xdot) - psi``
  (rad, in (-pi, pi]) and speed (m/s).  The velocity points along ``psi + beta``.
- Drift direction (paper): ``beta < 0`` with ``r > 0`` is a counter-clockwise drift (the
  velocity points to the right of the heading, the nose into the circle); ``beta > 0`` with
  ``r < 0`` is clockwise.  On a circle of radius ``R``: ``r = -sign(beta) V / R``.
- Mirror symmetry: ``(r, beta, V; delta, omega) -> (-r, -beta, V; -delta, omega)``.

Numpy arrays hold the components on the *last* axis (state ``(..., 3)``, inputs ``(..., 2)``,
full state ``(..., 6)``), so a trajectory of shape ``(T, 3)`` is evaluated in one call; CasADi
arguments are column vectors (or lists of scalars) and give column vectors back.
"""

from __future__ import annotations

import functools
import math
import numbers
import os
import tempfile
from dataclasses import dataclass, fields
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import casadi as ca
import numpy as np
from scipy.optimize import least_squares

from mjdrift import params as _params
from mjdrift.params import ParameterError

__all__ = [
    "BicycleParams",
    "Tyre",
    "DOUBLE_TRACK_KEYS",
    "Equilibrium",
    "NoEquilibriumError",
    "EQUILIBRIUM_TOL",
    "load_bicycle",
    "load_bicycle_file",
    "save_bicycle",
    "magic_formula",
    "friction_limit",
    "normal_loads",
    "load_transfer",
    "wheel_force",
    "tyre_forces",
    "reduced_dynamics",
    "pose_kinematics",
    "full_dynamics",
    "reduced_from_full",
    "full_from_reduced",
    "casadi_function",
    "linearize",
    "drift_equilibrium",
]

# Added under the square root of |s|^2: keeps |s| and mu(|s|)/|s| differentiable at zero slip
# (pure rolling), where s/|s| would otherwise be 0/0.  Negligible for any slip above ~1e-4.
_SLIP_TINY = 1e-10

# Residual norm (SI units of (rdot, betadot, Vdot)) below which an equilibrium counts as exact.
EQUILIBRIUM_TOL = 1e-9

_CASADI_TYPES = (ca.SX, ca.MX, ca.DM)


# --------------------------------------------------------------------------------------------
# Parameters
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Tyre:
    """Pacejka magic-formula coefficients of one axle's tyres (-)."""

    B: float  # stiffness factor
    C: float  # shape factor
    D: float  # peak friction coefficient
    E: float  # curvature factor, <= 1


# The keys a single-track record with one tyre leaves out (BicycleParams.as_record).
DOUBLE_TRACK_KEYS = ("track", "cg_height", "B_rear", "C_rear", "D_rear", "E_rear")


@dataclass(frozen=True)
class BicycleParams:
    """Design model parameters (SI units).

    With ``track = cg_height = 0`` and one tyre this is the paper's bicycle: one lumped wheel
    per axle under its static load.  With ``track > 0`` each axle has a left and a right wheel
    (the locked differential spins all four at ``omega``, so the inner and outer wheels slip
    differently) and with ``cg_height > 0`` the normal loads follow the body-frame
    acceleration; the state and inputs stay (r, beta, V) and (delta, omega)."""

    mass: float  # kg
    yaw_inertia: float  # kg m^2, about the vertical axis through the CoM
    lf: float  # m, CoM to front axle
    lr: float  # m, CoM to rear axle
    wheel_radius: float  # m
    B: float  # Pacejka stiffness factor (-)
    C: float  # Pacejka shape factor (-)
    D: float  # Pacejka peak friction coefficient (-)
    E: float  # Pacejka curvature factor (-), <= 1
    gravity: float  # m/s^2
    slip_eps: float  # m/s, floor of the slip denominator (wheel surface speed) at lock
    max_steer: float  # rad, |delta| limit
    omega_max: float  # rad/s, wheel speed limit (0 <= omega <= omega_max)
    # The double-track extension (0 and the front tyre: the paper's single-track bicycle).
    track: float = 0.0  # m, distance between the left and right contacts (0: one wheel per axle)
    cg_height: float = 0.0  # m, CoM height for the load transfer (0: static axle loads)
    B_rear: float | None = None  # rear-axle tyre (None: the front's B, C, D, E)
    C_rear: float | None = None
    D_rear: float | None = None
    E_rear: float | None = None

    @property
    def front_tyre(self) -> Tyre:
        return Tyre(self.B, self.C, self.D, self.E)

    @property
    def rear_tyre(self) -> Tyre:
        """The rear axle's tyre: each coefficient left None is the front's."""
        front = self.front_tyre
        return Tyre(*(getattr(front, k) if getattr(self, f"{k}_rear") is None
                      else getattr(self, f"{k}_rear") for k in ("B", "C", "D", "E")))

    @property
    def single_track(self) -> bool:
        """True for the paper's bicycle: one lumped wheel per axle, static loads."""
        return self.track == 0.0 and self.cg_height == 0.0

    def as_record(self) -> dict[str, float]:
        """The values as a file or a library records them: the double-track keys only where
        they differ from their defaults, so the paper's bicycle reads as it always did."""
        defaults = {f.name: f.default for f in fields(self) if f.name in DOUBLE_TRACK_KEYS}
        return {f.name: getattr(self, f.name) for f in fields(self)
                if f.name not in defaults or getattr(self, f.name) != defaults[f.name]}

    def validate(self, where: str) -> None:
        """Raise :class:`ParameterError` (prefixed by ``where``) for an unusable model."""
        for name in (
            "mass",
            "yaw_inertia",
            "lf",
            "lr",
            "wheel_radius",
            "B",
            "C",
            "D",
            "gravity",
            "slip_eps",
            "max_steer",
            "omega_max",
        ):
            value = getattr(self, name)
            if not math.isfinite(value) or value <= 0:
                raise ParameterError(f"{where}.{name}: must be finite and > 0, got {value}")
        for name in ("B_rear", "C_rear", "D_rear"):
            value = getattr(self, name)
            if value is not None and (not math.isfinite(value) or value <= 0):
                raise ParameterError(f"{where}.{name}: must be finite and > 0, got {value}")
        for name in ("track", "cg_height"):
            value = getattr(self, name)
            if not math.isfinite(value) or value < 0:
                raise ParameterError(f"{where}.{name}: must be finite and >= 0, got {value}")
        for axle, suffix in (("front", ""), ("rear", "_rear")):
            tyre = getattr(self, f"{axle}_tyre")
            if not math.isfinite(tyre.E) or tyre.E > 1.0:
                # E > 1 drives the magic formula's argument to -inf at large slip: mu < 0 there.
                raise ParameterError(f"{where}.E{suffix}: must be finite and <= 1, got {tyre.E}")
            limit = _friction_limit(tyre)
            if limit <= 0:
                # A non-positive sliding limit makes locked wheels push forwards, which creates
                # spurious zero-force equilibria for the optimiser.
                raise ParameterError(
                    f"{where}: {axle} friction at large slip D sin(C atan(...)) = {limit:.4g} is"
                    f" not positive; lower C{suffix} (B={tyre.B}, C={tyre.C}, E={tyre.E})"
                )
        if self.max_steer >= math.pi / 2:
            raise ParameterError(f"{where}.max_steer: must be < pi/2 rad, got {self.max_steer}")

    @property
    def wheelbase(self) -> float:
        """lf + lr (m)."""
        return self.lf + self.lr


def load_bicycle_file(path: str | Path | None = None) -> tuple[BicycleParams, dict[str, Any]]:
    """Load and validate a bicycle TOML file (default ``params.BICYCLE_FILE``).

    Returns ``(params, provenance)``; provenance is the optional ``[provenance]`` table.
    """
    path = Path(path) if path is not None else _params.BICYCLE_FILE
    data = _params.read_toml(path)
    _params.check_schema(data, path)
    unknown = sorted(set(data) - {"schema_version", "bicycle", "provenance"})
    if unknown:
        raise ParameterError(
            f"{path}: unknown top-level key(s) {', '.join(unknown)} "
            "(known: schema_version, [bicycle], [provenance])"
        )
    if "bicycle" not in data:
        raise ParameterError(f"{path}: missing section [bicycle]")
    bike = _params.build_section(BicycleParams, _with_single_track_defaults(data["bicycle"]),
                                 f"{path}[bicycle]")
    provenance = data.get("provenance", {})
    if not isinstance(provenance, dict):
        raise ParameterError(f"{path}[provenance]: expected a table, got {provenance!r}")
    for key, value in provenance.items():
        if isinstance(value, bool) or not isinstance(value, str | int | float):
            raise ParameterError(
                f"{path}[provenance].{key}: expected a string or a number, got {value!r}"
            )
    return bike, dict(provenance)


def _with_single_track_defaults(table: Any) -> Any:
    """A [bicycle] table with the track and CoM height it leaves out set to 0: a file written
    before they existed (or for the paper's bicycle) reads as one wheel per axle (the rear
    tyre's keys may be left out too: build_section leaves them None, the front's)."""
    if not isinstance(table, dict):
        return table
    out = dict(table)
    out.setdefault("track", 0.0)
    out.setdefault("cg_height", 0.0)
    return out


def load_bicycle(path: str | Path | None = None) -> BicycleParams:
    """Load and validate the bicycle parameters (default: the packaged ``bicycle.toml``)."""
    return load_bicycle_file(path)[0]


def save_bicycle(
    params: BicycleParams, path: str | Path, provenance: dict[str, Any] | None = None
) -> Path:
    """Write ``params`` (validated) and ``provenance`` (str/number values) to a TOML file.

    The file is written to a temporary sibling and moved into place with ``os.replace``, so a
    reader never sees a half-written file.  Returns the path.
    """
    path = Path(path)
    params.validate(f"save_bicycle({path})")
    lines = [
        "# Bicycle design model for mjdrift, generated by scripts/identify.py",
        "# (mjdrift.design.bicycle.save_bicycle). Units: SI (kg, m, s, rad); omega_max in rad/s.",
        f"schema_version = {_params.SCHEMA_VERSION}",
        "",
        "[bicycle]",
    ]
    for name, value in params.as_record().items():
        lines.append(f"{name} = {_toml_value(value, name)}")
    if provenance:
        lines += ["", "[provenance]"]
        for key, value in provenance.items():
            lines.append(f"{_toml_key(str(key))} = {_toml_value(value, f'provenance.{key}')}")
    text = "\n".join(lines) + "\n"

    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        # Never leave a stray temporary next to the real file.
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _toml_key(key: str) -> str:
    if key and all(c.isascii() and (c.isalnum() or c in "_-") for c in key):
        return key
    return _toml_string(key)


def _toml_value(value: Any, name: str) -> str:
    if isinstance(value, bool) or isinstance(value, np.bool_):
        raise ParameterError(f"{name}: booleans are not stored, got {value!r}")
    if isinstance(value, str):
        return _toml_string(value)
    if isinstance(value, numbers.Integral):
        return str(int(value))
    if isinstance(value, numbers.Real):
        value = float(value)
        if not math.isfinite(value):
            raise ParameterError(f"{name}: must be finite, got {value!r}")
        # repr() is the shortest string that round-trips the double exactly; it is valid TOML.
        return repr(value)
    raise ParameterError(f"{name}: expected a string or a number, got {value!r}")


_TOML_ESCAPES = {'"': '\\"', "\\": "\\\\", "\b": "\\b", "\t": "\\t", "\n": "\\n",
                 "\f": "\\f", "\r": "\\r"}  # fmt: skip


def _toml_string(text: str) -> str:
    out = []
    for ch in text:
        if ch in _TOML_ESCAPES:
            out.append(_TOML_ESCAPES[ch])
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04X}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


# --------------------------------------------------------------------------------------------
# Backend dispatch
# --------------------------------------------------------------------------------------------


def _stack_numpy(parts: list[Any]) -> np.ndarray:
    return np.stack(np.broadcast_arrays(*parts), axis=-1)


_NUMPY = SimpleNamespace(
    casadi=False,
    sin=np.sin,
    cos=np.cos,
    atan=np.arctan,
    atan2=np.arctan2,
    sqrt=np.sqrt,
    fmax=np.fmax,
    fmin=np.fmin,
    stack=_stack_numpy,
)

_CASADI = SimpleNamespace(
    casadi=True,
    sin=ca.sin,
    cos=ca.cos,
    atan=ca.atan,
    atan2=ca.atan2,
    sqrt=ca.sqrt,
    fmax=ca.fmax,
    fmin=ca.fmin,
    stack=lambda parts: ca.vertcat(*parts),
)


def _has_casadi(obj: Any) -> bool:
    if isinstance(obj, _CASADI_TYPES):
        return True
    if isinstance(obj, list | tuple):
        return any(_has_casadi(o) for o in obj)
    return False


def _ops(*args: Any) -> SimpleNamespace:
    """Math namespace: CasADi if any argument (or list element) is a CasADi type, else numpy."""
    return _CASADI if any(_has_casadi(a) for a in args) else _NUMPY


def _scalar(value: Any, ops: SimpleNamespace) -> Any:
    if ops.casadi:
        # A numpy scalar in front of an SX would turn the product into a numpy object array.
        return value if isinstance(value, _CASADI_TYPES) else float(value)
    return np.asarray(value, dtype=float)


def _parts(value: Any, n: int, ops: SimpleNamespace, name: str) -> list[Any]:
    """Split a length-``n`` vector (list, numpy ``(..., n)`` or CasADi ``n x 1``)."""
    if ops.casadi:
        if isinstance(value, _CASADI_TYPES):
            if value.numel() != n:
                raise ValueError(f"{name}: expected {n} elements, got shape {value.shape}")
            return [value[i] for i in range(n)]
        if isinstance(value, list | tuple):
            if len(value) != n:
                raise ValueError(f"{name}: expected {n} elements, got {len(value)}")
            return [_scalar(v, ops) for v in value]
        arr = np.asarray(value, dtype=float).reshape(-1)
        if arr.size != n:
            raise ValueError(f"{name}: expected {n} elements, got {arr.size}")
        return [float(v) for v in arr]
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0 or arr.shape[-1] != n:
        raise ValueError(f"{name}: expected a last axis of length {n}, got shape {arr.shape}")
    return [arr[..., i] for i in range(n)]


# --------------------------------------------------------------------------------------------
# Tyre model
# --------------------------------------------------------------------------------------------


def magic_formula(slip: Any, p: BicycleParams, axle: str = "front") -> Any:
    """Friction coefficient mu(|s|) = D sin(C atan(B s - E (B s - atan(B s)))) (-) of the
    ``axle``'s tyre ("front" or "rear")."""
    ops = _ops(slip)
    return _mu(ops, _scalar(slip, ops), _tyre(p, axle))


def _tyre(p: BicycleParams, axle: str) -> Tyre:
    if axle not in ("front", "rear"):
        raise ValueError(f"axle must be 'front' or 'rear', got {axle!r}")
    return p.front_tyre if axle == "front" else p.rear_tyre


def _mu(ops: SimpleNamespace, slip: Any, tyre: Tyre) -> Any:
    bs = tyre.B * slip
    return tyre.D * ops.sin(tyre.C * ops.atan(bs - tyre.E * (bs - ops.atan(bs))))


def _friction_limit(tyre: Tyre) -> float:
    if tyre.E == 1.0:
        return tyre.D * math.sin(tyre.C * math.atan(math.pi / 2))
    if tyre.E < 1.0:
        return tyre.D * math.sin(tyre.C * math.pi / 2)
    return -tyre.D * math.sin(tyre.C * math.pi / 2)  # E > 1: argument -> -inf (rejected)


def friction_limit(p: BicycleParams, axle: str = "front") -> float:
    """lim mu(s) as s -> inf (-) of the ``axle``'s tyre: the friction of a locked or wildly
    spinning wheel."""
    return _friction_limit(_tyre(p, axle))


def normal_loads(p: BicycleParams) -> tuple[float, float]:
    """Static normal loads (Fz_front, Fz_rear) of the axles in N (at rest: no load transfer)."""
    weight = p.mass * p.gravity
    return weight * p.lr / p.wheelbase, weight * p.lf / p.wheelbase


def _wheel_force(ops: SimpleNamespace, vx: Any, vy: Any, omega: Any, fz: Any, p: BicycleParams,
                 tyre: Tyre) -> tuple[Any, Any]:  # fmt: skip
    u = omega * p.wheel_radius  # wheel surface speed, m/s
    # Smooth max(u, 0) floored at slip_eps/2: equals u up to slip_eps^2/(4u) when spinning,
    # stays positive at lock (omega = 0), so the slip is finite and the force is pure braking.
    den = 0.5 * (u + ops.sqrt(u * u + p.slip_eps**2))
    sx = (vx - u) / den
    sy = vy / den
    smag = ops.sqrt(sx * sx + sy * sy + _SLIP_TINY)
    k = -_mu(ops, smag, tyre) * fz / smag  # the force points against the slip vector
    return k * sx, k * sy


def wheel_force(vx: Any, vy: Any, omega: Any, fz: float, p: BicycleParams,
                axle: str = "front") -> tuple[Any, Any]:  # fmt: skip
    """Tyre force (fx, fy) in N, in the wheel frame, for the wheel-frame contact velocity
    (vx forward, vy left; m/s), wheel speed ``omega`` (rad/s) and normal load ``fz`` (N), with
    the ``axle``'s tyre.

    Combined slip s = (vx - omega Rw, vy) / den(omega Rw); force = -mu(|s|) fz s / |s|.
    """
    ops = _ops(vx, vy, omega)
    return _wheel_force(ops, _scalar(vx, ops), _scalar(vy, ops), _scalar(omega, ops), fz, p,
                        _tyre(p, axle))


def _axle_forces(ops: SimpleNamespace, vxb: Any, vyb: Any, r: Any, delta: Any, omega: Any,
                 p: BicycleParams) -> tuple[Any, Any, Any, Any]:  # fmt: skip
    """Single track: (f_fx, f_fy) in the front wheel frame, (f_rx, f_ry) in the body frame
    (N), from the body-frame CoM velocity (vxb, vyb) and yaw rate r."""
    fz_f, fz_r = normal_loads(p)
    cd, sd = ops.cos(delta), ops.sin(delta)
    vyf = vyb + p.lf * r  # front axle velocity, body frame
    # Rotate by -delta into the front wheel frame.
    ffx, ffy = _wheel_force(ops, cd * vxb + sd * vyf, -sd * vxb + cd * vyf, omega, fz_f, p,
                            p.front_tyre)
    frx, fry = _wheel_force(ops, vxb, vyb - p.lr * r, omega, fz_r, p, p.rear_tyre)
    return ffx, ffy, frx, fry


@dataclass(frozen=True)
class _Wheels:
    """Double track, per wheel (front left, front right, rear left, rear right): the tyre
    force per newton of normal load in the body frame (ux, uy) and in the wheel frame (wx, wy),
    the normal load fz (N) and the contact position (px, py) relative to the CoM (m)."""

    ux: list[Any]
    uy: list[Any]
    wx: list[Any]
    wy: list[Any]
    fz: list[Any]
    px: list[float]
    py: list[float]


def _double_track(ops: SimpleNamespace, vxb: Any, vyb: Any, r: Any, delta: Any, omega: Any,
                  p: BicycleParams) -> _Wheels:  # fmt: skip
    """The four wheels' forces and loads from the body-frame CoM velocity (vxb, vyb) (m/s),
    yaw rate r (rad/s), steering delta (rad) and the common wheel speed omega (rad/s).

    Every tyre force is mu(slip) times its normal load, so with the quasi-static load transfer
    Fz_i = Fz_i0 + kx_i Fx + ky_i Fy (Fx, Fy the body-frame resultant: m times the CoM
    acceleration; the front axle unloads by Fx h / L, the left side by Fy h / track) the
    resultant solves a 2x2 linear system, in closed form here."""
    cd, sd = ops.cos(delta), ops.sin(delta)
    half = 0.5 * p.track
    px = [p.lf, p.lf, -p.lr, -p.lr]
    py = [half, -half, half, -half]
    fz0, kx, ky = load_transfer(p)
    ux, uy, wx, wy = [], [], [], []
    for i in range(4):
        vx, vy = vxb - r * py[i], vyb + r * px[i]  # contact velocity, body frame
        if i < 2:  # steered: into the wheel frame and back
            fx, fy = _wheel_force(ops, cd * vx + sd * vy, -sd * vx + cd * vy, omega, 1.0, p,
                                  p.front_tyre)
            ux.append(cd * fx - sd * fy)
            uy.append(sd * fx + cd * fy)
        else:
            fx, fy = _wheel_force(ops, vx, vy, omega, 1.0, p, p.rear_tyre)
            ux.append(fx)
            uy.append(fy)
        wx.append(fx)
        wy.append(fy)
    a11 = 1.0 - sum(ux[i] * kx[i] for i in range(4))
    a12 = -sum(ux[i] * ky[i] for i in range(4))
    a21 = -sum(uy[i] * kx[i] for i in range(4))
    a22 = 1.0 - sum(uy[i] * ky[i] for i in range(4))
    b1 = sum(ux[i] * fz0[i] for i in range(4))
    b2 = sum(uy[i] * fz0[i] for i in range(4))
    det = a11 * a22 - a12 * a21
    fx_total = (b1 * a22 - a12 * b2) / det
    fy_total = (a11 * b2 - a21 * b1) / det
    fz = [fz0[i] + kx[i] * fx_total + ky[i] * fy_total for i in range(4)]
    return _Wheels(ux, uy, wx, wy, fz, px, py)


def load_transfer(p: BicycleParams) -> tuple[list[float], list[float], list[float]]:
    """The double track's wheel loads (FL, FR, RL, RR) as ``Fz_i = fz0_i + kx_i Fx + ky_i Fy``
    for a body-frame force resultant (Fx, Fy) (N; m times the CoM acceleration): the static
    loads ``fz0`` (N) and the gains ``kx``, ``ky`` (1; the front axle unloads by Fx h / L, the
    left side by Fy h / track, half on each wheel)."""
    fz_f, fz_r = normal_loads(p)
    fz0 = [0.5 * fz_f, 0.5 * fz_f, 0.5 * fz_r, 0.5 * fz_r]
    kx = [-0.5 * p.cg_height / p.wheelbase] * 2 + [0.5 * p.cg_height / p.wheelbase] * 2
    ky = [0.0] * 4 if p.track == 0 else [-0.5 * p.cg_height / p.track,
                                         0.5 * p.cg_height / p.track] * 2  # fmt: skip
    return fz0, kx, ky


def _body_wrench(ops: SimpleNamespace, vxb: Any, vyb: Any, r: Any, delta: Any, omega: Any,
                 p: BicycleParams) -> tuple[Any, Any, Any]:  # fmt: skip
    """Body-frame tyre force resultant (fx, fy) (N) and yaw moment about the CoM mz (N m)."""
    cd, sd = ops.cos(delta), ops.sin(delta)
    if p.single_track:
        ffx, ffy, frx, fry = _axle_forces(ops, vxb, vyb, r, delta, omega, p)
        fxb = cd * ffx - sd * ffy + frx
        fyb = sd * ffx + cd * ffy + fry
        mz = p.lf * (sd * ffx + cd * ffy) - p.lr * fry
        return fxb, fyb, mz
    w = _double_track(ops, vxb, vyb, r, delta, omega, p)
    fxs = [w.ux[i] * w.fz[i] for i in range(4)]
    fys = [w.uy[i] * w.fz[i] for i in range(4)]
    mz = sum(w.px[i] * fys[i] - w.py[i] * fxs[i] for i in range(4))
    return sum(fxs), sum(fys), mz


def tyre_forces(state: Any, inputs: Any, p: BicycleParams) -> tuple[Any, Any, Any, Any]:
    """Axle tyre forces (f_fx, f_fy, f_rx, f_ry) in N for reduced state (r, beta, V) and
    inputs (delta, omega): front in the front wheel frame, rear in the body frame (as in eq.
    rbV); a double track sums each axle's two wheels."""
    ops = _ops(state, inputs)
    r, beta, v = _parts(state, 3, ops, "state")
    delta, omega = _parts(inputs, 2, ops, "inputs")
    vxb, vyb = v * ops.cos(beta), v * ops.sin(beta)
    if p.single_track:
        return _axle_forces(ops, vxb, vyb, r, delta, omega, p)
    w = _double_track(ops, vxb, vyb, r, delta, omega, p)
    return (w.wx[0] * w.fz[0] + w.wx[1] * w.fz[1], w.wy[0] * w.fz[0] + w.wy[1] * w.fz[1],
            w.wx[2] * w.fz[2] + w.wx[3] * w.fz[3], w.wy[2] * w.fz[2] + w.wy[3] * w.fz[3])


# --------------------------------------------------------------------------------------------
# Dynamics
# --------------------------------------------------------------------------------------------


def reduced_dynamics(state: Any, inputs: Any, p: BicycleParams) -> Any:
    """Eq. rbV: (rdot [rad/s^2], betadot [rad/s], Vdot [m/s^2]) for state (r, beta, V) and
    inputs (delta [rad], omega [rad/s]).  Needs V > 0."""
    ops = _ops(state, inputs)
    r, beta, v = _parts(state, 3, ops, "state")
    delta, omega = _parts(inputs, 2, ops, "inputs")
    cb, sb = ops.cos(beta), ops.sin(beta)
    if not p.single_track:
        fxb, fyb, mz = _body_wrench(ops, v * cb, v * sb, r, delta, omega, p)
        return ops.stack([mz / p.yaw_inertia, (fyb * cb - fxb * sb) / (p.mass * v) - r,
                          (fxb * cb + fyb * sb) / p.mass])  # fmt: skip
    ffx, ffy, frx, fry = _axle_forces(ops, v * ops.cos(beta), v * ops.sin(beta), r, delta, omega, p)
    cd, sd = ops.cos(delta), ops.sin(delta)
    cdb, sdb = ops.cos(delta - beta), ops.sin(delta - beta)
    rdot = (p.lf * (ffy * cd + ffx * sd) - p.lr * fry) / p.yaw_inertia
    betadot = (ffy * cdb + ffx * sdb + fry * cb - frx * sb) / (p.mass * v) - r
    vdot = (-ffy * sdb + ffx * cdb + fry * sb + frx * cb) / p.mass
    return ops.stack([rdot, betadot, vdot])


def pose_kinematics(psi: Any, state: Any) -> Any:
    """Eq. xypsi: world-frame (xdot, ydot [m/s], psidot [rad/s]) from yaw psi and (r, beta, V)."""
    ops = _ops(psi, state)
    psi = _scalar(psi, ops)
    r, beta, v = _parts(state, 3, ops, "state")
    return ops.stack([v * ops.cos(beta + psi), v * ops.sin(beta + psi), r])


def full_dynamics(X: Any, U: Any, p: BicycleParams) -> Any:
    """Xdot for the world-frame state X = (x, y, psi, xdot, ydot, psidot) and U = (delta, omega),
    from body-frame Newton-Euler with the same tyre forces, rotated into the world frame."""
    ops = _ops(X, U)
    _x, _y, psi, xd, yd, psid = _parts(X, 6, ops, "X")
    delta, omega = _parts(U, 2, ops, "U")
    cp, sp = ops.cos(psi), ops.sin(psi)
    vxb = cp * xd + sp * yd  # world velocity rotated by -psi into the body frame
    vyb = -sp * xd + cp * yd
    fxb, fyb, mz = _body_wrench(ops, vxb, vyb, psid, delta, omega, p)
    return ops.stack([
        xd,
        yd,
        psid,
        (cp * fxb - sp * fyb) / p.mass,
        (sp * fxb + cp * fyb) / p.mass,
        mz / p.yaw_inertia,
    ])  # fmt: skip


def reduced_from_full(X: Any) -> Any:
    """(r, beta, V) from X = (x, y, psi, xdot, ydot, psidot); beta in (-pi, pi]."""
    ops = _ops(X)
    _x, _y, psi, xd, yd, psid = _parts(X, 6, ops, "X")
    cp, sp = ops.cos(psi), ops.sin(psi)
    # atan2 of the body-frame velocity is atan2(ydot, xdot) - psi already wrapped to (-pi, pi].
    beta = ops.atan2(-sp * xd + cp * yd, cp * xd + sp * yd)
    return ops.stack([psid, beta, ops.sqrt(xd * xd + yd * yd)])


def full_from_reduced(pose: Any, state: Any) -> Any:
    """X = (x, y, psi, xdot, ydot, psidot) from a pose (x, y, psi) and (r, beta, V)."""
    ops = _ops(pose, state)
    x, y, psi = _parts(pose, 3, ops, "pose")
    r, beta, v = _parts(state, 3, ops, "state")
    return ops.stack([x, y, psi, v * ops.cos(psi + beta), v * ops.sin(psi + beta), r])


def casadi_function(p: BicycleParams) -> ca.Function:
    """``casadi.Function('rbv', [x(3), u(2)], [xdot(3)])`` of eq. rbV, built with SX."""
    x = ca.SX.sym("x", 3)
    u = ca.SX.sym("u", 2)
    return ca.Function("rbv", [x, u], [reduced_dynamics(x, u, p)], ["x", "u"], ["xdot"])


@functools.lru_cache(maxsize=16)
def _jacobian_function(p: BicycleParams) -> ca.Function:
    # Cached per (frozen, hashable) parameter set: the equilibrium solver calls it many times.
    x = ca.SX.sym("x", 3)
    u = ca.SX.sym("u", 2)
    f = reduced_dynamics(x, u, p)
    return ca.Function("rbv_jac", [x, u], [f, ca.jacobian(f, x), ca.jacobian(f, u)])


def linearize(p: BicycleParams, state: Any, inputs: Any) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians A = d(rbV)/d(r, beta, V) (3x3) and B = d(rbV)/d(delta, omega) (3x2)."""
    _f, a, b = _jacobian_function(p)(np.asarray(state, float), np.asarray(inputs, float))
    return np.asarray(a, dtype=float), np.asarray(b, dtype=float)


# --------------------------------------------------------------------------------------------
# Drift equilibria
# --------------------------------------------------------------------------------------------


class NoEquilibriumError(ValueError):
    """No steady drift exists for the requested state within the input limits."""


@dataclass(frozen=True)
class Equilibrium:
    """A steady circular drift: state (r [rad/s], beta [rad], V [m/s]) held by constant inputs
    (delta [rad], omega [rad/s]); ``residual`` is |(rdot, betadot, Vdot)| (SI units) there."""

    r: float
    beta: float
    V: float
    delta: float
    omega: float
    residual: float
    exact: bool

    @property
    def radius(self) -> float:
        """Radius of the CoM path, V / |r| (m)."""
        return self.V / abs(self.r)

    @property
    def state(self) -> np.ndarray:
        return np.array([self.r, self.beta, self.V])

    @property
    def inputs(self) -> np.ndarray:
        return np.array([self.delta, self.omega])

    def mirrored(self) -> Equilibrium:
        """The same drift in the other direction."""
        return Equilibrium(-self.r, -self.beta, self.V, -self.delta, self.omega,
                           self.residual, self.exact)  # fmt: skip


def _finite(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name} must be a real number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return value


def drift_equilibrium(
    p: BicycleParams,
    beta: float,
    *,
    V: float | None = None,
    R: float | None = None,
    r: float | None = None,
) -> Equilibrium:
    """Steady drift (rdot = betadot = Vdot = 0) at sideslip ``beta`` (rad, 0 < |beta| < pi/2).

    Give exactly one of ``V`` (m/s), ``R`` (m, circle radius) or ``r`` (rad/s): the system is
    square (unknowns delta, omega and the remaining one of V / r) and is solved exactly, or
    :class:`NoEquilibriumError` is raised.  Give two (V and R, V and r, or R and r) to fix the
    whole state: three equations in (delta, omega) are then overdetermined, and the
    least-squares inputs are returned with ``exact`` telling whether the residual is below
    :data:`EQUILIBRIUM_TOL` (generically not: e.g. the paper's target (r, beta, V) =
    (-1.9, 1.0, 1.9) is only near an equilibrium of this model).

    ``r = -sign(beta) V / R``; limits |delta| <= max_steer, 0 <= omega <= omega_max hold.  The
    solve is done for beta > 0 and mirrored, so results at -beta are exact mirror images.
    """
    beta = _finite("beta", beta)
    if beta == 0 or abs(beta) >= math.pi / 2:
        raise ValueError(f"beta must be nonzero with |beta| < pi/2 rad for a drift, got {beta}")
    given = {k: _finite(k, v) for k, v in (("V", V), ("R", R), ("r", r)) if v is not None}
    if not given or len(given) == 3:
        raise ValueError(
            "give exactly one of V, R, r (square solve) or two of them (least squares); "
            f"got {sorted(given) or 'none'}"
        )
    if given.get("V", 1.0) <= 0:
        raise ValueError(f"V must be > 0 m/s, got {V}")
    if given.get("R", 1.0) <= 0:
        raise ValueError(f"R must be > 0 m, got {R}")
    if "r" in given and (given["r"] == 0 or (given["r"] > 0) == (beta > 0)):
        raise ValueError(
            f"r must be nonzero with the opposite sign of beta (beta < 0 drifts "
            f"counter-clockwise with r > 0), got r={r}, beta={beta}"
        )

    sign = 1.0 if beta > 0 else -1.0
    b = abs(beta)
    # Canonical (clockwise, beta > 0, r < 0) problem; mirrored back at the end.
    spec = dict(given)
    if "r" in spec:
        spec["r"] = sign * spec["r"]
    request = ", ".join(f"{k}={v:g}" for k, v in given.items())
    found = _solve_canonical(p, b, spec, f"beta={beta:g}, {request}", sign)
    return Equilibrium(
        r=sign * found[0],
        beta=beta,
        V=found[2],
        delta=sign * found[3],
        omega=found[4],
        residual=found[5],
        exact=found[5] <= EQUILIBRIUM_TOL,
    )


def _solve_canonical(
    p: BicycleParams, b: float, spec: dict[str, float], request: str, sign: float
) -> tuple[float, float, float, float, float, float]:
    """Solve the beta = b > 0 problem; returns (r, beta, V, delta, omega, residual).

    ``sign`` (of the requested beta) only mirrors the values quoted in an error message."""
    jac_fn = _jacobian_function(p)
    mu_g = p.D * p.gravity  # point-mass rule of thumb: V^2 / R = mu g when all wheels slide
    base, dstate, q0, q_bounds = _canonical_unknowns(spec, b, mu_g)
    unpack, fun, jac = _equilibrium_equations(jac_fn, base, dstate)
    v0 = q0 if dstate is not None and dstate[2] != 0 else base[2]
    lo_a, hi_a, margin = _search_box(p, dstate, q_bounds)
    starts = _starts(p, b, v0, q0, dstate is not None, lo_a, hi_a, margin)
    res, z = _best_root(fun, jac, starts, lo_a, hi_a, square=dstate is not None)
    state, u = unpack(z)
    if dstate is not None and res > EQUILIBRIUM_TOL:
        raise NoEquilibriumError(
            f"no drift equilibrium at {request} within |delta| <= {p.max_steer:g} rad, "
            f"0 <= omega <= {p.omega_max:g} rad/s; closest found: "
            f"r={sign * state[0]:.4g} rad/s, V={state[2]:.4g} m/s, delta={sign * u[0]:.4g} rad, "
            f"omega={u[1]:.4g} rad/s with residual {res:.3g} (tolerance {EQUILIBRIUM_TOL:g})"
        )
    return (float(state[0]), float(state[1]), float(state[2]), float(u[0]), float(u[1]), res)


def _canonical_unknowns(spec: dict[str, float], b: float, mu_g: float
                        ) -> tuple[np.ndarray, np.ndarray | None, float, tuple[float, float]]:
    """(base, dstate, q0, q bounds): state (r rad/s, beta rad, V m/s) = base + dstate * q,
    q the free state variable (dstate None when the state is fixed: overdetermined); q0 its
    initial guess (``mu_g``: D g, m/s^2)."""
    q0, q_bounds = 0.0, (-np.inf, np.inf)
    if "V" in spec and "R" in spec:
        base, dstate = np.array([-spec["V"] / spec["R"], b, spec["V"]]), None
    elif "V" in spec and "r" in spec:
        base, dstate = np.array([spec["r"], b, spec["V"]]), None
    elif "R" in spec and "r" in spec:
        base, dstate = np.array([spec["r"], b, -spec["r"] * spec["R"]]), None
    elif "V" in spec:  # free yaw rate r <= 0
        base, dstate = np.array([0.0, b, spec["V"]]), np.array([1.0, 0.0, 0.0])
        q0, q_bounds = -mu_g / spec["V"], (-np.inf, 0.0)
    elif "R" in spec:  # free speed, r = -V / R
        base, dstate = np.array([0.0, b, 0.0]), np.array([-1.0 / spec["R"], 0.0, 1.0])
        q0, q_bounds = math.sqrt(mu_g * spec["R"]), (1e-3, np.inf)
    else:  # r given, free speed
        base, dstate = np.array([spec["r"], b, 0.0]), np.array([0.0, 0.0, 1.0])
        q0, q_bounds = mu_g / abs(spec["r"]), (1e-3, np.inf)
    return base, dstate, q0, q_bounds


def _equilibrium_equations(jac_fn, base: np.ndarray, dstate: np.ndarray | None):
    """(unpack, fun, jac) of the unknowns z = (delta rad, omega rad/s[, q]): z to (state,
    inputs), the state derivative (zero at an equilibrium) and its Jacobian in z."""
    def unpack(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        state = base if dstate is None else base + dstate * z[2]
        return state, z[:2]

    def fun(z: np.ndarray) -> np.ndarray:
        state, u = unpack(z)
        return np.asarray(jac_fn(state, u)[0], dtype=float).ravel()

    def jac(z: np.ndarray) -> np.ndarray:
        state, u = unpack(z)
        _f, jx, ju = (np.asarray(m, dtype=float) for m in jac_fn(state, u))
        if dstate is None:
            return ju
        return np.column_stack([ju, jx @ dstate])

    return unpack, fun, jac


def _search_box(p: BicycleParams, dstate: np.ndarray | None, q_bounds: tuple[float, float]
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(lower, upper bounds of z: |delta| <= max_steer, 0 <= omega <= omega_max[, q], the
    interior margin of a start)."""
    lo = [-p.max_steer, 0.0]
    hi = [p.max_steer, p.omega_max]
    if dstate is not None:
        lo.append(q_bounds[0])
        hi.append(q_bounds[1])
    lo_a, hi_a = np.array(lo), np.array(hi)
    # Interior margin: the trust-region solver needs a strictly feasible start.
    margin = 1e-6 * np.where(np.isfinite(hi_a - lo_a), hi_a - lo_a, 1.0)
    return lo_a, hi_a, margin


def _starts(p: BicycleParams, b: float, v0: float, q0: float, free: bool, lo_a: np.ndarray,
            hi_a: np.ndarray, margin: np.ndarray) -> list[np.ndarray]:
    """The starts of the solve, most plausible first (``v0``: guessed speed, m/s; ``free``:
    z has the free state variable q, started at ``q0``).

    Drift needs the wheels to spin well above ground speed: in steady sliding the forces are
    normal to the velocity when omega Rw ~ V / cos(beta).  Try faster spins and both steering
    directions (into the turn: delta < 0 here; countersteer: delta > 0) around it."""
    omega_base = v0 / (p.wheel_radius * math.cos(b))
    starts = []
    for factor in (1.0, 1.3, 1.7, 2.3, 0.8):
        for d0 in (0.0, -0.2, 0.2, -0.6, 0.6):
            z0 = [d0 * p.max_steer, factor * omega_base]
            if free:
                z0.append(q0)
            starts.append(np.clip(np.array(z0), lo_a + margin, hi_a - margin))
    return starts


def _best_root(fun, jac, starts: list[np.ndarray], lo_a: np.ndarray, hi_a: np.ndarray,
               square: bool) -> tuple[float, np.ndarray]:
    """(residual norm, z) of the best least-squares solve over ``starts``; for a ``square``
    system, the first exact root."""
    best: tuple[float, np.ndarray] | None = None
    for z0 in starts:
        sol = least_squares(fun, z0, jac=jac, bounds=(lo_a, hi_a), method="trf",
                            x_scale="jac", ftol=1e-15, xtol=1e-15, gtol=1e-15,
                            max_nfev=200)  # fmt: skip
        z = np.clip(sol.x, lo_a, hi_a)
        res = float(np.linalg.norm(fun(z)))
        if best is None or res < best[0]:
            best = (res, z)
        if square and res <= EQUILIBRIUM_TOL:
            break  # square case: the first exact root from the most plausible start wins
    assert best is not None
    return best
