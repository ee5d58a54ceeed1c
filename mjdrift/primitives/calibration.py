"""Calibration of ideal inertia-drift primitives on the MuJoCo car (paper sections IV-A and V).

For one ideal primitive (bicycle-model optimum from grid point (r0, beta0, V0)) on a design
model (:class:`Design`: the bicycle model and the optimiser settings, whose target drift and
scales, ``primitive.toml``, judge every distance here):

1. **Guide** into the grid point (the paper guides with an LQR from rest; ours has two
   phases). (a) The car is reset onto a drift of radius R on a circle centred at the world
   origin, in the grid point's direction and at its |beta0|, and held there by
   :class:`~mjdrift.control.sustained.SustainedDriftController`. A sustained drift lives on
   r V = a (the design model's steady drift at beta0, :func:`drift_acceleration`), so R is the
   radius whose drift (r, V) = (sqrt(a/R), sqrt(a R)) is nearest the grid point, clipped to
   the radii the controller holds. Once the drift has settled (errors within the guide bounds
   for ``settle_hold``), the state nearest the grid point within ``window`` seconds is taken.
   (b) Most grid points are no steady drift of the car (r0 V0 from 2.3 to 5.3 m/s^2 against
   a of about 3.5): from that state an *approach*, eq. opt on the design model to the grid
   point without the steady arrival, is tracked, and the switch is its step nearest the grid
   point; its target is moved against its miss and solved again (``approach_*``), the nearest
   pass over all solves kept. The reached state and its gap from the grid point are recorded
   (``reached_state``, ``reached_gap``). Every rollout starts from that switch state: the
   simulator is snapshot there (:meth:`~mjdrift.sim.simulator.Simulator.snapshot`: all of
   mjData and the episode's Python side; the guide's controllers play no part after the
   switch) and restored for each, the same bits as replaying the deterministic guide
   (which a simulator with pose noise still does: its estimator is not snapshot).
   (c) *Rescue* (only where (a)-(b) fall short): a switch farther from the grid point than
   ``gap_goal_*`` in any of (r, beta, V) (e.g. a |beta| 0.7 drift the car does not hold, or a
   grid point the approach cannot reach from that drift) tries other drifts, the grid point's
   |beta| and ``rescue_beta`` on ``rescue_radii`` radii, each with an approach whose
   infeasible targets are moved back towards the last feasible one, its passes ranked by the
   goal; the first that meets it is the switch. A flip rejected in step 5 is tried again
   from the next rescue pass that meets the goal (``retry_guides`` at most; the first guide
   is always tried, so a grid point accepted without the rescue stays accepted), and the
   first accepted attempt is kept (``guide_attempts``, ``guide_rescue`` in its info).
2. **Track** the reference with :class:`~mjdrift.control.tracking.PrimitiveTracker` for its
   length plus a settling tail (``acceptance.settle_tail``: the final sample, the target drift
   and its inputs, held), recording the state the controller sees every step. The tail is
   short (0.5 s) against the manoeuvre (about 1.9 s), and it is there because the car ends the
   flip still converging: judged at the flip's last sample, the median terminal error of the
   first rollout was 1.24 scaled against 0.51 after the tail, and the iteration below did not
   recover the difference (11 of 27 accepted without the tail, 22 with it, same settings).
3. **Real primitive**: tau from what the car did: (r, beta, V) measured at each sample and
   (omega, delta) the command actually applied from that sample (after the actuator clip; the
   last row holds the command the tracker computes at the final state, which the primitive
   itself never applies). Its first row is the state at the switch; (dx_b, dy_b, dpsi) come
   from the recorded CoM poses (initial body frame, unwrapped yaw).
4. **Iterate** (``[iteration]``, our addition): the rollout misses the target by the tracking
   and model error, and a real primitive that misses it passes the miss on to every later
   use. So the trajectory optimisation is solved again from the state the guide actually
   reached, its terminal target moved against the miss, target_{k+1} = target_k - gain
   (terminal_k - target) per (r, beta, V) (target_0 the true target; the step halved up to
   :data:`BACKTRACKS` times when the shifted target is infeasible), started from the previous
   reference's knots; that reference is tracked from the same switch state, up to
   ``iterations`` times. The rollout kept is one that keeps ``min_speed`` if any, then the one
   with the smallest terminal error; every iteration is recorded in its info
   (``calibration.iteration``), the re-solved reference it tracked as provenance
   (``calibration.reference``; the library's ``ideal/`` keeps the original optimum).
   4b. **Learn** (``[learning]``, :mod:`mjdrift.primitives.learning`): the kept rollout ends
   near the target, but its path is the car's, not the optimum's, and the real flips landed
   far outside the next circle (median +0.63 m on the touching circles of the target drift,
   :meth:`Primitive.landing_gap`). Its reference's wheel speed and steering get smooth
   corrections fitted by rollouts to make the landing gap, the terminal miss (each in units
   of what acceptance allows) and the speed's deviation from the reference small together;
   the best rollout is kept, never worse than the one learning started from.
5. **Accept** if the terminal reduced state is within ``acceptance.tolerance`` (scaled) of the
   target (mirrored for cw_to_ccw), the flip lands within ``acceptance.landing_gap_max`` of
   the next circle, the car kept ``acceptance.min_speed`` throughout and the switch state is
   within the library's ``MAX_GRID_GAP`` of the grid point; otherwise reject with the reason
   (terminal error, landing gap, speed, start, SimulationError, guide timeout).

Units: SI throughout (rad/s, rad, m/s, m, s); poses in the world frame, displacements in the
initial body frame.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import multiprocessing as mp
import signal
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from mjdrift import interrupts
from mjdrift.control.sustained import SustainedDriftController
from mjdrift.control.tracking import (
    CALIBRATION_FILE,
    PrimitiveTracker,
    TrackingGains,
    TrackingStatus,
)
from mjdrift.files import json_ready
from mjdrift.geometry import Circle
from mjdrift.params import (
    SCHEMA_VERSION,
    ParameterError,
    Params,
    build_section,
    load_params,
    read_toml,
)
from mjdrift.primitives.learning import (
    LearnedFeedforward,
    LearningConfig,
    hat_basis,
    learn_feedforward,
)
from mjdrift.primitives.library import MAX_GRID_GAP
from mjdrift.primitives.primitive import Primitive, displacement_from_poses, path_deviation
from mjdrift.primitives.target import scaled_distance, target_for, target_radius
from mjdrift.sim.simulator import SimSnapshot, SimulationError, Simulator, reduced_from_full

if TYPE_CHECKING:  # trajopt (CasADi) is imported only when a re-solve needs it
    from mjdrift.design.bicycle import BicycleParams
    from mjdrift.primitives.trajopt import InertiaDriftOcp, OcpSolution, TrajoptConfig

__all__ = [
    "GuideConfig",
    "AcceptanceConfig",
    "IterationConfig",
    "CalibrationConfig",
    "Design",
    "CalibrationResult",
    "load_calibration_config",
    "scaled_distance",
    "guide_radius",
    "target_state",
    "GuideOutcome",
    "GuideTimeout",
    "run_guide",
    "guides",
    "calibrate_primitive",
    "calibrate_many",
]


# --------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class GuideConfig:
    """The guide into the initial state (``calibration.toml`` [guide]; SI units)."""

    radius_min: float  # m
    radius_max: float  # m
    low_beta: float  # rad
    low_beta_radius_min: float  # m
    settle_e_slip: float  # rad
    settle_e_pos: float  # m
    settle_e_dir: float  # rad
    settle_hold: float  # s
    window: float  # s
    timeout: float  # s (simulated time)
    approach_iterations: float  # approach solves (a whole number; 0: no approach)
    approach_gain: float  # fraction of the approach's miss moved off its target per solve
    approach_intervals: float  # shooting intervals of the approach OCP
    approach_T_min: float  # s, shortest approach
    approach_T_max: float  # s, longest approach
    approach_skip: float  # scaled distance below which the drift's own state is kept
    gap_goal_r: float  # rad/s, |r - r0| beyond which the rescue guides are tried
    gap_goal_beta: float  # rad, |beta - beta0| likewise
    gap_goal_V: float  # m/s, |V - V0| likewise
    rescue_beta: float  # rad, |beta| of the rescue drifts besides the grid point's own
    rescue_radii: float  # rescue drift radii per |beta| (a whole number; 0: no rescue)
    rescue_approach_iterations: float  # approach solves from each rescue drift
    retry_guides: float  # rescue guides a rejected flip is tried again from (whole number)

    def validate(self, where: str) -> None:
        for name in ("radius_min", "radius_max", "low_beta_radius_min", "settle_e_slip",
                     "settle_e_pos", "settle_e_dir", "window", "timeout"):
            if getattr(self, name) <= 0:
                raise ParameterError(f"{where}.{name}: must be > 0, got {getattr(self, name)}")
        if self.radius_min > self.radius_max:
            raise ParameterError(f"{where}: radius_min must not exceed radius_max")
        if self.settle_hold < 0 or self.low_beta < 0:
            raise ParameterError(f"{where}: settle_hold and low_beta must be >= 0")
        if self.settle_hold + self.window >= self.timeout:
            raise ParameterError(f"{where}: timeout must exceed settle_hold + window")
        n = self.approach_iterations
        if n != int(n) or not 0 <= n <= 5:
            raise ParameterError(f"{where}.approach_iterations: must be a whole number in "
                                 f"[0, 5], got {n}")
        if self.approach_intervals != int(self.approach_intervals) or self.approach_intervals < 2:
            raise ParameterError(f"{where}.approach_intervals: must be a whole number >= 2")
        if not 0 < self.approach_gain <= 2:
            raise ParameterError(f"{where}.approach_gain: must be in (0, 2]")
        if not 0 < self.approach_T_min < self.approach_T_max <= 3 or self.approach_skip < 0:
            raise ParameterError(f"{where}: need 0 < approach_T_min < approach_T_max <= 3 s "
                                 f"and approach_skip >= 0")
        for name in ("gap_goal_r", "gap_goal_beta", "gap_goal_V", "rescue_beta"):
            if getattr(self, name) <= 0:
                raise ParameterError(f"{where}.{name}: must be > 0, got {getattr(self, name)}")
        for name in ("rescue_radii", "rescue_approach_iterations", "retry_guides"):
            n = getattr(self, name)
            if n != int(n) or not 0 <= n <= 5:
                raise ParameterError(f"{where}.{name}: must be a whole number in [0, 5], "
                                     f"got {n}")

    @property
    def gap_goal(self) -> np.ndarray:
        """(r, beta, V) bound of a reached state's gap from its grid point."""
        return np.array([self.gap_goal_r, self.gap_goal_beta, self.gap_goal_V])


