"""The identification experiments on the MuJoCo car (paper section III, step 2).

Steady drifts held by the sustained-drift controller over a (|beta|, R, direction) grid, and
transients from a steady drift (input steps, Ornstein-Uhlenbeck input perturbations, open-loop
brake-and-flip manoeuvres), as a :class:`~mjdrift.design.identification.Plan` lists them. The
logged model inputs are the *actual* steering angle and wheel speed (the actuators lag and
delay the commands). Runs are spread over processes.

The data feed :func:`mjdrift.design.identification.identify`, which fits the design model;
:func:`identify_car` runs both. Kept apart from the fit because these runs drive the car with
a controller of :mod:`mjdrift.control` (the design layer sits below it). Units: SI; reduced
state (r rad/s, beta rad, V m/s).
"""

from __future__ import annotations

import dataclasses
import math
import multiprocessing
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from mjdrift.control.sustained import SustainedDriftController
from mjdrift.design.identification import (
    BETA_MAX,
    FLIP_HANDOVER_BETA,
    V_MIN,
    EquilibriumSpec,
    Plan,
    TransientSpec,
    identify,
    measured_grip,
    scaled_friction,
    steady_point,
)
from mjdrift.geometry import Circle
from mjdrift.params import load_params
from mjdrift.sim.simulator import SimulationError, Simulator

# One simulator per process, parameter file and friction scale.
_SIMS: dict[tuple[str | None, float], Simulator] = {}


def _simulator(params_path: str | None, friction_scale: float = 1.0) -> Simulator:
    key = (params_path, friction_scale)
    sim = _SIMS.get(key)
    if sim is None:
        sim = Simulator(scaled_friction(load_params(params_path), friction_scale))
        _SIMS[key] = sim
    return sim


def _start_drift(sim: Simulator, beta: float, radius: float, direction: str, grip: float
                 ) -> SustainedDriftController:  # fmt: skip
    """Reset ``sim`` straight into a drift on a circle centred at the origin; return the
    controller that holds it.  Speed from the point-mass rule V^2 / R = grip g, ``grip`` the
    lateral acceleration / g the caller believes the car has (the controller adapts it)."""
    p = sim.params
    circle = Circle((0.0, 0.0), radius, direction)
    ctl = SustainedDriftController(p, circle, beta, sim.wheel_radius)
    s = circle.beta_sign
    beta0 = circle.beta_ref(beta)
    mu = grip
    v = math.sqrt(mu * p.sim.gravity * radius)
    chi = -s * math.pi / 2  # velocity direction at (R, 0): tangent in the circle's sense
    w = ctl.feedforward_omega(v)
    sim.reset((radius, 0.0, chi - beta0), (v * math.cos(chi), v * math.sin(chi), -s * v / radius),
              wheel_speed=w, command=(-s * p.sustained.steer_ff, w))
    ctl.reset(alat=mu * p.sim.gravity)
    return ctl


# Columns of the optional chassis log (``collect(..., chassis=True)``): the sprung mass's
# attitude (rad) and rates (rad/s, body frame; CarPhysics.chassis_attitude) and the four tyre
# contact normal forces (N; CarPhysics.tyre_normal_forces).  Diagnostics: the fit does not read
# them, and a run without them logs exactly what it always did.
# After them, per wheel (FL, FR, RL, RR) the wheel speed (rad/s) and suspension travel (m,
# + up) and per knuckle (left, right) the steering angle (rad): what the design model lumps
# into one omega, one delta and a rigid body; last the floor's force on each tyre along the
# chassis x and y axes (N) and its moment about the vertical through the CoM (N m).
CHASSIS_CHANNELS = ("roll", "pitch", "roll_rate", "pitch_rate",
                    "fz_fl", "fz_fr", "fz_rl", "fz_rr",
                    "omega_fl", "omega_fr", "omega_rl", "omega_rr",
                    "susp_fl", "susp_fr", "susp_rl", "susp_rr",
                    "steer_left", "steer_right",
                    "fx_fl", "fx_fr", "fx_rl", "fx_rr", "fy_fl", "fy_fr", "fy_rl", "fy_rr",
                    "mz_fl", "mz_fr", "mz_rl", "mz_rr")  # fmt: skip


