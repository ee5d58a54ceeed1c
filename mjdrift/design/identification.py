"""Identification of the bicycle design model from MuJoCo (paper section III).

MuJoCo is the "real" platform and the Pacejka bicycle model (:mod:`mjdrift.design.bicycle`) the
design model.  The pipeline:

1. **Vehicle constants from the compiled model** (:func:`vehicle_constants`): mass, composite
   yaw inertia about the vertical axis through the CoM, CoM-to-axle distances, wheel radius;
   limits and gravity from ``params.toml``.  Nothing here is fitted.
2. **Experiments in MuJoCo** (:func:`mjdrift.primitives.experiments.collect`, kept there
   because they drive the car with a controller of :mod:`mjdrift.control`): steady drifts
   held by the sustained-drift controller over a (|beta|, R, direction) grid, and transients
   (input steps from a steady drift, closed-loop drifts with Ornstein-Uhlenbeck input
   perturbations, open-loop brake-and-flip manoeuvres).  The logged model inputs are the
   *actual* steering angle and wheel speed (the actuators lag and delay the commands).
3. **Fit** (:func:`fit_tyre`) of the tyre parameters B, C, D, E (and optionally a yaw-inertia
   scale) by ``scipy.optimize.least_squares``: equation error of eq. rbV on the transients
   plus the steady-state residual at the measured equilibria, from several starting points.
4. **Evaluation** (:func:`evaluate_equilibria`, :func:`r2_per_channel`): predicted vs measured
   equilibrium inputs and the transient R^2 per channel.

Conventions are those of :mod:`mjdrift.design.bicycle`: reduced state (r [rad/s], beta [rad],
V [m/s]), inputs (delta [rad], omega [rad/s]); beta < 0 with r > 0 is a counter-clockwise
drift.  Times in s, sampled at the control rate (``params.sim.control_dt``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.metadata
import json
import math
import multiprocessing
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
from scipy.optimize import least_squares
from scipy.signal import savgol_filter

from mjdrift.design import bicycle as bk
from mjdrift.files import json_ready
from mjdrift.geometry import Circle
from mjdrift.params import PARAMS_FILE, Params, load_params
from mjdrift.sim.simulator import CAR_FILE, CHASSIS, SCENE_FILE, Simulator

__all__ = [
    "SLIP_EPS",
    "CHANNELS",
    "VehicleConstants",
    "vehicle_constants",
    "bicycle_params",
    "EquilibriumSpec",
    "TransientSpec",
    "Plan",
    "default_plan",
    "tiny_plan",
    "scaled_friction",
    "SteadyPoint",
    "steady_point",
    "TransientData",
    "transient_data",
    "FitResult",
    "fit_tyre",
    "default_starts",
    "measured_grip",
    "validation_runs",
    "evaluate_equilibria",
    "r2_per_channel",
    "residual_bands",
    "RESIDUAL_BANDS",
    "BICYCLE",
    "DOUBLE_TRACK",
    "STRUCTURES",
    "simulate",
    "identify",
    "plot_identification",
    "DEFAULT_BETAS",
    "DEFAULT_RADII",
]

# Floor of the bicycle model's slip denominator (m/s).  A numerical regularisation that keeps the
# slip finite at wheel lock; MuJoCo has no such quantity, so it is set, not identified.
SLIP_EPS = 0.05

CHANNELS = ("rdot", "betadot", "Vdot")  # rad/s^2, rad/s, m/s^2

# Samples below this speed (m/s) are dropped: eq. rbV divides by V and a nearly stopped car is
# no drift.  A transient run ends when the speed falls below it.
V_MIN = 0.4
BETA_MAX = 1.7  # rad; beyond this the car is spinning out, not drifting: the run ends
FLIP_HANDOVER_BETA = 0.5  # rad, new-direction sideslip at which a flip hands over to control

# Savitzky-Golay window (samples at 100 Hz) and order of the equation-error prefilter: about a
# 9 Hz pass band.  Over half of the raw yaw-acceleration variance of a drift lies at 10-40 Hz:
# wheel hop (spinning tyres touch the floor intermittently, with a few times their static load)
# and suspension motion, which the rigid bicycle model cannot have; the drift dynamics and the
# actuator lags live below a few Hz.
SG_WINDOW = 15
SG_ORDER = 3


# --------------------------------------------------------------------------------------------
# Vehicle constants
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class VehicleConstants:
    """Constants read off the compiled MuJoCo model at its rest configuration (SI units).

    ``mass`` (kg) is the chassis subtree mass; ``yaw_inertia`` (kg m^2) the composite inertia of
    that subtree about the vertical axis through its CoM; ``lf`` / ``lr`` (m) the distances from
    the CoM to the front / rear wheel centres along the chassis x axis; ``cg_height`` (m) the
    CoM height above the floor (not in the bicycle model: it sets the load transfer the model
    ignores); ``track`` (m) the lateral wheel spacing; ``wheel_radius`` (m) the tyre size;
    ``max_steer`` (rad), ``omega_max`` (rad/s) and ``gravity`` (m/s^2) from ``params.toml``.
    The grip is not a constant read off anything: the experiments measure it
    (:func:`measured_grip`).
    """

    mass: float
    yaw_inertia: float
    lf: float
    lr: float
    cg_height: float
    track: float
    wheel_radius: float
    max_steer: float
    omega_max: float
    gravity: float

    @property
    def wheelbase(self) -> float:
        """lf + lr (m)."""
        return self.lf + self.lr


_WHEEL_BODIES = ("wheel_front_left", "wheel_front_right", "wheel_rear_left", "wheel_rear_right")


def vehicle_constants(sim: Simulator | None = None) -> VehicleConstants:
    """Read :class:`VehicleConstants` from ``sim`` (default: a nominal :class:`Simulator`).

    The car is placed at its settled rest configuration (suspension compressed by its weight,
    wheels straight) before the composite quantities are computed.
    """
    sim = sim if sim is not None else Simulator()
    m, phys = sim.model, sim.physics
    d = mujoco.MjData(m)  # a scratch copy: the simulator's own state stays untouched
    d.qpos[:] = phys.rest_qpos
    mujoco.mj_forward(m, d)
    chassis = m.body(CHASSIS).id
    subtree = [b for b in range(m.nbody) if _in_subtree(m, b, chassis)]
    com = d.subtree_com[chassis].copy()
    rot = d.xmat[chassis].reshape(3, 3)
    iz = 0.0
    for b in subtree:
        ri = d.ximat[b].reshape(3, 3)
        inertia_world = ri @ np.diag(m.body_inertia[b]) @ ri.T
        dx, dy = d.xipos[b, :2] - com[:2]
        # Parallel-axis theorem onto the vertical axis through the composite CoM.
        iz += inertia_world[2, 2] + m.body_mass[b] * (dx * dx + dy * dy)
    centres = np.array([rot.T @ (d.xpos[m.body(n).id] - com) for n in _WHEEL_BODIES])
    lf = float(centres[:2, 0].mean())
    lr = float(-centres[2:, 0].mean())
    track = float(centres[0, 1] - centres[1, 1])
    rw = sim.wheel_radius
    # Wheel centres sit one tyre radius above the floor (sphere tyres).
    cg_height = float(-centres[:, 2].mean() + rw)
    p = sim.params
    return VehicleConstants(
        mass=float(m.body_subtreemass[chassis]),
        yaw_inertia=float(iz),
        lf=lf,
        lr=lr,
        cg_height=cg_height,
        track=track,
        wheel_radius=rw,
        max_steer=p.steering.max_angle,
        omega_max=p.drive.omega_max,
        gravity=p.sim.gravity,
    )


def _in_subtree(m: mujoco.MjModel, body: int, root: int) -> bool:
    while body not in (0, root):
        body = int(m.body_parentid[body])
    return body == root


# The design model structures the fit can identify (``structure`` of :func:`fit_tyre`):
# the paper's bicycle (one lumped wheel per axle, static loads, one tyre) and the double track
# (a left and a right wheel per axle at the car's track, quasi-static load transfer from its
# CoM height, a tyre per axle; same state and inputs).  Measured on the nominal car: see
# docs/tuning.md, "The design model's structure".
BICYCLE = "bicycle"
DOUBLE_TRACK = "double_track"
STRUCTURES = (BICYCLE, DOUBLE_TRACK)
TYRE_KEYS = ("B", "C", "D", "E")
REAR_KEYS = ("B_rear", "C_rear", "D_rear", "E_rear")


def bicycle_params(vc: VehicleConstants, B: float, C: float, D: float, E: float,
                   yaw_inertia_scale: float = 1.0, *, structure: str = BICYCLE,
                   rear: Sequence[float] | None = None) -> bk.BicycleParams:  # fmt: skip
    """The design model for vehicle constants ``vc`` and front tyre (B, C, D, E): the paper's
    bicycle, or with ``structure`` DOUBLE_TRACK four wheels at ``vc``'s track and CoM height;
    ``rear`` the rear tyre's (B, C, D, E) (default: the front's)."""
    if structure not in STRUCTURES:
        raise ValueError(f"structure must be one of {', '.join(STRUCTURES)}, got {structure!r}")
    rear_tyre = dict(zip(REAR_KEYS, (float(v) for v in rear), strict=True)) if rear else {}
    double = structure == DOUBLE_TRACK
    return bk.BicycleParams(
        mass=vc.mass,
        yaw_inertia=vc.yaw_inertia * yaw_inertia_scale,
        lf=vc.lf,
        lr=vc.lr,
        wheel_radius=vc.wheel_radius,
        B=float(B),
        C=float(C),
        D=float(D),
        E=float(E),
        gravity=vc.gravity,
        slip_eps=SLIP_EPS,
        max_steer=vc.max_steer,
        omega_max=vc.omega_max,
        track=vc.track if double else 0.0,
        cg_height=vc.cg_height if double else 0.0,
        **rear_tyre,
    )


# --------------------------------------------------------------------------------------------
# Experiment plans
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EquilibriumSpec:
    """Hold a steady drift: |beta| ``beta`` (rad) on a circle of ``radius`` (m) in
    ``direction`` ("ccw" / "cw") for ``duration`` s; average over the last ``window`` s."""

    beta: float
    radius: float
    direction: str
    duration: float = 20.0
    window: float = 8.0

    @property
    def name(self) -> str:
        return f"eq_b{self.beta:.2f}_R{self.radius:.2f}_{self.direction}"

    @property
    def sim_seconds(self) -> float:
        return self.duration


@dataclass(frozen=True)
class TransientSpec:
    """A transient from a steady drift (|beta| ``beta`` rad, ``radius`` m, ``direction``),
    held for ``settle`` s by the sustained controller, then:

    - ``"step"``: the mean command of the last 0.5 s plus a step of ``size`` in ``channel``
      ("delta" rad, signed into the turn; "omega" rad/s), held open loop for ``duration`` s;
    - ``"ou"``: the controller's commands plus Ornstein-Uhlenbeck perturbations (time constant
      ``tau`` s, stationary std ``sd_delta`` rad / ``sd_omega`` rad/s), its target (|beta|, R)
      redrawn every ``retarget`` s, for ``duration`` s;
    - ``"flip"``: open loop near-lock braking, a throttle burst, then the controller on a
      circle in the *other* direction through the car's position, ``duration`` s in all.

    ``seed`` makes the random parts reproducible; ``pre`` s before the manoeuvre are logged.
    """

    kind: str
    beta: float
    radius: float
    direction: str
    seed: int = 0
    settle: float = 3.0
    duration: float = 2.0
    pre: float = 0.5
    channel: str = "delta"
    size: float = 0.0
    tau: float = 0.3
    sd_delta: float = 0.06
    sd_omega: float = 15.0
    retarget: float = 4.0

    def __post_init__(self) -> None:
        if self.kind not in ("step", "ou", "flip"):
            raise ValueError(f"transient kind must be step, ou or flip, got {self.kind!r}")
        if self.channel not in ("delta", "omega"):
            raise ValueError(f"step channel must be delta or omega, got {self.channel!r}")

    @property
    def name(self) -> str:
        base = f"{self.kind}_b{self.beta:.2f}_R{self.radius:.2f}_{self.direction}"
        if self.kind == "step":
            return f"{base}_{self.channel}{self.size:+g}"
        return f"{base}_s{self.seed}"

    @property
    def sim_seconds(self) -> float:
        return self.settle + self.duration


@dataclass(frozen=True)
class Plan:
    """Everything that is run in MuJoCo; ``params_path`` None means the packaged params.toml.
    ``friction_scale`` multiplies its tyre friction (a car whose grip differs from the file's,
    e.g. ``mjdrift identify --friction-scale 0.8``).  No experiment reads that product: the
    equilibria start from :attr:`prior_grip` and the transients from the grip the equilibria
    measured, as on a car whose grip nobody told us."""

    equilibria: tuple[EquilibriumSpec, ...]
    transients: tuple[TransientSpec, ...]
    params_path: str | None = None
    friction_scale: float = 1.0

    @property
    def specs(self) -> list[EquilibriumSpec | TransientSpec]:
        return [*self.equilibria, *self.transients]

    def params(self) -> Params:
        """The platform the plan runs on: the parameter file, tyre friction scaled."""
        return scaled_friction(load_params(self.params_path), self.friction_scale)

    @property
    def prior_grip(self) -> float:
        """Lateral acceleration / g the equilibria start from: the parameter file's tyre
        friction, what the user believes of the car (not the scaled one the car has)."""
        return load_params(self.params_path).tyre.friction

    def to_dict(self) -> dict[str, Any]:
        return {
            "equilibria": [dataclasses.asdict(s) for s in self.equilibria],
            "transients": [dataclasses.asdict(s) for s in self.transients],
            "params_path": self.params_path,
            "friction_scale": self.friction_scale,
        }


def scaled_friction(params: Params, friction_scale: float) -> Params:
    """``params`` with the tyre friction of the MuJoCo car multiplied by ``friction_scale``."""
    if friction_scale == 1.0:
        return params
    return params.replace(tyre=dataclasses.replace(
        params.tyre, friction=params.tyre.friction * friction_scale))


DEFAULT_BETAS = (0.7, 1.0, 1.3)
# R = V^2 / (mu g) with mu 0.37 over the paper's speeds 1.5-2.3 m/s gives about 0.6-1.5 m.
DEFAULT_RADII = (0.6, 0.8, 1.0, 1.25, 1.5)


def default_plan(
    betas: Sequence[float] = DEFAULT_BETAS,
    radii: Sequence[float] = DEFAULT_RADII,
    directions: Sequence[str] = ("ccw", "cw"),
    *,
    eq_duration: float = 20.0,
    eq_window: float = 8.0,
    n_ou: int = 8,
    n_flip: int = 8,
    seed: int = 0,
    params_path: str | None = None,
    friction_scale: float = 1.0,
) -> Plan:
    """The full identification plan: the equilibrium grid and a spread of transients.

    Steps (delta +-0.08 rad, omega +-25 rad/s) start from four drifts spanning the grid; OU and
    flip runs start from seeded random grid drifts, alternating direction.
    """
    eqs = tuple(EquilibriumSpec(b, r, d, eq_duration, eq_window)
                for b in betas for r in radii for d in directions)  # fmt: skip
    trans: list[TransientSpec] = []
    step_bases = ((1.0, 1.0), (0.7, 1.5), (1.3, 1.0), (1.0, 0.6))
    steps = (("delta", 0.08), ("delta", -0.08), ("omega", 25.0), ("omega", -25.0))
    i = 0
    for b, r in step_bases:
        for ch, size in steps:
            trans.append(TransientSpec("step", b, r, directions[i % len(directions)],
                                       channel=ch, size=size, settle=3.0, duration=2.0))
            i += 1
    rng = np.random.default_rng(seed)
    for k in range(n_ou):
        b, r = float(rng.choice([1.0, 1.3])), float(rng.choice([1.0, 1.25, 1.5]))
        trans.append(TransientSpec("ou", b, r, directions[k % len(directions)], seed=seed + k,
                                   settle=2.0, duration=20.0, pre=0.0))
    for k in range(n_flip):
        b, r = float(rng.choice([0.7, 1.0, 1.3])), float(rng.choice([1.0, 1.25, 1.5]))
        trans.append(TransientSpec("flip", b, r, directions[k % len(directions)],
                                   seed=seed + 100 + k, settle=3.0, duration=3.5))
    return Plan(eqs, tuple(trans), params_path, friction_scale)


def tiny_plan(params_path: str | None = None, friction_scale: float = 1.0) -> Plan:
    """A few-second plan for tests: two short equilibria and one short step transient."""
    eqs = (EquilibriumSpec(1.0, 1.0, "ccw", 7.0, 2.0), EquilibriumSpec(1.0, 1.25, "cw", 7.0, 2.0))
    trans = (TransientSpec("step", 1.0, 1.0, "ccw", channel="omega", size=25.0, settle=2.0,
                           duration=1.5),)
    return Plan(eqs, trans, params_path, friction_scale)


def measured_grip(points: Sequence[SteadyPoint], gravity: float) -> float | None:
    """The car's grip as lateral acceleration / g: the median of V |r| / g over the held
    steady drifts (a drift saturates both axles, so this is about the tyre-floor friction);
    None when no drift was held."""
    held = [s.V * abs(s.r) / gravity for s in points if s.ok]
    return float(np.median(held)) if held else None


# --------------------------------------------------------------------------------------------
# Steady drift points
# --------------------------------------------------------------------------------------------

# Acceptance of a held drift over the averaging window.
STEADY_BETA_TOL = 0.15  # rad, |mean beta - target|
STEADY_BETA_STD = 0.05  # rad
STEADY_REL_STD = 0.1  # std / mean of r and V
STEADY_EPOS_MAX = 0.3  # m
STEADY_SAT_MAX = 0.2  # largest fraction of the window with the steering command at its limit


@dataclass(frozen=True)
class SteadyPoint:
    """A measured steady drift, averaged over the last ``window`` s of an equilibrium run.

    Means of the reduced state (r rad/s, beta rad, V m/s) and of the *actual* inputs
    (delta rad, omega rad/s); ``R`` = V / |r| (m).  ``std`` holds their standard deviations;
    ``ok`` is False (with ``reason``) when the drift was not held: such a point is "not
    reachable" and left out of the fit.
    """

    name: str
    direction: str
    beta_target: float  # rad, signed
    radius_target: float  # m
    r: float
    beta: float
    V: float
    delta: float
    omega: float
    R: float
    std: dict[str, float]
    e_pos_mean: float  # m
    e_pos_max: float  # m
    steer_saturated: float  # fraction of the window with |delta command| at the limit
    ok: bool
    reason: str | None

    @property
    def state(self) -> np.ndarray:
        return np.array([self.r, self.beta, self.V])

    @property
    def inputs(self) -> np.ndarray:
        return np.array([self.delta, self.omega])


def steady_point(result: dict[str, Any], max_steer: float, control_dt: float = 0.01
                 ) -> SteadyPoint:  # fmt: skip
    """Average an equilibrium run's window and decide whether the drift was held."""
    spec = result["spec"]
    circle = Circle((0.0, 0.0), spec["radius"], spec["direction"])
    beta_target = circle.beta_ref(spec["beta"])
    n = int(round(spec["window"] / control_dt))
    full = int(round(spec["duration"] / control_dt))
    state, inputs = result["state"], result["inputs"]
    reasons = []
    if result["stopped"] or len(state) < full:
        reasons.append(result["stopped"] or "run ended early")
    w = slice(max(0, len(state) - n), len(state))
    x, u = state[w], inputs[w]
    if len(x) == 0:
        nan = float("nan")
        return SteadyPoint(result["name"], spec["direction"], beta_target, spec["radius"], nan,
                           nan, nan, nan, nan, nan, {}, nan, nan, nan, False,
                           "; ".join(reasons) or "no samples")  # fmt: skip
    mean_x, mean_u = x.mean(axis=0), u.mean(axis=0)
    std_x, std_u = x.std(axis=0), u.std(axis=0)
    e_pos = result["errors"][w, 1]
    sat = float(np.mean(np.abs(result["command"][w, 0]) >= max_steer - 1e-6))
    r, beta, v = (float(c) for c in mean_x)
    if np.sign(beta) != np.sign(beta_target) or abs(beta - beta_target) > STEADY_BETA_TOL:
        reasons.append(f"lost the drift: mean beta {beta:+.2f} rad vs target "
                       f"{beta_target:+.2f} rad")
    if std_x[1] > STEADY_BETA_STD:
        reasons.append(f"beta not steady (std {std_x[1]:.3f} rad)")
    if std_x[0] > STEADY_REL_STD * abs(r) or std_x[2] > STEADY_REL_STD * v:
        reasons.append(f"r or V not steady (std {std_x[0]:.2f} rad/s, {std_x[2]:.2f} m/s)")
    if np.max(np.abs(e_pos)) > STEADY_EPOS_MAX:
        reasons.append(f"off the circle (max |e_pos| {np.max(np.abs(e_pos)):.2f} m)")
    if reasons and sat > STEADY_SAT_MAX:
        reasons.append(f"steering command at the {max_steer:g} rad limit {100 * sat:.0f} % of "
                       "the time: needs more steering than the limit")
    return SteadyPoint(
        name=result["name"],
        direction=spec["direction"],
        beta_target=beta_target,
        radius_target=spec["radius"],
        r=r,
        beta=beta,
        V=v,
        delta=float(mean_u[0]),
        omega=float(mean_u[1]),
        R=v / abs(r) if r != 0 else float("inf"),
        std={"r": float(std_x[0]), "beta": float(std_x[1]), "V": float(std_x[2]),
             "delta": float(std_u[0]), "omega": float(std_u[1])},
        e_pos_mean=float(np.mean(e_pos)),
        e_pos_max=float(np.max(np.abs(e_pos))),
        steer_saturated=sat,
        ok=not reasons,
        reason="; ".join(reasons) if reasons else None,
    )