@dataclass(frozen=True)
class AcceptanceConfig:
    """Acceptance test on the terminal reduced state (``calibration.toml`` [acceptance])."""

    tolerance: float  # scaled distance (primitive.toml [scale]) from the target
    settle_tail: float  # s, the reference's last sample held this long before judging
    min_speed: float  # m/s, the car must keep at least this speed throughout
    landing_gap_max: float  # m, |landing gap| on the target drift's touching circles

    def validate(self, where: str) -> None:
        if self.tolerance <= 0:
            raise ParameterError(f"{where}.tolerance: must be > 0, got {self.tolerance}")
        if self.min_speed < 0:
            raise ParameterError(f"{where}.min_speed: must be >= 0, got {self.min_speed}")
        if not self.landing_gap_max > 0:
            raise ParameterError(f"{where}.landing_gap_max: must be > 0 m, got "
                                 f"{self.landing_gap_max}")
        if not 0 <= self.settle_tail <= 2:
            raise ParameterError(f"{where}.settle_tail: must be in [0, 2] s, got "
                                 f"{self.settle_tail}")


@dataclass(frozen=True)
class IterationConfig:
    """Iterative calibration (``calibration.toml`` [iteration], module doc step 4)."""

    iterations: float  # re-solves after the first rollout (a whole number; 0: one rollout)
    gain: float  # fraction of the terminal miss moved off the optimiser's target per re-solve
    good_enough: float  # scaled terminal error of a speed-keeping rollout that ends it early

    MAX_ITERATIONS = 5  # each costs a trajectory optimisation (seconds) per primitive

    def validate(self, where: str) -> None:
        n = self.iterations
        if n != int(n) or not 0 <= n <= self.MAX_ITERATIONS:
            raise ParameterError(f"{where}.iterations: must be a whole number in "
                                 f"[0, {self.MAX_ITERATIONS}], got {n}")
        if not 0 < self.gain <= 2:
            raise ParameterError(f"{where}.gain: must be in (0, 2], got {self.gain}")
        if self.good_enough < 0:
            raise ParameterError(f"{where}.good_enough: must be >= 0, got {self.good_enough}")

    @property
    def count(self) -> int:
        return int(self.iterations)


@dataclass(frozen=True)
class CalibrationConfig:
    """Everything calibration needs besides the platform parameters."""

    tracking: TrackingGains
    guide: GuideConfig
    acceptance: AcceptanceConfig
    iteration: IterationConfig
    learning: LearningConfig
    source: str = "<memory>"


_CAL_SECTIONS = {
    "tracking": TrackingGains,
    "guide": GuideConfig,
    "acceptance": AcceptanceConfig,
    "iteration": IterationConfig,
    "learning": LearningConfig,
}


@dataclass(frozen=True)
class Design:
    """The design model and optimiser settings of the ideal primitives, for the re-solves of
    the iteration and the guide's approach (the build passes the ones it built the ideal
    library with)."""

    bike: BicycleParams
    trajopt: TrajoptConfig

    @classmethod
    def packaged(cls, params: Params | None = None) -> Design:
        """The packaged ``bicycle.toml`` and ``trajopt.toml`` (platform limits from params)."""
        from mjdrift.design.bicycle import load_bicycle
        from mjdrift.primitives.trajopt import load_trajopt_config

        return cls(load_bicycle(), load_trajopt_config(params=params))

    @classmethod
    def of_library(cls, provenance: dict[str, Any]) -> Design | None:
        """The design a library was built with, from its manifest provenance (``inputs``:
        ``design.bicycle`` the bicycle values, ``trajopt`` the effective optimiser settings;
        see :mod:`mjdrift.primitives.build`); None for a library that did not record them."""
        from mjdrift.design.bicycle import BicycleParams
        from mjdrift.primitives.trajopt import OcpParams, TrajoptConfig

        inputs = provenance.get("inputs") if isinstance(provenance, dict) else None
        try:
            bike = BicycleParams(**inputs["design"]["bicycle"])
            t = dict(inputs["trajopt"])
            t["ocp"] = OcpParams(**t["ocp"])
            for name in ("target", "scale"):
                t[name] = tuple(float(v) for v in t[name])
            t["grid"] = tuple(tuple(float(v) for v in axis) for axis in t["grid"])
            return cls(bike, TrajoptConfig(**t, source="library provenance"))
        except (KeyError, TypeError, ValueError):
            return None

    def key(self) -> str:
        """A canonical JSON text of both (the key of the per-process optimiser cache)."""
        return json.dumps(json_ready({"bicycle": self.bike.as_record(),
                                      "trajopt": {k: v for k, v in dataclasses.asdict(
                                          self.trajopt).items() if k != "source"}}),
                          sort_keys=True)


def load_calibration_config(path: str | Path | None = None) -> CalibrationConfig:
    """Load and validate ``calibration.toml`` (default: the packaged one)."""
    path = Path(path) if path is not None else CALIBRATION_FILE
    data = read_toml(path)
    if data.get("schema_version") != SCHEMA_VERSION:
        raise ParameterError(f"{path}: schema_version is {data.get('schema_version')!r}, "
                             f"this mjdrift reads {SCHEMA_VERSION}")
    unknown = sorted(set(data) - set(_CAL_SECTIONS) - {"schema_version"})
    if unknown:
        raise ParameterError(f"{path}: unknown section(s) {', '.join(unknown)}")
    sections = {}
    for name, cls in _CAL_SECTIONS.items():
        if name not in data:
            raise ParameterError(f"{path}: missing section [{name}]")
        sections[name] = build_section(cls, data[name], f"{path}[{name}]")
    return CalibrationConfig(**sections, source=str(path))


# --------------------------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------------------------