class _Logger:
    """Per-control-step log: time, reduced state, actual and commanded inputs, circle errors;
    with ``chassis`` also the :data:`CHASSIS_CHANNELS` (and ``on_physics_step(physics)``
    called after every physics step, for diagnostics that need the steps themselves)."""

    def __init__(self, sim: Simulator, chassis: bool = False,
                 on_physics_step: Callable[[Any], None] | None = None):
        self.sim = sim
        self.rows: list[list[float]] = []
        self.chassis = chassis
        self.chassis_rows: list[np.ndarray] = []
        if chassis:
            _average_tyre_forces(sim.physics, on_physics_step)

    def log(self, command: tuple[float, float], errors: tuple[float, float, float]) -> None:
        ph = self.sim.physics
        r, beta, v = self.sim.reduced_state()
        self.rows.append([self.sim.time, r, beta, v, float(ph.steer_angles().mean()),
                          float(ph.wheel_speeds().mean()), command[0], command[1], *errors])
        if self.chassis:
            # Contact forces chatter from one physics step to the next (wheel hop): the mean
            # over the control period's steps, not the last step's value.
            f = ph.fz_sum / max(ph.fz_count, 1)
            ph.fz_sum, ph.fz_count = np.zeros((4, 4)), 0
            self.chassis_rows.append(np.concatenate([ph.chassis_attitude(), f[:, 2],
                                                     ph.wheel_speeds(),
                                                     ph.suspension_travel(),
                                                     ph.steer_angles(), f[:, 0], f[:, 1],
                                                     f[:, 3]]))

    def arrays(self) -> dict[str, np.ndarray]:
        a = np.array(self.rows, dtype=float).reshape(-1, 11)
        out = {"t": a[:, 0], "state": a[:, 1:4], "inputs": a[:, 4:6], "command": a[:, 6:8],
               "errors": a[:, 8:11]}
        if self.chassis:
            out["chassis"] = np.array(self.chassis_rows, dtype=float).reshape(
                -1, len(CHASSIS_CHANNELS))
        return out


def _average_tyre_forces(physics: Any,
                         on_step: Callable[[Any], None] | None = None) -> None:
    """Make ``physics.step(n)`` take its n physics steps one at a time (the same steps) and
    add up the tyre normal forces after each into ``fz_sum`` / ``fz_count`` (then call
    ``on_step(physics)``, if given).  Only for the chassis log: installed once on the
    instance, the class' step is untouched."""
    if getattr(physics, "fz_sum", None) is not None:
        return
    physics.fz_sum, physics.fz_count = np.zeros((4, 4)), 0
    one_step = physics.step

    def step(nstep: int = 1) -> None:
        for _ in range(nstep):
            one_step(1)
            physics.fz_sum = physics.fz_sum + physics.tyre_contact_forces()
            physics.fz_count += 1
            if on_step is not None:
                on_step(physics)

    physics.step = step


def run_experiment(spec: EquilibriumSpec | TransientSpec, params_path: str | None = None,
                   friction_scale: float = 1.0, grip: float | None = None,
                   chassis: bool = False,
                   on_physics_step: Callable[[Any], None] | None = None) -> dict[str, Any]:
    """Run one experiment in this process's simulator (``params_path``, tyre friction times
    ``friction_scale``), its drifts started at lateral acceleration ``grip`` g (None: the
    parameter file's friction); returns a picklable result dict with ``name``, ``spec``,
    ``kind``, the log arrays (see :class:`_Logger`) and ``stopped`` (why a run ended early,
    or None); with ``chassis`` also ``chassis``, the :data:`CHASSIS_CHANNELS` per logged
    step, and ``on_physics_step(physics)`` is called after every physics step of the log."""
    sim = _simulator(params_path, friction_scale)
    if grip is None:
        grip = load_params(params_path).tyre.friction
    if isinstance(spec, EquilibriumSpec):
        out = _run_equilibrium(sim, spec, grip, chassis, on_physics_step)
    else:
        out = _run_transient(sim, spec, grip, chassis, on_physics_step)
    out.update(name=spec.name, spec=dataclasses.asdict(spec),
               kind="equilibrium" if isinstance(spec, EquilibriumSpec) else spec.kind)
    return out


def _errors(ctl: SustainedDriftController) -> tuple[float, float, float]:
    st = ctl.status
    return (st.e_slip, st.e_pos, st.e_dir)


