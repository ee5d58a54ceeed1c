"""The offline pipeline behind ``scripts/calibrate.py``: ideal primitives -> MuJoCo calibration
-> library (-> lookup table), resumable.

Progress is kept in ``<out>/calibration_state.json`` (one entry per ideal primitive, keyed by
its file name, with the sha256 of the ideal file it was calibrated from and of the settings
that change the result: the whole calibration config, including the ``[iteration]`` settings,
and, when iterating, the design model and optimiser of the re-solves); each accepted real
primitive is written atomically as soon as it arrives. An interrupted run therefore loses at
most the primitives in flight, and ``resume`` redoes only what is missing or was calibrated
from a different ideal primitive or with other settings (a resumed run never mixes them).
Interrupts (:mod:`mjdrift.interrupts`): the ideal grid is solved whole or not written (each
IPOPT solve finishes first, so an interrupt never becomes a cold-start fallback), a real
primitive and its state entry are saved together, workers are stopped at once; a resumed
build therefore computes exactly what an uninterrupted one does.

Calibration iterates (``calibration.toml [iteration]``, see
:mod:`mjdrift.primitives.calibration`): the re-solved references are provenance in each real
primitive's info; ``ideal/`` always holds the original optimiser primitives.

What a changed config redoes follows the library's rule (``library.LIBRARY_DEPENDENCIES``,
the same as ``Library.stale``): the ideal set is re-solved only if a section the ideal
primitives depend on changed, all calibrations are redone only if one the real primitives
depend on changed since the manifest was written (e.g. ``params.toml [tyre]``), and a comment
or a ``[planner]`` value in params.toml redoes nothing.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import hashlib
import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from mjdrift import interrupts
from mjdrift import params as _params
from mjdrift.bicycle import BicycleParams, load_bicycle
from mjdrift.files import atomic_path, atomic_write
from mjdrift.params import ParameterError, load_params
from mjdrift.primitives import library as lib
from mjdrift.primitives.calibration import (
    CalibrationConfig,
    CalibrationResult,
    Design,
    calibrate_many,
    load_calibration_config,
)
from mjdrift.primitives.primitive import DIRECTIONS, integrate_poses
from mjdrift.primitives.trajopt import (
    TrajoptConfig,
    build_ideal_library,
    grid_points,
    load_trajopt_config,
)

STATE_FILE = "calibration_state.json"
REPORT_FILE = "calibration_report.json"
FIGURE_FILE = "calibration.png"
# Provenance fields describing the configs: a build records its own (lib.config_record), never
# the ones inherited from the ideal set's manifest or from a migration.
_CONFIG_KEYS = ("config_sha256", lib.SECTION_HASHES, "section_hashes_added")


def _atomic_json(path: Path, obj: Any) -> None:
    atomic_write(path, (json.dumps(obj, indent=1, allow_nan=False) + "\n").encode())


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def settings_sha256(config: CalibrationConfig, design: Design) -> str:
    """sha256 of what, besides the ideal primitive, decides a calibration result: the
    effective calibration config (after the friction scaling) and, if it iterates, the design
    model and optimiser settings of the re-solves."""
    cal = {k: v for k, v in dataclasses.asdict(config).items() if k != "source"}
    text = json.dumps({"calibration": cal,
                       "design": design.key() if config.iteration.count else None},
                      sort_keys=True, allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


def _load_state(path: Path) -> dict[str, Any]:
    if not path.is_file():
        return {}
    try:
        state = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return {}  # a damaged progress file only costs a recalibration
    return state if isinstance(state, dict) else {}


def _stale_calibrations(out: Path) -> list[str]:
    """Why the calibrations recorded in ``out`` (state file, real/) may not be reused: the
    config sections the real primitives depend on that changed since the manifest was written
    (``lib.config_changes``, the rule of ``Library.stale``), or why the manifest cannot say.
    Empty: reusable.  The manifest is written at the end of every run, when the ideal set is
    rebuilt and when a change clears the calibrations, so it describes the configs the
    recorded calibrations were made with."""
    try:
        provenance = lib.read_manifest(out)["provenance"]
    except lib.LibraryError as exc:
        return [f"no usable manifest ({exc})"]
    return lib.config_changes(provenance, ("real",))[0]


def _ideal_set(out: Path, resume: bool, log: Callable[[str], None],
               config: TrajoptConfig, bike: BicycleParams) -> lib.Library:
    """The ideal library in ``out``: reused when resuming and still valid (no section it
    depends on changed, the same design model and target), else rebuilt."""
    expected = 2 * len(grid_points(config))
    if resume:
        try:
            ideal = lib.load_library(out, kind="ideal")
            same = (ideal.provenance.get("bicycle") == dataclasses.asdict(bike)
                    and ideal.provenance.get("target") == list(config.target))
            if not ideal.stale and len(ideal) == expected and same:
                log(f"ideal primitives: reusing {len(ideal)} in {out}/ideal")
                return ideal
            if ideal.stale:
                log(f"ideal primitives: {', '.join(ideal.stale)} changed since their build")
        except lib.LibraryError:
            pass
    log("ideal primitives: solving the trajectory optimisation grid (CasADi/IPOPT)")
    results, _ = build_ideal_library(out, bike=bike, config=config, progress=False)
    failures = [r for r in results if not r.success]
    for r in failures:
        log(f"  trajopt failed at {r.grid_point}: {r.reason}")
    # A new ideal set invalidates every real primitive recorded from the old one.
    with interrupts.deferred():
        for old in (out / "real").glob("*.json"):
            old.unlink()
    return lib.load_library(out, kind="ideal")


def calibrate_library(out: str | Path = lib.DEFAULT_DIR, *, workers: int = 2, resume: bool = True,
                      progress: bool = True, log: Callable[[str], None] = print,
                      trajopt_config: TrajoptConfig | None = None,
                      calibration_config: CalibrationConfig | None = None,
                      table: bool = True, friction_scale: float = 1.0) -> dict:
    """Run the pipeline into ``out``; returns the report (also written to
    ``out/calibration_report.json``). The configs default to the packaged files; ``table``
    builds the lookup table next to the library (``out/table``).

    ``friction_scale`` rebuilds the library for a car whose tyre friction is that multiple of
    params.toml's, without identifying it again: the ideal primitives come from the identified
    bicycle model with its peak friction scaled (:func:`_scaled_design`), the MuJoCo car has
    the scaled friction, the guide's lateral acceleration is scaled with it and the acceptance
    target's r and V with its square root (the drift on the 1 m circle of that car). The scale
    is recorded in the manifest and the state file, so a resumed run never mixes two cars."""
    if not (math.isfinite(friction_scale) and 0.2 <= friction_scale <= 5.0):
        raise ValueError(f"friction_scale must be in [0.2, 5], got {friction_scale}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    record = lib.config_record()  # the configs this run reads, for its manifest
    changed = _stale_calibrations(out) if resume else []  # before _ideal_set rewrites it
    trajopt_config = trajopt_config if trajopt_config is not None else load_trajopt_config()
    bike, trajopt_config = _scaled_design(load_bicycle(), trajopt_config, friction_scale)
    ideal_lib = _ideal_set(out, resume, log, trajopt_config, bike)
    ideals = [p for d in DIRECTIONS for p in ideal_lib.primitives(d)]
    state_path = out / STATE_FILE
    state = _load_state(state_path) if resume else {}
    params = load_params()
    params = dataclasses.replace(params, tyre=dataclasses.replace(
        params.tyre, friction=params.tyre.friction * friction_scale))
    calibration_config = (calibration_config if calibration_config is not None
                          else load_calibration_config())
    if not _is_packaged(calibration_config):
        # Settings passed in, not calibration.toml's: the manifest must not claim its sections.
        record[lib.SECTION_HASHES]["calibration.toml"] = lib.UNKNOWN
    calibration_config = _scaled_calibration(calibration_config, friction_scale)
    base = {**{k: v for k, v in ideal_lib.provenance.items() if k not in _CONFIG_KEYS},
            **record}
    if state and changed:
        log(f"calibration: {', '.join(changed)} changed since the recorded calibrations: "
            f"redoing all {len(ideals)}")
        state = {}
        with interrupts.deferred():  # the clear and its record in the manifest as one step
            _atomic_json(state_path, state)
            for old in (out / "real").glob("*.json"):
                old.unlink()
            # Record the configs now, so a resume after an interruption keeps the new results.
            lib.write_manifest(out, base, kinds=("ideal",))
    design = Design(bike, trajopt_config)  # the re-solves use the ideal library's design
    settings = settings_sha256(calibration_config, design)
    iteration = {"iterations": calibration_config.iteration.count,
                 "gain": calibration_config.iteration.gain}
    keys = {}
    for p in ideals:
        rel = lib.primitive_filename(p)  # "ideal/<name>.json"
        keys[id(p)] = (Path(rel).name, _sha(out / rel))
    todo = [p for p in ideals
            if state.get(keys[id(p)][0], {}).get("ideal_sha256") != keys[id(p)][1]
            or state[keys[id(p)][0]].get("friction_scale", 1.0) != friction_scale
            or state[keys[id(p)][0]].get("settings_sha256") != settings
            or (state[keys[id(p)][0]].get("accepted") and not (out / "real" / keys[id(p)][0])
                .is_file())]
    log(f"calibration: {len(ideals) - len(todo)} of {len(ideals)} already done, "
        f"{len(todo)} to run on {workers} worker(s)")
    by_key = {(p.direction, p.grid_point): keys[id(p)] for p in ideals}

    def on_result(res: CalibrationResult) -> None:
        name, sha = by_key[(res.direction, tuple(res.grid_point))]
        if res.accepted and res.real is not None:
            lib.save_primitive(out, res.real)
        else:
            stale = out / "real" / name
            if stale.is_file():
                stale.unlink()
        state[name] = {
            "ideal_sha256": sha, "direction": res.direction,
            "grid_point": list(res.grid_point), "accepted": bool(res.accepted),
            "reason": res.reason, "terminal_error": res.terminal_error,
            "distance_from_grid": res.distance_from_grid,
            "reached_state": None if res.reached_state is None
            else [float(v) for v in res.reached_state],
            "wall_time_s": res.wall_time_s, "friction_scale": friction_scale,
            "settings_sha256": settings, "iteration": iteration,
            **_iteration_summary(res.info.get("iteration")),
        }
        _atomic_json(state_path, state)

    if todo:
        calibrate_many(todo, workers=workers, on_result=on_result, progress=progress,
                       params=params, config=calibration_config, design=design)
    entries = [state[keys[id(p)][0]] for p in ideals]
    accepted = [e for e in entries if e["accepted"]]
    rejected = [{"direction": e["direction"], "grid_point": e["grid_point"],
                 "reason": e["reason"]} for e in entries if not e["accepted"]]
    provenance = {
        "builder": "scripts/calibrate.py (mjdrift.primitives.pipeline)",
        "calibration": {"accepted": len(accepted), "total": len(entries),
                        "iteration": iteration},
        "friction": params.tyre.friction, "friction_scale": friction_scale,
    }
    table_dir = None
    if accepted:
        lib.write_manifest(out, {**base, **provenance})
        if table:
            from mjdrift.datadriven.table import build_table

            log("lookup table: soft-DTW averages over the grid of initial states "
                "(resumable)")
            table_dir = build_table(out, kind="real", workers=workers, resume=resume,
                                    progress=progress)
    wall = time.perf_counter() - start
    report = {
        "created_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "total": len(entries),
        "accepted": len(accepted),
        "rejected": rejected,
        "wall_time_s": wall,
        "resumed": len(ideals) - len(todo),
        "table": str(table_dir) if table_dir is not None else None,
        "friction_scale": friction_scale,
        "primitives": entries,
        "distance_from_grid": _stats([e["distance_from_grid"] for e in entries]),
        "terminal_error": _stats([e["terminal_error"] for e in entries]),
        "iteration": {
            **iteration,
            "first_terminal_error": _stats([e.get("first_terminal_error") for e in entries]),
            "chosen_counts": {str(k): sum(1 for e in entries if e.get("chosen_iteration") == k)
                              for k in range(iteration["iterations"] + 1)},
        },
    }
    _atomic_json(out / REPORT_FILE, report)
    try:
        plot_library(out, ideal_lib, out / FIGURE_FILE)
    except lib.LibraryError:
        pass
    return report


def _scaled_calibration(config: CalibrationConfig, friction_scale: float) -> CalibrationConfig:
    """The calibration settings for a car with ``friction_scale`` times the grip: the guide's
    lateral acceleration scaled with it, the acceptance target's r and V with its square root
    (the drift on the 1 m circle of that car, see :func:`_scaled_design`)."""
    grow = math.sqrt(friction_scale)
    acceptance = config.acceptance
    return dataclasses.replace(
        config,
        guide=dataclasses.replace(config.guide, alat=config.guide.alat * friction_scale),
        acceptance=dataclasses.replace(acceptance, target_r=acceptance.target_r * grow,
                                       target_V=acceptance.target_V * grow))


def _is_packaged(config: CalibrationConfig) -> bool:
    """Whether ``config`` holds exactly the values of the config directory's calibration.toml
    (the file whose section hashes the manifest records)."""
    try:
        packaged = load_calibration_config(_params.CONFIG_DIR / "calibration.toml")
    except ParameterError:
        return False
    return dataclasses.replace(config, source="") == dataclasses.replace(packaged, source="")


def calibration_settings_match(directory: str | Path,
                               manifest: dict[str, Any]) -> tuple[bool, str]:
    """Whether the calibrations of the library in ``directory`` (its parsed ``manifest``)
    provably used the current calibration.toml: (verdict, the evidence or why not).  For
    libraries built before the manifest hashed that file (``lib.upgrade_provenance``).

    Both are required: every listed ideal primitive has a state-file entry calibrated from
    that very file (``ideal_sha256``) with the ``settings_sha256`` recomputed from the current
    calibration.toml (and, as the build hashed it, the current design model and optimiser) at
    the library's ``friction_scale``; and every listed real primitive (its sha256 checked
    against the manifest) records the current tracking gains, iteration settings and
    acceptance tolerance in its info.  Any doubt gives False."""
    directory = Path(directory)
    scale = manifest["provenance"].get("friction_scale", 1.0)
    cfg = _params.CONFIG_DIR
    try:
        params = load_params(cfg / "params.toml")
        trajopt = load_trajopt_config(cfg / "trajopt.toml", params=params)
        bike, trajopt = _scaled_design(load_bicycle(cfg / "bicycle.toml"), trajopt, scale)
        config = _scaled_calibration(load_calibration_config(cfg / "calibration.toml"), scale)
    except ParameterError as exc:
        return False, f"the current config files do not load ({exc})"
    settings = settings_sha256(config, Design(bike, trajopt))
    state = _load_state(directory / STATE_FILE)
    files = [e for e in manifest["files"] if isinstance(e, dict)]
    ideal = [e for e in files if e.get("kind") == "ideal"]
    real = [e for e in files if e.get("kind") == "real"]
    if not state:
        return False, f"no readable {STATE_FILE} to compare with"
    if not real:
        return False, "the library has no real primitives"
    for entry in ideal:
        name = Path(str(entry.get("path"))).name
        rec = state.get(name)
        if not isinstance(rec, dict) or rec.get("ideal_sha256") != entry.get("sha256"):
            return False, f"{STATE_FILE} has no calibration of {entry.get('path')} as listed"
        if (rec.get("friction_scale", 1.0) != scale
                or rec.get("settings_sha256") != settings):
            return False, (f"{STATE_FILE}: {name} was calibrated with other settings than "
                           f"the current calibration.toml's (settings_sha256 differs)")
    tracking, iteration = config.tracking, config.iteration
    expected = {"gains": [tracking.k_V, tracking.k_beta, tracking.k_r,
                          tracking.feedforward_advance],
                "iteration": [iteration.count, iteration.gain],
                "tolerance": config.acceptance.tolerance}
    for entry in real:
        rel = str(entry.get("path"))
        if not (state.get(Path(rel).name) or {}).get("accepted"):
            return False, f"{STATE_FILE} does not record {rel} as accepted"
        data = (directory / rel).read_bytes()
        if hashlib.sha256(data).hexdigest() != entry.get("sha256"):
            return False, f"{rel}: sha256 does not match the manifest"
        try:
            info = json.loads(data)["info"]["calibration"]
            it = info["iteration"]
            got = {"gains": info["gains"], "iteration": [it["iterations"], it["gain"]],
                   "tolerance": info["tolerance"]}
        except (ValueError, KeyError, TypeError) as exc:
            return False, f"{rel}: no calibration settings in its info ({exc!r})"
        if got != expected:
            return False, f"{rel}: its info records other settings ({got}, now {expected})"
    return True, (f"{STATE_FILE} settings_sha256 of all {len(ideal)} calibrations and the "
                  f"tracking gains, iteration and tolerance in all {len(real)} real "
                  f"primitives match it")


def _scaled_design(bike: BicycleParams, config: TrajoptConfig,
                   friction_scale: float) -> tuple[BicycleParams, TrajoptConfig]:
    """The design model and optimiser settings for a car with ``friction_scale`` times the
    identified grip, without identifying it again.

    A sliding tyre's force scales with friction (Pacejka D), so the same drift circle is
    driven with r V = a_lat scaled by it and with r and V each scaled by its square root:
    the target, the grid of initial (r0, V0) and the speed bounds move with it; sideslip
    angles stay."""
    if friction_scale == 1.0:
        return bike, config
    grow = math.sqrt(friction_scale)
    r, beta, v = config.target
    r0, beta0, v0 = config.grid
    ocp = dataclasses.replace(config.ocp, V_floor=config.ocp.V_floor * grow,
                              V_max=config.ocp.V_max * grow)
    config = dataclasses.replace(
        config, ocp=ocp, target=(r * grow, beta, v * grow),
        grid=(tuple(x * grow for x in r0), beta0, tuple(x * grow for x in v0)))
    return dataclasses.replace(bike, D=bike.D * friction_scale), config


def _iteration_summary(it: dict | None) -> dict[str, Any]:
    """State-file fields of a result's ``info["iteration"]`` (none if the run failed early)."""
    if not it:
        return {"first_terminal_error": None, "chosen_iteration": None, "iteration_errors": []}
    return {"first_terminal_error": it["first_terminal_error"],
            "chosen_iteration": it["chosen"],
            "iteration_errors": [h.get("terminal_error", h.get("failed"))
                                 for h in it["history"]]}