def target_state(direction: str, design: Design) -> np.ndarray:
    """Terminal target (r, beta, V) of a ``direction`` primitive on ``design``."""
    return target_for(direction, design.trajopt.target)


def guide_radius(grid_point: Any, guide: GuideConfig, design: Design) -> float:
    """Radius (m) of the sustained drift whose (r, V) is nearest the grid point.

    On a sustained drift r V = a_lat, r = sqrt(a / R), V = sqrt(a R); the radius is searched
    on a fine grid (cheap, and the distance is not convex in R) within the radii the
    controller holds at this |beta|.
    """
    r0, beta0, v0 = (float(v) for v in grid_point)
    r_min = guide.radius_min
    if abs(beta0) < guide.low_beta:
        r_min = max(r_min, guide.low_beta_radius_min)
    r_min = min(r_min, guide.radius_max)
    radii = np.linspace(r_min, guide.radius_max, 401)
    a = drift_acceleration(design, beta0)
    scale_r, _, scale_v = design.trajopt.scale
    d = (((np.sqrt(a / radii) - abs(r0)) / scale_r) ** 2
         + ((np.sqrt(a * radii) - v0) / scale_v) ** 2)
    return float(radii[int(np.argmin(d))])


def drift_acceleration(design: Design, beta: float) -> float:
    """|r V| (m/s^2) of the design model's steady drift at sideslip ``beta`` (rad) on a 1 m
    circle: the lateral acceleration of a sustained drift of this car (nearly independent of
    the radius), which places the guide's circle."""
    return _drift_acceleration(design.bike, abs(float(beta)))


@functools.lru_cache(maxsize=64)
def _drift_acceleration(bike: BicycleParams, beta: float) -> float:
    """:func:`drift_acceleration` of a (frozen, hashable) bicycle model, once per process:
    the equilibrium solve (~17 ms) is a pure function of its arguments, and every guide run
    places its drift with it."""
    from mjdrift.design.bicycle import drift_equilibrium

    eq = drift_equilibrium(bike, beta, R=1.0)
    return abs(eq.r * eq.V)


@dataclass
class CalibrationResult:
    """Outcome of calibrating one ideal primitive.

    ``reached_state`` is the reduced state (r, beta, V) at the switch (None if the guide
    failed); ``distance_from_grid`` its scaled distance from the nominal grid point;
    ``terminal_error`` the scaled distance of the real terminal state from the target (None if
    tracking did not finish). ``real`` is the real primitive (kept even when rejected for the
    terminal error, so it can be inspected; None when the run failed).
    """

    grid_point: tuple[float, float, float]
    direction: str
    accepted: bool
    reason: str
    real: Primitive | None
    reached_state: np.ndarray | None
    distance_from_grid: float | None
    terminal_error: float | None
    wall_time_s: float
    info: dict = field(default_factory=dict)


class GuideTimeout(RuntimeError):
    """The guide found no state to switch from in time (a drift that never settles still
    yields its nearest late state; this is left for a run with no usable state at all)."""


def _estimator(params: Params, noise: bool):
    """The run's estimator factory under ``noise``: the project's (the model estimator unless
    ``[estimation] model_based`` is off), as a closed-loop run has it."""
    if not (noise and params.estimation.model_based):
        return None
    from mjdrift.control.estimator import model_estimator_factory

    return model_estimator_factory(params)


def _drift_reset(sim: Simulator, controller: SustainedDriftController, circle: Circle,
                 beta_mag: float, speed: float) -> None:
    """Reset the car onto ``circle`` at (R, 0) in a steady drift of |beta| ``beta_mag``."""
    radius = circle.radius
    beta = circle.beta_ref(beta_mag)
    heading = math.pi / 2 if circle.direction == "ccw" else -math.pi / 2  # tangent at (R, 0)
    r = circle.yaw_rate_sign * speed / radius
    omega = controller.feedforward_omega(speed)
    steer = -circle.beta_sign * controller.gains.steer_ff
    sim.reset((circle.center[0] + radius, circle.center[1], heading - beta),
              (speed * math.cos(heading), speed * math.sin(heading), r),
              wheel_speed=omega, command=(steer, omega))


def _run_guide(params: Params, seed: int, circle: Circle, beta_mag: float,
               grid_point: np.ndarray, config: CalibrationConfig, design: Design,
               noise: bool = False, *, approach: Primitive | None = None, start: int = 0,
               stop_at: int | None = None, metric: Callable[[np.ndarray], float] | None = None,
               resume: SimSnapshot | None = None
               ) -> tuple[Simulator, int, float, np.ndarray, bool]:
    """Run the guide from its reset: the sustained drift, and with ``approach`` that reference
    tracked from control step ``start`` on. Returns (sim, step, distance, reduced state,
    settled) of the step nearest the grid point: within the window after the drift settled
    (no approach; a drift that never settles within ``timeout``: within the last window before
    it, ``settled`` False), or during the approach. With ``stop_at``: stop after that many
    control steps instead. ``metric`` (of the reduced state) picks the approach's step instead
    of the scaled distance (which is still the distance returned).
    ``noise``: the controllers see the Kalman estimate from noisy poses (seeded).
    ``resume``: the run's snapshot at step ``start`` (taken by a run with ``stop_at=start``),
    restored instead of driving the drift there again, with the same result; only for a run
    that leaves the drift at ``start`` (an approach, or ``stop_at=start``), as the drift
    controller's own state is not in it."""
    g, scale = config.guide, design.trajopt.scale
    if resume is None:
        sim = Simulator(params, seed=seed, noise=noise, estimator=_estimator(params, noise))
        ctl = SustainedDriftController(params, circle, beta_mag, sim.wheel_radius)
        _drift_reset(sim, ctl, circle, beta_mag,
                     math.sqrt(drift_acceleration(design, beta_mag) * circle.radius))
        first_k = 0
    else:
        if approach is None and stop_at != start:
            raise ValueError("a resumed guide run must leave the drift where it resumes")
        sim, first_k = resume.owner, start
        sim.restore(resume)
    dt = sim.control_dt
    hold_steps = int(round(g.settle_hold / dt))
    window_steps = max(1, int(round(g.window / dt)))
    tracker = None if approach is None else PrimitiveTracker(params, config.tracking, approach)
    max_steps = int(round(g.timeout / dt)) if tracker is None else start + tracker.steps
    inside, window_start = 0, None
    best_k, best_d, best_x = 0, math.inf, np.full(3, np.nan)
    best_key = math.inf
    late: tuple[int, np.ndarray | None, float] = (0, None, math.inf)  # unsettled fallback
    for k in range(first_k, max_steps + 1):
        x = sim.measured_reduced_state()
        d = scaled_distance(x, grid_point, scale)
        if stop_at is not None and k == stop_at:
            return sim, k, d, x, True
        if tracker is not None and k >= start:
            key = d if metric is None else metric(x)
            if stop_at is None and key < best_key:
                best_k, best_key, best_d, best_x = k, key, d, x
            if k == max_steps:
                break
            delta, omega = tracker(sim.measured, k - start)
        else:
            delta, omega = ctl(sim.measured)
            st = ctl.status
            if stop_at is None and tracker is None:
                if window_start is None:
                    ok = (abs(st.e_slip) < g.settle_e_slip and abs(st.e_pos) < g.settle_e_pos
                          and abs(st.e_dir) < g.settle_e_dir)
                    inside = inside + 1 if ok else 0
                    if inside > hold_steps:
                        window_start = k
                if window_start is not None:
                    if d < best_d:
                        best_k, best_d, best_x = k, d, x
                    if k - window_start >= window_steps:
                        return sim, best_k, best_d, best_x, True
                elif k >= max_steps - window_steps and d < late[2]:
                    late = (k, x, d)
        sim.step(delta, omega)
    if tracker is not None and stop_at is None:
        return sim, best_k, best_d, best_x, True
    if stop_at is None and late[1] is not None:
        # The approach's start need not be a settled drift, only a state it can leave from.
        return sim, late[0], late[2], late[1], False
    raise GuideTimeout(f"guide timeout: no settled drift on R = {circle.radius:.2f} m at "
                       f"|beta| {beta_mag:.2f} rad within {g.timeout:g} s")