# --------------------------------------------------------------------------------------------
# Transient data for the equation error
# --------------------------------------------------------------------------------------------


@dataclass
class TransientData:
    """Transient samples, one contiguous segment per run, at the control rate ``dt`` (s).

    ``state`` (N, 3) and ``inputs`` (N, 2) are the raw logs (beta unwrapped per segment);
    ``deriv`` (N, 3) the prefiltered derivative of the state (Savitzky-Golay, deriv=1);
    ``valid`` marks samples a full filter half-window away from a segment end; ``segments``
    the (start, stop) index ranges; ``names`` / ``kinds`` per segment.  The model side of the
    equation error is the *same* filter applied to f(state, inputs) (:meth:`predict`): a linear
    filter commutes with d/dt, so both sides see the same pass band.
    """

    state: np.ndarray
    inputs: np.ndarray
    deriv: np.ndarray
    valid: np.ndarray
    segments: list[tuple[int, int]]
    names: list[str]
    kinds: list[str]
    dt: float
    window: int = SG_WINDOW
    order: int = SG_ORDER

    @property
    def n_valid(self) -> int:
        return int(self.valid.sum())

    def predict(self, p: bk.BicycleParams) -> np.ndarray:
        """Prefiltered model derivatives (N, 3) at the logged states and inputs."""
        if len(self.state) == 0:
            return np.zeros_like(self.deriv)
        return self.prefiltered(bk.reduced_dynamics(self.state, self.inputs, p))

    def prefiltered(self, x: np.ndarray, deriv: int = 0) -> np.ndarray:
        """``x`` (N, ...), aligned with the samples, through the Savitzky-Golay prefilter run
        by run (``deriv`` 1: its time derivative, per second): what the fit compares."""
        out = np.zeros_like(np.asarray(x, float))
        for a, b in self.segments:
            out[a:b] = prefilter(x[a:b], self.window, self.order, deriv, self.dt)
        return out

    def subset(self, keep: Iterable[int]) -> TransientData:
        """The segments with indices ``keep``."""
        parts = [self.segments[i] for i in keep]
        idx = np.concatenate([np.arange(a, b) for a, b in parts]) if parts else np.zeros(0, int)
        segs, start = [], 0
        for a, b in parts:
            segs.append((start, start + b - a))
            start += b - a
        return TransientData(self.state[idx], self.inputs[idx], self.deriv[idx], self.valid[idx],
                             segs, [self.names[i] for i in keep], [self.kinds[i] for i in keep],
                             self.dt, self.window, self.order)  # fmt: skip