def _stats(values: list[float | None]) -> dict[str, float | None]:
    v = np.array([x for x in values if x is not None], dtype=float)
    if not v.size:
        return {"min": None, "median": None, "max": None}
    return {"min": float(v.min()), "median": float(np.median(v)), "max": float(v.max())}


def plot_library(out: Path, ideal_lib: lib.Library, path: Path) -> None:
    """Ideal vs real primitives: (r, beta, V) over time and the placed S-curves in the plane."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    try:
        real = lib.load_library(out, kind="real")
        real_prims = {(p.direction, p.grid_point): p for d in DIRECTIONS
                      for p in real.primitives(d)}
    except lib.LibraryError:
        real_prims = {}
    fig, axes = plt.subplots(2, 2, figsize=(12, 8))
    labels = ("r (rad/s)", "beta (rad)", "V (m/s)")
    for ideal in ideal_lib.primitives("ccw_to_cw"):
        real_p = real_prims.get((ideal.direction, ideal.grid_point))
        t = np.arange(ideal.T) * ideal.dt
        for j, ax in enumerate((axes[0, 0], axes[0, 1], axes[1, 0])):
            ax.plot(t, ideal.tau[:, j], color="0.6", lw=0.7)
            if real_p is not None:
                ax.plot(np.arange(real_p.T) * real_p.dt, real_p.tau[:, j], color="C3", lw=0.7)
        poses = integrate_poses(ideal.tau, ideal.dt)
        axes[1, 1].plot(poses[:, 0], poses[:, 1], color="0.6", lw=0.7)
        if real_p is not None:
            rp = integrate_poses(real_p.tau, real_p.dt)
            axes[1, 1].plot(rp[:, 0], rp[:, 1], color="C3", lw=0.7)
    for j, ax in enumerate((axes[0, 0], axes[0, 1], axes[1, 0])):
        ax.set_xlabel("t (s)")
        ax.set_ylabel(labels[j])
        ax.grid(alpha=0.3)
    ax = axes[1, 1]
    ax.set_aspect("equal")
    ax.set_xlabel("x_b (m), initial body frame")
    ax.set_ylabel("y_b (m)")
    ax.grid(alpha=0.3)
    fig.suptitle(f"ccw_to_cw primitives: ideal (bicycle model, grey) vs real (MuJoCo, red); "
                 f"{len(real_prims)} real of {len(ideal_lib)} ideal")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