class _GuideRun:
    """One guide drift (the arguments of :func:`_run_guide` before ``noise``, and ``noise``),
    run as :func:`_run_guide` does. A run that leaves the drift at a step ``start`` (an
    approach, or the switch of the drift's own state) restores a snapshot of the drift there,
    taken by the first such run (which drives the drift to it once): every later approach
    from that state skips the seconds of drift before it, with the same bits. Under noise
    every run starts from the reset (a snapshot does not capture the estimator)."""

    def __init__(self, *args: Any, noise: bool = False):
        self.args, self.noise = (*args, noise), noise
        self._at: dict[int, SimSnapshot] = {}  # control step -> the drift's snapshot there

    def __call__(self, *, approach: Primitive | None = None, start: int = 0,
                 stop_at: int | None = None,
                 metric: Callable[[np.ndarray], float] | None = None
                 ) -> tuple[Simulator, int, float, np.ndarray, bool]:
        if self.noise or start <= 0 or (approach is None and stop_at != start):
            return self.replay(approach=approach, start=start, stop_at=stop_at, metric=metric)
        if start not in self._at:
            sim = _run_guide(*self.args, stop_at=start)[0]
            self._at[start] = sim.snapshot()
        return _run_guide(*self.args, approach=approach, start=start, stop_at=stop_at,
                          metric=metric, resume=self._at[start])

    def replay(self, **kwargs: Any) -> tuple[Simulator, int, float, np.ndarray, bool]:
        """The run from the reset, in a new simulator (:func:`_run_guide`'s keywords)."""
        return _run_guide(*self.args, **kwargs)


@dataclass
class GuideOutcome:
    """The car at the switch: ``sim`` is ready to be stepped from ``switch_step``.

    ``reached_state`` (r, beta, V) is the state the controller sees at the switch,
    ``distance`` its scaled distance from the grid point, ``radius`` (m) the guide circle;
    ``drift_state`` / ``drift_distance`` the nearest state of the sustained drift alone, and
    ``approach`` the approach reference tracked from it (None if the drift's state was kept);
    ``drift_settled`` False when the drift never settled and its state nearest the grid point
    in the last window before the timeout was taken instead; ``beta`` the guide drift's
    |beta|; ``rescue`` the rescue guides tried (empty when the first guide met the goal),
    ``rescued`` True for a rescue guide's pass; ``replay`` runs the guide to the switch again
    from its reset, in a new simulator (what :meth:`fresh_sim` does under pose noise).
    """

    sim: Simulator
    switch_step: int
    reached_state: np.ndarray
    distance: float
    radius: float
    circle: Circle
    drift_state: np.ndarray | None = None
    drift_distance: float | None = None
    approach: Primitive | None = None
    approach_history: list[dict] = field(default_factory=list)
    drift_settled: bool = True
    replay: Callable[[], Simulator] | None = field(default=None, repr=False)
    beta: float | None = None
    rescue: list[dict] = field(default_factory=list)
    rescued: bool = False
    _used: bool = field(default=False, repr=False)
    _switch: SimSnapshot | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        # Taken now, while ``sim`` is still at the switch.
        if not self.sim.noise:
            self._switch = self.sim.snapshot()

    def fresh_sim(self) -> Simulator:
        """The car at the switch (each rollout starts from the same switch state): ``sim`` the
        first time, then ``sim`` restored to its snapshot at the switch, the same bits as
        the deterministic guide run again (under pose noise, which a snapshot does not
        capture, that run again in a new simulator). The simulator of the last call is
        reset by the next: a caller must be done with it."""
        if not self._used:
            self._used = True
            return self.sim
        if self._switch is not None:
            self.sim.restore(self._switch)
            return self.sim
        assert self.replay is not None
        return self.replay()


def run_guide(grid_point: Any, direction: str, params: Params | None = None,
              config: CalibrationConfig | None = None, seed: int = 0,
              design: Design | None = None, noise: bool = False, *,
              rescue: bool = False) -> GuideOutcome:
    """Guide the car into ``grid_point`` for a primitive of ``direction`` (module doc, step 1).

    The sustained drift nearest the grid point is held until settled; from its nearest state,
    an *approach* (eq. opt on the design model from that state to the grid point, without the
    steady arrival, tracked like a primitive) carries the car through the grid point, which
    need not be a steady drift of this car. The approach's target is moved against its miss
    (``approach_iterations`` solves, as the calibration iteration); the switch is the step
    nearest the grid point over all of them. With ``rescue``, a switch that misses the gap
    goal tries the rescue guides (module doc, step 1c) and the first of them meeting the goal
    is returned (the first of :func:`guides`; calibration uses them all). ``design`` defaults
    to the packaged one;
    ``noise`` makes every controller see a Kalman estimate from noisy poses (seeded).

    Raises :class:`GuideTimeout` if no state to switch from was found and
    :class:`~mjdrift.sim.physics.SimulationError` if the simulation fails. Deterministic for a
    seed.
    """
    for outcome in guides(grid_point, direction, params, config, seed, design, noise,
                          rescue=rescue):
        return outcome  # the first guide, or the rescue pass nearest the goal
    raise AssertionError("guides() yields at least one guide")


def guides(grid_point: Any, direction: str, params: Params | None = None,
           config: CalibrationConfig | None = None, seed: int = 0,
           design: Design | None = None, noise: bool = False, *,
           rescue: bool = True) -> Iterator[GuideOutcome]:
    """The guides into ``grid_point`` in the order calibration tries them (:func:`run_guide`
    is the first). The first guide (the drift nearest the grid point and its approach) comes
    first if its switch meets the gap goal (``gap_goal_*``), followed lazily by the rescue
    passes that meet it too (each drift of :func:`_rescue_passes`), for retries of a rejected
    flip. If the first guide misses the goal, the rescue passes meeting it come first, then
    the rescue pass nearest the goal if nearer than the first guide, then the first guide.
    Without rescue (``rescue`` False or ``rescue_radii`` 0): the first guide alone."""
    params = params if params is not None else load_params()
    config = config if config is not None else load_calibration_config()
    g = config.guide
    design = design if design is not None else Design.packaged(params)
    grid = np.asarray(grid_point, float)
    # The grid point's sign says which way the car circles before the flip.
    circle_dir = "ccw" if direction == "ccw_to_cw" else "cw"
    radius = guide_radius(grid, g, design)
    circle = Circle((0.0, 0.0), radius, circle_dir)
    beta_mag = abs(float(grid[1]))
    run = _GuideRun(params, seed, circle, beta_mag, grid, config, design, noise=noise)
    _, drift_k, drift_d, drift_x, settled = run()
    first = _Pass(run, radius, circle, beta_mag, drift_k, drift_x, drift_d, settled, None,
                  drift_k, drift_d, drift_x)
    if g.approach_iterations and drift_d > g.approach_skip:
        first = _approach_passes(first, grid, design, g, int(g.approach_iterations), 0, None)
    goal = g.gap_goal

    def excess(p: _Pass) -> float:
        return _goal_excess(p.x, grid, goal)

    if excess(first) <= 1:
        yield _outcome(first, [])
    if not (rescue and g.rescue_radii):
        if excess(first) > 1:
            yield _outcome(first, [])
        return
    record: list[dict] = [{"beta": first.beta, "radius": first.radius, "first": True,
                           "drift_state": first.drift_x.tolist(), "reached": first.x.tolist(),
                           "excess": excess(first), "approach_history": first.history}]
    near: _Pass | None = None  # the rescue pass nearest the goal that misses it
    for found, entry in _rescue_passes(grid, params, seed, config, design, noise,
                                       circle_dir):
        record.append(entry)
        if found is None:
            continue
        if excess(found) <= 1:
            yield _outcome(found, record, rescued=True)
        elif near is None or excess(found) < excess(near):
            near = found
    if excess(first) > 1:
        if near is not None and excess(near) < excess(first):
            yield _outcome(near, record, rescued=True)
        yield _outcome(first, record)


def _outcome(p: _Pass, record: list[dict], rescued: bool = False) -> GuideOutcome:
    """The car at ``p``'s switch (the guide run to it again), with the rescue ``record`` so
    far; its ``replay`` runs the guide from the reset."""
    to_switch = {"approach": p.approach, "start": p.drift_k, "stop_at": p.k}
    sim, _, dist, _, _ = p.run(**to_switch)
    return GuideOutcome(sim, p.k, sim.measured_reduced_state(), dist, p.radius, p.circle,
                        p.drift_x, p.drift_d, p.approach, p.history, p.settled,
                        lambda: p.run.replay(**to_switch)[0], p.beta, list(record), rescued)


