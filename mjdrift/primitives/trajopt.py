"""Ideal inertia-drift primitives by trajectory optimisation (paper section IV-A, eq. opt).

For an initial reduced state x0 = (r0, beta0, V0) and a target x_des (``primitive.toml``: the
clockwise drift (-1.9, 1.0, 1.9)) the optimal control problem is

    min_{T, x(.), u(.)}  r_time T + int_0^T  r_omega (omega / omega_max)^2
                                              + r_delta (delta / delta_max)^2  dt
                         + r_rate sum_k |u_n,k+1 - u_n,k|^2
    s.t.  x' = rbV(x, u)  (mjdrift.design.bicycle.reduced_dynamics, evaluated symbolically),
          x(0) = x0,  |(x(T) - x_des) / scale| <= eps,
          |rbV(x_k, u_k) / scale| <= eps_dot over the last ``arrival_intervals`` intervals,
          omega_min <= omega <= omega_max,  |delta| <= delta_max,
          min(V_floor, V0) <= V <= ceiling_k,  T_min <= T <= T_max,

with the speed ceiling max(V_max, V0) at the start falling linearly to V_max at the middle knot.

The manoeuvre is the flip itself, in minimal time: ``r_time`` prices the final time against
the input effort, so T* lies strictly inside its bounds (1.45-2.2 s over the packaged grid,
median 1.86 s; the sideslip is within 0.1 rad of the target after a median 1.56 s), and it
arrives *in* the target drift over only the last ``arrival_intervals`` intervals (about 0.1 s).
The terms beyond eq. opt are for the MuJoCo car: without a steady arrival the optimum coasts
*through* the target with the wheels nearly locked (final omega about 4 rad/s where the target
drift needs about 70); without the input-change penalty it flips with bang-bang inputs that the
car (actuator lag and delay) cannot follow; without the speed floor it nearly stops and pivots
(the cost rewards slow, low-throttle manoeuvres; the floor is active at every grid point); a
fast entry that re-accelerates above V_max leaves the car too fast with too little sideslip at
the end. Scales: ``primitive.toml [scale]``.

Transcription: direct multiple shooting over N intervals of length h = T / N (T is a decision
variable), inputs constant on each interval, RK4 integration (``substeps`` steps per interval).
The inputs are optimised as u_n = (delta / delta_max, omega / omega_max) so that every variable
is O(1).  One CasADi ``nlpsol`` (IPOPT) is built per (bicycle, config) with x0 and x_des as
parameters, and reused for every solve; warm starts pass primal and dual variables.

Grid solves (:func:`solve_grid`) run by continuation outward from the grid centre: each point
is warm-started from its nearest already-solved neighbour, which matters because the problem
has several local optima and the planner wants displacements that vary smoothly over the grid
(cold starts also converge, but T* scatters by up to +-0.3 s between neighbours).  The cold
start (:meth:`InertiaDriftOcp.cold_guess`) interpolates the states linearly from x0 to x_des,
with inputs blended between the least-squares drift equilibria of the two ends.

On the packaged model the optimum brakes to the speed floor, straightens the car (beta and r
through zero), turns in with a burst of wheel speed and arrives in the clockwise drift.

Resampling (:func:`to_primitive`): the primitive stores samples every ``control_dt`` seconds
at t_j = j dt, j = 0 .. round(T / dt).  The inputs are piecewise constant per control period:
sample j holds the mean of the optimiser's piecewise-constant input over [t_j, t_j + dt) (the
last interval's value beyond T), so a controller applying them zero-order-hold at 100 Hz
reproduces the optimised input up to a timing error well below one period.  The states are those
of the optimiser's own discretisation: from the knot x_k at the start of the interval, one RK4
step of length t_j - t_k with that interval's input, so every sample lies on the transcribed
trajectory (equal to the knots where they coincide).  (dx_b, dy_b, dpsi) integrate eq. xypsi
along the samples (:func:`~mjdrift.primitives.primitive.integrate_poses`, trapezoidal rule).

Frames: the reduced state is frame-free; displacements are in the initial body frame (m, rad).

Interrupts: IPOPT inside CasADi polls Python's signal handlers and swallows what they raise:
the solve stops within an iteration and returns ``NonIpopt_Exception_Thrown`` after a CasADi
warning on stderr, so a Ctrl-C used to look like a failed solve and the grid went on with a
cold start.  :meth:`InertiaDriftOcp.solve` takes that return status for the interrupt it is
(these problems hold no other code that could throw), drops the warning and raises
KeyboardInterrupt (:class:`mjdrift.interrupts.Interrupted` under a command's signal handling);
an interrupt that surfaces as another exception out of a CasADi call (a SystemError whose
cause is the KeyboardInterrupt) is raised as the interrupt too.  Nothing of an interrupted
grid is written.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from mjdrift import interrupts
from mjdrift import params as _params
from mjdrift.design import bicycle as _bicycle
from mjdrift.design.bicycle import BicycleParams
from mjdrift.params import ParameterError
from mjdrift.primitives.primitive import Primitive, displacement_from_poses, integrate_poses
from mjdrift.primitives.target import PrimitiveTarget, load_primitive_target

__all__ = [
    "TRAJOPT_FILE",
    "OcpParams",
    "TrajoptConfig",
    "load_trajopt_config",
    "config_for_design",
    "OcpSolution",
    "InertiaDriftOcp",
    "IdealResult",
    "grid_points",
    "solve_grid",
    "to_primitive",
    "ideal_primitives",
    "simulate_inputs",
]

TRAJOPT_FILE = _params.CONFIG_DIR / "trajopt.toml"
DIRECTION = "ccw_to_cw"  # the direction solved; the other one is mirrored
# IPOPT's return status when CasADi caught an exception during the solve: with these pure-SX
# problems only the KeyboardInterrupt raised by a signal handler (see the module doc).
INTERRUPTED_STATUS = "NonIpopt_Exception_Thrown"


# --------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class OcpParams:
    """Transcription, bounds and weights of eq. opt (``trajopt.toml [ocp]``; SI units)."""

    N: float  # shooting intervals (stored as float by build_section; see ``intervals``)
    substeps: float  # RK4 steps per interval
    T_min: float  # s
    T_max: float  # s
    T_guess: float  # s, final time of the cold-start guess
    V_floor: float  # m/s
    r_omega: float  # weight of (omega / omega_max)^2
    r_delta: float  # weight of (delta / delta_max)^2
    eps: float  # terminal tolerance on the scaled error
    arrival_intervals: float  # last intervals over which the car must be in steady drift
    eps_dot: float  # 1/s, bound on |xdot / scale| over those intervals
    omega_min: float  # rad/s, lower bound of the wheel speed during the manoeuvre
    V_max: float  # m/s, speed ceiling
    r_rate: float  # weight of the squared input change per interval (normalised inputs)
    r_time: float  # 1/s, weight of the final time T in the cost

    def validate(self, where: str) -> None:
        for name in ("N", "substeps"):
            value = getattr(self, name)
            if value < 1 or value != int(value):
                raise ParameterError(f"{where}.{name}: must be a whole number >= 1, got {value}")
        if not 0 <= self.arrival_intervals < self.N or self.arrival_intervals != int(
                self.arrival_intervals):
            raise ParameterError(f"{where}.arrival_intervals: must be a whole number in "
                                 f"[0, N), got {self.arrival_intervals}")
        for name in ("T_min", "T_max", "T_guess", "V_floor", "eps", "eps_dot"):
            if getattr(self, name) <= 0:
                raise ParameterError(f"{where}.{name}: must be > 0, got {getattr(self, name)}")
        for name in ("r_omega", "r_delta"):
            if getattr(self, name) < 0:
                raise ParameterError(f"{where}.{name}: must be >= 0, got {getattr(self, name)}")
        if self.r_omega + self.r_delta <= 0:
            raise ParameterError(f"{where}: r_omega + r_delta must be > 0")
        if not self.T_min < self.T_guess < self.T_max:
            raise ParameterError(f"{where}: need T_min < T_guess < T_max")

    @property
    def intervals(self) -> int:
        return int(self.N)

    @property
    def rk4_steps(self) -> int:
        return int(self.substeps)


@dataclass(frozen=True)
class TrajoptConfig:
    """Everything the optimiser needs besides the bicycle model."""

    ocp: OcpParams
    target: tuple[float, float, float]  # (r [rad/s], beta [rad], V [m/s]) of ccw_to_cw
    scale: tuple[float, float, float]  # distance scales, same units (primitive.toml)
    grid: tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]  # r0, beta0, V0
    ipopt: dict[str, Any]
    ipopt_warm: dict[str, Any]
    control_dt: float  # s, sample period of the primitives (params.toml [sim])
    delta_max: float  # rad, params.toml [steering] max_angle
    omega_max: float  # rad/s, params.toml [drive] omega_max
    source: str = "<memory>"


def load_trajopt_config(
    path: str | Path | None = None, params: _params.Params | None = None,
    primitive: PrimitiveTarget | None = None,
) -> TrajoptConfig:
    """Load ``trajopt.toml`` (default: the packaged one), the target and scales from
    ``primitive`` (default: the packaged ``primitive.toml``) and the platform values it needs
    from ``params`` (default: the packaged ``params.toml``).  Raises :class:`ParameterError`."""
    path = Path(path) if path is not None else TRAJOPT_FILE
    params = params if params is not None else _params.load_params()
    data = _params.read_toml(path)
    _params.check_schema(data, path)
    known = {"schema_version", "ocp", "grid", "ipopt", "ipopt_warm"}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ParameterError(f"{path}: unknown section(s) {', '.join(unknown)}")
    for name in known - {"schema_version"}:
        if name not in data:
            raise ParameterError(f"{path}: missing section [{name}]")
    ocp = _params.build_section(OcpParams, data["ocp"], f"{path}[ocp]")
    primitive = primitive if primitive is not None else load_primitive_target()
    if primitive.target[2] <= ocp.V_floor:
        raise ParameterError(f"{primitive.source}[target]: V must exceed {path}[ocp] V_floor "
                             f"{ocp.V_floor:g}, got {primitive.target[2]:g}")
    grid = _read_grid(data["grid"], f"{path}[grid]")
    for name in ("ipopt", "ipopt_warm"):
        if not isinstance(data[name], dict):
            raise ParameterError(f"{path}[{name}]: expected a table")
    return TrajoptConfig(
        ocp=ocp,
        target=primitive.target,
        scale=primitive.scale,
        grid=grid,
        ipopt=dict(data["ipopt"]),
        ipopt_warm=dict(data["ipopt_warm"]),
        control_dt=params.sim.control_dt,
        delta_max=params.steering.max_angle,
        omega_max=params.drive.omega_max,
        source=str(path),
    )


def config_for_design(config: TrajoptConfig, bike: BicycleParams,
                      reference: BicycleParams | None = None) -> TrajoptConfig:
    """``config`` moved to a design model ``bike`` of another grip than the one it was written
    for (``reference``, default the packaged ``bicycle.toml``; ``config`` itself when equal).

    The target is a drift on a circle (radius |V / r|) at a sideslip; on a car with other
    grip the same circle and sideslip are driven at another speed.  With s = V_bike / V_ref of
    the two models' steady drifts on that circle at that sideslip
    (:func:`mjdrift.design.bicycle.drift_equilibrium`), the target's r and V, the grid's r0 and V0
    and the speed bounds are multiplied by s; sideslip angles stay.  Nothing but the two
    models decides s (no friction factor is assumed)."""
    reference = reference if reference is not None else _bicycle.load_bicycle()
    if bike == reference:
        return config
    r, beta, v = config.target
    radius = abs(v / r)
    s = (_bicycle.drift_equilibrium(bike, beta, R=radius).V
         / _bicycle.drift_equilibrium(reference, beta, R=radius).V)
    r0, beta0, v0 = config.grid
    ocp = dataclasses.replace(config.ocp, V_floor=config.ocp.V_floor * s,
                              V_max=config.ocp.V_max * s)
    return dataclasses.replace(
        config, ocp=ocp, target=(r * s, beta, v * s),
        grid=(tuple(x * s for x in r0), beta0, tuple(x * s for x in v0)))


def _read_grid(table: Any, where: str) -> tuple[tuple[float, ...], ...]:
    if not isinstance(table, dict) or set(table) != {"r0", "beta0", "V0"}:
        raise ParameterError(f"{where}: expected exactly the keys r0, beta0, V0")
    axes = []
    for name in ("r0", "beta0", "V0"):
        values = table[name]
        if (
            not isinstance(values, list)
            or not values
            or any(isinstance(v, bool) or not isinstance(v, int | float) for v in values)
            or not all(math.isfinite(v) for v in values)
        ):
            raise ParameterError(f"{where}.{name}: expected a non-empty list of numbers")
        axes.append(tuple(float(v) for v in values))
    r0, beta0, v0 = axes
    if min(r0) <= 0 or max(beta0) >= 0 or min(v0) <= 0:
        raise ParameterError(
            f"{where}: ccw_to_cw primitives start counter-clockwise: need r0 > 0, beta0 < 0, "
            "V0 > 0"
        )
    return r0, beta0, v0


def grid_points(config: TrajoptConfig) -> list[tuple[float, float, float]]:
    """All (r0, beta0, V0) of the grid, r0 varying slowest."""
    r0, beta0, v0 = config.grid
    return [(r, b, v) for r in r0 for b in beta0 for v in v0]


# --------------------------------------------------------------------------------------------
# The optimal control problem
# --------------------------------------------------------------------------------------------


@dataclass
class OcpSolution:
    """One IPOPT solve: knots X (N+1, 3) of (r, beta, V), inputs U (N, 2) of
    (delta [rad], omega [rad/s]) constant on each interval, final time T (s)."""

    X: np.ndarray
    U: np.ndarray
    T: float
    cost: float
    success: bool
    status: str  # IPOPT's return status
    iterations: int
    solve_time_s: float
    terminal_error: float  # scaled |(x(T) - x_des) / scale|
    x0: np.ndarray
    x_des: np.ndarray
    warm: bool
    # Raw solver vectors for warm starts of a neighbour.
    z: np.ndarray = field(repr=False)
    lam_x: np.ndarray = field(repr=False)
    lam_g: np.ndarray = field(repr=False)

    @property
    def times(self) -> np.ndarray:
        """Knot times (N+1,) in s."""
        return np.linspace(0.0, self.T, self.X.shape[0])


class InertiaDriftOcp:
    """Eq. opt transcribed once for a bicycle model and config; :meth:`solve` per x0."""

    def __init__(self, bike: BicycleParams, config: TrajoptConfig):
        self.bike = bike
        self.config = config
        o = config.ocp
        self.N = o.intervals
        # The primitives must run on the car: take the tighter of the model's and the
        # platform's limits.
        self.delta_max = min(bike.max_steer, config.delta_max)
        self.omega_max = min(bike.omega_max, config.omega_max)
        self._scale = np.asarray(config.scale, dtype=float)
        self._rk4 = _rk4_function(bike, o.rk4_steps)

        N = self.N
        T = ca.SX.sym("T")
        X = ca.SX.sym("X", 3, N + 1)
        Un = ca.SX.sym("Un", 2, N)  # (delta / delta_max, omega / omega_max)
        p = ca.SX.sym("p", 6)  # x0, x_des
        h = T / N
        U = ca.vertcat(self.delta_max * Un[0, :], self.omega_max * Un[1, :])
        step = self._rk4.map(N)
        defects = X[:, 1:] - step(X[:, :-1], U, ca.repmat(h, 1, N))
        err = (X[:, N] - p[3:6]) / self._scale
        # Arrive *in* the drift, not through it: over the last intervals the state must be
        # (nearly) steady under the inputs applied, so the sustained-drift controller can take
        # over with the inputs the primitive ends on (without this the optimum coasts through
        # the target with the wheels almost locked).
        M = int(o.arrival_intervals)
        f = _bicycle.casadi_function(bike).map(M) if M else None
        steady = (ca.vec(f(X[:, N - M:N], U[:, N - M:]) / ca.repmat(self._scale, 1, M))
                  if M else ca.SX(0, 1))
        g = ca.vertcat(X[:, 0] - p[:3], ca.vec(defects), steady, ca.sumsqr(err))
        cost = h * ca.sum2(o.r_delta * Un[0, :] ** 2 + o.r_omega * Un[1, :] ** 2)
        # Input changes: the car's actuators lag and delay, so bang-bang references that the
        # bicycle model likes are not what a real car can follow.
        cost += o.r_rate * ca.sumsqr(ca.diff(Un, 1, 1))
        cost += o.r_time * T
        z = ca.vertcat(T, ca.vec(X), ca.vec(Un))
        nlp = {"x": z, "p": p, "f": cost, "g": g}

        self._ng = g.shape[0]
        self._lbg = np.zeros(self._ng)
        self._ubg = np.zeros(self._ng)
        n_steady = 3 * int(o.arrival_intervals)
        self._lbg[-1 - n_steady:-1] = -o.eps_dot
        self._ubg[-1 - n_steady:-1] = o.eps_dot
        self._lbg[-1] = -np.inf
        self._ubg[-1] = o.eps**2  # squared norm: smooth, same feasible set
        lbX = np.tile([[-np.inf], [-math.pi / 2], [o.V_floor]], (1, N + 1))
        ubX = np.tile([[np.inf], [math.pi / 2], [o.V_max]], (1, N + 1))
        lbU = np.tile([[-1.0], [o.omega_min / self.omega_max]], (1, N))
        ubU = np.tile([[1.0], [1.0]], (1, N))
        self._lbx = np.concatenate([[o.T_min], lbX.ravel("F"), lbU.ravel("F")])
        self._ubx = np.concatenate([[o.T_max], ubX.ravel("F"), ubU.ravel("F")])

        base = {"ipopt": dict(config.ipopt), "print_time": False}
        base["ipopt"].setdefault("sb", "yes")
        warm = {"ipopt": {**config.ipopt, **config.ipopt_warm}, "print_time": False}
        warm["ipopt"].setdefault("sb", "yes")
        self._nlp = nlp
        self._warm_opts = warm
        self._cold = ca.nlpsol("inertia_drift_cold", "ipopt", nlp, base)
        self._warm_solver: ca.Function | None = None

    @property
    def _warm(self) -> ca.Function:
        # Built on first use: construction costs seconds (SX Hessian), and one-off solves
        # (tests, a single point) never need it.
        if self._warm_solver is None:
            self._warm_solver = ca.nlpsol("inertia_drift_warm", "ipopt", self._nlp,
                                          self._warm_opts)  # fmt: skip
        return self._warm_solver

    # -- packing -----------------------------------------------------------------------------

    def _pack(self, X: np.ndarray, U: np.ndarray, T: float) -> np.ndarray:
        un = np.column_stack([U[:, 0] / self.delta_max, U[:, 1] / self.omega_max])
        return np.concatenate([[T], np.asarray(X, float).ravel(), un.ravel()])

    def _unpack(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        N = self.N
        T = float(z[0])
        X = z[1 : 1 + 3 * (N + 1)].reshape(N + 1, 3)
        un = z[1 + 3 * (N + 1) :].reshape(N, 2)
        U = np.column_stack([un[:, 0] * self.delta_max, un[:, 1] * self.omega_max])
        return X.copy(), U, T

    # -- guesses -----------------------------------------------------------------------------

    def cold_guess(self, x0: Any, x_des: Any) -> np.ndarray:
        """States linear from x0 to x_des; inputs blended linearly between the least-squares
        drift equilibria of the two ends; T = T_guess.  Returns the packed vector."""
        x0 = np.asarray(x0, float)
        x_des = np.asarray(x_des, float)
        s = np.linspace(0.0, 1.0, self.N + 1)[:, None]
        X = (1 - s) * x0 + s * x_des
        u0, u1 = self._equilibrium_inputs(x0), self._equilibrium_inputs(x_des)
        sm = 0.5 * (s[:-1] + s[1:])
        U = (1 - sm) * u0 + sm * u1
        return self._pack(X, U, self.config.ocp.T_guess)

    def _equilibrium_inputs(self, x: np.ndarray) -> np.ndarray:
        eq = _bicycle.drift_equilibrium(self.bike, float(x[1]), V=float(x[2]), r=float(x[0]))
        return np.array([
            np.clip(eq.delta, -self.delta_max, self.delta_max),
            np.clip(eq.omega, 0.0, self.omega_max),
        ])  # fmt: skip

    def shifted_guess(self, neighbour: OcpSolution, x0: Any) -> np.ndarray:
        """A neighbour's solution with its states moved towards the new x0, the offset fading
        linearly to zero at the end (so the start is consistent and the arrival unchanged)."""
        x0 = np.asarray(x0, float)
        s = np.linspace(1.0, 0.0, self.N + 1)[:, None]
        X = neighbour.X + s * (x0 - neighbour.X[0])
        X[:, 2] = np.maximum(X[:, 2], self.config.ocp.V_floor)
        return self._pack(X, neighbour.U, neighbour.T)

    # -- solve -------------------------------------------------------------------------------

    def solve(
        self,
        x0: Any,
        x_des: Any | None = None,
        *,
        neighbour: OcpSolution | None = None,
        guess: tuple[Any, Any, float] | None = None,
    ) -> OcpSolution:
        """Solve eq. opt from x0 (r0, beta0, V0) to x_des (default the config target).

        With ``neighbour`` the solve is warm-started (primal and dual) from that solution.
        With ``guess`` = (X (N+1, 3), U (N, 2) of (delta, omega), T s) the cold solver starts
        from that primal point instead of :meth:`cold_guess` (e.g. a stored primitive's knots,
        whose multipliers are not stored).

        Raises KeyboardInterrupt (:class:`mjdrift.interrupts.Interrupted` under a command's
        signal handling) when interrupted, never a solution of an interrupted solve."""
        if neighbour is not None and guess is not None:
            raise ValueError("pass neighbour or guess, not both")
        with interrupts_raised():
            sol = self._solve(x0, x_des, neighbour, guess)
        if sol.status == INTERRUPTED_STATUS:
            raise interrupts.interrupt(f"IPOPT was interrupted ({sol.status})")
        return sol

    def _solve(self, x0: Any, x_des: Any | None, neighbour: OcpSolution | None,
               guess: tuple[Any, Any, float] | None) -> OcpSolution:
        x0 = np.asarray(x0, dtype=float).reshape(3)
        x_des = np.asarray(self.config.target if x_des is None else x_des, float).reshape(3)
        # The speed ceiling never excludes the start itself (grid speeds may exceed it): above
        # V_max it falls linearly from V0 at the start to V_max at mid-manoeuvre, so a fast
        # entry sheds its excess before the turn-in instead of re-accelerating beyond V_max
        # (which the car follows with too little sideslip and too much speed at the end).
        ubx = self._ubx.copy()
        v_idx = slice(3, 1 + 3 * (self.N + 1), 3)  # V of every knot in z = (T, X, U)
        fall = np.clip(1.0 - np.arange(self.N + 1) / (self.N / 2), 0.0, 1.0)
        excess = max(x0[2] + 1e-6 - self.config.ocp.V_max, 0.0)
        ubx[v_idx] = np.maximum(ubx[v_idx], self.config.ocp.V_max + excess * fall)
        lbx = self._lbx.copy()  # nor does the floor (a calibration re-solve from a slow start)
        lbx[v_idx] = np.minimum(lbx[v_idx], x0[2] - 1e-6)
        args = {
            "p": np.concatenate([x0, x_des]),
            "lbx": lbx,
            "ubx": ubx,
            "lbg": self._lbg,
            "ubg": self._ubg,
        }
        if neighbour is not None:
            args["x0"] = self.shifted_guess(neighbour, x0)
            args["lam_x0"] = neighbour.lam_x
            args["lam_g0"] = neighbour.lam_g
            solver = self._warm
        else:
            if guess is None:
                args["x0"] = self.cold_guess(x0, x_des)
            else:
                X, U, T = (np.asarray(guess[0], float), np.asarray(guess[1], float),
                           float(guess[2]))
                if X.shape != (self.N + 1, 3) or U.shape != (self.N, 2):
                    raise ValueError(f"guess needs X ({self.N + 1}, 3) and U ({self.N}, 2), "
                                     f"got {X.shape} and {U.shape}")
                args["x0"] = self._pack(X, U, T)
            solver = self._cold
        start = time.perf_counter()
        # CasADi writes its warnings to sys.stderr; the one an interrupt causes is dropped,
        # any other passed on.
        captured = io.StringIO()
        with contextlib.redirect_stderr(captured):
            out = solver(**args)
        elapsed = time.perf_counter() - start
        stats = solver.stats()
        if stats.get("return_status") != INTERRUPTED_STATUS and captured.getvalue():
            sys.stderr.write(captured.getvalue())
        z = np.asarray(out["x"], float).ravel()
        X, U, T = self._unpack(z)
        terminal = float(np.linalg.norm((X[-1] - x_des) / self._scale))
        return OcpSolution(
            X=X,
            U=U,
            T=T,
            cost=float(out["f"]),
            success=bool(stats.get("success", False)),
            status=str(stats.get("return_status", "unknown")),
            iterations=int(stats.get("iter_count", -1)),
            solve_time_s=elapsed,
            terminal_error=terminal,
            x0=x0,
            x_des=x_des,
            warm=neighbour is not None,
            z=z,
            lam_x=np.asarray(out["lam_x"], float).ravel(),
            lam_g=np.asarray(out["lam_g"], float).ravel(),
        )

    def step(self, x: Any, u: Any, h: float) -> np.ndarray:
        """The transcription's integrator: state after ``h`` s from x with inputs
        u = (delta, omega) held (numerically, through the same RK4 function)."""
        return np.asarray(self._rk4(np.asarray(x, float), np.asarray(u, float), h)).ravel()


@contextlib.contextmanager
def interrupts_raised():
    """An interrupt that surfaces as another exception out of a CasADi call (a SystemError
    whose cause is the KeyboardInterrupt raised in a signal handler) is raised as the
    interrupt it is."""
    try:
        yield
    except KeyboardInterrupt:
        raise
    except Exception as exc:
        if interrupts.is_interrupt(exc):
            raise interrupts.interrupt(f"interrupted ({type(exc).__name__})") from None
        raise


def _rk4_function(bike: BicycleParams, steps: int) -> ca.Function:
    """``F(x, u, h)``: ``steps`` RK4 steps of eq. rbV over h seconds with u held."""
    x = ca.SX.sym("x", 3)
    u = ca.SX.sym("u", 2)
    h = ca.SX.sym("h")
    f = _bicycle.casadi_function(bike)
    dt = h / steps
    xk = x
    for _ in range(steps):
        k1 = f(xk, u)
        k2 = f(xk + 0.5 * dt * k1, u)
        k3 = f(xk + 0.5 * dt * k2, u)
        k4 = f(xk + dt * k3, u)
        xk = xk + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function("rk4", [x, u, h], [xk], ["x", "u", "h"], ["xf"])


# --------------------------------------------------------------------------------------------
# Resampling and primitives
# --------------------------------------------------------------------------------------------


def to_primitive(
    ocp: InertiaDriftOcp, sol: OcpSolution, grid_point: Any, info: dict | None = None
) -> Primitive:
    """The ccw_to_cw ideal :class:`Primitive` sampled every ``control_dt`` (see module doc)."""
    dt = ocp.config.control_dt
    N = sol.U.shape[0]
    h = sol.T / N
    n = max(int(round(sol.T / dt)), 1)
    t = np.arange(n + 1) * dt
    k = np.minimum((t / h).astype(int), N - 1)  # interval containing t (the last beyond T)
    # Guard floating error at the knots: t slightly below k h must not pick interval k - 1.
    k = np.where((t - k * h) >= h * (1 - 1e-12), np.minimum(k + 1, N - 1), k)
    states = np.empty((n + 1, 3))
    for j in range(n + 1):
        tau = t[j] - k[j] * h
        states[j] = sol.X[k[j]] if tau == 0.0 else ocp.step(sol.X[k[j]], sol.U[k[j]], tau)
    # IPOPT meets the input bounds to its bound tolerance (1e-8 relative): the stored
    # commands are the ones the car accepts.
    inputs = _period_means(sol.U, h, t, dt)
    inputs[:, 0] = np.clip(inputs[:, 0], -ocp.delta_max, ocp.delta_max)
    inputs[:, 1] = np.clip(inputs[:, 1], 0.0, ocp.omega_max)
    tau_arr = np.column_stack([states, inputs[:, 1], inputs[:, 0]])  # r, beta, V, omega, delta
    dx_b, dy_b, dpsi = displacement_from_poses(integrate_poses(tau_arr, dt))
    meta = {
        "T_opt": sol.T,
        "cost": sol.cost,
        "status": sol.status,
        "iterations": sol.iterations,
        "solve_time_s": sol.solve_time_s,
        "warm_start": sol.warm,
        "terminal_error_scaled": sol.terminal_error,
        "target": [float(v) for v in sol.x_des],
        "N": N,
        # The optimiser's own knots, enough to reproduce the solution exactly.
        "knots_X": sol.X.tolist(),
        "knots_U": sol.U.tolist(),
        "input_hold": "zoh_period_mean",
    }
    meta.update(info or {})
    return Primitive(
        direction=DIRECTION if sol.x0[1] < 0 else "cw_to_ccw",
        kind="ideal",
        dt=dt,
        tau=tau_arr,
        dx_b=dx_b,
        dy_b=dy_b,
        dpsi=dpsi,
        grid_point=tuple(float(v) for v in grid_point),
        info=meta,
    )


def _period_means(U: np.ndarray, h: float, t: np.ndarray, dt: float) -> np.ndarray:
    """Mean of the piecewise-constant U (intervals of h s, the last extended beyond T) over
    each control period [t_j, t_j + dt): the zero-order-hold command that best reproduces the
    optimiser's input (switching times of the two grids do not coincide)."""
    N = U.shape[0]
    edges = np.arange(N + 1) * h
    edges[-1] = np.inf  # the last input holds beyond T
    edges[0] = -np.inf
    out = np.zeros((t.size, U.shape[1]))
    for j, tj in enumerate(t):
        lo, hi = tj, tj + dt
        first = min(int(tj / h), N - 1)
        for k in range(max(first - 1, 0), N):
            if edges[k] >= hi:
                break
            overlap = min(hi, edges[k + 1]) - max(lo, edges[k])
            if overlap > 0:
                out[j] += overlap * U[k]
        out[j] /= dt
    return out