def prefilter(x: np.ndarray, window: int, order: int, deriv: int, dt: float) -> np.ndarray:
    """One run's samples ``x`` (N, ...) through the fit's Savitzky-Golay prefilter (``window``
    samples, polynomial ``order``; ``deriv`` 1: the time derivative at sample period ``dt``)."""
    return savgol_filter(x, window, order, deriv=deriv, delta=dt, axis=0, mode="interp")


def is_fit_run(result: dict[str, Any], window: int = SG_WINDOW) -> bool:
    """Whether :func:`transient_data` takes ``result``: a transient run at least three
    prefilter windows long (equilibria are fitted as steady points)."""
    return result["kind"] != "equilibrium" and len(result["state"]) >= 3 * window


def transient_data(results: Iterable[dict[str, Any]], dt: float, window: int = SG_WINDOW,
                   order: int = SG_ORDER) -> TransientData:  # fmt: skip
    """Stack the transient runs of ``results`` (equilibrium runs are skipped) into
    :class:`TransientData`; runs shorter than three filter windows are dropped."""
    states, inputs, derivs, valids, segs, names, kinds = [], [], [], [], [], [], []
    start = 0
    half = window // 2
    for res in results:
        if not is_fit_run(res, window):
            continue
        x = res["state"].copy()
        n = len(x)
        x[:, 1] = np.unwrap(x[:, 1])
        valid = np.zeros(n, bool)
        valid[half : n - half] = True
        # Belt and braces: the runs stop at these limits already.
        valid &= (x[:, 2] >= V_MIN) & (np.abs(x[:, 1]) <= BETA_MAX)
        states.append(x)
        inputs.append(res["inputs"])
        derivs.append(prefilter(x, window, order, 1, dt))
        valids.append(valid)
        segs.append((start, start + n))
        names.append(res["name"])
        kinds.append(res["kind"])
        start += n
    if not states:
        z3, z2 = np.zeros((0, 3)), np.zeros((0, 2))
        return TransientData(z3, z2, z3.copy(), np.zeros(0, bool), [], [], [], dt, window, order)
    return TransientData(np.concatenate(states), np.concatenate(inputs), np.concatenate(derivs),
                         np.concatenate(valids), segs, names, kinds, dt, window, order)


def r2_per_channel(p: bk.BicycleParams, data: TransientData) -> dict[str, float | None]:
    """Coefficient of determination 1 - SS_res / SS_tot of the prefiltered equation error,
    per channel (rdot, betadot, Vdot) over the valid samples; None without data."""
    if data.n_valid == 0:
        return {c: None for c in CHANNELS}
    y = data.deriv[data.valid]
    e = y - data.predict(p)[data.valid]
    ss_tot = ((y - y.mean(axis=0)) ** 2).sum(axis=0)
    return {c: float(1.0 - (e[:, i] ** 2).sum() / ss_tot[i]) for i, c in enumerate(CHANNELS)}