def _goal_excess(x: np.ndarray, grid: np.ndarray, goal: np.ndarray) -> float:
    """max over (r, beta, V) of |x - grid| / goal: <= 1 when the gap meets the goal."""
    return float(np.max(np.abs(np.asarray(x, float) - grid) / goal))


@dataclass
class _Pass:
    """One guide drift and its best pass: ``run`` runs it again (see :class:`_GuideRun`); the
    switch is step ``k`` (reduced state ``x``, scaled distance ``d``) of the drift alone or of
    ``approach`` tracked from the drift's step ``drift_k``."""

    run: _GuideRun
    radius: float
    circle: Circle
    beta: float
    drift_k: int
    drift_x: np.ndarray
    drift_d: float
    settled: bool
    approach: Primitive | None
    k: int
    d: float
    x: np.ndarray
    history: list[dict] = field(default_factory=list)


def _approach_passes(drift: _Pass, grid: np.ndarray, design: Design, g: GuideConfig,
                     solves: int, backtracks: int,
                     metric: Callable[[np.ndarray], float] | None) -> _Pass:
    """Approaches from ``drift``'s state: each target moved against the last pass's miss
    (``approach_gain``); an infeasible target is moved halfway back to the last feasible one
    (the drift's state before the first) up to ``backtracks`` times, else the solves stop.
    Returns the best pass (by ``metric``, default the scaled distance), ``drift``'s own state
    included."""
    key = (lambda p: p.d) if metric is None else (lambda p: metric(p.x))
    best = drift
    history: list[dict] = []
    base, proposed, previous = drift.drift_x, grid.copy(), None
    for i in range(solves):
        target = proposed
        for j in range(backtracks + 1):
            if j:
                target = base + 0.5 ** j * (proposed - base)
            approach, why = _approach(drift.drift_x, target, design, g, previous)
            entry: dict[str, Any] = {"solve": i, "target": target.tolist(), "trajopt": why}
            history.append(entry)
            if approach is not None:
                break
        if approach is None:
            break
        try:
            _, k, d, x, _ = drift.run(approach=approach, start=drift.drift_k, metric=metric)
        except SimulationError as exc:
            entry["failed"] = f"SimulationError ({exc.kind}): {exc}"
            break
        entry.update(reached=x.tolist(), distance=d, step=k)
        candidate = dataclasses.replace(drift, approach=approach, k=k, d=d, x=x)
        if key(candidate) < key(best):
            best = candidate
        base, previous = target, approach
        proposed = target - g.approach_gain * (x - grid)
    return dataclasses.replace(best, history=history)


def _rescue_passes(grid: np.ndarray, params: Params, seed: int, config: CalibrationConfig,
                   design: Design, noise: bool, circle_dir: str
                   ) -> Iterator[tuple[_Pass | None, dict]]:
    """The rescue guides, one drift at a time: the grid point's |beta| and ``rescue_beta``,
    each on ``rescue_radii`` radii over those the controller holds, with approaches whose
    infeasible targets are backed off and whose passes are ranked by the gap goal. Yields
    (the best pass or None when the drift failed, its record)."""
    g = config.guide
    goal = g.gap_goal
    betas = [abs(float(grid[1]))]
    if abs(g.rescue_beta - betas[0]) > 1e-9:
        betas.append(g.rescue_beta)

    def excess(x: np.ndarray) -> float:
        return _goal_excess(x, grid, goal)

    for beta_mag in betas:
        r_min = g.radius_min
        if beta_mag < g.low_beta:
            r_min = max(r_min, g.low_beta_radius_min)
        for radius in np.linspace(min(r_min, g.radius_max), g.radius_max,
                                  int(g.rescue_radii)):
            radius = float(radius)
            circle = Circle((0.0, 0.0), radius, circle_dir)
            run = _GuideRun(params, seed, circle, beta_mag, grid, config, design, noise=noise)
            entry: dict[str, Any] = {"beta": beta_mag, "radius": radius}
            try:
                _, drift_k, drift_d, drift_x, settled = run()
            except (GuideTimeout, SimulationError) as exc:
                entry["failed"] = f"{type(exc).__name__}: {exc}"
                yield None, entry
                continue
            drift = _Pass(run, radius, circle, beta_mag, drift_k, drift_x, drift_d, settled,
                          None, drift_k, drift_d, drift_x)
            found = _approach_passes(drift, grid, design, g, int(g.rescue_approach_iterations),
                                     BACKTRACKS, excess)
            entry.update(drift_state=drift_x.tolist(), drift_settled=settled,
                         reached=found.x.tolist(), excess=excess(found.x),
                         approach_history=found.history)
            yield found, entry


def _approach(start: np.ndarray, target: np.ndarray, design: Design, guide: GuideConfig,
              previous: Primitive | None) -> tuple[Primitive | None, str]:
    """Eq. opt on the design model from ``start`` to ``target`` with no steady arrival and
    room for the grid's speeds: the approach reference (None and why when it fails)."""
    from mjdrift.primitives.trajopt import to_primitive

    o = design.trajopt.ocp
    ocp_params = dataclasses.replace(
        o, N=guide.approach_intervals, arrival_intervals=0, T_min=guide.approach_T_min,
        T_max=guide.approach_T_max,
        T_guess=(guide.approach_T_min + guide.approach_T_max) / 2,
        V_max=max(o.V_max, float(max(design.trajopt.grid[2])) + 0.5))
    approach_design = Design(design.bike, dataclasses.replace(design.trajopt, ocp=ocp_params))
    ocp = _ocp_for(approach_design)
    sol = ocp.solve(start, target, guess=None if previous is None else _knots(previous, ocp))
    if not sol.success or sol.terminal_error > 1.01 * o.eps:
        return None, f"failed: {sol.status}, terminal error {sol.terminal_error:.3g}"
    return to_primitive(ocp, sol, start, info={"resolved_for": "guide approach"}), (
        f"ok: T {sol.T:.2f} s, {sol.iterations} it")


class _TrackingFailed(RuntimeError):
    """A SimulationError while tracking; ``reached`` is the (r, beta, V) at the switch."""

    def __init__(self, message: str, reached: np.ndarray):
        super().__init__(message)
        self.reached = reached


@dataclass
class _Rollout:
    """One guide + tracking run: the recorded tau, displacement and diagnostics."""

    reference: Primitive
    guide: GuideOutcome
    tau: np.ndarray  # (T, 5) r, beta, V, omega, delta
    displacement: tuple[float, float, float]
    statuses: list[TrackingStatus]
    terminal_error: float

    @property
    def reached(self) -> np.ndarray:
        return self.tau[0, :3].copy()

    @property
    def terminal(self) -> np.ndarray:
        return self.tau[-1, :3].copy()

    @property
    def min_speed(self) -> float:
        """m/s, the slowest the car went."""
        return float(self.tau[:, 2].min())


def _rank(rollout: _Rollout, acc: AcceptanceConfig) -> tuple[bool, float]:
    """Order of the rollouts an iteration may keep: one that keeps its speed, then the
    smallest terminal error."""
    return (rollout.min_speed < acc.min_speed, rollout.terminal_error)