def simulate_inputs(
    bike: BicycleParams, x0: Any, U: np.ndarray, T: float, steps_per_interval: int = 20
) -> np.ndarray:
    """Re-integrate piecewise-constant inputs U (N, 2) of (delta, omega) over T seconds with the
    *numpy* model (fine RK4); returns the states (N+1, 3) at the interval boundaries."""
    U = np.asarray(U, float)
    N = U.shape[0]
    dt = T / N / steps_per_interval
    x = np.asarray(x0, float).copy()
    out = [x.copy()]
    for k in range(N):
        u = U[k]
        for _ in range(steps_per_interval):
            k1 = _bicycle.reduced_dynamics(x, u, bike)
            k2 = _bicycle.reduced_dynamics(x + 0.5 * dt * k1, u, bike)
            k3 = _bicycle.reduced_dynamics(x + 0.5 * dt * k2, u, bike)
            k4 = _bicycle.reduced_dynamics(x + dt * k3, u, bike)
            x = x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        out.append(x.copy())
    return np.array(out)


# --------------------------------------------------------------------------------------------
# The grid
# --------------------------------------------------------------------------------------------


@dataclass
class IdealResult:
    """Outcome of one grid point (ccw_to_cw).  ``reason`` is IPOPT's return status (with the
    terminal error) when ``success`` is False, else "ok"."""

    grid_point: tuple[float, float, float]
    success: bool
    reason: str
    primitive: Primitive | None
    cost: float
    T: float
    solve_time_s: float  # s, IPOPT wall time of the accepted (or last) solve
    iterations: int
    warm: bool = False
    attempts: list[str] = field(default_factory=list)  # every solve tried, in order
    solution: OcpSolution | None = field(default=None, repr=False)