def _run_equilibrium(sim: Simulator, spec: EquilibriumSpec, grip: float,
                     chassis: bool = False,
                     on_physics_step: Callable[[Any], None] | None = None) -> dict[str, Any]:
    ctl = _start_drift(sim, spec.beta, spec.radius, spec.direction, grip)
    log = _Logger(sim, chassis, on_physics_step)
    stopped = None
    try:
        for _ in range(int(round(spec.duration / sim.control_dt))):
            cmd = ctl(sim.measured)
            sim.step(*cmd)
            log.log(cmd, _errors(ctl))
    except SimulationError as exc:
        stopped = f"simulation failed: {exc}"
    return {**log.arrays(), "stopped": stopped}


def _ou_step(x: float, tau: float, sd: float, dt: float, rng: np.random.Generator) -> float:
    # Exact discretisation of dx = -x/tau dt + sd sqrt(2/tau) dW: stationary std is sd.
    a = math.exp(-dt / tau)
    return a * x + sd * math.sqrt(1.0 - a * a) * rng.standard_normal()


def _run_transient(sim: Simulator, spec: TransientSpec, grip: float,
                   chassis: bool = False,
                   on_physics_step: Callable[[Any], None] | None = None) -> dict[str, Any]:
    dt = sim.control_dt
    ctl = _start_drift(sim, spec.beta, spec.radius, spec.direction, grip)
    rng = np.random.default_rng(spec.seed)
    log = _Logger(sim, chassis, on_physics_step)
    n_settle = int(round(spec.settle / dt))
    n_pre = int(round(spec.pre / dt))
    n_run = int(round(spec.duration / dt))
    recent: list[tuple[float, float]] = []
    stopped = None

    def advance(cmd: tuple[float, float], record: bool) -> bool:
        sim.step(*cmd)
        if record:
            log.log(cmd, _errors(ctl))
        _r, beta, v = sim.reduced_state()
        return v >= V_MIN and abs(beta) <= BETA_MAX

    try:
        for k in range(n_settle):
            cmd = ctl(sim.measured)
            recent = (recent + [cmd])[-50:]
            advance(cmd, record=k >= n_settle - n_pre)
        if spec.kind == "step":
            delta0, omega0 = np.mean(recent, axis=0)
            into = -float(Circle((0, 0), 1.0, spec.direction).beta_sign)  # +1 ccw: left turn
            if spec.channel == "delta":
                cmd = (delta0 + into * spec.size, omega0)
            else:
                cmd = (delta0, omega0 + spec.size)
            for _ in range(n_run):
                if not advance(cmd, True):
                    stopped = "left the drift region"
                    break
        elif spec.kind == "ou":
            ed = ew = 0.0
            n_retarget = max(1, int(round(spec.retarget / dt)))
            for k in range(n_run):
                if k and k % n_retarget == 0:
                    # A new target forces a transient between drifts; same centre.
                    beta_ref = float(rng.uniform(0.7, 1.2))
                    radius = float(rng.uniform(0.8, 1.5))
                    ctl.set_target(Circle((0.0, 0.0), radius, spec.direction), beta_ref)
                ed = _ou_step(ed, spec.tau, spec.sd_delta, dt, rng)
                ew = _ou_step(ew, spec.tau, spec.sd_omega, dt, rng)
                d, w = ctl(sim.measured)
                if not advance((d + ed, w + ew), True):
                    stopped = "left the drift region"
                    break
        else:  # flip
            stopped = _run_flip(sim, spec, ctl, rng, advance, grip)
    except SimulationError as exc:
        stopped = f"simulation failed: {exc}"
    return {**log.arrays(), "stopped": stopped}