def _rollout(reference: Primitive, guide: GuideOutcome, direction: str, params: Params,
             config: CalibrationConfig, design: Design) -> _Rollout:
    """Track ``reference`` once from the guide's switch state (module doc steps 2-3).

    Raises :class:`_TrackingFailed` from the tracking."""
    sim = guide.fresh_sim()
    tail = int(round(config.acceptance.settle_tail / reference.dt))
    tracker = PrimitiveTracker(params, config.tracking, _with_tail(reference, tail))
    states = [sim.measured.copy()]
    commands: list[tuple[float, float]] = []
    statuses: list[TrackingStatus] = []
    try:
        for k in range(tracker.steps):
            delta, omega = tracker(states[-1], k)
            statuses.append(tracker.status)
            commands.append((delta, omega))
            states.append(sim.step(delta, omega).measured.copy())
    except SimulationError as exc:
        raise _TrackingFailed(f"SimulationError while tracking at step {len(commands)} "
                              f"({exc.kind}): {exc}", reduced_from_full(states[0])) from exc
    # The last row's command: what the tracker asks for at the final state (never applied
    # inside the primitive; it keeps tau's columns aligned sample by sample).
    commands.append(tracker(states[-1], tracker.steps))
    full = np.array(states)
    reduced = np.array([reduced_from_full(s) for s in full])
    cmd = np.array(commands)
    tau = np.column_stack([reduced, cmd[:, 1], cmd[:, 0]])  # r, beta, V, omega, delta
    poses = full[:, :3].copy()
    poses[:, 2] = np.unwrap(poses[:, 2])
    term = scaled_distance(reduced[-1], target_state(direction, design),
                           design.trajopt.scale)
    return _Rollout(reference, guide, tau, displacement_from_poses(poses), statuses, term)


def _with_tail(reference: Primitive, steps: int) -> Primitive:
    """``reference`` with its last sample (the target drift and its inputs) repeated ``steps``
    more times: what the tracker holds while the car settles before it is judged."""
    if steps <= 0:
        return reference
    tau = np.vstack([reference.tau, np.repeat(reference.tau[-1:], steps, axis=0)])
    return dataclasses.replace(reference, tau=tau)


_OCP_CACHE: dict[str, InertiaDriftOcp] = {}  # per process: a build costs seconds


def _ocp_for(design: Design) -> InertiaDriftOcp:
    from mjdrift.primitives.trajopt import InertiaDriftOcp

    key = design.key()
    if key not in _OCP_CACHE:
        if len(_OCP_CACHE) >= 2:  # the primitives' and the approach's of one design
            _OCP_CACHE.clear()  # do not keep an old design's solvers alive
        _OCP_CACHE[key] = InertiaDriftOcp(design.bike, design.trajopt)
    return _OCP_CACHE[key]


def _knots(prim: Primitive, ocp: InertiaDriftOcp) -> tuple[Any, Any, float] | None:
    """(X, U, T) of the optimiser's knots stored in ``prim.info``, if they fit ``ocp``."""
    info = prim.info
    try:
        X, U = np.asarray(info["knots_X"], float), np.asarray(info["knots_U"], float)
        T = float(info["T_opt"])
    except (KeyError, TypeError, ValueError):
        return None
    return (X, U, T) if X.shape == (ocp.N + 1, 3) and U.shape == (ocp.N, 2) else None


BACKTRACKS = 2  # halvings of an infeasible target shift before the iteration stops


def _resolve(ideal: Primitive, target: np.ndarray, design: Design, previous: Primitive,
             start: np.ndarray | None = None) -> tuple[Primitive | None, OcpSolution, str]:
    """Eq. opt from the ideal's grid point to the shifted ``target`` (in the ideal's own
    direction: the problem is mirror-symmetric), started from ``previous``'s knots (the last
    reference, so the re-solve stays on the same local optimum), else from a cold guess.
    Returns (primitive or None, the solution, "ok" or why it was refused)."""
    from mjdrift.primitives.trajopt import to_primitive

    ocp = _ocp_for(design)
    x0 = ideal.grid_point if start is None else start
    sol = ocp.solve(x0, target, guess=_knots(previous, ocp))
    eps = design.trajopt.ocp.eps
    # As trajopt's grid solves: IPOPT's flag alone can leave the terminal constraint violated.
    if not sol.success:
        return None, sol, f"IPOPT: {sol.status}"
    if sol.terminal_error > 1.01 * eps:
        return None, sol, f"terminal error {sol.terminal_error:.3g} > eps {eps:g}"
    prim = to_primitive(ocp, sol, ideal.grid_point, info={"resolved_for": "calibration"})
    return prim, sol, "ok"


@dataclass
class _Calibration:
    """What every step of one primitive's calibration shares: the ideal, the car, the
    settings, the grid point (r m, beta rad, V m/s), the target and the start time."""

    ideal: Primitive
    params: Params
    config: CalibrationConfig
    design: Design
    grid: np.ndarray
    target: np.ndarray
    base_info: dict[str, Any]
    t_start: float  # s, time.perf_counter() at the start of the calibration

    @property
    def direction(self) -> str:
        return self.ideal.direction

    def result(self, accepted: bool, reason: str, real: Primitive | None = None,
               reached: np.ndarray | None = None, dist: float | None = None,
               term: float | None = None, info: dict[str, Any] | None = None
               ) -> CalibrationResult:
        """A :class:`CalibrationResult` timed from the start (``info`` default: the base)."""
        return CalibrationResult(tuple(float(v) for v in self.grid), self.direction, accepted,
                                 reason, real, reached, dist, term,
                                 time.perf_counter() - self.t_start,
                                 self.base_info if info is None else info)


def calibrate_primitive(ideal: Primitive, params: Params | None = None,
                        config: CalibrationConfig | None = None,
                        seed: int = 0, design: Design | None = None) -> CalibrationResult:
    """Guide, track, iterate and check one ideal primitive on the MuJoCo car (module doc),
    from the guides of :func:`guides` in turn until one is accepted (step 1c).

    ``design`` is the model and optimiser of the re-solves (default
    :meth:`Design.packaged`; only used when ``config.iteration.iterations > 0``).
    Deterministic for a given ``seed`` (no pose noise: calibration sees the true state).
    """
    t_start = time.perf_counter()
    params = params if params is not None else load_params()
    config = config if config is not None else load_calibration_config()
    if design is None:
        design = Design.packaged(params)
    grid = np.asarray(ideal.grid_point, float)
    cal = _Calibration(ideal, params, config, design, grid,
                       target_state(ideal.direction, design),
                       {"seed": seed, "guide": "sustained-drift controller"}, t_start)
    attempts, failed = _attempts_over_guides(cal, seed)
    if failed is not None:
        return failed
    chosen = _choose_attempt(attempts, config.acceptance.min_speed)
    chosen.wall_time_s = time.perf_counter() - t_start
    return chosen


def _attempts_over_guides(cal: _Calibration, seed: int
                          ) -> tuple[list[CalibrationResult], CalibrationResult | None]:
    """(the attempts, or the failed result when the guides failed before any attempt).

    Guides in turn (:func:`guides`): a rejected flip is tried again from another guide's
    switch (up to retry_guides rescue guides; the first guide is always tried), and the
    first accepted is kept."""
    attempts: list[CalibrationResult] = []
    rescued = 0
    try:
        for guide in guides(cal.grid, cal.direction, cal.params, cal.config, seed, cal.design):
            if guide.rescued:
                if rescued >= cal.config.guide.retry_guides:
                    continue
                rescued += 1
            res = _attempt(cal, guide)
            attempts.append(res)
            if res.accepted:
                break
    except GuideTimeout as exc:
        if not attempts:
            return attempts, cal.result(False, str(exc))
    except SimulationError as exc:
        if not attempts:
            return attempts, cal.result(
                False, f"SimulationError during the guide ({exc.kind}): {exc}")
    return attempts, None


def _choose_attempt(attempts: list[CalibrationResult], min_speed: float) -> CalibrationResult:
    """The first accepted attempt, else the one nearest acceptance (min_speed in m/s); with
    several attempts, all of them recorded in its info (and its real primitive's)."""
    chosen = next((r for r in attempts if r.accepted), None)
    if chosen is None:
        chosen = min(attempts, key=functools.partial(_attempt_rank, min_speed=min_speed))
    if len(attempts) > 1:
        chosen.info["guide_attempts"] = [
            {"reason": r.reason, "accepted": r.accepted, "terminal_error": r.terminal_error,
             "reached_state": None if r.reached_state is None else r.reached_state.tolist()}
            for r in attempts]
        if chosen.real is not None:
            chosen.real.info["calibration"]["guide_attempts"] = json_ready(
                chosen.info["guide_attempts"])
    return chosen


