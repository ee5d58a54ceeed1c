"""A library that learns from the car it drives (``mjdrift run ... --adapt``).

The planner (:class:`~mjdrift.control.planner.PlannerDriver`) calls the hooks of an
:class:`Adapter` when one is attached (:func:`attach`); without one nothing changes.
docs/adaptation.md has the measurements behind every rule.

0. **Grip similarity** (:meth:`Adapter.observe`, :class:`AdaptiveLookup`; with ``params.toml
   [planner] grip_similarity``): the car's grip over the library's design, g
   (:class:`~mjdrift.control.grip.GripEstimate`), and the library used through the similarity
   of drifts on the same circles (:mod:`mjdrift.datadriven.similarity`): queries
   (r / sqrt(g), beta, V / sqrt(g)); the tracked reference resampled to 1/sqrt(g) of its
   duration with r, V, omega x sqrt(g); predicted T / sqrt(g), terminal (r, V) x sqrt(g),
   displacement unchanged.
1. **Record** (:meth:`Adapter.on_switch`, :meth:`Adapter.on_step`): every executed inertia
   drift, from the state the controller sees (the estimator's under sensing; never the
   simulator's truth): the reduced state (r rad/s, beta rad, V m/s) and the command
   (omega rad/s, delta rad) of every control step from the switch to the hand-over, the pose
   (x, y m, psi rad, world frame) for the body-frame displacement, the query state the
   prediction was made from and the pose it was made at (one step before the switch with
   ``switch_at_minimum``).
2. **Admit** (:meth:`Adapter.on_handover` queues, :meth:`Adapter.work` runs): the recorded
   flip becomes a candidate real :class:`~mjdrift.primitives.primitive.Primitive`; it joins
   the overlay (:mod:`mjdrift.primitives.overlay`) as a primitive of its cell (the library
   primitive whose initial state is nearest to the start's similar state, scaled metric) when
   it passes the library's acceptance test (``calibration.toml [acceptance]``: terminal error
   against the library's target drift on this car, (r, V) x sqrt(g), <= ``tolerance``
   (scaled), |landing gap| on the target's touching circles <= ``landing_gap_max``, start
   within the library's grid gap; speed >= ``adaptation.toml [admission] min_speed``) and the
   library's content checks.
3. **Look up with the overlay** (:class:`AdaptiveLookup`, the planner's primitive set while
   adapting). The prediction of a query q (T, dx_b, dy_b, dpsi, terminal r, beta, V) is the
   library's plus a correction from the admitted flips::

       c(q) = sum_j w_j k_j(q) (y_j - p_j) / (prior_weight + sum_j w_j k_j(q))

   y_j: flip j's outcome (its end pose in the body frame of the pose the switch was predicted
   from); p_j: the library's prediction at the query it was switched from;
   w_j = forgetting^(number of newer flips of its cell) (at most ``cap`` flips per cell kept);
   k_j(q) = exp(-d^2 / 2) with d the scaled distance (primitive.toml [scale]) from q to that
   query: the car's own recent flips dominate where they were driven, the library elsewhere.
   The tracked reference is averaged with the same shares, sample for sample from the
   switch: the library's trajectory (table blend, through the grip similarity) plus
   ``trajectory_gain`` x sum_j share_j (tau_j - tau), over the flips that landed within
   ``trajectory_gap_max`` (a flip that landed wider corrects the prediction only: tracking
   it would repeat its miss). A new flip updates only its direction's arrays (one job).
4. **Misses correct the next attempt** (:func:`correction_step`): a wheel-speed offset per
   direction (rad/s) added to the tracked reference's feedforward, moved after each flip
   against its landing gap (half the secant step, or ``-gain * gap``), clipped to
   ``step_max`` per flip and ``offset_max``; nothing within ``deadband`` or beyond
   ``outlier_gap``; back to the previous offset when the gap grew, to the last admitted
   flip's offset after a flip that is no valid primitive. One flip moves it by at most
   ``step_max``, and a flip is admitted only if it passes acceptance, so one bad flip cannot
   poison the overlay or the correction.

Bookkeeping runs as jobs, ``jobs_per_step`` per control step outside the inertia drift (each a
fraction of a millisecond), so no control step waits for a whole update.
Settings: ``mjdrift/config/adaptation.toml``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.ndimage import uniform_filter1d

from mjdrift.control.grip import GripEstimate, target_lateral_acceleration
from mjdrift.control.landing_bias import LandingBias
from mjdrift.datadriven.reference import Prediction, _linear_prediction
from mjdrift.datadriven.similarity import GripSimilarity, trajectory_for_car
from mjdrift.geometry import wrap_angle
from mjdrift.params import CONFIG_DIR, GripParams, ParameterError, load_sections, read_toml
from mjdrift.primitives import library as lib
from mjdrift.primitives.overlay import Overlay, OverlayEntry, manifest_sha256
from mjdrift.primitives.primitive import DIRECTIONS, Primitive
from mjdrift.primitives.target import (
    library_target,
    load_primitive_target,
    scaled_distance,
    target_for,
    target_radius,
)

__all__ = ["ADAPTATION_FILE", "AdaptationConfig", "load_adaptation_config", "Acceptance",
           "Verdict", "judge", "flip_weights", "correction_step", "AdaptiveLookup", "Adapter",
           "attach"]

ADAPTATION_FILE = CONFIG_DIR / "adaptation.toml"
CALIBRATION_FILE = CONFIG_DIR / "calibration.toml"
_ROW = ("T", "dx_b", "dy_b", "dpsi", "r_end", "beta_end", "V_end")  # a prediction's outcome


# --- settings --------------------------------------------------------------------------------


@dataclass(frozen=True)
class AdmissionSettings:
    """``[admission]``: the speed floor of an admitted flip (the rest of the test is the
    library's, calibration.toml [acceptance])."""

    min_speed: float  # m/s

    def validate(self, where: str) -> None:
        if not (math.isfinite(self.min_speed) and self.min_speed >= 0):
            raise ParameterError(f"{where}.min_speed: must be a number >= 0 m/s, got "
                                 f"{self.min_speed}")


@dataclass(frozen=True)
class LookupSettings:
    """``[lookup]``: how the flips of a cell weigh against the library (module doc, step 3)."""

    prior_weight: float  # the library's weight against one fresh flip
    forgetting: float  # weight factor per newer flip of the same cell, (0, 1]
    cap: float  # flips kept per cell (a whole number >= 1)
    trajectory_gain: float  # share of the flips' weight in the tracked trajectory, [0, 1]
    trajectory_gap_max: float  # m, |landing gap| of a flip whose trajectory is averaged in
    trajectory_smoothing: float  # s, moving average of the flips' part of the reference

    def validate(self, where: str) -> None:
        if not self.prior_weight > 0:
            raise ParameterError(f"{where}.prior_weight: must be > 0, got {self.prior_weight}")
        if not 0 <= self.trajectory_smoothing <= 1:
            raise ParameterError(f"{where}.trajectory_smoothing: must be in [0, 1] s, got "
                                 f"{self.trajectory_smoothing}")
        if not 0 <= self.trajectory_gain <= 1:
            raise ParameterError(f"{where}.trajectory_gain: must be in [0, 1], got "
                                 f"{self.trajectory_gain}")
        if not 0 < self.forgetting <= 1:
            raise ParameterError(f"{where}.forgetting: must be in (0, 1], got "
                                 f"{self.forgetting}")
        if self.cap != int(self.cap) or not 1 <= self.cap <= 100:
            raise ParameterError(f"{where}.cap: must be a whole number in [1, 100], got "
                                 f"{self.cap}")


@dataclass(frozen=True)
class CorrectionSettings:
    """``[correction]``: the wheel-speed offset learned from the landing gaps (step 4)."""

    gain: float  # rad/s per m of landing gap
    step_max: float  # rad/s, largest change from one flip
    offset_max: float  # rad/s, |offset| limit
    outlier_gap: float  # m, a flip with a larger |gap| changes nothing
    deadband: float  # m, a flip with a smaller |gap| changes nothing

    def validate(self, where: str) -> None:
        for name in ("gain", "step_max", "offset_max", "outlier_gap", "deadband"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ParameterError(f"{where}.{name}: must be a number >= 0, got {value}")


@dataclass(frozen=True)
class BudgetSettings:
    """``[budget]``: bookkeeping jobs per control step."""

    jobs_per_step: float

    def validate(self, where: str) -> None:
        if self.jobs_per_step != int(self.jobs_per_step) or not 1 <= self.jobs_per_step <= 10:
            raise ParameterError(f"{where}.jobs_per_step: must be a whole number in [1, 10], "
                                 f"got {self.jobs_per_step}")


@dataclass(frozen=True)
class AdaptationConfig:
    """Everything in ``adaptation.toml``."""

    admission: AdmissionSettings
    lookup: LookupSettings
    correction: CorrectionSettings
    budget: BudgetSettings
    source: str = "<memory>"

    def as_dict(self) -> dict[str, Any]:
        return {"admission": dataclasses.asdict(self.admission),
                "lookup": dataclasses.asdict(self.lookup),
                "correction": dataclasses.asdict(self.correction),
                "budget": dataclasses.asdict(self.budget), "source": self.source}


def load_adaptation_config(path: str | Path | None = None) -> AdaptationConfig:
    """Read and check ``adaptation.toml`` (default: the packaged one); ParameterError."""
    path = Path(path) if path is not None else ADAPTATION_FILE
    sections = load_sections(path, {"admission": AdmissionSettings,
                                    "lookup": LookupSettings,
                                    "correction": CorrectionSettings,
                                    "budget": BudgetSettings})
    return AdaptationConfig(sections["admission"], sections["lookup"],
                            sections["correction"], sections["budget"], str(path))


# --- admission -------------------------------------------------------------------------------


@dataclass(frozen=True)
class Acceptance:
    """The library's acceptance test as an overlay applies it: ``calibration.toml
    [acceptance]`` (tolerance scaled, min_speed m/s, landing_gap_max m) with the library's
    design target (ccw_to_cw r rad/s, beta rad, V m/s), distance scales and circle radius (m)."""

    tolerance: float
    min_speed: float
    landing_gap_max: float
    target: tuple[float, float, float]
    scale: tuple[float, float, float]
    radius: float

    @classmethod
    def of_library(cls, provenance: dict[str, Any], min_speed: float | None = None,
                   calibration_file: str | Path | None = None) -> Acceptance:
        """From the library's provenance (its recorded design target and scales; else
        primitive.toml's) and calibration.toml [acceptance] (``min_speed``, m/s, replaces
        its speed floor: adaptation.toml [admission])."""
        path = Path(calibration_file) if calibration_file is not None else CALIBRATION_FILE
        try:
            acc = read_toml(path)["acceptance"]
            values = [float(acc[k]) for k in ("tolerance", "min_speed", "landing_gap_max")]
        except (KeyError, TypeError, ValueError) as exc:
            raise ParameterError(f"{path}[acceptance]: {exc}") from None
        if min_speed is not None:
            values[1] = float(min_speed)
        target = library_target(provenance)
        scale = lib.recorded_metric(provenance) or load_primitive_target().scale
        return cls(*values, target, tuple(scale), target_radius(target))  # type: ignore[arg-type]


@dataclass(frozen=True)
class Verdict:
    """What the acceptance test says of one recorded flip."""

    admitted: bool
    reason: str
    landing_gap: float  # m, > 0 outside the next circle
    terminal_error: float  # scaled distance of the end state from the target drift
    min_speed: float  # m/s


def judge(prim: Primitive, acc: Acceptance, cell_distance: float,
          limits: lib.ContentLimits | None = None, grip: float = 1.0) -> Verdict:
    """Admit ``prim`` (a recorded flip) as :func:`calibration._verdict` accepts a rollout:
    terminal error, speed, landing gap, a start within the library's grid gap
    (``cell_distance``, scaled, from its cell's grid point), and the library's content checks
    (``limits``; None: skipped). The terminal error is measured against the library's target
    drift on a car of grip ratio ``grip``: (r, V) x sqrt(grip), the target the car's own
    calibrated library has (friction_0.8: V_t 1.6996 = 1.9 sqrt(0.8))."""
    gap = prim.landing_gap(acc.radius)
    k = math.sqrt(grip)
    r_t, b_t, v_t = acc.target
    term = scaled_distance(prim.terminal_state,
                           target_for(prim.direction, (r_t * k, b_t, v_t * k)), acc.scale)
    slowest = float(prim.tau[:, 2].min())
    if not math.isfinite(gap):
        return Verdict(False, "landing gap not finite", gap, term, slowest)
    if term > acc.tolerance:
        reason = f"terminal error {term:.3f} > tolerance {acc.tolerance:g}"
    elif slowest < acc.min_speed:
        reason = f"speed fell to {slowest:.2f} m/s < min_speed {acc.min_speed:g}"
    elif abs(gap) > acc.landing_gap_max:
        reason = f"landing gap {gap:+.3f} m beyond landing_gap_max {acc.landing_gap_max:g} m"
    elif cell_distance > lib.MAX_GRID_GAP:
        reason = (f"start {cell_distance:.2f} (scaled) from its cell, beyond the library's "
                  f"{lib.MAX_GRID_GAP:g}")
    else:
        reason = ""
    if not reason and limits is not None:
        try:
            lib.check_primitive(prim, limits)
        except lib.LibraryError as exc:
            reason = f"refused by the library's checks: {exc}"
    if reason:
        return Verdict(False, reason, gap, term, slowest)
    return Verdict(True, f"admitted: terminal error {term:.3f}, landing gap {gap:+.3f} m",
                   gap, term, slowest)


def flip_weights(count: int, forgetting: float) -> np.ndarray:
    """Weights of a cell's ``count`` flips, oldest first: forgetting^(newer flips)."""
    return forgetting ** np.arange(count - 1, -1, -1, dtype=float)


@dataclass
class CorrectionState:
    """The wheel-speed correction of one direction: the offset (rad/s) the next flip is
    driven with, the gain scale (halved on every step back) and the previous flip's
    (offset, gap m)."""

    offset: float = 0.0
    gain_scale: float = 1.0
    previous: tuple[float, float] | None = None
    good: float | None = None  # the last offset whose flip passed the acceptance test


def correction_step(state: CorrectionState, gap: float, settings: CorrectionSettings,
                    valid: bool = True) -> CorrectionState:
    """The correction after a flip driven with ``state.offset`` that landed ``gap`` m from
    the next circle (module doc, step 4): nothing for a non-finite gap, one beyond
    ``outlier_gap`` or within ``deadband``; back to the previous offset (gain halved) when
    |gap| grew by more than the deadband since the offset moved; else a step against the gap:
    half the secant step ``-gap / slope`` when the last two flips give a slope of the
    expected sign (d gap / d offset > 0), ``-gain * gap`` otherwise, clipped to ``step_max``
    and the offset to ``offset_max``. A flip that is no valid primitive (``valid`` false:
    refused by the acceptance test for anything but its landing gap) says the offset has left
    the region where flips are flips: back to the last offset whose flip was admitted (or
    unchanged before any), gain halved."""
    if not math.isfinite(gap) or abs(gap) > settings.outlier_gap:
        return state
    good = state.good
    if not valid:
        back = good if good is not None else state.offset
        return CorrectionState(back, 0.5 * state.gain_scale, None, good)
    good = state.offset
    prev = state.previous
    if (prev is not None and prev[0] != state.offset
            and abs(gap) > abs(prev[1]) + settings.deadband):
        return CorrectionState(prev[0], 0.5 * state.gain_scale, None, good)
    here = (state.offset, gap)
    if abs(gap) <= settings.deadband:
        return CorrectionState(state.offset, state.gain_scale, here, good)
    step = -settings.gain * state.gain_scale * gap
    if prev is not None and prev[0] != state.offset:
        slope = (gap - prev[1]) / (state.offset - prev[0])  # m per rad/s
        if slope > 0:
            step = -0.5 * gap / slope
    step = min(max(step, -settings.step_max), settings.step_max)
    offset = min(max(state.offset + step, -settings.offset_max), settings.offset_max)
    return CorrectionState(offset, state.gain_scale, here, good)


# --- the lookup ------------------------------------------------------------------------------


class AdaptiveLookup(GripSimilarity):
    """The planner's primitive set while adapting: the library's
    (:class:`~mjdrift.datadriven.reference.PrimitiveSet`, unchanged) with the overlay's
    correction on every prediction (module doc, step 3), its flips averaged into every
    tracked reference (step 3) and the wheel-speed offset on every reference (step 4).
    Everything else is the library set's, seen through the grip similarity with the current
    ratio (also for a reference: the recorded flips' kernel is centred on the car's state)."""

    def __init__(self, base, scale: tuple[float, float, float]):
        super().__init__(base)
        self._scale = tuple(float(v) for v in scale)
        # Per direction: flip queries (n, 3), forgetting weights (n,), residual rows (n, 7).
        self._queries: dict[str, np.ndarray] = {d: np.zeros((0, 3)) for d in DIRECTIONS}
        self._weights: dict[str, np.ndarray] = {d: np.zeros(0) for d in DIRECTIONS}
        self._residuals: dict[str, np.ndarray] = {d: np.zeros((0, 7)) for d in DIRECTIONS}
        # Per direction, row for row with the queries: the flips' recorded (r, beta, V, omega,
        # delta) per control step, their own wheel-speed offset taken out.
        self._taus: dict[str, list[np.ndarray | None]] = {d: [] for d in DIRECTIONS}
        self.prior_weight = 1.0
        self.trajectory_gain = 0.0  # share of the flips' weight in the tracked reference
        self.last_share = 0.0  # gain x the flips' total share in the last reference averaged
        self.smoothing_steps = 1  # control steps of the moving average of the flips' part
        self.offset = {d: 0.0 for d in DIRECTIONS}  # rad/s, added to the feedforward

    def library_prediction(self, direction: str, state) -> Prediction:
        """The library's own prediction (the linear averages of its weights) for the car's
        ``state``, through the grip similarity."""
        pred = _linear_prediction(self.base, direction, self.library_state(state),
                                  record_query=self.base.method == "table")
        return self.prediction_for_car(pred)

    def set_flips(self, direction: str, queries: np.ndarray, weights: np.ndarray,
                  residuals: np.ndarray, prior_weight: float,
                  taus: list[np.ndarray | None] | None = None,
                  trajectory_gain: float = 0.0, smoothing_steps: int = 1) -> None:
        """Replace ``direction``'s correction data (one job: arrays built beforehand);
        ``taus``, row for row with ``queries``: the flips' trajectories (without their
        wheel-speed offset) for the tracked reference's average."""
        self._queries[direction] = np.asarray(queries, float).reshape(-1, 3)
        self._weights[direction] = np.asarray(weights, float).reshape(-1)
        self._residuals[direction] = np.asarray(residuals, float).reshape(-1, 7)
        self._taus[direction] = list(taus) if taus is not None else []
        self.prior_weight = float(prior_weight)
        self.trajectory_gain = float(trajectory_gain)
        self.smoothing_steps = max(1, int(smoothing_steps))

    def _shares(self, direction: str, state) -> np.ndarray | None:
        """w_j k_j(q) / (prior_weight + sum_j w_j k_j(q)) of every flip of ``direction`` at
        the car's ``state`` (module doc, step 3), None without flips or weight."""
        queries = self._queries[direction]
        if not len(queries):
            return None
        q = np.asarray(state, float)
        d2 = (((queries - q) / self._scale) ** 2).sum(axis=1)
        w = self._weights[direction] * np.exp(-0.5 * d2)
        total = float(w.sum())
        if total <= 0.0:
            return None
        return w / (self.prior_weight + total)

    def correction(self, direction: str, state) -> np.ndarray | None:
        """c(q) of the module doc (7 values: T samples, m, m, rad, rad/s, rad, m/s), or None
        without flips in ``direction``."""
        shares = self._shares(direction, state)
        if shares is None:
            return None
        return shares @ self._residuals[direction]

    def _averaged(self, direction: str, state, tau: np.ndarray) -> np.ndarray:
        """``tau`` (the library's reference for the car, n x 5) averaged with the flips
        driven near ``state``, sample for sample from the switch: tau + gain x
        sum_j share_j (tau_j - tau), each flip's difference held at its last sample beyond
        its hand-over (the tail the late hand-over rarely reaches), the flips' part smoothed
        over ``smoothing_steps`` control steps (centred moving average). The same shares as
        the prediction's correction, so the reference tracked is the one whose outcome the
        planner predicted."""
        self.last_share = 0.0
        shares = self._shares(direction, state)
        taus = self._taus[direction]
        if shares is None or not taus or self.trajectory_gain == 0.0:
            return tau
        n = len(tau)
        total = np.zeros_like(tau)
        for share, flip in zip(shares, taus, strict=True):
            if flip is None or share < 1e-4:  # landed wide, or far from the state
                continue
            self.last_share += self.trajectory_gain * float(share)
            m = min(n, len(flip))
            diff = flip[:m] - tau[:m]
            total[:m] += (self.trajectory_gain * share) * diff
            if m < n:
                total[m:] += (self.trajectory_gain * share) * diff[-1]
        if self.smoothing_steps > 1:  # the estimator's noise in the recorded flips
            total = uniform_filter1d(total, self.smoothing_steps, axis=0, mode="nearest")
        return tau + total

    def predict(self, direction: str, state) -> Prediction:
        pred = self.prediction_for_car(self.base.predict(direction, self.library_state(state)))
        c = self.correction(direction, state)
        if c is None:
            return pred
        T, dx, dy, dpsi, r, beta, v = c.tolist()
        d0, d1, d2 = pred.displacement
        t0, t1, t2 = pred.terminal.tolist()
        return dataclasses.replace(pred, T=max(2, int(round(pred.T + T))),
                                   displacement=(d0 + dx, d1 + dy, d2 + dpsi),
                                   terminal=np.array((t0 + r, t1 + beta, t2 + v)))

    def reference(self, direction: str, state, prediction: Prediction | None = None
                  ) -> Primitive:
        ref = self.base.reference(direction, self.library_state(state), prediction)
        self.last_share = 0.0
        offset, k = self.offset[direction], self._root
        # The car's state the switch's prediction was made from (the flips' kernel centre).
        query = getattr(prediction, "query", None)
        at = self.car_state(query) if query is not None else state
        if offset == 0.0 and k == 1.0 and self._shares(direction, at) is None:
            return ref
        tau = self._averaged(direction, at, trajectory_for_car(ref.tau, k))
        tau[:, 3] = np.clip(tau[:, 3] + offset, 0.0, self._omega_max)
        return dataclasses.replace(ref, tau=tau)

    _omega_max = math.inf  # set by the Adapter (params.toml [drive] omega_max)


# --- the recorder and the adapter ------------------------------------------------------------


@dataclass
class _Flip:
    """One inertia drift being recorded (controller's view, SI units, world frame poses)."""

    direction: str
    t_switch: float
    query: tuple[float, float, float]  # the state the prediction was made from
    predicted: tuple[float, ...]  # the library's prediction there (row of _ROW)
    omega_offset: float
    trajectory_share: float = 0.0  # the flips' share in the reference tracked (0: the library's)
    count: int = 0  # samples recorded so far into the adapter's buffers
    yaw_travel: float = 0.0
    record: dict | None = None
    origin: tuple[float, float, float] | None = None  # pose the switch was predicted from


class Adapter:
    """The online recorder, admission and lookup update of one run (module doc).

    ``lookup`` is the planner's primitive set while adapting; ``overlay`` the admitted flips
    (loaded from ``--overlay DIR`` or new); ``events`` one dict per recorded flip."""

    def __init__(self, primitives, library: lib.Library, config: AdaptationConfig,
                 overlay: Overlay, omega_max: float, run_info: dict[str, Any] | None = None,
                 acceptance: Acceptance | None = None, grip: GripParams | None = None):
        """``grip``: the estimate's settings (params.toml [grip]) with the grip similarity,
        None without it (``[planner] grip_similarity = false``)."""
        self.config = config
        self.library = library
        self.acceptance = acceptance or Acceptance.of_library(library.provenance,
                                                              config.admission.min_speed)
        self.lookup = AdaptiveLookup(primitives, self.acceptance.scale)
        self.lookup._omega_max = float(omega_max)
        self.overlay = overlay
        self.limits = lib.ContentLimits.current(None, lib.recorded_metric(library.provenance))
        self.events: list[dict[str, Any]] = []
        self.run_info = dict(run_info or {})
        self._jobs: deque = deque()
        self._flip: _Flip | None = None
        # Recording buffers of the flip under way (reused): 20 s at the control period.
        n = int(round(20.0 / self.limits.control_dt))
        self._rows = np.zeros((n, 5))  # r, beta, V, omega, delta
        self._poses = np.zeros((n, 3))  # x, y, psi
        self._cells = {d: np.array([p.grid_point for p in library.primitives(d)])
                       for d in DIRECTIONS}
        self._inits = {d: library.initial_states(d) for d in DIRECTIONS}
        self.admitted_here = 0
        self.job_ns: list[int] = []  # wall time of every bookkeeping job (ns)
        self.error: str | None = None  # what stopped the adaptation (a failed job)
        self.corrections = {d: CorrectionState() for d in DIRECTIONS}
        # The last two sustained-drift states seen (observe): with switch_at_minimum the
        # switch's prediction was made one step before the switch, from the earlier one.
        self._before = self._now = None
        self.predicted_one_step_early = True
        offsets = overlay.car.get("omega_offset") if isinstance(overlay.car, dict) else None
        for d in DIRECTIONS:  # an overlay's wheel-speed correction, clipped to this config's
            value = offsets.get(d) if isinstance(offsets, dict) else None
            if isinstance(value, int | float) and math.isfinite(value):
                limit = config.correction.offset_max
                self.corrections[d] = CorrectionState(min(max(float(value), -limit), limit))
                self.lookup.offset[d] = self.corrections[d].offset
        # The grip estimate (None: the library as it is), from an overlay's ratio if it has one.
        start = overlay.car.get("grip_ratio") if isinstance(overlay.car, dict) else None
        start = float(start) if isinstance(start, int | float) and math.isfinite(start) else None
        self.estimate = None if grip is None else GripEstimate(
            grip, target_lateral_acceleration(self.acceptance.target), self.limits.control_dt,
            start)
        if self.estimate is not None:
            self.lookup.set_grip(self.estimate.ratio)
        for d in DIRECTIONS:
            self._rebuild(d)

    # -- planner hooks -----------------------------------------------------------------------
    def on_switch(self, direction: str, reduced, prediction, mean, t: float) -> None:
        """An inertia drift starts (``reduced``: the state at the switch; ``prediction``: the
        lookup's prediction it switched on, whose ``query`` (table) is the library-side state
        of the similarity; ``mean``: the planner's filtered state, for the other methods)."""
        query = getattr(prediction, "query", None)
        if query is not None:
            q = self.lookup.car_state(query)
        else:
            q = tuple(float(v) for v in (mean if mean is not None else reduced))
        lib_pred = self.lookup.library_prediction(direction, q)
        row = (lib_pred.T, *lib_pred.displacement, *lib_pred.terminal.tolist())
        self._flip = _Flip(direction, float(t), q, tuple(float(v) for v in row),
                           self.lookup.offset[direction], self.lookup.last_share)
        origin = self._before if self.predicted_one_step_early else self._now
        if origin is not None:
            self._flip.origin = (float(origin[0]), float(origin[1]), float(origin[2]))

    def on_step(self, state, command, yaw_travel: float) -> None:
        """One control step of the inertia drift: the state the controller saw and the
        command (delta rad, omega rad/s) it sent."""
        flip = self._flip
        if flip is None or flip.count >= len(self._rows):
            return  # longer than the buffers (20 s): the flip is cut there
        x, y, psi, xdot, ydot, psidot = (state.tolist() if isinstance(state, np.ndarray)
                                         else [float(v) for v in state])
        beta = wrap_angle(math.atan2(ydot, xdot) - psi)
        delta, omega = command
        i = flip.count
        self._rows[i] = (psidot, beta, math.hypot(xdot, ydot), float(omega), float(delta))
        self._poses[i] = (x, y, psi)
        flip.count = i + 1
        flip.yaw_travel = float(yaw_travel)

    def on_handover(self, record: dict) -> None:
        """The inertia drift ended (``record``: the planner's transition record): queue its
        judgement (run by :meth:`work`)."""
        flip, self._flip = self._flip, None
        if flip is None or flip.count < 2:
            return
        flip.record = record
        # Copies of the filled rows (microseconds): the buffers serve the next flip.
        tau, poses = self._rows[:flip.count].copy(), self._poses[:flip.count].copy()
        self._jobs.append(lambda: self._make_candidate(flip, tau, poses))

    def observe(self, state, t: float) -> None:
        """A sustained-drift step (the state the controller saw, time s): the grip estimate
        (a few float operations); its time constant keeps it within a fraction of a per cent
        over an approach."""
        self._before, self._now = self._now, state
        if self.estimate is not None:
            self.lookup.set_grip(self.estimate.observe(state, t))

    @property
    def grip(self) -> float:
        return self.lookup.grip

    def work(self, state=None, t: float | None = None) -> None:
        """Each sustained-drift step: the grip estimate (:meth:`observe`) and the queued
        bookkeeping jobs allowed per control step."""
        if state is not None and t is not None:
            self.observe(state, t)
        for _ in range(int(self.config.budget.jobs_per_step)):
            if not self._jobs:
                return
            self._run(self._jobs.popleft())

    def _run(self, job) -> None:
        """One job; a failing one stops the adaptation (recorded in ``error``), never the
        car: the lookup then predicts as it last did, without further updates."""
        if self.error is not None:
            return
        t0 = time.perf_counter_ns()
        try:
            job()
            self.job_ns.append(time.perf_counter_ns() - t0)
        except Exception as exc:  # noqa: BLE001 - the control loop must go on
            self.error = f"{type(exc).__name__}: {exc}"
            self._jobs.clear()

    @property
    def idle(self) -> bool:
        return not self._jobs

    def finish(self) -> None:
        """Run every queued job (end of the run)."""
        while self._jobs:
            self._run(self._jobs.popleft())

    # -- jobs --------------------------------------------------------------------------------
    # Each job queues the next: candidate, verdict, correction, admission, lookup update
    # (each a fraction of a millisecond; measured in ``job_ns``).
    def _make_candidate(self, flip: _Flip, tau: np.ndarray, poses: np.ndarray) -> None:
        prim, cell, dist = self._candidate(flip, tau, poses)
        self._jobs.append(lambda: self._judge(flip, prim, cell, dist))

    def _candidate(self, flip: _Flip, tau: np.ndarray, poses: np.ndarray
                   ) -> tuple[Primitive, int, float]:
        """The recorded flip as a real primitive, its cell index and scaled distance."""
        x0, y0, psi0 = poses[0]
        dx, dy = poses[-1, 0] - x0, poses[-1, 1] - y0
        c, s = math.cos(psi0), math.sin(psi0)
        start = tau[0, :3]
        # The cell: the library grid point nearest to the start's similar state (grip).
        similar = np.asarray(self.lookup.library_state(start))
        dist = np.linalg.norm((self._cells[flip.direction] - similar)
                              / np.asarray(self.acceptance.scale), axis=1)
        cell = int(np.argmin(dist))
        prim = Primitive(
            direction=flip.direction, kind="real", dt=self.limits.control_dt, tau=tau,
            dx_b=float(c * dx + s * dy), dy_b=float(-s * dx + c * dy), dpsi=flip.yaw_travel,
            grid_point=tuple(float(v) for v in start),
            info={"adaptation": {
                "cell": [float(v) for v in self._cells[flip.direction][cell]],
                "query": list(flip.query), "library_prediction": list(flip.predicted),
                "omega_offset": flip.omega_offset, "t_switch": flip.t_switch,
                "outcome": self._outcome(flip, tau, poses),
                "run": self.run_info}})
        return prim, cell, float(dist[cell])

    def _outcome(self, flip: _Flip, tau: np.ndarray, poses: np.ndarray) -> list[float]:
        """What the switch's prediction should have said (row of _ROW): the flip's T and
        terminal state, and its end pose in the body frame of the pose the prediction was made
        from (one control step before the switch with switch_at_minimum: the car moves on by
        V dt and turns by r dt meanwhile, which over a 2.8 m flip moves the end by ~5 cm)."""
        x0, y0, psi0 = flip.origin if flip.origin is not None else poses[0]
        dx, dy = poses[-1, 0] - x0, poses[-1, 1] - y0
        c, s = math.cos(psi0), math.sin(psi0)
        dpsi = flip.yaw_travel + wrap_angle(float(poses[0, 2]) - psi0)
        return [float(len(tau)), float(c * dx + s * dy), float(-s * dx + c * dy), float(dpsi),
                *(float(v) for v in tau[-1, :3])]

    def _judge(self, flip: _Flip, prim: Primitive, cell: int, dist: float) -> None:
        verdict = judge(prim, self.acceptance, dist, self.limits, self.grip)
        self._jobs.append(lambda: self._correct(flip, prim, cell, verdict))

    def _correct(self, flip: _Flip, prim: Primitive, cell: int, verdict: Verdict) -> None:
        d = flip.direction
        before = self.lookup.offset[d]
        valid = verdict.admitted or verdict.reason.startswith("landing gap")
        self.corrections[d] = correction_step(self.corrections[d], verdict.landing_gap,
                                              self.config.correction, valid)
        self.lookup.offset[d] = self.corrections[d].offset
        event = {"t_switch": flip.t_switch, "direction": d,
                 "cell": [float(v) for v in self._cells[d][cell]],
                 "landing_gap": verdict.landing_gap, "terminal_error": verdict.terminal_error,
                 "min_speed": verdict.min_speed, "admitted": verdict.admitted,
                 "reason": verdict.reason, "omega_offset": before, "grip": self.grip,
                 "omega_offset_next": self.lookup.offset[d], "samples": prim.T,
                 "trajectory_share": flip.trajectory_share}
        self.events.append(event)
        if flip.record is not None:
            flip.record["adaptation"] = {k: event[k] for k in (
                "landing_gap", "admitted", "omega_offset", "omega_offset_next",
                "trajectory_share")}
        if verdict.admitted:
            self._jobs.append(lambda: self._admit(prim, cell, verdict.landing_gap))

    def _admit(self, prim: Primitive, cell: int, landing_gap: float) -> None:
        d = prim.direction
        key = tuple(float(v) for v in self._cells[d][cell])
        seq = self.overlay.next_seq()
        info = dict(prim.info)
        info["adaptation"] = dict(info["adaptation"], seq=seq, landing_gap=float(landing_gap))
        prim = dataclasses.replace(prim, info=info)
        self.overlay.entries.append(OverlayEntry(prim, key, seq))
        kept = self.overlay.of_cell(d, key)
        cap = int(self.config.lookup.cap)
        dropped = {e.seq for e in kept[:-cap]} if len(kept) > cap else set()
        if dropped:
            self.overlay.entries = [e for e in self.overlay.entries if e.seq not in dropped]
        self.admitted_here += 1
        self._jobs.append(lambda: self._rebuild(d))

    def _rebuild(self, direction: str) -> None:
        """Recompute ``direction``'s correction arrays and averaged trajectories from the
        overlay (one job)."""
        lk = self.config.lookup
        queries, weights, residuals, taus = [], [], [], []
        cells = {e.cell for e in self.overlay.entries if e.direction == direction}
        for cell in sorted(cells):
            entries = self.overlay.of_cell(direction, cell)[-int(lk.cap):]
            w = flip_weights(len(entries), lk.forgetting)
            for entry, wj in zip(entries, w, strict=True):
                query, residual = self._residual(direction, entry.primitive)
                queries.append(query)
                weights.append(float(wj))
                residuals.append(residual)
                taus.append(self._averaged_trajectory(entry.primitive))
        self.lookup.set_flips(direction, np.array(queries), np.array(weights),
                              np.array(residuals), lk.prior_weight, taus, lk.trajectory_gain,
                              int(round(lk.trajectory_smoothing / self.limits.control_dt)))

    def _residual(self, direction: str, p: Primitive) -> tuple[list[float], np.ndarray]:
        """An admitted flip's query and its outcome minus the library's prediction there."""
        info = p.info["adaptation"]
        outcome = np.asarray(info.get("outcome") or
                             [p.T, *p.displacement, *p.terminal_state], float)
        predicted = info.get("library_prediction")
        query = info.get("query", list(p.initial_state))
        if predicted is None or len(predicted) != 7:
            pred = self.lookup.library_prediction(direction, query)
            predicted = [pred.T, *pred.displacement, *pred.terminal.tolist()]
        return [float(v) for v in query], outcome - np.asarray(predicted, float)

    def _averaged_trajectory(self, p: Primitive) -> np.ndarray | None:
        """The flip's trajectory for the tracked reference's average (its own wheel-speed
        offset taken out of the commands), None if it landed wider than trajectory_gap_max
        (or was recorded before landing gaps were kept): its outcome only."""
        info = p.info["adaptation"]
        gap = info.get("landing_gap")
        if not (isinstance(gap, int | float)
                and abs(gap) <= self.config.lookup.trajectory_gap_max):
            return None
        tau = np.array(p.tau, float)
        tau[:, 3] -= float(info.get("omega_offset", 0.0))
        return tau

    # -- report ------------------------------------------------------------------------------
    def summary(self) -> dict[str, Any]:
        admitted = [e for e in self.events if e["admitted"]]
        averaged = sum(1 for e in self.events if e["trajectory_share"] > 0.0)
        return {"recorded": len(self.events), "admitted": len(admitted), "error": self.error,
                "references_averaged": averaged,
                "overlay_entries": len(self.overlay.entries),
                "omega_offset": dict(self.lookup.offset), "grip_ratio": self.grip,
                "job_us": {"count": len(self.job_ns),
                           "max": max(self.job_ns, default=0) / 1e3,
                           "median": float(np.median(self.job_ns)) / 1e3 if self.job_ns
                           else 0.0},
                "config": self.config.as_dict(),
                "acceptance": dataclasses.asdict(self.acceptance),
                "flips": self.events}


def attach(driver, library_dir: str | Path, config: AdaptationConfig | None = None,
           overlay: Overlay | None = None, run_info: dict[str, Any] | None = None) -> Adapter:
    """Give ``driver`` (a :class:`~mjdrift.control.planner.PlannerDriver`) an adapter on the
    library in ``library_dir``: its primitive set becomes the adapter's lookup. ``overlay``:
    flips to start from (default: none). Returns the adapter (``driver.adapter``)."""
    library = lib.load_library(library_dir, "real")
    config = config if config is not None else load_adaptation_config()
    if overlay is None:
        overlay = Overlay(Path(library_dir).resolve(), manifest_sha256(library_dir))
    similarity = bool(driver.p.grip_similarity)
    grip = driver.params.grip if similarity else None
    overlay.rule = {**config.as_dict(),
                    "grip": {"similarity": similarity, **dataclasses.asdict(driver.params.grip)}}
    # The adapter's lookup replaces the planner's own grip similarity (it has its own).
    adapter = Adapter(driver.library_set, library, config, overlay,
                      driver.params.drive.omega_max, run_info, grip=grip)
    adapter.predicted_one_step_early = bool(driver.p.switch_at_minimum)
    driver.primitives, driver.grip = adapter.lookup, None
    # The lookup's prediction correction already learns the flips' misses (per cell, from the
    # recorded flips): the planner's landing bias on top would count them twice (figure8 20
    # laps with --adapt: x0.8 0.028 -> 0.035 m, x1.2 0.023 -> 0.025 m with both).
    driver.landing_bias = LandingBias(0.0, driver.p.landing_bias_max, driver.p.landing_bias_max_dir)
    driver.adapter = adapter
    return adapter