def _accept(sol: OcpSolution, eps: float) -> tuple[bool, str]:
    # IPOPT's success flag alone is not enough: "Solved To Acceptable Level" can leave the
    # terminal constraint slightly violated.  Allow 1 % slack on eps for the constraint tol.
    if not sol.success:
        return False, f"IPOPT: {sol.status}"
    if sol.terminal_error > 1.01 * eps:
        return False, f"terminal error {sol.terminal_error:.3g} > eps {eps:g} ({sol.status})"
    return True, "ok"


def _continuation_order(shape: tuple[int, int, int]) -> list[tuple[int, int, int]]:
    """Grid indices sorted by (Chebyshev, then Euclidean) distance from the centre."""
    centre = np.array([(n - 1) / 2 for n in shape])
    idx = [(i, j, k) for i in range(shape[0]) for j in range(shape[1]) for k in range(shape[2])]
    return sorted(
        idx,
        key=lambda q: (
            float(np.max(np.abs(np.array(q) - centre))),
            float(np.sum((np.array(q) - centre) ** 2)),
            q,
        ),
    )


def solve_grid(
    bike: BicycleParams | None = None,
    config: TrajoptConfig | None = None,
    *,
    ocp: InertiaDriftOcp | None = None,
    progress: bool = False,
) -> list[IdealResult]:
    """Solve eq. opt for every grid point (ccw_to_cw), by continuation from the centre.

    Each point is warm-started from its nearest solved neighbour (fewest index steps; ties to
    the one solved first); if that fails, or no neighbour is solved, a cold start is tried.
    Every failure is kept with IPOPT's status as its reason.  Results are in
    :func:`grid_points` order.  ``bike``/``config`` default to the packaged files (read now).
    """
    bike = bike if bike is not None else _bicycle.load_bicycle()
    config = config if config is not None else load_trajopt_config()
    ocp = ocp if ocp is not None else InertiaDriftOcp(bike, config)
    eps = config.ocp.eps
    axes = config.grid
    shape = (len(axes[0]), len(axes[1]), len(axes[2]))
    solved: dict[tuple[int, int, int], OcpSolution] = {}
    results: dict[tuple[int, int, int], IdealResult] = {}
    order = _continuation_order(shape)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(order), desc="inertia-drift OCP", unit="pt")
    for q in order:
        with interrupts_raised():  # to_primitive's CasADi calls too
            _solve_point(ocp, q, axes, eps, solved, results)
        if bar is not None:
            bar.update(1)
    # A point that failed before its neighbours were solved (the centre, solved first and
    # cold) gets one more try, warm from its nearest solved neighbour now.
    for q in [q for q in order if not results[q].success]:
        earlier = results[q].attempts
        with interrupts_raised():
            _solve_point(ocp, q, axes, eps, solved, results)
        results[q].attempts[:0] = earlier
    if bar is not None:
        bar.close()
    flat = [(i, j, k) for i in range(shape[0]) for j in range(shape[1]) for k in range(shape[2])]
    return [results[q] for q in flat]