def _attempt(cal: _Calibration, guide: GuideOutcome) -> CalibrationResult:
    """Track, iterate and judge from ``guide``'s switch (steps 2-5)."""
    info = dict(cal.base_info)
    scale = cal.design.trajopt.scale
    try:
        first = _rollout(cal.ideal, guide, cal.direction, cal.params, cal.config, cal.design)
    except _TrackingFailed as exc:
        return cal.result(False, str(exc), None, exc.reached,
                          scaled_distance(exc.reached, cal.grid, scale), info=info)
    best, best_k, history = _iterate(cal, guide, first)
    learned = _learn(cal, guide, best)
    if learned is not None and learned.improved:
        best = learned.outcome
    reached = best.reached
    dist0 = scaled_distance(reached, cal.grid, scale)
    term = best.terminal_error
    gap = _landing_gap(cal, best)
    info.update(_attempt_info(cal, first, best, best_k, history, dist0, gap))
    info["learning"] = _learning_info(cal, learned)
    accepted, reason = _verdict(cal, first, best, best_k, len(history) - 1, dist0, gap)
    info["min_speed"] = best.min_speed
    info["reason"] = reason
    real = _real_primitive(cal, best, info)
    return cal.result(accepted, reason, real, reached, dist0, term, info=info)


def _real_primitive(cal: _Calibration, rollout: _Rollout,
                    info: dict[str, Any] | None = None) -> Primitive:
    """The real primitive a rollout recorded (step 3), ``info`` as its calibration record."""
    dx_b, dy_b, dpsi = rollout.displacement
    return Primitive(direction=cal.direction, kind="real", dt=cal.ideal.dt, tau=rollout.tau,
                     dx_b=dx_b, dy_b=dy_b, dpsi=dpsi,
                     grid_point=tuple(float(v) for v in cal.grid),
                     info={} if info is None else {"calibration": json_ready(info)})


def _landing_gap(cal: _Calibration, rollout: _Rollout) -> float:
    """m, where the rollout's flip lands against a circle touching the one it left
    (:meth:`Primitive.landing_gap` on the target drift's circle; > 0 outside)."""
    return _real_primitive(cal, rollout).landing_gap(target_radius(cal.design.trajopt.target))


def _learning_residual(cal: _Calibration, rollout: _Rollout, reference: Primitive,
                       basis: np.ndarray) -> np.ndarray:
    """Step 4b's residual of a rollout of ``reference`` (the kept rollout's, before any
    correction): the landing gap in ``gap_scale``, the terminal miss per (r, beta, V) in units
    of the acceptance tolerance (scaled), and the speed's deviation from the reference's over
    the flip in ``speed_scale``, one mean per basis function (weighted by it: the flip keeps
    the optimum's speed, which the corrections could otherwise trade for the landing);
    infinite for a rollout acceptance refuses for its speed (``basis``: the hat functions
    over ``reference``'s samples)."""
    acc, lc = cal.config.acceptance, cal.config.learning
    scale = np.asarray(cal.design.trajopt.scale, float)
    if rollout.min_speed < acc.min_speed:
        return np.full(4 + basis.shape[1], np.inf)
    miss = (rollout.terminal - cal.target) / scale / acc.tolerance
    speed = (basis.T @ (rollout.tau[:reference.T, 2] - reference.tau[:, 2])) / basis.sum(axis=0)
    return np.concatenate([[_landing_gap(cal, rollout) / lc.gap_scale], miss,
                           speed / lc.speed_scale])


def _learn(cal: _Calibration, guide: GuideOutcome, kept: _Rollout
           ) -> LearnedFeedforward[_Rollout | None] | None:
    """Step 4b: the kept rollout's reference with its feedforward learned from rollouts
    (:mod:`mjdrift.primitives.learning`) so the flip lands on the next circle and ends at the
    target; None when ``[learning] iterations`` is 0."""
    if not cal.config.learning.count:
        return None
    basis = hat_basis(kept.reference.T, int(cal.config.learning.bases))

    def evaluate(reference: Primitive) -> tuple[np.ndarray, _Rollout | None]:
        try:
            rollout = _rollout(reference, guide, cal.direction, cal.params, cal.config,
                               cal.design)
        except (GuideTimeout, SimulationError, _TrackingFailed):
            return np.array([np.nan]), None
        return _learning_residual(cal, rollout, kept.reference, basis), rollout

    return learn_feedforward(kept.reference, evaluate, cal.config.learning,
                             cal.params.drive.omega_max, cal.params.steering.max_angle,
                             start=(_learning_residual(cal, kept, kept.reference, basis), kept))


def _learning_info(cal: _Calibration, learned: LearnedFeedforward | None) -> dict[str, Any]:
    """Step 4b's record: the objective before and after, the weights, every improvement."""
    if learned is None:
        return {"enabled": False}
    # A start that acceptance refuses for its speed has an infinite residual: JSON null.
    return json_ready({
        "enabled": True, "improved": learned.improved, "rollouts": learned.rollouts,
        "bases": int(cal.config.learning.bases), "objective_start": learned.start_objective,
        "objective": learned.objective, "residual_start": learned.start_residual.tolist(),
        "residual": learned.residual.tolist(), "weights": learned.weights.tolist(),
        "history": [dataclasses.asdict(step) for step in learned.history]})


def _iterate(cal: _Calibration, guide: GuideOutcome, first: _Rollout
             ) -> tuple[_Rollout, int, list[dict[str, Any]]]:
    """Step 4: (the best rollout, its iteration, the history of every iteration).

    Moves the optimiser's target against the miss of the last rollout (a fixed-point
    iteration on the terminal state; the guide is deterministic, so every rollout starts
    from the same switch state and only the reference differs)."""
    acc, it_cfg, target = cal.config.acceptance, cal.config.iteration, cal.target
    history: list[dict[str, Any]] = [{"iteration": 0, "reference_target": target.tolist(),
                                      "terminal_state": first.terminal.tolist(),
                                      "terminal_error": first.terminal_error}]
    best, best_k, last = first, 0, first
    reference_target = target.copy()
    for k in range(1, it_cfg.count + 1):
        if _rank(best, acc) <= (False, it_cfg.good_enough):
            break  # near enough: another re-solve costs more than it can gain
        shift = it_cfg.gain * (last.terminal - target)
        candidate, reference, sol, why = _resolve_backtracking(cal, reference_target, shift,
                                                               last)
        entry: dict[str, Any] = {"iteration": k, "reference_target": candidate.tolist()}
        history.append(entry)
        entry["trajopt"] = {"status": sol.status, "T_opt": sol.T, "cost": sol.cost,
                            "iterations": sol.iterations, "solve_time_s": sol.solve_time_s}
        if reference is None:
            entry["failed"] = f"trajopt: {why}"
            break
        reference_target = candidate
        try:
            last = _rollout(reference, guide, cal.direction, cal.params, cal.config,
                            cal.design)
        except (GuideTimeout, SimulationError, _TrackingFailed) as exc:
            entry["failed"] = f"rollout: {exc}"
            break
        entry.update(terminal_state=last.terminal.tolist(),
                     terminal_error=last.terminal_error)
        if _rank(last, acc) < _rank(best, acc):
            best, best_k = last, k
    return best, best_k, history


def _resolve_backtracking(cal: _Calibration, reference_target: np.ndarray, shift: np.ndarray,
                          last: _Rollout
                          ) -> tuple[np.ndarray, Primitive | None, OcpSolution, str]:
    """(the last target tried, its re-solved reference or None, the solution, why not).

    A shifted target the model cannot reach in steady drift makes the re-solve infeasible:
    the step is halved until it is feasible (BACKTRACKS times at most)."""
    for _ in range(BACKTRACKS + 1):
        candidate = reference_target - shift
        reference, sol, why = _resolve(cal.ideal, candidate, cal.design, last.reference,
                                       start=last.reached)
        if reference is not None:
            break
        shift = shift / 2
    return candidate, reference, sol, why


def _reference_info(best: _Rollout, best_k: int, history: list[dict[str, Any]]
                    ) -> dict[str, Any]:
    """What the kept rollout tracked: the ideal, or the re-solve of iteration ``best_k``."""
    if best_k == 0:
        return {"kind": "ideal"}
    ref = best.reference.info
    return {"kind": "re-solved", "iteration": best_k,
            "target": history[best_k]["reference_target"],
            **{key: ref[key] for key in ("T_opt", "cost", "status", "N",
                                         "knots_X", "knots_U", "input_hold")}}