# Frequency bands (Hz) over which residual_bands splits 1 - R^2: the drift dynamics and the
# actuator lags live below a few Hz; wheel hop and the 5 Hz suspension above.
RESIDUAL_BANDS = ((0.0, 2.0), (2.0, 4.0), (4.0, math.inf))


def residual_bands(p: bk.BicycleParams, data: TransientData) -> dict[str, dict[str, float]]:
    """1 - R^2 of each channel split by frequency (Parseval over each run's valid samples):
    ``{channel: {"0-2 Hz": share, ...}}``, the shares summing to 1 - R^2 of
    :func:`r2_per_channel`.  Shows whether the model misses the drift or the chassis' shake."""
    names = [f"{lo:g}-{hi:g} Hz" if math.isfinite(hi) else f">{lo:g} Hz"
             for lo, hi in RESIDUAL_BANDS]
    if data.n_valid == 0:
        return {}
    y_all = data.deriv[data.valid]
    ss_tot = ((y_all - y_all.mean(axis=0)) ** 2).sum(axis=0)
    err = data.deriv - data.predict(p)
    energy = np.zeros((len(RESIDUAL_BANDS), 3))
    for a, b in data.segments:
        e = err[a:b][data.valid[a:b]]
        n = len(e)
        if n == 0:
            continue
        spec = np.abs(np.fft.rfft(e, axis=0)) ** 2 / n
        spec[1 : (n + 1) // 2] *= 2.0  # the negative frequencies of a real signal
        freq = np.fft.rfftfreq(n, data.dt)
        for k, (lo, hi) in enumerate(RESIDUAL_BANDS):
            energy[k] += spec[(freq >= lo) & (freq < hi)].sum(axis=0)
    return {c: {names[k]: float(energy[k, i] / ss_tot[i]) for k in range(len(names))}
            for i, c in enumerate(CHANNELS)}  # fmt: skip


# --------------------------------------------------------------------------------------------
# Fit
# --------------------------------------------------------------------------------------------

# Bounds of the fitted parameters.  B is capped because a stiffer tyre makes the design model
# stiff for the trajectory optimiser's RK4.  C in [0.72, 1.28] keeps the large-slip friction
# D sin(C pi/2) (E < 1) within 10 % of the peak D: positive, as BicycleParams.validate
# requires, and close to MuJoCo's Coulomb contact, whose friction does not drop with slip (the
# penalty below covers E = 1, where the limit is D sin(C atan(pi/2)) instead).
# E >= -5: on the MuJoCo data the cost keeps falling very slowly as E -> -inf (an ever sharper
# rise after a soft start, about 1.5 % lower cost at E = -20); the bound keeps the curve regular.
FIT_BOUNDS = {
    "B": (0.3, 60.0),
    "C": (0.72, 1.28),
    "D": (0.05, 1.5),
    "E": (-5.0, 1.0),
    "B_rear": (0.3, 60.0),  # the rear tyre (double track): the same bounds for the same reasons
    "C_rear": (0.72, 1.28),
    "D_rear": (0.05, 1.5),
    "E_rear": (-5.0, 1.0),
    "yaw_inertia_scale": (0.5, 2.0),
}
# Large-slip friction below this fraction of the peak D is penalised: a locked or wildly
# spinning wheel that barely grips creates spurious equilibria, and MuJoCo's Coulomb contact
# keeps its full friction at any slip.
FRICTION_LIMIT_MIN = 0.9


def default_starts(friction: float) -> list[dict[str, float]]:
    """Starting points of the multi-start fit: soft to stiff tyres, sharp to slow saturation;
    the peak friction starts at ``friction``, the grip the experiments measured (lateral
    acceleration / g of the held drifts)."""
    return [{"B": b, "C": 1.1, "D": friction, "E": e}
            for b in (2.0, 8.0, 30.0) for e in (-1.0, 0.8)]  # fmt: skip


@dataclass
class FitResult:
    """Outcome of :func:`fit_tyre`: the best parameters and every start's result.

    ``cost`` is least_squares' 0.5 * sum(residual^2) with the weighting described in
    :func:`fit_tyre` (half the normalised mean squared equation error plus the steady part);
    ``scales`` the per-channel std used to normalise (rad/s^2, rad/s, m/s^2).
    """

    params: bk.BicycleParams
    values: dict[str, float]
    cost: float
    cost_transient: float
    cost_steady: float
    success: bool
    message: str
    nfev: int
    starts: list[dict[str, Any]]
    scales: dict[str, float]
    at_bounds: list[str]
    fit_inertia: bool
    structure: str
    steady_weight: float
    n_transient: int
    n_steady: int


class _Problem:
    """The weighted residual vector of :func:`fit_tyre` (picklable, for worker processes)."""

    def __init__(self, vc: VehicleConstants, data: TransientData, xs: np.ndarray,
                 us: np.ndarray, fit_inertia: bool, steady_weight: float,
                 structure: str = BICYCLE):  # fmt: skip
        self.vc, self.data, self.xs, self.us = vc, data, xs, us
        self.fit_inertia = fit_inertia
        self.structure = structure
        self.names = (list(TYRE_KEYS) + (list(REAR_KEYS) if structure == DOUBLE_TRACK else [])
                      + (["yaw_inertia_scale"] if fit_inertia else []))  # fmt: skip
        self.log_b = [i for i, n in enumerate(self.names) if n in ("B", "B_rear")]
        n_tr, n_ss = data.n_valid, len(xs)
        if n_tr > 0:
            self.y = data.deriv[data.valid]
            scale = self.y.std(axis=0)
        else:
            # Without transients, normalise by typical drift magnitudes (rad/s^2, rad/s, m/s^2).
            self.y, scale = np.zeros((0, 3)), np.array([5.0, 0.5, 1.0])
        self.scale = np.where(scale > 0, scale, 1.0)
        self.w_tr = 1.0 / math.sqrt(max(n_tr, 1))
        self.w_ss = math.sqrt(steady_weight / max(n_ss, 1))

    def params(self, z: np.ndarray) -> bk.BicycleParams:
        v = self.values(z)
        rear = [v[n] for n in REAR_KEYS] if self.structure == DOUBLE_TRACK else None
        return bicycle_params(self.vc, v["B"], v["C"], v["D"], v["E"],
                              v.get("yaw_inertia_scale", 1.0), structure=self.structure,
                              rear=rear)  # fmt: skip

    def parts(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        p = self.params(z)
        d = self.data
        r_tr = ((d.predict(p)[d.valid] - self.y) / self.scale).ravel() * self.w_tr
        if len(self.xs):
            r_ss = (bk.reduced_dynamics(self.xs, self.us, p) / self.scale).ravel() * self.w_ss
        else:
            r_ss = np.zeros(0)
        # Steep enough to act as a constraint: 0.01 below the limit costs more than the fit.
        r_pen = np.array([100.0 * max(0.0, FRICTION_LIMIT_MIN - bk.friction_limit(p, axle) / d)
                          for axle, d in (("front", p.D), ("rear", p.rear_tyre.D))])
        return r_tr, r_ss, r_pen

    def __call__(self, z: np.ndarray) -> np.ndarray:
        return np.concatenate(self.parts(z))

    def z0(self, start: dict[str, float]) -> np.ndarray:
        """The search vector of a start; a start without a rear tyre starts it at the front's."""
        full = {"yaw_inertia_scale": 1.0, **start}
        for front, rear in zip(TYRE_KEYS, REAR_KEYS, strict=True):
            full.setdefault(rear, full[front])
        z = np.array([full[n] for n in self.names], dtype=float)
        z[self.log_b] = np.log(z[self.log_b])
        return z

    def values(self, z: np.ndarray) -> dict[str, float]:
        out = {n: float(v) for n, v in zip(self.names, z, strict=True)}
        for i in self.log_b:
            out[self.names[i]] = math.exp(out[self.names[i]])
        return out


def _solve_start(problem: _Problem, start: dict[str, float], lo: np.ndarray, hi: np.ndarray,
                 max_nfev: int) -> dict[str, Any]:  # fmt: skip
    z0 = np.clip(problem.z0(start), lo + 1e-9 * (hi - lo), hi - 1e-9 * (hi - lo))
    try:
        sol = least_squares(problem, z0, bounds=(lo, hi), method="trf", x_scale="jac",
                            max_nfev=max_nfev, ftol=1e-10, xtol=1e-10, gtol=1e-10)
    except (FloatingPointError, ValueError) as exc:
        return {"start": dict(start), "error": str(exc)}
    return {"start": dict(start), "values": problem.values(sol.x), "cost": float(sol.cost),
            "nfev": int(sol.nfev), "status": int(sol.status), "success": bool(sol.success),
            "message": str(sol.message), "z": sol.x.tolist()}


def fit_tyre(
    vc: VehicleConstants,
    data: TransientData,
    steady: Sequence[SteadyPoint] | tuple[np.ndarray, np.ndarray] = (),
    *,
    structure: str = BICYCLE,
    fit_inertia: bool = False,
    steady_weight: float = 1.0,
    starts: Sequence[dict[str, float]] | None = None,
    bounds: dict[str, tuple[float, float]] | None = None,
    max_nfev: int = 400,
    workers: int = 1,
) -> FitResult:
    """Fit B, C, D, E (for the DOUBLE_TRACK ``structure`` also the rear tyre's, and with
    ``fit_inertia`` a yaw-inertia scale) by least squares.

    Residuals, each channel divided by the std of its measured derivative over ``data``:

    - equation error, prefiltered model derivative minus prefiltered measured derivative at
      every valid transient sample, weighted 1/sqrt(N_transient);
    - steady state: eq. rbV at each measured equilibrium (state, actual inputs), which should
      vanish, weighted sqrt(steady_weight / N_steady): the steady block as a whole weighs
      ``steady_weight`` times the transient block;
    - a penalty keeping each axle's large-slip friction above FRICTION_LIMIT_MIN * D.

    ``steady`` is a list of :class:`SteadyPoint` (only ``ok`` ones are used) or a pair of
    arrays (states (M, 3), inputs (M, 2)).  Every start of ``starts`` (default
    :func:`default_starts`) is run, over ``workers`` processes; the lowest cost wins.
    """
    bounds = {**FIT_BOUNDS, **(bounds or {})}
    xs, us = _steady_arrays(steady)
    if data.n_valid == 0 and len(xs) == 0:
        raise ValueError("fit_tyre: no transient samples and no steady points to fit")
    if structure not in STRUCTURES:
        raise ValueError(f"structure must be one of {', '.join(STRUCTURES)}, got {structure!r}")
    problem = _Problem(vc, data, xs, us, fit_inertia, steady_weight, structure)
    # Search in log B (scale-free) and in the others directly.
    lo = np.array([bounds[n][0] for n in problem.names], dtype=float)
    hi = np.array([bounds[n][1] for n in problem.names], dtype=float)
    lo[problem.log_b], hi[problem.log_b] = np.log(lo[problem.log_b]), np.log(hi[problem.log_b])
    if starts is None:
        # The peak friction starts at the grip the data show: steady drifts if any, else the
        # transients' V |r| (a drift runs near the friction limit).
        x = xs if len(xs) else data.state
        starts = default_starts(float(np.median(x[:, 2] * np.abs(x[:, 0]))) / vc.gravity)
    runs = _solve_starts(problem, list(starts), lo, hi, max_nfev, workers)
    good = [r for r in runs if "cost" in r]
    if not good:
        raise RuntimeError(f"fit_tyre: every start failed: {runs}")
    best = min(good, key=lambda r: r["cost"])
    return _fit_result(problem, best, runs, lo, hi, steady_weight)


def _steady_arrays(steady: Sequence[SteadyPoint] | tuple[np.ndarray, np.ndarray]
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(states (M, 3) r rad/s, beta rad, V m/s; inputs (M, 2) delta rad, omega rad/s) of the
    ``ok`` steady points, or of the pair of arrays given."""
    if isinstance(steady, tuple) and len(steady) == 2 and isinstance(steady[0], np.ndarray):
        xs = np.asarray(steady[0], float).reshape(-1, 3)
        us = np.asarray(steady[1], float).reshape(-1, 2)
    else:
        pts = [s for s in steady if s.ok]
        xs = np.array([s.state for s in pts]).reshape(-1, 3)
        us = np.array([s.inputs for s in pts]).reshape(-1, 2)
    return xs, us


def _solve_starts(problem: _Problem, starts: list[dict[str, float]], lo: np.ndarray,
                  hi: np.ndarray, max_nfev: int, workers: int) -> list[dict[str, Any]]:
    """:func:`_solve_start` from every start, in order (over ``workers`` spawned processes
    when more than one)."""
    jobs = [(problem, st, lo, hi, max_nfev) for st in starts]
    if workers > 1 and len(jobs) > 1:
        ctx = multiprocessing.get_context("spawn")
        with ctx.Pool(min(workers, len(jobs))) as pool:
            return pool.starmap(_solve_start, jobs)
    return [_solve_start(*job) for job in jobs]


def _fit_result(problem: _Problem, best: dict[str, Any], runs: list[dict[str, Any]],
                lo: np.ndarray, hi: np.ndarray, steady_weight: float) -> FitResult:
    """The :class:`FitResult` of the ``best`` start (validated; ``lo``, ``hi``: the search
    bounds, log B for B)."""
    z = np.array(best["z"])
    p = problem.params(z)
    p.validate("identification fit")
    r_tr, r_ss, _ = problem.parts(z)
    at_bounds = [n for n, zi, a, b in zip(problem.names, z, lo, hi, strict=True)
                 if min(zi - a, b - zi) <= 1e-6 * (b - a)]  # fmt: skip
    return FitResult(
        params=p,
        values=best["values"],
        cost=best["cost"],
        cost_transient=float(0.5 * r_tr @ r_tr),
        cost_steady=float(0.5 * r_ss @ r_ss),
        success=best["success"],
        message=best["message"],
        nfev=best["nfev"],
        starts=[{k: v for k, v in r.items() if k != "z"} for r in runs],
        scales=dict(zip(CHANNELS, (float(v) for v in problem.scale), strict=True)),
        at_bounds=at_bounds,
        fit_inertia=problem.fit_inertia,
        structure=problem.structure,
        steady_weight=steady_weight,
        n_transient=problem.data.n_valid,
        n_steady=len(problem.xs),
    )


# --------------------------------------------------------------------------------------------
# Evaluation
# --------------------------------------------------------------------------------------------


def evaluate_equilibria(p: bk.BicycleParams, points: Sequence[SteadyPoint]
                        ) -> list[dict[str, Any]]:  # fmt: skip
    """Predicted vs measured equilibrium inputs.

    For each held drift, ``drift_equilibrium(p, beta, V=V_measured)`` gives the model's
    (r, delta, omega) at the measured sideslip and speed.  Rows hold beta (rad), R (m),
    V (m/s), r (rad/s), the measured and predicted delta (rad) and omega (rad/s), r_pred and
    R_pred; ``error`` says why a prediction is missing (no model equilibrium there, or the
    drift was not held in MuJoCo).
    """
    rows = []
    for s in points:
        row: dict[str, Any] = {
            "name": s.name, "direction": s.direction, "beta_target": s.beta_target,
            "R_target": s.radius_target, "beta": s.beta, "R": s.R, "V": s.V, "r": s.r,
            "delta_meas": s.delta, "omega_meas": s.omega, "delta_pred": None,
            "omega_pred": None, "r_pred": None, "R_pred": None, "reachable": s.ok,
            "error": None if s.ok else f"not reachable in MuJoCo: {s.reason}",
        }  # fmt: skip
        if s.ok:
            try:
                eq = bk.drift_equilibrium(p, s.beta, V=s.V)
                row.update(delta_pred=eq.delta, omega_pred=eq.omega, r_pred=eq.r,
                           R_pred=eq.radius)
            except bk.NoEquilibriumError as exc:
                row["error"] = f"no model equilibrium: {exc}"
        rows.append(row)
    return rows


def _rms(rows: list[dict[str, Any]], key: str) -> float | None:
    e = [r[f"{key}_pred"] - r[key if key == "r" else f"{key}_meas"] for r in rows
         if r[f"{key}_pred"] is not None]  # fmt: skip
    return float(np.sqrt(np.mean(np.square(e)))) if e else None


def _mirror_check(points: Sequence[SteadyPoint]) -> dict[str, Any]:
    """Largest |value| differences between a ccw drift and its cw mirror (same target)."""
    by_key: dict[tuple[float, float], dict[str, SteadyPoint]] = {}
    for s in points:
        if s.ok:
            by_key.setdefault((abs(s.beta_target), s.radius_target), {})[s.direction] = s
    diffs: dict[str, list[float]] = {k: [] for k in ("r", "beta", "V", "delta", "omega")}
    for pair in by_key.values():
        if len(pair) == 2:
            a, b = pair["ccw"], pair["cw"]
            for k in diffs:
                diffs[k].append(abs(abs(getattr(a, k)) - abs(getattr(b, k))))
    n = len(diffs["r"])
    return {"pairs": n, **{f"max_abs_diff_{k}": (max(v) if v else None) for k, v in diffs.items()}}


def simulate(p: bk.BicycleParams, x0: np.ndarray, inputs: np.ndarray, dt: float) -> np.ndarray:
    """Open-loop RK4 response (len(inputs), 3) of eq. rbV from ``x0`` with zero-order-hold
    ``inputs`` (N, 2) at step ``dt`` (s); row k is the state at t = k dt."""
    x = np.asarray(x0, float).copy()
    out = np.empty((len(inputs), 3))
    for k, u in enumerate(inputs):
        out[k] = x
        k1 = bk.reduced_dynamics(x, u, p)
        k2 = bk.reduced_dynamics(x + 0.5 * dt * k1, u, p)
        k3 = bk.reduced_dynamics(x + 0.5 * dt * k2, u, p)
        k4 = bk.reduced_dynamics(x + dt * k3, u, p)
        x = x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        if not np.all(np.isfinite(x)) or x[2] <= 0.05:
            out[k + 1 :] = np.nan
            break
    return out


# --------------------------------------------------------------------------------------------
# The whole pipeline
# --------------------------------------------------------------------------------------------

VALIDATION_EVERY = 4  # a quarter of the transient runs of each kind is held out of the fit


def _sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _version(dist: str) -> str:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def validation_runs(kinds: Sequence[str]) -> list[int]:
    """Indices of the held-out transient runs: per kind, within-kind index i with
    (i + i // 4) % 4 == 3 (a diagonal, so that the step runs held out cover every step type and
    every base drift of :func:`default_plan`).  Kinds with fewer than 4 runs stay in the fit."""
    out = []
    for kind in dict.fromkeys(kinds):
        idx = [i for i, k in enumerate(kinds) if k == kind]
        if len(idx) >= VALIDATION_EVERY:
            n = VALIDATION_EVERY
            out += [g for j, g in enumerate(idx) if (j + j // n) % n == n - 1]
    return sorted(out)


def _split(data: TransientData) -> tuple[TransientData, TransientData]:
    val = set(validation_runs(data.kinds))
    return (data.subset([i for i in range(len(data.segments)) if i not in val]),
            data.subset(sorted(val)))


def _r2_by_kind(p: bk.BicycleParams, data: TransientData) -> dict[str, dict[str, float | None]]:
    kinds = dict.fromkeys(data.kinds)
    return {k: r2_per_channel(p, data.subset([i for i, kk in enumerate(data.kinds) if kk == k]))
            for k in kinds}  # fmt: skip


def identify(
    plan: Plan,
    out_dir: str | Path,
    *,
    workers: int = 2,
    bicycle_path: str | Path | None = None,
    bicycle_record: str | Path | None = None,
    structure: str = DOUBLE_TRACK,
    fit_inertia: bool = False,
    steady_weight: float = 1.0,
    starts: Sequence[dict[str, float]] | None = None,
    plot: bool = True,
    results: list[dict[str, Any]],
    simulation_s: float = 0.0,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Fit the tyre to ``results`` (``plan``'s experiments, run by
    :func:`mjdrift.primitives.experiments.collect` in ``simulation_s`` s), evaluate, write
    ``identification.json`` (and ``identification.png``) into ``out_dir``, and the fitted model
    to ``bicycle_path`` (skipped when None; ``bicycle_record``, default ``bicycle_path``, is
    the name the report records: where a caller moves a staged file).  Returns the report (the
    json)."""
    t0 = time.perf_counter() - simulation_s
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    vc, dt = _plan_vehicle(plan, log)
    sim_wall = simulation_s
    points, grip = _steady_points(plan, results, vc, dt, log)
    data = transient_data(results, dt)
    train, val = _split(data)
    log(f"data: {sum(s.ok for s in points)}/{len(points)} equilibria held, "
        f"{len(data.segments)} transient runs, {train.n_valid} fit samples, "
        f"{val.n_valid} validation samples")
    t_fit = time.perf_counter()
    fit, alt, paper = _fit_and_references(vc, train, points, grip, structure=structure,
                                          fit_inertia=fit_inertia,
                                          steady_weight=steady_weight, starts=starts,
                                          workers=workers, log=log)
    fit_wall = time.perf_counter() - t_fit
    p = fit.params
    rows = evaluate_equilibria(p, points)
    rms = {"delta": _rms(rows, "delta"), "omega": _rms(rows, "omega"), "r": _rms(rows, "r")}
    r2 = {"fit": r2_per_channel(p, train), "validation": r2_per_channel(p, val)}
    gap = _gap(p, rows, vc)
    coulomb = _coulomb_reference(p, points, val, vc, rms, gap)
    report = _report(plan, vc, grip, fit, alt, data, train, val, points, results, rows, rms,
                     r2, gap, dt)
    report["paper_bicycle"] = _reference_report(paper, points, train, val)
    report["residual_bands"] = {"fit": residual_bands(p, train),
                                "validation": residual_bands(p, val)}
    report["runtime_s"] = {"simulation": sim_wall, "fit": fit_wall}
    report["plan"] = plan.to_dict()
    _log_report(report, fit, alt, coulomb, log)
    provenance = _provenance(plan, vc, points, train, val, rms, r2, fit, grip)
    report["provenance"] = provenance
    if bicycle_path is not None:
        _write_bicycle(p, bicycle_path, provenance, report, log, bicycle_record)
    if plot:
        plot_identification(report, data, p, out_dir / "identification.png",
                            reference=None if paper is fit else paper.params)
    report["runtime_s"]["total"] = time.perf_counter() - t0
    (out_dir / "identification.json").write_text(json.dumps(json_ready(report), indent=2) + "\n")
    log(f"wrote {out_dir / 'identification.json'}" + (" and identification.png" if plot else ""))
    return report


def _plan_vehicle(plan: Plan, log: Callable[[str], None]) -> tuple[VehicleConstants, float]:
    """(the car's constants read from its MuJoCo model, the control period in s), logged."""
    params = plan.params()
    sim = Simulator(params)
    vc = vehicle_constants(sim)
    dt = params.sim.control_dt
    log(f"vehicle: m={vc.mass:.3f} kg, Iz={vc.yaw_inertia:.5f} kg m^2, lf={vc.lf:.4f} m, "
        f"lr={vc.lr:.4f} m, r_w={vc.wheel_radius:.3f} m, h_cg={vc.cg_height:.3f} m")
    return vc, dt


def _steady_points(plan: Plan, results: list[dict[str, Any]], vc: VehicleConstants, dt: float,
                   log: Callable[[str], None]) -> tuple[list[SteadyPoint], float]:
    """(the equilibrium runs' steady points, the grip V|r|/g the fit starts from: measured
    on the held drifts, else the plan's prior)."""
    points = [steady_point(r, vc.max_steer, dt) for r in results if r["kind"] == "equilibrium"]
    for s in points:
        if not s.ok:
            log(f"  {s.name}: not reachable ({s.reason})")
    grip = measured_grip(points, vc.gravity)
    if grip is None:
        grip = plan.prior_grip
        log(f"grip: no drift held; the fit starts from the parameter file's {grip:g}")
    else:
        log(f"grip: the held drifts measure V|r|/g = {grip:.3f} (the parameter file says "
            f"{plan.prior_grip:g}); the transients ran and the fit starts at it")
    return points, grip


def _fit_and_references(vc: VehicleConstants, train: TransientData, points: list[SteadyPoint],
                        grip: float, *, structure: str, fit_inertia: bool, steady_weight: float,
                        starts: Sequence[dict[str, float]] | None, workers: int,
                        log: Callable[[str], None]) -> tuple[FitResult, FitResult, FitResult]:
    """(the ``structure``'s fit from ``starts`` (default: :func:`default_starts` of
    ``grip``), the fit with the other choice about the yaw inertia, refined from the winner,
    the paper's bicycle fitted from the same starts: what the structure gains)."""
    starts = list(starts) if starts is not None else default_starts(grip)
    log(f"fitting the {structure.replace('_', ' ')} model from {len(starts)} starting points"
        + (" (with a yaw-inertia scale)" if fit_inertia else "") + " ...")
    fit = fit_tyre(vc, train, points, structure=structure, fit_inertia=fit_inertia,
                   steady_weight=steady_weight, starts=starts, workers=workers)
    # The other choice about the yaw inertia, refined from the winner: how much would (not)
    # correcting the model's composite inertia change the fit?
    alt_start = {**fit.values, "yaw_inertia_scale": 1.0}
    alt = fit_tyre(vc, train, points, structure=structure, fit_inertia=not fit_inertia,
                   steady_weight=steady_weight, starts=[alt_start])
    paper = fit if structure == BICYCLE else fit_tyre(
        vc, train, points, structure=BICYCLE, fit_inertia=fit_inertia,
        steady_weight=steady_weight, starts=starts, workers=workers)
    return fit, alt, paper


def _reference_report(ref: FitResult, points: list[SteadyPoint], train: TransientData,
                      val: TransientData) -> dict[str, Any]:
    """A reference fit's values, cost, equilibrium RMS errors and R^2 (fit and validation)."""
    rows = evaluate_equilibria(ref.params, points)
    return {"structure": ref.structure, "values": ref.values, "cost": ref.cost,
            "rms": {"delta": _rms(rows, "delta"), "omega": _rms(rows, "omega"),
                    "r": _rms(rows, "r")},
            "r2": {"fit": r2_per_channel(ref.params, train),
                   "validation": r2_per_channel(ref.params, val)}}  # fmt: skip


def _coulomb_reference(p: bk.BicycleParams, points: list[SteadyPoint], val: TransientData,
                       vc: VehicleConstants, rms: dict[str, float | None],
                       gap: dict[str, Any]) -> bk.BicycleParams:
    """A near-Coulomb tyre (stiffest B, flat saturation, same D), evaluated into
    ``gap["coulomb_reference"]`` (and its sentence in the summary); returns it.

    If its equilibria are as far off as the fit's, the equilibrium error is the model
    class's, not the fit's."""
    structure = BICYCLE if p.single_track else DOUBLE_TRACK
    coulomb = bicycle_params(vc, FIT_BOUNDS["B"][1], 1.0, p.D, 0.0, structure=structure,
                             rear=(FIT_BOUNDS["B"][1], 1.0, p.rear_tyre.D, 0.0))
    c_rows = evaluate_equilibria(coulomb, points)
    gap["coulomb_reference"] = {
        "params": {"B": coulomb.B, "C": coulomb.C, "D": coulomb.D, "E": coulomb.E},
        "rms": {"delta": _rms(c_rows, "delta"), "omega": _rms(c_rows, "omega"),
                "r": _rms(c_rows, "r")},
        "r2_validation": r2_per_channel(coulomb, val),
    }  # fmt: skip
    c = gap["coulomb_reference"]["rms"]
    if c["delta"] is not None and rms["delta"] is not None:
        gap["summary"] += (
            f" A near-Coulomb reference tyre (B={coulomb.B:g}, C=1, E=0, same D) predicts the "
            f"equilibria about as well (RMS delta {c['delta']:.4f} vs {rms['delta']:.4f} rad, "
            f"omega {c['omega']:.2f} vs {rms['omega']:.2f} rad/s): with all four wheels "
            "sliding only D matters there, so B, C, E are set by the transients."
        )
    return coulomb


def _report(plan: Plan, vc: VehicleConstants, grip: float, fit: FitResult, alt: FitResult,
            data: TransientData, train: TransientData, val: TransientData,
            points: list[SteadyPoint], results: list[dict[str, Any]],
            rows: list[dict[str, Any]], rms: dict[str, float | None],
            r2: dict[str, Any], gap: dict[str, Any], dt: float) -> dict[str, Any]:
    """The identification report up to ``gap`` (``dt``: the control period, s)."""
    p = fit.params
    return {
        "vehicle": dataclasses.asdict(vc),
        "grip": {"prior": plan.prior_grip, "measured": grip},  # lateral acceleration / g
        "params": dataclasses.asdict(p),
        "fit": {
            "values": fit.values, "cost": fit.cost, "cost_transient": fit.cost_transient,
            "cost_steady": fit.cost_steady, "success": fit.success, "message": fit.message,
            "nfev": fit.nfev, "at_bounds": fit.at_bounds, "bounds": FIT_BOUNDS,
            "fit_inertia": fit.fit_inertia, "structure": fit.structure,
            "steady_weight": fit.steady_weight,
            "channel_scales": fit.scales, "starts": fit.starts,
            "prefilter": {"savgol_window": data.window, "savgol_order": data.order,
                          "dt": dt},
            "alternative": {
                "fit_inertia": alt.fit_inertia, "values": alt.values, "cost": alt.cost,
                "r2_validation": r2_per_channel(alt.params, val),
            },
        },  # fmt: skip
        "data": {
            "equilibria_run": len(points),
            "equilibria_used": sum(s.ok for s in points),
            "not_reachable": [{"name": s.name, "reason": s.reason} for s in points if not s.ok],
            "transient_runs": len(data.segments),
            "transient_runs_fit": train.names,
            "transient_runs_validation": val.names,
            "transient_samples_fit": train.n_valid,
            "transient_samples_validation": val.n_valid,
            "transient_stops": {r["name"]: r["stopped"] for r in results
                                if r["kind"] != "equilibrium" and r["stopped"]},
        },  # fmt: skip
        "equilibria": rows,
        "steady_std": {s.name: s.std for s in points},
        "rms": rms,
        "r2": r2,
        "r2_by_kind": {"fit": _r2_by_kind(p, train), "validation": _r2_by_kind(p, val)},
        "mirror": _mirror_check(points),
        "gap": gap,
    }


def _log_report(report: dict[str, Any], fit: FitResult, alt: FitResult,
                coulomb: bk.BicycleParams, log: Callable[[str], None]) -> None:
    """The report's lines: equilibria table, RMS errors, R^2, the fits, the near-Coulomb
    reference, the mirror check and the remaining gap."""
    rms, r2, gap = report["rms"], report["r2"], report["gap"]
    c = gap["coulomb_reference"]["rms"]
    log(_table(report["equilibria"]))
    log(f"RMS error: delta {_fmt(rms['delta'], '.4f')} rad, omega {_fmt(rms['omega'], '.2f')}"
        f" rad/s, r {_fmt(rms['r'], '.3f')} rad/s")
    for split, vals in r2.items():
        log(f"transient R^2 ({split}): " + ", ".join(f"{k} {_fmt(v, '.3f')}"
                                                      for k, v in vals.items()))
    log("fitted: " + ", ".join(f"{k}={v:.4g}" for k, v in fit.values.items())
        + f" (cost {fit.cost:.4g}; at bounds: {', '.join(fit.at_bounds) or 'none'})")
    log(f"alternative (fit_inertia={alt.fit_inertia}): "
        + ", ".join(f"{k}={v:.4g}" for k, v in alt.values.items()) + f", cost {alt.cost:.4g}")
    paper = report["paper_bicycle"]
    if fit.structure != BICYCLE:
        log("the paper's bicycle (one wheel per axle, one tyre) fitted the same way: R^2 "
            + "; ".join(f"{split} " + ", ".join(f"{k} {_fmt(v, '.3f')}" for k, v in vals.items())
                        for split, vals in paper["r2"].items())
            + f"; equilibrium RMS delta {_fmt(paper['rms']['delta'], '.4f')} rad, omega "
            f"{_fmt(paper['rms']['omega'], '.2f')} rad/s")
    for ch, shares in report["residual_bands"].get("validation", {}).items():
        log(f"1 - R^2 of {ch} (validation) by frequency: "
            + ", ".join(f"{band} {v:.3f}" for band, v in shares.items()))
    log(f"near-Coulomb reference tyre (B={coulomb.B:g}, C=1, E=0, same D): equilibrium RMS "
        f"delta {_fmt(c['delta'], '.4f')} rad, omega {_fmt(c['omega'], '.2f')} rad/s")
    mirror = report["mirror"]
    if mirror["pairs"]:
        log(f"mirror check over {mirror['pairs']} ccw/cw pairs: max | |ccw| - |cw| | "
            f"beta {mirror['max_abs_diff_beta']:.4f} rad, r {mirror['max_abs_diff_r']:.4f} "
            f"rad/s, V {mirror['max_abs_diff_V']:.4f} m/s, delta "
            f"{mirror['max_abs_diff_delta']:.4f} rad, omega {mirror['max_abs_diff_omega']:.2f}"
            " rad/s")
    log("remaining gap: " + gap["summary"])


def _write_bicycle(p: bk.BicycleParams, bicycle_path: str | Path, provenance: dict[str, Any],
                   report: dict[str, Any], log: Callable[[str], None],
                   record: str | Path | None = None) -> None:
    """The fitted model to ``bicycle_path`` (readable like its neighbours), noted in
    ``report`` as ``record`` (default ``bicycle_path``)."""
    bk.save_bicycle(p, bicycle_path, provenance)
    # save_bicycle writes through mkstemp, which creates the file owner-only (0600); a
    # shipped config file should be readable like its neighbours.
    Path(bicycle_path).chmod(0o644)
    report["bicycle_file"] = str(record if record is not None else bicycle_path)
    log(f"wrote {report['bicycle_file']}")


def _fmt(v: float | None, spec: str) -> str:
    return "n/a" if v is None else format(v, spec)


def _table(rows: list[dict[str, Any]]) -> str:
    head = (f"{'beta':>6} {'R':>5} {'V':>5} {'r':>6} | {'delta_m':>7} {'delta_p':>7} | "
            f"{'omega_m':>7} {'omega_p':>7} | {'r_pred':>6}")
    lines = ["equilibria (measured in MuJoCo vs predicted by the fitted model at the same "
             "beta, V):", head]
    for r in rows:
        if r["delta_pred"] is None:
            lines.append(f"{r['beta']:6.2f} {r['R']:5.2f} {r['V']:5.2f} {r['r']:6.2f} | "
                         f"{r['error']}")
            continue
        lines.append(f"{r['beta']:6.2f} {r['R']:5.2f} {r['V']:5.2f} {r['r']:6.2f} | "
                     f"{r['delta_meas']:7.3f} {r['delta_pred']:7.3f} | {r['omega_meas']:7.1f} "
                     f"{r['omega_pred']:7.1f} | {r['r_pred']:6.2f}")
    return "\n".join(lines)


def _gap(p: bk.BicycleParams, rows: list[dict[str, Any]], vc: VehicleConstants
         ) -> dict[str, Any]:  # fmt: skip
    """What the model class cannot reproduce: lateral acceleration V |r| over the drift map
    (MuJoCo: Coulomb contact, about the same at any slip) vs the model's, and the input
    errors."""
    ok = [r for r in rows if r["delta_pred"] is not None]
    out: dict[str, Any] = {"points": len(ok)}
    if not ok:
        out["summary"] = "no equilibrium could be compared"
        return out
    g = vc.gravity
    a_meas = np.array([r["V"] * abs(r["r"]) / g for r in ok])
    a_pred = np.array([r["V"] * abs(r["r_pred"]) / g for r in ok])
    d_err = np.array([r["delta_pred"] - r["delta_meas"] for r in ok])
    w_err = np.array([r["omega_pred"] - r["omega_meas"] for r in ok])
    out.update(
        lateral_accel_over_g_meas=[float(a_meas.min()), float(a_meas.max())],
        lateral_accel_over_g_pred=[float(a_pred.min()), float(a_pred.max())],
        max_abs_delta_error=float(np.abs(d_err).max()),
        max_abs_omega_error=float(np.abs(w_err).max()),
        mean_delta_error=float(d_err.mean()),
        mean_omega_error=float(w_err.mean()),
    )
    out["summary"] = (
        f"MuJoCo drifts at V|r|/g = {a_meas.min():.3f}-{a_meas.max():.3f} (Coulomb contact: "
        "about the same friction whatever the slip), the fitted model at "
        f"{a_pred.min():.3f}-{a_pred.max():.3f}; equilibrium inputs are off by up to "
        f"{np.abs(d_err).max():.3f} rad steering and {np.abs(w_err).max():.1f} rad/s wheel "
        f"speed (mean bias {d_err.mean():+.3f} rad, {w_err.mean():+.1f} rad/s). "
        + ("The bicycle model has static axle loads (no load transfer; CoM height "
           f"{vc.cg_height:.3f} m in MuJoCo), one lumped wheel per axle and no suspension or "
           "contact dynamics, so this is the floor of the model class, not of the fit."
           if p.single_track else
           f"The double-track model has a wheel per corner (track {p.track:.3f} m) and "
           f"quasi-static load transfer (CoM height {p.cg_height:.3f} m), but no suspension "
           "travel, roll or pitch dynamics, wheel hop or contact compliance: what remains "
           "above a few Hz (residual_bands) is of that kind.")
    )
    return out


def _provenance(plan: Plan, vc: VehicleConstants, points: Sequence[SteadyPoint],
                train: TransientData, val: TransientData, rms: dict[str, float | None],
                r2: dict[str, dict[str, float | None]], fit: FitResult, grip: float
                ) -> dict[str, Any]:  # fmt: skip
    params_file = Path(plan.params_path) if plan.params_path else PARAMS_FILE
    prov: dict[str, Any] = {
        "source": "scripts/identify.py",
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
        "model_rc_car_sha256": _sha256(CAR_FILE),
        "model_scene_sha256": _sha256(SCENE_FILE),
        "params_toml_sha256": _sha256(params_file),
        "friction_scale": plan.friction_scale,
        "version_mjdrift": _version("mjdrift"),
        "version_mujoco": mujoco.__version__,
        "version_numpy": np.__version__,
        "version_scipy": _version("scipy"),
        # What the experiments started from (the file's friction) and what they measured.
        "grip_prior": plan.prior_grip,
        "grip_measured": grip,
        "n_equilibria": sum(s.ok for s in points),
        "n_equilibria_not_reachable": sum(not s.ok for s in points),
        "n_transient_samples": train.n_valid,
        "n_validation_samples": val.n_valid,
        "fit_cost": fit.cost,
        "fit_inertia": "yes" if fit.fit_inertia else "no",
        "structure": fit.structure,
        "yaw_inertia_model": vc.yaw_inertia,
    }
    for k, v in rms.items():
        if v is not None:
            prov[f"rms_{k}"] = v
    for split, vals in r2.items():
        for k, v in vals.items():
            if v is not None:
                prov[f"r2_{split}_{k}"] = v
    return prov


# --------------------------------------------------------------------------------------------
# Figure
# --------------------------------------------------------------------------------------------


def plot_identification(report: dict[str, Any], data: TransientData, p: bk.BicycleParams,
                        path: str | Path, reference: bk.BicycleParams | None = None
                        ) -> Path:  # fmt: skip
    """Predicted vs measured equilibrium delta, omega and r (coloured by |beta|); the three
    rates over a flip (measured, the design model ``p``, the paper's bicycle ``reference``);
    yaw acceleration on an OU run, the open-loop response to one MuJoCo step, and how 1 - R^2
    splits over frequency."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(3, 3, figsize=(15, 13))
    _plot_equilibria(fig, ax[0], report)
    pred = data.predict(p)
    ref = data.predict(reference) if reference is not None else None
    units = ("rad/s^2", "rad/s", "m/s^2")
    seg = _pick_segment(data, ("flip", "ou", "step"))
    for ch in range(3):
        _plot_rate(ax[1, ch], data, seg, ch, units[ch], pred, ref, seconds=3.0)
    _plot_rate(ax[2, 0], data, _pick_segment(data, ("ou", "step")), 0, units[0], pred, None,
               seconds=8.0)
    _plot_step_response(ax[2, 1], data, p)
    _plot_bands(ax[2, 2], report)
    fig.suptitle(f"mjdrift identification: {report['fit'].get('structure', BICYCLE)} design "
                 "model (Pacejka) fitted to MuJoCo; "
                 + ", ".join(f"{k}={v:.3g}" for k, v in report["fit"]["values"].items()),
                 fontsize=10)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _plot_equilibria(fig: Any, row: Any, report: dict[str, Any]) -> None:
    rows = [r for r in report["equilibria"] if r["delta_pred"] is not None]
    for a, key, unit in ((row[0], "delta", "rad"), (row[1], "omega", "rad/s"),
                         (row[2], "r", "rad/s")):  # fmt: skip
        meas = [r[key if key == "r" else f"{key}_meas"] for r in rows]
        pred = [r[f"{key}_pred"] for r in rows]
        if rows:
            sc = a.scatter(meas, pred, c=[abs(r["beta"]) for r in rows], cmap="viridis",
                           vmin=0.6, vmax=1.4, marker="o", edgecolors="k")
            lo, hi = min(meas + pred), max(meas + pred)
            a.plot([lo, hi], [lo, hi], "k--", lw=1, label="identity")
            fig.colorbar(sc, ax=a, label="|beta| (rad)")
            a.legend(loc="upper left")
        rms = report["rms"].get(key)
        a.set_title(f"equilibrium {key} (RMS {_fmt(rms, '.3g')} {unit})")
        a.set_xlabel(f"measured in MuJoCo ({unit})")
        a.set_ylabel(f"predicted by the design model ({unit})")


def _plot_rate(a: Any, data: TransientData, seg: int | None, ch: int, unit: str,
               pred: np.ndarray, ref: np.ndarray | None, seconds: float) -> None:
    """Channel ``ch`` of run ``seg``: measured (filtered), the design model, the reference."""
    if seg is not None:
        a0, b0 = data.segments[seg]
        b0 = min(b0, a0 + int(round(seconds / data.dt)))
        m = data.valid[a0:b0]
        tt = (np.arange(b0 - a0) * data.dt)[m]
        a.plot(tt, data.deriv[a0:b0, ch][m], "k", lw=1.2, label="MuJoCo (filtered)")
        a.plot(tt, pred[a0:b0, ch][m], "C1", lw=1.2, label="design model")
        if ref is not None:
            a.plot(tt, ref[a0:b0, ch][m], "C0", lw=1, ls="--", label="paper's bicycle")
        a.set_title(f"{CHANNELS[ch]} on run {data.names[seg]}")
        a.legend(loc="best", fontsize=8)
    a.set_xlabel("t (s)")
    a.set_ylabel(f"{CHANNELS[ch]} ({unit})")


def _plot_step_response(a: Any, data: TransientData, p: bk.BicycleParams) -> None:
    seg = _pick_segment(data, ("step",))
    if seg is not None:
        a0, b0 = data.segments[seg]
        k0 = a0 + int(round(0.5 / data.dt))  # the steps log 0.5 s before the step
        k1 = min(b0, k0 + int(round(1.2 / data.dt)))
        sim_x = simulate(p, data.state[k0], data.inputs[k0:k1], data.dt)
        tt = np.arange(k1 - k0) * data.dt
        for ch, name, col in ((0, "r (rad/s)", "C0"), (1, "beta (rad)", "C2"),
                              (2, "V (m/s)", "C3")):  # fmt: skip
            a.plot(tt, data.state[k0:k1, ch], color=col, lw=1.5, label=f"MuJoCo {name}")
            a.plot(tt, sim_x[:, ch], color=col, lw=1.5, ls="--", label=f"model {name}")
        a.set_title(f"open-loop response to {data.names[seg]}")
        a.legend(fontsize=7, loc="best")
    a.set_xlabel("t after the step (s)")


def _plot_bands(a: Any, report: dict[str, Any]) -> None:
    """1 - R^2 on the validation runs, stacked by frequency band, per channel."""
    bands = report.get("residual_bands", {}).get("validation", {})
    if not bands:
        a.set_axis_off()
        return
    names = list(next(iter(bands.values())))
    bottom = np.zeros(len(bands))
    for k, band in enumerate(names):
        vals = np.array([bands[c][band] for c in bands])
        a.bar(list(bands), vals, bottom=bottom, color=f"C{k}", label=band)
        bottom += vals
    a.set_ylabel("1 - R^2 (validation)")
    a.set_title("what the model misses, by frequency")
    a.legend(fontsize=8)


def _pick_segment(data: TransientData, kinds: tuple[str, ...]) -> int | None:
    """The longest segment of the first kind in ``kinds`` that exists."""
    for kind in kinds:
        idx = [i for i, k in enumerate(data.kinds) if k == kind]
        if idx:
            return max(idx, key=lambda i: data.segments[i][1] - data.segments[i][0])
    return None
