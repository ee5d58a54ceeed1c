"""Evaluation of one inertia drift from random sustained-drift states, per reference method.

Each trial draws a direction and a random target state inside the box of the library's
initial reduced states (seeded), guides the MuJoCo car into the sustained drift nearest to it
(the calibration guide: sustained-drift controller, switch at the nearest moment), and then
tracks one reference with the primitive-tracking law:

- ``lut_barycenter``: the lookup table entry of the state (needs ``primitives/table``);
- ``online_barycenter``: the soft-DTW weighted average for the exact state;
- ``nearest_primitive``: the single real primitive whose initial state is nearest;
- ``ideal_primitive``: the optimiser's (uncalibrated) primitive of the nearest grid point.

The guide is deterministic, so every method starts from the same state. Reported per method:
``success_rate`` (terminal |beta - beta_target| within the planner's eps_slip and still
drifting: |beta| above ``DRIFTING_BETA``), ``mean_terminal_error`` (scaled distance of the
terminal (r, beta, V) from the target, calibration metric) and ``mean_tracking_rmse`` (RMS of
the scaled distance between actual and reference reduced state over the manoeuvre).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from mjdrift.control.tracking import PrimitiveTracker
from mjdrift.datadriven.reference import PrimitiveSet
from mjdrift.params import Params, load_params
from mjdrift.primitives.calibration import (
    CalibrationConfig,
    Design,
    GuideOutcome,
    GuideTimeout,
    load_calibration_config,
    run_guide,
    target_state,
)
from mjdrift.primitives.library import Library
from mjdrift.primitives.primitive import DIRECTIONS, Primitive
from mjdrift.primitives.target import scaled_distance
from mjdrift.sim.simulator import SimulationError

METHODS = ("lut_barycenter", "online_barycenter", "nearest_primitive", "ideal_primitive")
DRIFTING_BETA = 0.5  # rad: a car with less sideslip at the end has lost the drift
MIN_GUIDE_BETA = 0.75  # rad, smallest |beta| drawn for the sustained drift before the switch


@dataclass
class TrialResult:
    """One (trial, method): the start state, the outcome, and the two trajectories."""

    trial: int
    method: str
    direction: str
    start: np.ndarray  # (r, beta, V) at the switch
    success: bool
    terminal_error: float
    tracking_rmse: float
    reference: Primitive
    actual: np.ndarray  # (T, 3) reduced states the car had


def _draw_trials(n: int, seed: int, boxes: dict[str, np.ndarray]) -> list[tuple[str, np.ndarray]]:
    rng = np.random.default_rng(seed)
    trials = []
    for i in range(n):
        direction = DIRECTIONS[i % 2]
        lo, hi = boxes[direction]
        point = rng.uniform(lo, hi)
        # Below about 0.75 rad the guide cannot hold a sustained drift on every radius.
        point[1] = np.sign(point[1]) * max(abs(point[1]), MIN_GUIDE_BETA)
        trials.append((direction, point))
    return trials


def _nearest_ideal(ideal: Library, direction: str, state: np.ndarray,
                   design: Design) -> Primitive:
    prims = ideal.primitives(direction)
    d = [scaled_distance(np.asarray(p.grid_point), state, design.trajopt.scale) for p in prims]
    return prims[int(np.argmin(d))]


def _track(params: Params, config: CalibrationConfig, design: Design, trial: int,
           direction: str, guide: GuideOutcome, method: str,
           reference_of: Callable[[np.ndarray], Primitive], eps_slip: float) -> TrialResult:
    sim, start = guide.fresh_sim(), guide.reached_state.copy()
    reference = reference_of(start)
    tracker = PrimitiveTracker(params, config.tracking, reference)
    actual = [start]
    for k in range(tracker.steps):
        sim.step(*tracker(sim.measured, k))
        actual.append(sim.measured_reduced_state())
    actual = np.array(actual)
    target = target_state(direction, design)
    terminal = actual[-1]
    scales = np.asarray(design.trajopt.scale)
    term = scaled_distance(terminal, target, scales)
    n = min(len(actual), reference.T)
    rmse = float(np.sqrt(np.mean(np.sum(((actual[:n] - reference.tau[:n, :3]) / scales) ** 2,
                                        axis=1))))
    success = bool(abs(terminal[1] - target[1]) <= eps_slip
                   and abs(terminal[1]) >= DRIFTING_BETA)
    return TrialResult(trial, method, direction, start, success, term, rmse, reference, actual)


def evaluate(real: Library, ideal: Library, trials: int = 40, seed: int = 0, table=None,
             params: Params | None = None, progress: Callable[[str], None] | None = None,
             design: Design | None = None, noise: bool = False,
             ) -> tuple[dict, list[TrialResult]]:
    """Run ``trials`` inertia drifts per method; returns the report and every trial's result.

    ``design`` is the library's design model (default the packaged one: its target and
    scales judge the terminal state; the guide's approach uses it). ``noise``: the guide and
    the tracker see a Kalman estimate from noisy poses (seeded per trial), not the true
    state the library was built with. Without ``table`` the lut method is reported as
    unavailable (never silently skipped)."""
    params = params if params is not None else load_params()
    config = load_calibration_config()
    design = design if design is not None else Design.packaged(params)
    sets = {"online_barycenter": PrimitiveSet.from_library(real, "online"),
            "nearest_primitive": PrimitiveSet.from_library(real, "nearest")}
    if table is not None:
        sets["lut_barycenter"] = PrimitiveSet.from_library(real, "table", table=table)
    boxes = _state_boxes(real)
    draws = _draw_trials(trials, seed, boxes)
    results: list[TrialResult] = []
    report: dict = {"trials": trials, "seed": seed, "methods": {},
                    "state_box": {d: boxes[d].tolist() for d in DIRECTIONS},
                    # How the real primitives were calibrated (accepted count, iteration).
                    "library_calibration": real.provenance.get("calibration"),
                    "noise": noise}
    start_time = time.perf_counter()
    guides = _run_guides(draws, trials, params, config, seed, design, noise, progress)
    for method in METHODS:
        if method == "lut_barycenter" and table is None:
            report["methods"][method] = {
                "error": "no lookup table: build it with `python scripts/calibrate.py`"}
            continue
        rows = []
        for i, (direction, _point) in enumerate(draws):
            ref = _reference_of(method, direction, ideal, sets, design)
            row, res = _trial(params, config, design, i, direction, guides[i], method, ref)
            rows.append(row)
            if res is None:
                continue
            results.append(res)
            if progress is not None:
                progress(f"{method} trial {i + 1}/{trials}: success {res.success}, terminal "
                         f"error {res.terminal_error:.2f}")
        report["methods"][method] = _method_summary(rows)
    report["wall_time_s"] = time.perf_counter() - start_time
    return report, results


def _state_boxes(real: Library) -> dict[str, np.ndarray]:
    """Per direction, the (2, 3) box (low, high) of the real primitives' initial states
    (r rad/s, beta rad, V m/s)."""
    boxes = {}
    for d in DIRECTIONS:
        P = real.initial_states(d)
        boxes[d] = np.array([P.min(axis=0), P.max(axis=0)])
    return boxes


def _run_guides(draws: list[tuple[str, np.ndarray]], trials: int, params: Params,
                config: CalibrationConfig, seed: int, design: Design, noise: bool,
                progress: Callable[[str], None] | None) -> dict[int, GuideOutcome | str]:
    """One guide per trial (or why it failed), replayed for every method (deterministic):
    all methods start alike."""
    guides: dict[int, GuideOutcome | str] = {}
    for i, (direction, point) in enumerate(draws):
        try:
            guides[i] = run_guide(point, direction, params, config, seed=seed + i,
                                  design=design, noise=noise)
        except (SimulationError, GuideTimeout) as exc:
            guides[i] = f"guide: {exc}"
        if progress is not None:
            progress(f"guide {i + 1}/{trials}")
    return guides


def _reference_of(method: str, direction: str, ideal: Library,
                  sets: dict[str, PrimitiveSet], design: Design
                  ) -> Callable[[np.ndarray], Primitive]:
    """The reference ``method`` gives a start state (r, beta, V) in ``direction``."""
    if method == "ideal_primitive":
        def ref(s, d=direction):
            return _nearest_ideal(ideal, d, s, design)
    else:
        def ref(s, d=direction, m=method):
            return sets[m].reference(d, s)
    return ref


def _trial(params: Params, config: CalibrationConfig, design: Design, i: int, direction: str,
           guide: GuideOutcome | str, method: str,
           ref: Callable[[np.ndarray], Primitive]) -> tuple[dict, TrialResult | None]:
    """(the report's row, the result or None) of trial ``i`` of ``method``: a failed guide
    or run is reported, not dropped."""
    if isinstance(guide, str):
        return {"trial": i, "error": guide}, None
    try:
        res = _track(params, config, design, i, direction, guide, method, ref,
                     params.planner.handover_e_slip)
    except (SimulationError, GuideTimeout) as exc:
        return {"trial": i, "error": str(exc)}, None
    return {"trial": i, "direction": direction, "start": res.start.tolist(),
            "success": res.success, "terminal_error": res.terminal_error,
            "tracking_rmse": res.tracking_rmse}, res


def _method_summary(rows: list[dict]) -> dict:
    """A method's success rate and mean errors over its trials that ran, and every row."""
    ok = [r for r in rows if "error" not in r]
    return {
        "failed_trials": len(rows) - len(ok),
        "success_rate": float(np.mean([r["success"] for r in ok])) if ok else None,
        "mean_terminal_error": float(np.mean([r["terminal_error"] for r in ok]))
        if ok else None,
        "mean_tracking_rmse": float(np.mean([r["tracking_rmse"] for r in ok]))
        if ok else None,
        "trials": rows,
    }


def plot_average_example(real: Library, path, direction: str = "ccw_to_cw") -> None:
    """Two primitives and their weighted soft-DTW average: path and speed (the paper's Fig. 5)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mjdrift.datadriven.barycenter import ChannelScaler, softdtw_average
    from mjdrift.primitives.primitive import integrate_poses

    prims = real.primitives(direction)
    P = real.initial_states(direction)
    i, j = int(np.argmin(P[:, 2])), int(np.argmax(P[:, 2]))  # slowest and fastest start
    pair = [prims[i], prims[j]]
    avg = softdtw_average(pair, np.array([0.5, 0.5]), ChannelScaler.fit(prims))
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.5))
    for p, label, colour in ((pair[0], "primitive A", "C0"), (pair[1], "primitive B", "C2"),
                             (avg, "weighted average (0.5 / 0.5)", "C3")):
        poses = integrate_poses(p.tau, p.dt)
        ax1.plot(poses[:, 0], poses[:, 1], color=colour, label=label)
        ax2.plot(np.arange(p.T) * p.dt, p.tau[:, 2], color=colour, label=label)
    ax1.set_aspect("equal")
    ax1.set_xlabel("x_b [m] (initial body frame)")
    ax1.set_ylabel("y_b [m]")
    ax2.set_xlabel("t [s]")
    ax2.set_ylabel("V [m/s]")
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("soft-DTW weighted average of two real primitives")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_tracking_example(result: TrialResult, path) -> None:
    """Reference vs actual (r, beta, V) during one inertia drift (the paper's Fig. 7d)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    ref = result.reference
    for j, (ax, label) in enumerate(zip(axes, ("r [rad/s]", "beta [rad]", "V [m/s]"),
                                        strict=True)):
        ax.plot(np.arange(ref.T) * ref.dt, ref.tau[:, j], "--", color="0.4", label="reference")
        ax.plot(np.arange(len(result.actual)) * ref.dt, result.actual[:, j], color="C3",
                label="actual (MuJoCo)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    axes[-1].set_xlabel("t since the switch [s]")
    fig.suptitle(f"{result.method}, trial {result.trial} ({result.direction}): terminal error "
                 f"{result.terminal_error:.2f}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