def _attempt_info(cal: _Calibration, first: _Rollout, best: _Rollout, best_k: int,
                  history: list[dict[str, Any]], dist0: float, gap: float) -> dict[str, Any]:
    """The diagnostics of one attempt (guide, switch, tracking, iteration), in the order
    the calibration record lists them (``dist0``: scaled distance of the switch state;
    ``gap``: the kept rollout's landing gap, m)."""
    guide, statuses, grid = best.guide, best.statuses, cal.grid
    acc, it_cfg, tracking = cal.config.acceptance, cal.config.iteration, cal.config.tracking
    reached = best.reached
    err = np.array([(s.e_r, s.e_beta, s.e_V) for s in statuses])
    reference_info = _reference_info(best, best_k, history)
    return dict(
        guide_radius=guide.radius,
        guide_beta=abs(float(grid[1])) if guide.beta is None else guide.beta,
        drift_state=None if guide.drift_state is None else guide.drift_state.tolist(),
        drift_distance=guide.drift_distance,
        drift_settled=guide.drift_settled,
        approach=None if guide.approach is None else {
            "T_opt": guide.approach.info.get("T_opt"), "knots_X": guide.approach.info.get(
                "knots_X"), "knots_U": guide.approach.info.get("knots_U")},
        approach_history=guide.approach_history,
        **({"guide_rescue": guide.rescue} if guide.rescue else {}),
        reached_gap=(reached - grid).tolist(),
        switch_time_s=guide.switch_step * guide.sim.control_dt,
        reached_state=reached.tolist(),
        distance_from_grid=dist0,
        terminal_state=best.terminal.tolist(),
        terminal_error=best.terminal_error,
        target=cal.target.tolist(),
        tolerance=acc.tolerance,
        tracking_rms=np.sqrt(np.mean(err ** 2, axis=0)).tolist(),  # (r, |beta|, V) errors
        saturation_fraction=[float(np.mean([s.delta_saturated for s in statuses])),
                             float(np.mean([s.omega_saturated for s in statuses]))],
        ideal_displacement=list(cal.ideal.displacement),
        landing_gap=gap,
        path_deviation=path_deviation(_real_primitive(cal, best), cal.ideal),
        gains=[tracking.k_V, tracking.k_beta, tracking.k_r, tracking.feedforward_advance],
        iteration={"iterations": it_cfg.count, "gain": it_cfg.gain, "chosen": best_k,
                   "first_terminal_error": first.terminal_error, "history": history},
        reference=reference_info,
    )


def _verdict(cal: _Calibration, first: _Rollout, best: _Rollout, best_k: int,
             resolves: int, dist0: float, gap: float) -> tuple[bool, str]:
    """Step 5: (accepted, why) for the kept rollout (``dist0``: scaled distance of its
    switch state from the grid point; ``resolves``: re-solves tried; ``gap``: its landing
    gap, m)."""
    acc, term, slowest = cal.config.acceptance, best.terminal_error, best.min_speed
    # A start this far from its grid point is another grid point's primitive: the library
    # refuses it (its MAX_GRID_GAP), so calibration does not accept it.
    far = dist0 > MAX_GRID_GAP
    lands = abs(gap) <= acc.landing_gap_max
    accepted = term <= acc.tolerance and slowest >= acc.min_speed and lands and not far
    chosen = (f" (rollout {best_k} of {resolves} re-solves; first rollout "
              f"{first.terminal_error:.3f})" if cal.config.iteration.count else "")
    if far:
        reason = (f"the guide reached a state {dist0:.2f} (scaled) from the grid point, more "
                  f"than a primitive may start from it ({MAX_GRID_GAP:g}; reached "
                  f"{np.round(best.reached, 3).tolist()})")
    elif accepted:
        reason = (f"accepted: terminal error {term:.3f} <= {acc.tolerance:g}, landing gap "
                  f"{gap:+.3f} m{chosen}")
    elif term > acc.tolerance:
        reason = (f"terminal error {term:.3f} > tolerance {acc.tolerance:g}{chosen} "
                  f"(terminal state {np.round(best.terminal, 3).tolist()}, "
                  f"target {cal.target.tolist()})")
    elif slowest < acc.min_speed:
        reason = (f"speed fell to {slowest:.2f} m/s < min_speed {acc.min_speed:g}{chosen} "
                  f"(terminal error {term:.3f})")
    else:
        reason = (f"landing gap {gap:+.3f} m beyond landing_gap_max {acc.landing_gap_max:g} m"
                  f"{chosen} (terminal error {term:.3f})")
    return accepted, reason


def _attempt_rank(res: CalibrationResult, min_speed: float) -> tuple[bool, bool, float]:
    """Order of rejected attempts: a start the library takes, a kept speed, then the
    smallest terminal error."""
    far = res.distance_from_grid is None or res.distance_from_grid > MAX_GRID_GAP
    slow = float(res.info.get("min_speed", 0.0)) < min_speed
    term = math.inf if res.terminal_error is None else res.terminal_error
    return (far, slow, term)


# --------------------------------------------------------------------------------------------
# Many primitives in parallel
# --------------------------------------------------------------------------------------------


def _calibrate_job(job: tuple[int, Primitive, Params, CalibrationConfig, int, Design | None]
                   ) -> tuple[int, CalibrationResult]:
    index, ideal, params, config, seed, design = job
    try:
        return index, calibrate_primitive(ideal, params, config, seed, design)
    except Exception as exc:  # noqa: BLE001 - a worker must report, not die, on any failure
        if interrupts.is_interrupt(exc):  # e.g. a SystemError out of CasADi while interrupted:
            # not a result (a "crashed" record would be kept by a resumed run)
            raise interrupts.interrupt(f"interrupted ({type(exc).__name__})") from None
        return index, CalibrationResult(tuple(ideal.grid_point), ideal.direction, False,
                                        f"calibration crashed: {type(exc).__name__}: {exc}",
                                        None, None, None, None, 0.0)


def _ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def calibrate_many(ideals: Iterable[Primitive], workers: int = 2,
                   on_result: Callable[[CalibrationResult], None] | None = None, *,
                   params: Params | None = None, config: CalibrationConfig | None = None,
                   seed: int = 0, progress: bool = True,
                   design: Design | None = None) -> list[CalibrationResult]:
    """Calibrate ``ideals`` in ``workers`` processes; results in input order (``design``: see
    :func:`calibrate_primitive`; each worker builds its optimiser once).

    ``on_result`` is called in the calling process as each primitive finishes (in completion
    order), so the caller can save it atomically and resume later by skipping those already
    saved (each call of ``on_result`` runs whole: an interrupt waits for it to return). Every
    primitive uses the same ``seed`` (each run is independent and deterministic).
    Workers are *spawned* (fresh interpreters: no forked MuJoCo/CasADi state), so a calling
    script needs the usual ``if __name__ == "__main__":`` guard. A primitive whose calibration
    raises is returned as rejected ("calibration crashed: ..."), never lost.
    """
    ideals = list(ideals)
    params = params if params is not None else load_params()
    config = config if config is not None else load_calibration_config()
    if design is None:
        design = Design.packaged(params)  # read once here, not per worker
    jobs = [(i, p, params, config, seed, design) for i, p in enumerate(ideals)]
    results: list[CalibrationResult | None] = [None] * len(jobs)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), desc="calibration", unit="prim")

    def collect(item: tuple[int, CalibrationResult]) -> None:
        index, res = item
        results[index] = res
        if on_result is not None:
            with interrupts.deferred():  # what the caller saves of one result is saved whole
                on_result(res)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(accepted=sum(1 for r in results if r is not None and r.accepted))

    try:
        if workers <= 1 or len(jobs) <= 1:
            for job in jobs:
                collect(_calibrate_job(job))
        else:
            # spawn: MuJoCo and CasADi state must not be forked into the workers. They ignore
            # SIGINT (a terminal's Ctrl-C reaches them too): this process stops them, and
            # leaving the with block on an interrupt terminates them at once.
            with mp.get_context("spawn").Pool(min(workers, len(jobs)),
                                              initializer=_ignore_sigint) as pool:
                for item in pool.imap_unordered(_calibrate_job, jobs):
                    collect(item)
    finally:
        if bar is not None:
            bar.close()
    return [r for r in results if r is not None]