def _run_flip(sim: Simulator, spec: TransientSpec, ctl: SustainedDriftController,
              rng: np.random.Generator, advance: Callable[[tuple[float, float], bool], bool],
              grip: float) -> str | None:  # fmt: skip
    """Inertia-drift-like manoeuvre (the shape of the paper's optimal primitives): near-lock
    braking while the yaw rate reverses, a throttle burst with steering towards the new turn,
    then the sustained controller on a circle of the other direction through the car."""
    dt = sim.control_dt
    # Steering sign of the new turn (+1 left); the new sideslip has the opposite sign.
    into_new = float(Circle((0, 0), 1.0, spec.direction).beta_sign)
    t_brake = float(rng.uniform(0.1, 0.35))
    t_throttle = float(rng.uniform(0.3, 0.8))
    brake = (into_new * float(rng.uniform(-0.2, 0.45)), float(rng.uniform(0.0, 30.0)))
    throttle = (into_new * float(rng.uniform(-0.1, 0.35)), float(rng.uniform(60.0, 130.0)))
    n_total = int(round(spec.duration / dt))
    k = 0
    for phase, (cmd, seconds) in enumerate(((brake, t_brake), (throttle, t_throttle))):
        for _ in range(int(round(seconds / dt))):
            if k >= n_total or not advance(cmd, True):
                return "left the drift region"
            k += 1
            # Hand over once the sideslip has built up the other way (as the entry does).
            if phase == 1 and -into_new * sim.reduced_state()[1] >= FLIP_HANDOVER_BETA:
                break
    new_dir = "cw" if spec.direction == "ccw" else "ccw"
    x, y, psi, xd, yd, _ = sim.full_state()
    v = math.hypot(xd, yd)
    radius = float(np.clip(v * v / (grip * sim.params.sim.gravity), 0.6, 1.5))
    chi = math.atan2(yd, xd)
    side = 1.0 if new_dir == "ccw" else -1.0  # ccw circle centre lies left of the velocity
    centre = (x - side * radius * math.sin(chi), y + side * radius * math.cos(chi))
    ctl.set_target(Circle(centre, radius, new_dir), spec.beta)
    ctl.reset()
    while k < n_total:
        if not advance(ctl(sim.measured), True):
            return "left the drift region"
        k += 1
    return None


def collect(plan: Plan, workers: int = 2, progress: bool = True, *, chassis: bool = False
            ) -> list[dict[str, Any]]:  # fmt: skip
    """Run every experiment of ``plan`` (longest first, over ``workers`` processes) and return
    the results in plan order.  ``workers`` <= 1 runs in this process; ``chassis`` adds the
    chassis log (:data:`CHASSIS_CHANNELS`) to every result.

    The equilibria run first, started at the plan's :attr:`Plan.prior_grip`; the transients
    then start at the grip those equilibria measured (:func:`measured_grip`), so a car with
    less or more grip than its parameter file says is driven at its own speeds."""
    from tqdm import tqdm

    params = plan.params()
    results: dict[int, dict[str, Any]] = {}
    n_eq = len(plan.equilibria)
    bar = tqdm(total=len(plan.specs), desc="MuJoCo experiments", unit="run",
               disable=not progress)
    pool = None
    try:
        if workers > 1:
            # spawn: a fresh interpreter per worker, no forked MuJoCo/CasADi state.
            pool = multiprocessing.get_context("spawn").Pool(workers)
        stages = ((0, plan.equilibria), (n_eq, plan.transients))
        grip = plan.prior_grip
        for offset, specs in stages:
            if offset:  # the transients: at the grip the equilibria measured
                points = [steady_point(results[i], params.steering.max_angle,
                                       params.sim.control_dt) for i in range(n_eq)]
                grip = measured_grip(points, params.sim.gravity) or plan.prior_grip
            order = sorted(range(len(specs)), key=lambda k: -specs[k].sim_seconds)
            jobs = [(offset + k, specs[k], plan.params_path, plan.friction_scale, grip, chassis)
                    for k in order]
            done = map(_run_indexed, jobs) if pool is None else pool.imap_unordered(
                _run_indexed, jobs)
            for i, res in done:
                results[i] = res
                bar.update()
    finally:
        if pool is not None:
            pool.terminate()
        bar.close()
    return [results[i] for i in sorted(results)]


def _run_indexed(job: tuple[int, Any, str | None, float, float, bool]
                 ) -> tuple[int, dict[str, Any]]:  # fmt: skip
    i, spec, path, friction_scale, grip, chassis = job
    return i, run_experiment(spec, path, friction_scale, grip, chassis)


def identify_car(plan: Plan, out_dir: str | Path, *, workers: int = 2, progress: bool = True,
                 **fit_options: Any) -> dict[str, Any]:
    """Run ``plan``'s experiments in MuJoCo (:func:`collect`), then fit and report
    (:func:`~mjdrift.design.identification.identify` with ``fit_options``); returns the
    report."""
    t_sim = time.perf_counter()
    results = collect(plan, workers=workers, progress=progress)
    return identify(plan, out_dir, results=results, workers=workers,
                    simulation_s=time.perf_counter() - t_sim, **fit_options)
