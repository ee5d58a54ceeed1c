"""The offline build behind ``mjdrift calibrate``: design model -> ideal primitives (trajectory
optimisation) -> calibration on the MuJoCo car -> library on disk -> lookup table, resumable.

**Design model.** The packaged ``bicycle.toml``; or ``bicycle`` (a file written by ``mjdrift
identify``); or, for a car with ``friction_scale`` != 1 and no file, the model identified on
that car in this build (:func:`mjdrift.primitives.experiments.identify_car` on the perturbed
car with the structure :data:`LIBRARY_STRUCTURE`, into ``<out>/identification/``, reused on
resume while the car (its parameter values and MJCF files) and the plan are the same). The
friction scale changes only the MuJoCo car (params.toml tyre friction times F): nothing
multiplies the design model or the calibration settings by it.

**Provenance by values.** The manifest records the configuration values the build consumed
(``provenance["inputs"]``, :class:`BuildInputs`): ``design`` (the bicycle model's values; for
an identified one also the car and plan it was identified on), ``trajopt`` (the effective
optimiser settings with primitive.toml's target and scales,
:func:`mjdrift.primitives.trajopt.config_for_design` applied), ``calibration``
(the calibration settings) and ``car`` (the params.toml sections :data:`CAR_SECTIONS` the MuJoCo
car, the guide and the tracker read, tyre friction scaled), with ``design_model`` saying where
the design model came from (file and sha256, or identified here). A library is *stale* when
those values differ from what a build would consume now (:func:`stale_inputs`,
:func:`library_staleness`): ideal primitives depend on ``design`` and ``trajopt``, real ones
on all four. A comment or a value nobody reads (params.toml ``[planner]``) changes nothing.

**Resume.** Progress is kept in ``<out>/calibration_state.json``: one entry per ideal
primitive, keyed by its file name, with the sha256 of the ideal file it was calibrated from and
``settings_sha256``, the hash of the four input values. Each accepted real primitive is written
atomically as soon as it arrives. The ideal set is reused iff its recorded ``design`` and
``trajopt`` values equal the current ones; calibrations are reused iff all four do (and the
ideal file is the one calibrated). Interrupts (:mod:`mjdrift.interrupts`): the ideal grid is
solved whole or not written, a real primitive and its state entry are saved together, workers
are stopped at once; a resumed build computes exactly what an uninterrupted one does.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import hashlib
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from mjdrift import interrupts
from mjdrift import params as _params
from mjdrift.datadriven.table import build_table
from mjdrift.design.bicycle import BicycleParams, load_bicycle
from mjdrift.files import atomic_path, atomic_write, file_sha256, json_ready
from mjdrift.params import ParameterError, Params, load_params
from mjdrift.primitives import library as lib
from mjdrift.primitives import trajopt
from mjdrift.primitives.calibration import (
    CalibrationConfig,
    CalibrationResult,
    Design,
    calibrate_many,
    load_calibration_config,
)
from mjdrift.primitives.primitive import DIRECTIONS, integrate_poses
from mjdrift.primitives.target import load_primitive_target
from mjdrift.primitives.trajopt import TrajoptConfig, grid_points, load_trajopt_config

if TYPE_CHECKING:  # identification (scipy) is imported only when a build identifies the car
    from mjdrift.design.identification import Plan
    from mjdrift.primitives.primitive import Primitive

__all__ = [
    "STATE_FILE",
    "REPORT_FILE",
    "CAR_SECTIONS",
    "IDEAL_INPUTS",
    "REAL_INPUTS",
    "BuildError",
    "DesignModel",
    "BuildInputs",
    "design_from_file",
    "car_values",
    "current_inputs",
    "stale_inputs",
    "library_staleness",
    "calibrate_library",
    "plot_library",
]

STATE_FILE = "calibration_state.json"
REPORT_FILE = "calibration_report.json"
FIGURE_FILE = "calibration.png"
IDENTIFICATION_DIR = "identification"  # the design model identified in a build, in <out>
_IDENTIFIED_RECORD = "design.json"  # what it was identified on (written last: the resume key)
BUILDER = "mjdrift calibrate (mjdrift.primitives.build)"
# The structure of a design model identified inside a build: the paper's bicycle, as the
# packaged bicycle.toml and the shipped x0.8 / x1.2 libraries' own models. The double track
# fits the car better (mjdrift identify's default), but its libraries were measured more
# sensitive to grip (docs/results.md, "The double-track library, calibrated with the learning").
LIBRARY_STRUCTURE = "bicycle"

# The params.toml sections the calibration reads: sim (periods, gravity), tyre (friction of the
# car's wheel contacts), steering and drive (actuators; trajopt's delta and omega bounds too),
# checks (speed/tilt limits whose SimulationError rejects a calibration) and sustained (the
# guide holds the drift with the sustained-drift controller). Not read: estimation
# (calibration sees the true state), entry (the guide resets the car onto the drift), settle
# (the guide has its own bounds, calibration.toml [guide]) and planner.
CAR_SECTIONS = ("sim", "tyre", "steering", "drive", "checks", "sustained")
IDEAL_INPUTS = ("design", "trajopt")  # what the ideal primitives are computed from
REAL_INPUTS = ("design", "trajopt", "calibration", "car")  # ... and the real ones
NOT_RECORDED = "built before config values were recorded"
_MAX_LISTED = 6  # differences named in a staleness list, the rest counted

# Where a design model came from (DesignModel.origin).
PACKAGED = "packaged bicycle.toml"
FILE = "--bicycle file"
IDENTIFIED = "identified in this build"


class BuildError(RuntimeError):
    """The build cannot produce a library (e.g. no ideal primitive converged)."""


# --------------------------------------------------------------------------------------------
# What a build consumes
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DesignModel:
    """The bicycle design model of a build and where it came from: ``origin`` one of
    :data:`PACKAGED`, :data:`FILE` (``path`` and its ``sha256``) or :data:`IDENTIFIED`
    (``identified_on``: the car values and identification plan it was fitted to; ``path``
    the bicycle.toml written into the library's ``identification/``)."""

    bike: BicycleParams
    origin: str
    path: str | None = None
    sha256: str | None = None
    identified_on: dict[str, Any] | None = None

    def values(self) -> dict[str, Any]:
        """The values the build consumes (not the file's name, hash or comments)."""
        out: dict[str, Any] = {"bicycle": self.bike.as_record()}
        if self.identified_on is not None:
            out["identified_on"] = self.identified_on
        return json_ready(out)

    def record(self) -> dict[str, Any]:
        """Where it came from, for the provenance (``design_model``)."""
        return {"origin": self.origin, "path": self.path, "sha256": self.sha256}


def design_from_file(path: str | Path, origin: str = FILE) -> DesignModel:
    """The design model in a bicycle.toml (``mjdrift identify``'s output); raises
    ParameterError naming the file when it is missing or does not parse."""
    path = Path(path)
    bike = load_bicycle(path)
    return DesignModel(bike, origin, str(path.resolve()), file_sha256(path))


def car_values(params: Params) -> dict[str, Any]:
    """The :data:`CAR_SECTIONS` of ``params`` (the MuJoCo car as calibrated), JSON-ready."""
    return json_ready({name: dataclasses.asdict(getattr(params, name)) for name in CAR_SECTIONS})


def _without_source(config: Any) -> dict[str, Any]:
    return {k: v for k, v in dataclasses.asdict(config).items() if k != "source"}


@dataclass(frozen=True)
class BuildInputs:
    """Everything a build consumes: the design model, the effective optimiser settings for it,
    the calibration settings and the MuJoCo car (``params``, tyre friction times
    ``friction_scale``)."""

    design: DesignModel
    trajopt: TrajoptConfig
    calibration: CalibrationConfig
    params: Params
    friction_scale: float = 1.0

    def values(self) -> dict[str, Any]:
        """``{design, trajopt, calibration, car}``: the values, JSON-ready (what the manifest
        records as ``inputs`` and staleness compares)."""
        return json_ready({"design": self.design.values(),
                           "trajopt": _without_source(self.trajopt),
                           "calibration": _without_source(self.calibration),
                           "car": car_values(self.params)})

    def provenance(self) -> dict[str, Any]:
        """The manifest fields describing these inputs."""
        return {"builder": BUILDER, lib.INPUTS: self.values(),
                "design_model": self.design.record(), "friction_scale": self.friction_scale,
                "friction": self.params.tyre.friction}


def settings_sha256(values: dict[str, Any]) -> str:
    """sha256 of the canonical JSON of what decides a calibration result besides the ideal
    primitive (the :data:`REAL_INPUTS` of ``values``)."""
    text = json.dumps({k: values[k] for k in REAL_INPUTS}, sort_keys=True, allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


def identification_plan(params_path: str, friction_scale: float) -> Plan:
    """The plan of an identification inside a build: ``mjdrift identify``'s default."""
    from mjdrift.design.identification import default_plan

    return default_plan(params_path=params_path, friction_scale=friction_scale)


def _trajopt_config(params: Params) -> TrajoptConfig:
    """The config directory's trajopt.toml and primitive.toml (before config_for_design)."""
    cfg = _params.CONFIG_DIR
    return load_trajopt_config(cfg / "trajopt.toml", params=params,
                               primitive=load_primitive_target(cfg / "primitive.toml"))


def _written_for() -> BicycleParams:
    """The design model trajopt.toml and primitive.toml were written for: the config
    directory's bicycle.toml (config_for_design's reference)."""
    return load_bicycle(_params.CONFIG_DIR / "bicycle.toml")


def _car(friction_scale: float) -> Params:
    """The MuJoCo car of a build: the config directory's params.toml, tyre friction times
    ``friction_scale`` (nothing else is scaled)."""
    params = load_params(_params.CONFIG_DIR / "params.toml")
    if friction_scale == 1.0:
        return params
    from mjdrift.design.identification import scaled_friction

    return scaled_friction(params, friction_scale)


def _identified_on(plan: Plan, params: Params) -> dict[str, Any]:
    """What an identified design model depends on: the car (its parameter values and its
    MJCF files) and the plan (not where the parameter file lies: its values are the car's)."""
    plan_values = {k: v for k, v in plan.to_dict().items() if k != "params_path"}
    return json_ready({"car": car_values(params), "models": lib.model_hashes(),
                       "plan": plan_values})


def current_inputs(provenance: dict[str, Any] | None = None, *,
                   friction_scale: float | None = None,
                   bicycle: str | Path | None = None) -> BuildInputs | str:
    """What ``mjdrift calibrate`` would consume now for a library with ``provenance`` (its
    friction scale and design-model origin; or ``friction_scale``/``bicycle`` as the command's
    options), read from the config directory. A design model identified in that build is not
    identified again: its values are taken as recorded, the car and plan it depends on as now.
    Returns a one-line reason instead when the current configuration does not load."""
    cfg = _params.CONFIG_DIR
    provenance = provenance or {}
    scale = float(provenance.get("friction_scale", 1.0) if friction_scale is None
                  else friction_scale)
    origin = (provenance.get("design_model") or {}).get("origin")
    recorded = (provenance.get(lib.INPUTS) or {}).get("design") or {}
    try:
        params = _car(scale)
        if bicycle is not None:
            design = design_from_file(bicycle)
        elif origin == FILE:
            design = design_from_file(provenance["design_model"]["path"])
        elif origin == IDENTIFIED:
            bike = BicycleParams(**recorded["bicycle"])
            plan = identification_plan(str(cfg / "params.toml"), scale)
            design = DesignModel(bike, IDENTIFIED, identified_on=_identified_on(plan, params))
        else:
            design = design_from_file(cfg / "bicycle.toml", PACKAGED)
        config = trajopt.config_for_design(_trajopt_config(params), design.bike,
                                           _written_for())
        calibration = load_calibration_config(cfg / "calibration.toml")
    except (ParameterError, KeyError, TypeError) as exc:
        return f"the current configuration does not load ({exc})"
    return BuildInputs(design, config, calibration, params, scale)


def _differences(then: Any, now: Any, where: str) -> list[str]:
    """Dotted paths of the leaves where two JSON values differ, with both values."""
    if isinstance(then, dict) and isinstance(now, dict):
        out = []
        for key in dict.fromkeys((*then, *now)):
            out += _differences(then.get(key), now.get(key), f"{where}.{key}")
        return out
    if then == now:
        return []
    return [f"{where} ({_short(then)} -> {_short(now)})"]


def _short(value: Any) -> str:
    text = json.dumps(value)
    return text if len(text) <= 40 else text[:37] + "..."


def stale_inputs(provenance: dict[str, Any], current: dict[str, Any],
                 keys: tuple[str, ...] = REAL_INPUTS) -> list[str]:
    """What differs between the input values a library's ``provenance`` records and
    ``current`` (:meth:`BuildInputs.values`), in the ``keys`` sections: e.g.
    ``["car.tyre.friction (0.37 -> 0.3)"]``; ``[NOT_RECORDED]`` for a library built before the
    values were recorded; empty when up to date."""
    recorded = provenance.get(lib.INPUTS)
    if not isinstance(recorded, dict):
        return [NOT_RECORDED]
    diffs = [d for key in keys for d in _differences(recorded.get(key), current.get(key), key)]
    if len(diffs) > _MAX_LISTED:
        diffs = diffs[:_MAX_LISTED] + [f"and {len(diffs) - _MAX_LISTED} more"]
    return diffs


def _changes(stale: list[str]) -> str:
    """A staleness list as a log phrase ("... since ..." follows)."""
    if stale == [NOT_RECORDED]:
        return "no configuration values recorded"
    return ", ".join(stale) + " changed"


def library_staleness(provenance: dict[str, Any], kinds: list[str] | tuple[str, ...]
                      ) -> list[str]:  # fmt: skip
    """What differs between the values a library of ``kinds`` was built from and what a build
    would consume now (:func:`current_inputs`, :func:`stale_inputs`)."""
    if not isinstance(provenance.get(lib.INPUTS), dict):
        return [NOT_RECORDED]
    now = current_inputs(provenance)
    if isinstance(now, str):
        return [now]
    keys = REAL_INPUTS if "real" in kinds else IDEAL_INPUTS
    return stale_inputs(provenance, now.values(), keys)


# --------------------------------------------------------------------------------------------
# The build
# --------------------------------------------------------------------------------------------


def _atomic_json(path: Path, obj: Any) -> None:
    atomic_write(path, (json.dumps(obj, indent=1, allow_nan=False) + "\n").encode())


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _load_state(path: Path) -> dict[str, Any]:
    if not path.is_file():
        return {}
    try:
        state = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return {}  # a damaged progress file only costs a recalibration
    return state if isinstance(state, dict) else {}


def _stale_calibrations(out: Path, values: dict[str, Any]) -> list[str]:
    """Why the calibrations recorded in ``out`` (state file, real/) may not be reused: the
    input values that differ from ``values`` since the manifest was written, or why the
    manifest cannot say. Empty: reusable. The manifest is written at the end of every run,
    when the ideal set is rebuilt and when a change clears the calibrations, so it describes
    the inputs the recorded calibrations were made with."""
    try:
        provenance = lib.read_manifest(out)["provenance"]
    except lib.LibraryError as exc:
        return [f"no usable manifest ({exc})"]
    return stale_inputs(provenance, values, REAL_INPUTS)


def _design_model(out: Path, bicycle: str | Path | None, friction_scale: float,
                  params: Params, resume: bool, workers: int, progress: bool,
                  log: Callable[[str], None]) -> DesignModel:
    """The design model of a build (module doc)."""
    if bicycle is not None:
        return design_from_file(bicycle)
    if friction_scale == 1.0:
        return design_from_file(_params.CONFIG_DIR / "bicycle.toml", PACKAGED)
    return _identified_design(out, friction_scale, params, resume, workers, progress, log)


def _identified_design(out: Path, friction_scale: float, params: Params, resume: bool,
                       workers: int, progress: bool,
                       log: Callable[[str], None]) -> DesignModel:
    """The design model identified on the car with ``friction_scale`` times the tyre friction,
    in ``out/identification`` (``mjdrift identify``'s procedure); reused when resuming and it
    was identified on the same car with the same plan."""
    where = out / IDENTIFICATION_DIR
    bicycle_path, record_path = where / "bicycle.toml", where / _IDENTIFIED_RECORD
    plan = identification_plan(str(_params.CONFIG_DIR / "params.toml"), friction_scale)
    identified_on = _identified_on(plan, params)
    if resume:
        try:
            record = json.loads(record_path.read_text())
            if (record.get("identified_on") == identified_on
                    and record.get("bicycle_sha256") == file_sha256(bicycle_path)):
                log(f"design model: reusing the one identified in {where}")
                return DesignModel(load_bicycle(bicycle_path), IDENTIFIED, str(bicycle_path),
                                   record["bicycle_sha256"], identified_on)
        except (OSError, ValueError, AttributeError, ParameterError):
            pass  # nothing reusable: identify again
    log(f"design model: identifying the car with {friction_scale:g} x the tyre friction "
        f"(mjdrift identify's plan; about a minute on 2 cores) into {where}")
    record_path.unlink(missing_ok=True)
    from mjdrift.primitives import experiments

    experiments.identify_car(plan, where, workers=workers, bicycle_path=bicycle_path,
                             structure=LIBRARY_STRUCTURE, progress=progress,
                             log=lambda text: log("  " + text))
    sha = file_sha256(bicycle_path)
    _atomic_json(record_path, {"identified_on": identified_on, "bicycle_sha256": sha})
    return DesignModel(load_bicycle(bicycle_path), IDENTIFIED, str(bicycle_path), sha,
                       identified_on)


def _write_ideal(out: Path, results: list[trajopt.IdealResult],
                 provenance: dict[str, Any]) -> None:
    """The ideal primitives of ``results`` and a manifest listing only them; ideal files of
    grid points not produced now are removed, and every real primitive (recorded from an older
    ideal set, no longer valid). Failures are kept in the provenance (``trajopt_failures``)."""
    written = {lib.save_primitive(out, prim).name for prim in trajopt.ideal_primitives(results)}
    for old in (out / "ideal").glob("*.json"):
        if old.name not in written:
            old.unlink()
    for old in (out / "real").glob("*.json"):
        old.unlink()
    ok = [r for r in results if r.success]
    lib.write_manifest(out, {
        **provenance,
        "trajopt_converged": f"{len(ok)}/{len(results)}",
        "trajopt_failures": [{"grid_point": list(r.grid_point), "reason": r.reason}
                             for r in results if not r.success],
    }, kinds=("ideal",))


def _ideal_set(out: Path, resume: bool, log: Callable[[str], None],
               inputs: BuildInputs) -> lib.Library:
    """The ideal library in ``out``: reused when resuming and its recorded design model and
    optimiser values equal ``inputs``', else solved again (sequential on purpose: each grid
    point is warm-started from a solved neighbour; seconds)."""
    values = inputs.values()
    expected = 2 * len(grid_points(inputs.trajopt))
    if resume:
        try:
            ideal = lib.load_library(out, kind="ideal")
            changed = stale_inputs(ideal.provenance, values, IDEAL_INPUTS)
            if not changed and len(ideal) == expected:
                log(f"ideal primitives: reusing {len(ideal)} in {out}/ideal")
                return ideal
            if changed:
                log(f"ideal primitives: {_changes(changed)} since their build")
        except lib.LibraryError:
            pass
    log("ideal primitives: solving the trajectory optimisation grid (CasADi/IPOPT)")
    results = trajopt.solve_grid(inputs.design.bike, inputs.trajopt, progress=False)
    for r in results:
        if not r.success:
            log(f"  trajopt failed at {r.grid_point}: {r.reason}")
    if not any(r.success for r in results):
        raise BuildError(f"the trajectory optimisation converged at none of the "
                         f"{len(results)} grid points with the design model "
                         f"({inputs.design.origin}"
                         f"{': ' + inputs.design.path if inputs.design.path else ''}): its "
                         f"target or grid (trajopt.toml) does not suit that model")
    with interrupts.deferred():  # the files and their manifest as one step
        _write_ideal(out, results, inputs.provenance())
    return lib.load_library(out, kind="ideal")


def calibrate_library(out: str | Path = lib.DEFAULT_DIR, *, workers: int = 2, resume: bool = True,
                      progress: bool = True, log: Callable[[str], None] = print,
                      trajopt_config: TrajoptConfig | None = None,
                      calibration_config: CalibrationConfig | None = None,
                      table: bool = True, friction_scale: float = 1.0,
                      bicycle: str | Path | None = None) -> dict:
    """Build the library into ``out`` (module doc); returns the report (also written to
    ``out/calibration_report.json``). The configs default to the config directory's files;
    ``trajopt_config`` is adapted to the design model
    (:func:`~mjdrift.primitives.trajopt.config_for_design`). ``table`` builds the lookup table
    next to the library (``out/table``).

    ``friction_scale`` calibrates on a car with that multiple of params.toml's tyre friction;
    its design model is ``bicycle`` (a bicycle.toml from ``mjdrift identify --friction-scale
    F``) or, without one, identified on that car in this build. ParameterError for a
    ``bicycle`` file that does not load."""
    if not (math.isfinite(friction_scale) and 0.2 <= friction_scale <= 5.0):
        raise ValueError(f"friction_scale must be in [0.2, 5], got {friction_scale}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    params = _car(friction_scale)
    design = _design_model(out, bicycle, friction_scale, params, resume, workers, progress, log)
    inputs = _build_inputs(design, params, friction_scale, trajopt_config, calibration_config)
    values = inputs.values()
    changed = _stale_calibrations(out, values) if resume else []  # before _ideal_set rewrites it
    ideal_lib = _ideal_set(out, resume, log, inputs)
    ideals = [p for d in DIRECTIONS for p in ideal_lib.primitives(d)]
    state_path = out / STATE_FILE
    state = _load_state(state_path) if resume else {}
    # The trajopt summary of the ideal set, with this run's description of the inputs.
    base = {**{k: v for k, v in ideal_lib.provenance.items()
               if k.startswith("trajopt_")}, **inputs.provenance()}
    if state and changed:
        state = _clear_calibrations(out, base, changed, len(ideals), log)
    settings = settings_sha256(values)
    calibration = inputs.calibration
    iteration = {"iterations": calibration.iteration.count, "gain": calibration.iteration.gain}
    keys = _ideal_keys(out, ideals)
    todo = [p for p in ideals if not _calibrated(out, state, keys[id(p)], settings)]
    log(f"calibration: {len(ideals) - len(todo)} of {len(ideals)} already done, "
        f"{len(todo)} to run on {workers} worker(s)")
    by_key = {(p.direction, p.grid_point): keys[id(p)] for p in ideals}
    on_result = _result_saver(out, state, by_key, {
        "friction_scale": friction_scale, "settings_sha256": settings, "iteration": iteration})
    if todo:
        calibrate_many(todo, workers=workers, on_result=on_result, progress=progress,
                       params=params, config=calibration,
                       design=Design(design.bike, inputs.trajopt))
    entries = [state[keys[id(p)][0]] for p in ideals]
    table_dir = _write_library(out, base, entries, iteration, table, workers, resume,
                               progress, log)
    report = _report(entries, iteration, time.perf_counter() - start, len(ideals) - len(todo),
                     table_dir, friction_scale, design)
    _atomic_json(out / REPORT_FILE, report)
    try:
        plot_library(out, ideal_lib, out / FIGURE_FILE)
    except lib.LibraryError:
        pass
    return report


def _build_inputs(design: DesignModel, params: Params, friction_scale: float,
                  trajopt_config: TrajoptConfig | None,
                  calibration_config: CalibrationConfig | None) -> BuildInputs:
    """The build's inputs: the design model, its trajopt config, the calibration config
    (default: the config directory's files) and the car (``friction_scale``: x params.toml's
    tyre friction)."""
    cfg = _params.CONFIG_DIR
    base_trajopt = trajopt_config if trajopt_config is not None else _trajopt_config(params)
    return BuildInputs(
        design, trajopt.config_for_design(base_trajopt, design.bike, _written_for()),
        calibration_config if calibration_config is not None
        else load_calibration_config(cfg / "calibration.toml"),
        params, friction_scale)


def _clear_calibrations(out: Path, base: dict[str, Any], changed: list[str], count: int,
                        log: Callable[[str], None]) -> dict[str, Any]:
    """Forget the recorded calibrations (their inputs ``changed``); the new, empty state."""
    log(f"calibration: {_changes(changed)} since the recorded calibrations: redoing "
        f"all {count}")
    state: dict[str, Any] = {}
    with interrupts.deferred():  # the clear and its record in the manifest as one step
        _atomic_json(out / STATE_FILE, state)
        for old in (out / "real").glob("*.json"):
            old.unlink()
        # Record the inputs now, so a resume after an interruption keeps the new results.
        lib.write_manifest(out, base, kinds=("ideal",))
    return state


def _ideal_keys(out: Path, ideals: list[Primitive]) -> dict[int, tuple[str, str]]:
    """id(ideal) -> (its file name, the sha256 of its file in ``out``)."""
    keys = {}
    for p in ideals:
        rel = lib.primitive_filename(p)  # "ideal/<name>.json"
        keys[id(p)] = (Path(rel).name, _sha(out / rel))
    return keys


def _calibrated(out: Path, state: dict[str, Any], key: tuple[str, str], settings: str) -> bool:
    """Whether the state records a calibration of this ideal file (``key``: name, sha256)
    with these settings (and, if accepted, its real file is there)."""
    name, sha = key
    entry = state.get(name, {})
    return (entry.get("ideal_sha256") == sha and entry.get("settings_sha256") == settings
            and (not entry.get("accepted") or (out / "real" / name).is_file()))


def _result_saver(out: Path, state: dict[str, Any],
                  by_key: dict[tuple[str, tuple[float, ...]], tuple[str, str]],
                  run: dict[str, Any]) -> Callable[[CalibrationResult], None]:
    """The callback that saves one result: its real file (or removes a stale one) and its
    entry in ``state`` (``run``: friction_scale, settings_sha256, iteration), written at
    once."""
    state_path = out / STATE_FILE

    def on_result(res: CalibrationResult) -> None:
        name, sha = by_key[(res.direction, tuple(res.grid_point))]
        if res.accepted and res.real is not None:
            lib.save_primitive(out, res.real)
        else:
            stale = out / "real" / name
            if stale.is_file():
                stale.unlink()
        # json_ready: a value a failed rollout leaves infinite is written as null, never a
        # crash of the build after the rollout's work.
        state[name] = json_ready({
            "ideal_sha256": sha, "direction": res.direction,
            "grid_point": list(res.grid_point), "accepted": bool(res.accepted),
            "reason": res.reason, "terminal_error": res.terminal_error,
            "distance_from_grid": res.distance_from_grid,
            "reached_state": None if res.reached_state is None
            else [float(v) for v in res.reached_state],
            "wall_time_s": res.wall_time_s, "friction_scale": run["friction_scale"],
            "settings_sha256": run["settings_sha256"], "iteration": run["iteration"],
            **_iteration_summary(res.info.get("iteration")),
            "landing_gap": res.info.get("landing_gap"),
            "path_deviation": res.info.get("path_deviation"),
            **_learning_summary(res.info.get("learning")),
        })
        _atomic_json(state_path, state)

    return on_result


def _write_library(out: Path, base: dict[str, Any], entries: list[dict[str, Any]],
                   iteration: dict[str, Any], table: bool, workers: int, resume: bool,
                   progress: bool, log: Callable[[str], None]) -> Path | None:
    """With any primitive accepted, the manifest of the real set and (``table``) the lookup
    table; the table's directory, or None."""
    accepted = [e for e in entries if e["accepted"]]
    table_dir = None
    if accepted:
        lib.write_manifest(out, {**base, "calibration": {
            "accepted": len(accepted), "total": len(entries), "iteration": iteration}})
        if table:
            log("lookup table: soft-DTW averages over the grid of initial states "
                "(resumable)")
            table_dir = build_table(out, kind="real", workers=workers, resume=resume,
                                    progress=progress)
    return table_dir


def _report(entries: list[dict[str, Any]], iteration: dict[str, Any], wall: float,
            resumed: int, table_dir: Path | None, friction_scale: float,
            design: DesignModel) -> dict[str, Any]:
    """The build's report (``wall``: s since the build started)."""
    accepted = [e for e in entries if e["accepted"]]
    rejected = [{"direction": e["direction"], "grid_point": e["grid_point"],
                 "reason": e["reason"]} for e in entries if not e["accepted"]]
    return {
        "created_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "total": len(entries),
        "accepted": len(accepted),
        "rejected": rejected,
        "wall_time_s": wall,
        "resumed": resumed,
        "table": str(table_dir) if table_dir is not None else None,
        "friction_scale": friction_scale,
        "design_model": design.record(),
        "primitives": entries,
        "distance_from_grid": _stats([e["distance_from_grid"] for e in entries]),
        "terminal_error": _stats([e["terminal_error"] for e in entries]),
        "landing_gap": _stats([e.get("landing_gap") for e in entries]),
        "path_deviation": _stats([e.get("path_deviation") for e in entries]),
        "learning": {
            "objective_start": _stats([e.get("learning_objective_start") for e in entries]),
            "objective": _stats([e.get("learning_objective") for e in entries]),
            "rollouts": _stats([e.get("learning_rollouts") for e in entries]),
        },
        "iteration": {
            **iteration,
            "first_terminal_error": _stats([e.get("first_terminal_error") for e in entries]),
            "chosen_counts": {str(k): sum(1 for e in entries if e.get("chosen_iteration") == k)
                              for k in range(iteration["iterations"] + 1)},
        },
    }


def _iteration_summary(it: dict | None) -> dict[str, Any]:
    """State-file fields of a result's ``info["iteration"]`` (none if the run failed early)."""
    if not it:
        return {"first_terminal_error": None, "chosen_iteration": None, "iteration_errors": []}
    return {"first_terminal_error": it["first_terminal_error"],
            "chosen_iteration": it["chosen"],
            "iteration_errors": [h.get("terminal_error", h.get("failed"))
                                 for h in it["history"]]}


def _learning_summary(learning: dict | None) -> dict[str, Any]:
    """State-file fields of a result's ``info["learning"]`` (None when it did not run)."""
    ran = bool(learning) and learning.get("enabled", False)
    return {"learning_objective_start": learning["objective_start"] if ran else None,
            "learning_objective": learning["objective"] if ran else None,
            "learning_rollouts": learning["rollouts"] if ran else None}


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
