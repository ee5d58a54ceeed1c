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


def _percentile_abs(values: np.ndarray, q: float) -> float | None:
    return float(np.percentile(np.abs(values), q)) if values.size else None


def statistic_key(name: str, percentile: float) -> str:
    """The per-lap record's key of the robust statistic of error ``name``: ``p90_abs_e_dir``."""
    return f"p{percentile:g}_abs_{name}"


def per_lap(log: Mapping[str, np.ndarray], mask: np.ndarray, laps_completed: int,
            bounds: BoundsConfig, percentile: float = GrowthConfig.percentile
            ) -> list[dict[str, Any]]:
    """Settled maxima of every lap in the log, complete or not (a lap cut short by a failure
    or the time limit has ``complete`` false), and the ``percentile`` (%) of each |e| over the
    lap's settled samples (:func:`statistic_key`, m or rad), the statistic of :func:`growth`."""
    lap = np.asarray(log["lap"]).astype(int)
    mode = np.asarray(log["mode"])
    # Sample i is the first of a sustained drift handed over from an inertia drift.
    handover = np.zeros(mode.size, dtype=bool)
    handover[1:] = (mode[1:] == "sustained") & (mode[:-1] == "inertia")
    records = []
    for k in range(1, int(lap.max(initial=0)) + 1):
        sel = mask & (lap == k)
        rec: dict[str, Any] = {"lap": k, **error_maxima(log, sel)}
        for name in ERRORS:
            rec[statistic_key(name, percentile)] = _percentile_abs(
                np.asarray(log[name])[sel], percentile)
        rec.update({"complete": k <= laps_completed, "settled_samples": int(sel.sum()),
                    "handovers": int(np.sum(handover & (lap == k)))})
        rec["bounded"] = _within(rec, bounds)
        records.append(rec)
    return records


def _within(maxima: Mapping[str, Any], bounds: BoundsConfig) -> bool:
    """True when every present maximum is inside its bound."""
    return all(maxima[f"max_abs_{n}"] is None or maxima[f"max_abs_{n}"] <= getattr(bounds, n)
               for n in ERRORS)


def theil_sen(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """(slope, intercept) of the Theil-Sen line through (x, y): the median of the pairwise
    slopes, and the median of y - slope x. At least two points with distinct x."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    i, j = np.triu_indices(x.size, k=1)
    slope = float(np.median((y[j] - y[i]) / (x[j] - x[i])))
    return slope, float(np.median(y - slope * x))


GROWTH_RULE = ("Theil-Sen trend of each complete comparable lap's p{q:g} of |e| (settled "
               "samples): the fitted rise from the first to the last of those laps <= "
               "(limit - 1) x the fitted start + slack")


def growth(laps: list[dict[str, Any]], config: GrowthConfig | None = None
           ) -> dict[str, Any] | None:
    """Lap-to-lap growth as a trend over the run, per error.

    The statistic of a lap is the ``config.percentile`` (90 %) of |e| over its settled samples
    (m or rad; :func:`per_lap`): unlike the lap's maximum, which one noisy spike sets (with
    pose noise the e_dir maxima of one run scatter 0.08-0.47 rad with no trend), it moves only
    when a tenth of the lap or more gets worse, as a drift that diverges does. The laps compared
    are the complete laps with as many hand-overs from inertia drift as the last one: on
    several circles lap 1 starts at the entry and lacks the landing on the first circle (the
    8-shape's lap 1 has one hand-over, every later lap two), so it is compared only on a
    single circle (no hand-overs at all); when fewer than two laps are alike, every complete
    lap is. Through the laps' statistics goes a Theil-Sen line (the median of the pairwise
    slopes, m or rad per lap; one outlying lap does not tilt it); ``start`` and ``end`` are
    the line at the first and last compared lap, ``rise`` = end - start (slope x laps
    spanned) the growth over the run, and ``ratio`` = end / start (None unless start > 0).

    With ``config`` each error is judged: ``within`` is rise <= (limit - 1) x max(start, 0)
    + slack, i.e. the fitted last lap <= limit x the fitted first lap + slack (the issue's
    "last lap no worse than the first settled lap plus 20 %", on the trend instead of two
    single laps; the slack is the resolution of the statistic: laps that do the same scatter
    by about that much). ``out["within"]`` is True when every error is.

    Few laps: None with fewer than two complete laps. With two compared laps the line passes
    through both, so the rule is exactly last <= limit x first + slack on the statistic (no
    trend test, a single noisy lap can still decide it); with three, the median of three
    slopes (still a weak test); with four (the 8-shape's 5 laps give laps 2-5) an outlying
    middle lap leaves the slope alone but an outlying last lap still moves it half-way; from
    five compared laps on one outlying lap cannot set it.
    """
    q = config.percentile if config is not None else GrowthConfig.percentile
    done = [rec for rec in laps if rec["complete"] and rec["settled_samples"] > 0]
    if len(done) < 2:
        return None
    last = done[-1]
    used = [rec for rec in done if rec.get("handovers") == last.get("handovers")]
    if len(used) < 2:
        used = done
    x = np.array([rec["lap"] for rec in used], dtype=float)
    out: dict[str, Any] = {"rule": GROWTH_RULE.format(q=q), "statistic": f"p{q:g}_abs",
                           "laps": [rec["lap"] for rec in used],
                           "first_lap": used[0]["lap"], "last_lap": last["lap"]}
    for name in ERRORS:
        values = [rec.get(statistic_key(name, q)) for rec in used]
        rec: dict[str, Any] = {"per_lap": values}
        if any(v is None for v in values):
            out[name] = {**rec, "slope_per_lap": None, "start": None, "end": None,
                         "rise": None, "ratio": None}
            continue
        slope, intercept = theil_sen(x, np.array(values))
        start, end = intercept + slope * x[0], intercept + slope * x[-1]
        rise = end - start
        rec.update({"slope_per_lap": slope, "start": start, "end": end, "rise": rise,
                    "ratio": end / start if start > 0 else None})
        if config is not None:
            allowance = (config.limit - 1.0) * max(start, 0.0) + config.slack(name)
            rec["allowance"] = allowance
            rec["within"] = bool(rise <= allowance)
        out[name] = rec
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
    laps = per_lap(log, mask, laps_completed, settings.bounds, settings.growth.percentile)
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