def _solve_point(ocp: InertiaDriftOcp, q: tuple[int, int, int], axes, eps: float,
                 solved: dict, results: dict) -> None:
    """Grid point ``q``: warm from its nearest solved neighbour, else cold (solve_grid)."""
    point = (axes[0][q[0]], axes[1][q[1]], axes[2][q[2]])
    attempts: list[str] = []
    candidates: list[OcpSolution | None] = []
    if solved:
        nearest = min(solved, key=lambda s: sum(abs(a - b) for a, b in zip(s, q, strict=True)))
        candidates.append(solved[nearest])
    candidates.append(None)  # cold start as the fallback
    best: tuple[OcpSolution, str] | None = None
    sol = None
    for neighbour in candidates:
        sol = ocp.solve(point, neighbour=neighbour)
        ok, why = _accept(sol, eps)
        label = "warm" if neighbour is not None else "cold"
        attempts.append(f"{label}: {why} ({sol.iterations} it, {sol.solve_time_s:.3f} s)")
        if ok:
            best = (sol, why)
            break
    if best is not None:
        sol = best[0]
        solved[q] = sol
        prim = to_primitive(ocp, sol, point, info={"attempts": attempts})
        results[q] = IdealResult(point, True, "ok", prim, sol.cost, sol.T, sol.solve_time_s,
                                 sol.iterations, sol.warm, attempts, sol)  # fmt: skip
    else:
        assert sol is not None
        reason = "; ".join(attempts)
        results[q] = IdealResult(point, False, reason, None, sol.cost, sol.T,
                                 sol.solve_time_s, sol.iterations, sol.warm, attempts,
                                 sol)  # fmt: skip


def ideal_primitives(results: list[IdealResult]) -> list[Primitive]:
    """The 2 x n ideal primitives of the converged grid points: each ccw_to_cw one and its
    mirror image (cw_to_ccw; the model is left-right symmetric)."""
    prims = [res.primitive for res in results if res.success and res.primitive is not None]
    return prims + [_mirrored(p) for p in prims]


def _mirrored(prim: Primitive) -> Primitive:
    # Primitive.mirrored() copies info verbatim; mirror the optimiser's knots and target too,
    # so the cw_to_ccw file's diagnostics describe its own trajectory.
    m = prim.mirrored()
    info = dict(m.info)
    if "knots_X" in info:
        info["knots_X"] = (np.asarray(info["knots_X"]) * [-1.0, -1.0, 1.0]).tolist()
    if "knots_U" in info:
        info["knots_U"] = (np.asarray(info["knots_U"]) * [-1.0, 1.0]).tolist()
    if "target" in info:
        info["target"] = [-info["target"][0], -info["target"][1], info["target"][2]]
    return dataclasses.replace(m, info=info)
