"""Episode metrics: the settled window, error maxima (overall and per lap), boundedness, and
what the settled window leaves out: the landings after each transition and the path's distance
from the task's circles.

Input is an episode log: a mapping of equal-length 1-d arrays (one row per control step)
with at least

- ``t`` (s), ``mode`` (str: "entry", "sustained" or "inertia"),
- ``e_slip`` (rad), ``e_pos`` (m), ``e_dir`` (rad): errors against the circle targeted at
  that sample (:func:`mjdrift.geometry.drift_errors_many`),
- ``lap`` (int): the lap in progress, 1-based; 0 while laps are not counted yet (entry).

The *settled window* is every ``sustained`` sample after the entry has settled, minus the
first ``[window] handover_exclusion`` seconds after each hand-over from an inertia drift;
inertia drifts themselves are never in it. The bounds, window and growth limit are the run
settings of :mod:`mjdrift.run_settings` (``config/metrics.toml``).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from mjdrift.run_settings import ERRORS, BoundsConfig, GrowthConfig, MetricsConfig

MODES = ("entry", "sustained", "inertia")


# --- the settled window ---------------------------------------------------------------------

def entry_time(t: np.ndarray, mode: np.ndarray) -> float | None:
    """Time (s) of the first sample past the entry (the entry settled), None if never."""
    after = np.flatnonzero(mode != "entry")
    return float(t[after[0]]) if after.size else None


def handover_times(t: np.ndarray, mode: np.ndarray) -> list[float]:
    """Times (s) of the first sustained sample after each inertia drift."""
    idx = np.flatnonzero((mode[1:] == "sustained") & (mode[:-1] == "inertia")) + 1
    return [float(t[i]) for i in idx]


def _intervals(t: np.ndarray, mask: np.ndarray) -> list[tuple[float, float]]:
    """Maximal runs of ``mask`` as (first time, last time) pairs (s)."""
    if not mask.any():
        return []
    edges = np.diff(mask.astype(np.int8), prepend=0, append=0)
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1
    return [(float(t[a]), float(t[b])) for a, b in zip(starts, ends, strict=True)]


def settled_window(t: np.ndarray, mode: np.ndarray,
                   handover_exclusion: float) -> tuple[np.ndarray, dict[str, Any]]:
    """Boolean mask of the settled samples and a JSON description of the window.

    ``t`` (s) and ``mode`` are log columns. The description gives the start (the entry's
    settling time), the end and the excluded intervals (s), each with its reason.
    """
    t = np.asarray(t, dtype=float)
    mode = np.asarray(mode)
    unknown = sorted(set(np.unique(mode)) - set(MODES))
    if unknown:
        raise ValueError(f"unknown mode(s) in the log: {unknown} (known: {MODES})")
    start = entry_time(t, mode)
    mask = mode == "sustained"
    excluded: list[dict[str, Any]] = []
    for a, b in _intervals(t, mode == "entry"):
        excluded.append({"start_s": a, "end_s": b, "reason": "entry"})
    for a, b in _intervals(t, mode == "inertia"):
        excluded.append({"start_s": a, "end_s": b, "reason": "inertia drift"})
    for h in handover_times(t, mode):
        # At most handover_exclusion: an inertia drift starting earlier ends it anyway.
        near = (t >= h) & (t < h + handover_exclusion) & mask
        if near.any():
            mask &= ~near
            excluded.append({"start_s": h, "end_s": float(t[near][-1]),
                             "reason": f"within {handover_exclusion:g} s after a hand-over "
                                       f"from inertia drift"})
    excluded.sort(key=lambda e: e["start_s"])
    dt = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    description = {
        "start_s": start,
        "end_s": float(t[-1]) if t.size else None,
        "duration_s": float(mask.sum() * dt),
        "samples": int(mask.sum()),
        "excluded": excluded,
        "rule": (f"sustained-drift samples after the entry settled, excluding inertia drifts "
                 f"and {handover_exclusion:g} s after each hand-over from inertia drift"),
    }
    return mask, description


# --- maxima, laps, growth, summary ----------------------------------------------------------

def _max_abs(values: np.ndarray) -> float | None:
    return float(np.max(np.abs(values))) if values.size else None


def error_maxima(log: Mapping[str, np.ndarray], mask: np.ndarray) -> dict[str, float | None]:
    """max |e| over the masked samples for each error (m or rad); None when empty."""
    return {f"max_abs_{name}": _max_abs(np.asarray(log[name])[mask]) for name in ERRORS}


def per_lap(log: Mapping[str, np.ndarray], mask: np.ndarray, laps_completed: int,
            bounds: BoundsConfig) -> list[dict[str, Any]]:
    """Settled maxima of every lap in the log, complete or not (a lap cut short by a failure
    or the time limit has ``complete`` false)."""
    lap = np.asarray(log["lap"]).astype(int)
    mode = np.asarray(log["mode"])
    # Sample i is the first of a sustained drift handed over from an inertia drift.
    handover = np.zeros(mode.size, dtype=bool)
    handover[1:] = (mode[1:] == "sustained") & (mode[:-1] == "inertia")
    records = []
    for k in range(1, int(lap.max(initial=0)) + 1):
        sel = mask & (lap == k)
        rec: dict[str, Any] = {"lap": k, **error_maxima(log, sel),
                               "complete": k <= laps_completed,
                               "settled_samples": int(sel.sum()),
                               "handovers": int(np.sum(handover & (lap == k)))}
        rec["bounded"] = _within(rec, bounds)
        records.append(rec)
    return records


def _within(maxima: Mapping[str, Any], bounds: BoundsConfig) -> bool:
    """True when every present maximum is inside its bound."""
    return all(maxima[f"max_abs_{n}"] is None or maxima[f"max_abs_{n}"] <= getattr(bounds, n)
               for n in ERRORS)


def growth(laps: list[dict[str, Any]], config: GrowthConfig | None = None
           ) -> dict[str, Any] | None:
    """Last complete lap's maxima over the first comparable settled lap's, per error.

    Comparable: a complete lap with as many hand-overs from inertia drift as the last one.
    On several circles lap 1 starts at the entry, so it lacks the landing on the first circle
    (the 8-shape's lap 1 has one hand-over, every later lap two) and its maxima miss that
    landing's after-effects; it is compared only on a single circle (no hand-overs at all).
    A ratio near (or below) 1 means no lap-to-lap growth. None with fewer than two complete
    laps; a ratio is None when the first lap's maximum is 0.

    With ``config``, each error is also judged: ``within`` is last <= limit * first + slack
    (the slack is the resolution below which a per-lap maximum does not show growth: the
    maxima of laps that do the same scatter by a few hundredths), and ``out["within"]`` is
    True when every error is.
    """
    done = [rec for rec in laps if rec["complete"] and rec["settled_samples"] > 0]
    if len(done) < 2:
        return None
    last = done[-1]
    alike = [rec for rec in done[:-1] if rec.get("handovers") == last.get("handovers")]
    first = alike[0] if alike else done[0]
    out: dict[str, Any] = {"first_lap": first["lap"], "last_lap": last["lap"],
                           "rule": "last complete lap over the first complete lap with as "
                                   "many hand-overs"}
    for name in ERRORS:
        a, b = first[f"max_abs_{name}"], last[f"max_abs_{name}"]
        out[name] = {"first": a, "last": b, "ratio": (b / a) if a else None}
        if config is not None and a is not None and b is not None:
            out[name]["within"] = bool(b <= config.limit * a + config.slack(name))
    if config is not None:
        out["limit"] = config.limit
        out["slack"] = {name: config.slack(name) for name in ERRORS}
        out["within"] = all(out[name].get("within", False) for name in ERRORS)
    return out


# --- what the settled window does not see: the landings and the whole path ----------------

def landings(log: Mapping[str, np.ndarray], window: float) -> dict[str, Any]:
    """The errors of every landing on a new circle (JSON-ready), from the log alone.

    A *transition* is a change of the ``target`` column; its *landing* is the first sample
    at or after the change that is not in an inertia drift (the hand-over of a planner, the
    switch itself for a controller without inertia drifts). Per landing: |e_pos| (m),
    |e_slip| and |e_dir| (rad) at that sample (against the new circle) and their maxima over
    the following ``window`` s (ended early by the next transition). ``mean``/``max`` over
    the run; a transition the run ended before landing is only counted (``unlanded``).
    """
    t = np.asarray(log["t"], dtype=float)
    mode = np.asarray(log["mode"])
    target = np.asarray(log["target"]).astype(int)
    errors = {name: np.abs(np.asarray(log[name], dtype=float)) for name in ERRORS}
    changes = np.flatnonzero(target[1:] != target[:-1]) + 1
    bounds = [*changes.tolist(), t.size]
    records, unlanded = [], 0
    for k, i in enumerate(changes.tolist()):
        after = np.flatnonzero(mode[i:bounds[k + 1]] != "inertia")
        if not after.size:
            unlanded += 1
            continue
        h = i + int(after[0])
        near = slice(h, h + int(np.searchsorted(t[h:bounds[k + 1]], t[h] + window)))
        rec: dict[str, Any] = {"t_switch_s": float(t[i]), "t_landing_s": float(t[h]),
                               "to": int(target[i])}
        for name, e in errors.items():
            rec[name] = float(e[h])
            rec[f"max_{name}"] = float(e[near].max())
        records.append(rec)
    out: dict[str, Any] = {"count": len(records), "unlanded": unlanded, "window_s": window}
    for key in (*ERRORS, *(f"max_{n}" for n in ERRORS)):
        values = np.array([rec[key] for rec in records])
        out[f"mean_{key}"] = float(values.mean()) if values.size else None
        out[f"worst_{key}"] = float(values.max()) if values.size else None
    out["per_transition"] = records
    out["rule"] = ("at the first sample on the new target circle outside an inertia drift, "
                   f"and the maxima over the {window:g} s after it")
    return out


def off_circle(log: Mapping[str, np.ndarray], centres: np.ndarray, radius: float
               ) -> dict[str, Any]:  # fmt: skip
    """Distance (m) of the path to the nearest of the task's circles (``centres`` (n, 2) m,
    ``radius`` m) over every sample after the entry: p99, max and mean; None before.

    ``by_mode`` splits the same samples by the controller's mode: "sustained" (the drift on
    a circle, hand-over swings included: the stages whose error the paper bounds) and
    "inertia" (the flips, whose path between the circles the paper leaves free)."""
    mode = np.asarray(log["mode"])
    after = mode != "entry"
    out: dict[str, Any] = {"samples": int(after.sum()), "rule": "every sample after the entry"}
    if not after.any():
        return {**out, "p99_m": None, "max_m": None, "mean_m": None, "by_mode": {}}
    x = np.asarray(log["x"], dtype=float)[after]
    y = np.asarray(log["y"], dtype=float)[after]
    c = np.asarray(centres, dtype=float).reshape(-1, 2)
    d = np.min(np.abs(np.hypot(x[:, None] - c[None, :, 0], y[:, None] - c[None, :, 1])
                      - radius), axis=1)
    modes = mode[after]
    by_mode = {}
    for name in ("sustained", "inertia"):
        dm = d[modes == name]
        by_mode[name] = {"samples": int(dm.size),
                         "p99_m": float(np.percentile(dm, 99)) if dm.size else None,
                         "max_m": float(dm.max()) if dm.size else None}
    return {**out, "p99_m": float(np.percentile(d, 99)), "max_m": float(d.max()),
            "mean_m": float(d.mean()), "by_mode": by_mode}


def transitions(mode: np.ndarray) -> tuple[int, int]:
    """(attempted, succeeded) inertia drifts from the mode column: every switch into
    "inertia" is an attempt; one that hands over to "sustained" succeeded."""
    mode = np.asarray(mode)
    starts = int(np.sum((mode[1:] == "inertia") & (mode[:-1] != "inertia")))
    if mode.size and mode[0] == "inertia":
        starts += 1
    ends = int(np.sum((mode[1:] == "sustained") & (mode[:-1] == "inertia")))
    return starts, ends


def summarize(log: Mapping[str, np.ndarray], *, task: str, laps_requested: int,
              laps_completed: int, failure: str | None, wall_time: float,
              config: Mapping[str, Any], settings: MetricsConfig) -> dict[str, Any]:
    """The episode summary (JSON-ready) from its log; see the module docstring for the log.

    ``failure`` is None or why the episode stopped early; ``wall_time`` (s) the run's
    duration; ``config`` everything needed to reproduce it.
    """
    t = np.asarray(log["t"], dtype=float)
    mode = np.asarray(log["mode"])
    mask, window = settled_window(t, mode, settings.window.handover_exclusion)
    settled: dict[str, Any] = error_maxima(log, mask)
    e_pos = np.asarray(log["e_pos"], dtype=float)[mask]
    settled["rms_e_pos"] = float(np.sqrt(np.mean(e_pos ** 2))) if e_pos.size else None
    settled["window"] = window
    laps = per_lap(log, mask, laps_completed, settings.bounds)
    attempted, succeeded = transitions(mode)
    bounded = (failure is None and mask.any() and _within(settled, settings.bounds)
               and all(rec["bounded"] for rec in laps))
    return {
        "task": task,
        "laps_requested": int(laps_requested),
        "laps_completed": int(laps_completed),
        "transitions_attempted": attempted,
        "transitions_succeeded": succeeded,
        "sim_time_s": float(t[-1]) if t.size else 0.0,
        "wall_time_s": float(wall_time),
        "entry_time_s": entry_time(t, mode),
        "settled": settled,
        "per_lap": laps,
        "growth": growth(laps, settings.growth),
        "landing": landings(log, settings.window.handover_exclusion),
        "bounds": {name: getattr(settings.bounds, name) for name in ERRORS},
        "bounded": bool(bounded),
        "failure": failure,
        "config": dict(config),
    }


