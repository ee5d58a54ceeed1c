"""Sweep configuration: what a Monte-Carlo robustness sweep runs, and its samples.

A sweep file (TOML, ``schema_version = 1``; the shipped ones are in ``mjdrift/config/sweeps/``)
describes either a distribution to sample or a fixed list of named runs:

- ``[sweep]``: ``name``, ``runs`` (samples drawn; ``--runs`` overrides), ``seed`` (``--seed``
  overrides), ``tasks`` (built-in names or task files relative to the sweep file; one drawn
  per sample), ``laps``, ``start`` (a list of "rest" / "drift", one drawn per sample) and
  optionally ``max_time_s`` (simulated time limit of a run; default ``metrics.toml``).
- ``[controller]``: ``name`` (one of ``mjdrift.controllers.CONTROLLERS``: planner,
  sustained, no_planner, model_inversion, ...), ``reference`` (online, table, linear,
  nearest; default table, the real-time one) and, for the planner, ``planner`` (its variant,
  as ``mjdrift run --planner`` and ``mjdrift ablation --variants``: "tuned", the default,
  "paper", or e.g. "paper+dwell"; :mod:`mjdrift.control.planner_variants`).
- ``[[friction]]`` (one table per range): ``scale = [low, high]`` (uniform), ``library``
  ("nominal" = the shipped library, the name of a shipped library folder such as
  "friction_0.8", or a library folder relative to the sweep file) and ``weight`` (the chance
  of this range relative to the others; default 1).
- ``[delay]``: ``ms = [low, high]``, both actuators' transport delay, uniform (no table:
  ``params.toml``'s delays).
- ``[noise]``: ``probability`` of pose noise (the ``degraded`` sensing profile: noisy poses
  and the Kalman filter) per run, and ``seed``: "drawn" (from the sample's generator) or a
  fixed integer.
- ``[sensing]`` (instead of ``[noise]``): ``profiles``, a table of sensing profiles
  (``config/sensing.toml``) and their weights (the chance of each relative to the others),
  e.g. ``{ideal = 1, mocap = 1}``, or ``profile = "mocap"`` for one; ``seed`` as ``[noise]``'s
  (a profile other than ``ideal`` gets the noise seed).
- ``[placement]`` (optional): ``rotation_deg = [low, high]`` and
  ``translation_m = [[xlow, xhigh], [ylow, yhigh]]``: the task rotated about the world origin
  and then moved, uniformly (:meth:`mjdrift.tasks.Task.transform`).
- ``[report]``: ``goal`` (success rate the report compares every bin against) and ``bins``
  (equal-width bins per sampled range in the report).
- ``[output]``: ``save_runs`` (also write each run's folder, ``DIR/<name>/``: summary.json,
  log and figures).
- ``[params]`` (optional): parameter overrides applied to every run, ``SECTION.KEY = value``
  (TOML dotted keys, or ``[params.SECTION]`` tables), the same names and values as
  ``mjdrift run --set SECTION.KEY=VALUE`` (:mod:`mjdrift.cli.overrides`): a section or key
  ``params.toml`` does not have, or a value it refuses, is an error naming it. E.g.::

      [params]
      planner.dwell = 0.5
      tyre.friction = 0.3

  They are part of every sample (``Sample.overrides``, so of every row of results.jsonl) and
  listed in report.md.
- ``[[grid]]`` (optional, with the distributions; one table per map): a grid of cells, each
  run ``runs`` times. ``x`` and ``y`` name the two axes, each one of :data:`GRID_AXES`
  (``delay_ms``: both actuators' delay, ms; ``noise_scale``: the sensing profile's pose noise
  std, position and yaw, times this (0: exact poses, still through the Kalman filter);
  ``friction_scale``: x the tyre friction), and the key of that name lists the axis' values,
  e.g. ``x = "delay_ms"``, ``delay_ms = [0, 20, 40]``. Another axis key with one number, or
  ``sensing`` (a profile name), fixes it for the grid's runs; what the grid does not set is
  drawn from the distributions as for any sample (so ``[[friction]]`` jitters the grip of
  every run of a delay x noise map). A grid with a ``noise_scale`` needs every one of its runs
  on a pose profile (``[sensing] profile``, ``[noise] probability = 1`` or its own
  ``sensing``). ``name`` names the map (``Sample.grid``). The samples: ``runs`` rounds, in
  each one run of every cell of every grid that has that many rounds (grids in file order,
  cells ``y`` outer, ``x`` inner), so the first ``--runs N`` cover the cells evenly; the
  sweep's runs are all of them (``[sweep] runs``, if given, must be their number).
- ``[[case]]`` (instead of the distributions): a fixed run per table with ``name`` and any of
  ``task``, ``laps``, ``controller``, ``reference``, ``library``, ``friction_scale``,
  ``delay_ms``, ``noise``, ``sensing`` (a profile name; ``noise = true`` is ``degraded``),
  ``noise_scale`` (x the profile's pose noise std, default 1),
  ``seed``, ``start``, ``rotation_deg``, ``translation_m``, ``max_time_s``, ``params`` (the
  case's own overrides, ``params.planner.dwell = 0.5`` or ``params = {planner = {dwell =
  0.5}}``, on top of the file's ``[params]``; a later value wins) (the rest from ``[sweep]`` /
  ``[controller]``; nominal platform).

Sample ``i`` of a distribution depends only on ``(seed, i)``: it is drawn from
``numpy.random.default_rng([seed, i])``, one uniform number per parameter in a fixed order
(so a sweep resumes or extends with the same samples, and changing one distribution leaves
the other parameters of every sample as they were); a ``[sensing]`` section's profile is
drawn after all of them (a sweep without one samples exactly as before). A grid sample is
the distribution's sample ``i`` with the grid's values in place of the drawn ones.

A sweep file given by a bare name (``--config envelope``) that is no file is the shipped
``mjdrift/config/sweeps/NAME.toml``.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from mjdrift.params import CONFIG_DIR

SCHEMA_VERSION = 1
SWEEPS_DIR = CONFIG_DIR / "sweeps"
DEFAULT_CONFIG = SWEEPS_DIR / "default.toml"
NOMINAL = "nominal"  # the shipped library (mjdrift.resources.shipped_library_dir())
STARTS = ("rest", "drift")
MAX_DELAY_MS = 500.0  # mjdrift.sim.physics.Perturbation's limit
NOISE_SEED_LIMIT = 2**31 - 1
MAX_NOISE_SCALE = 20.0  # x a profile's pose noise std (degraded x 20: 0.1 m, 0.2 rad)
# The parameters a [[grid]] may put on an axis or fix, with their (inclusive) limits.
GRID_AXES = {"delay_ms": (0.0, MAX_DELAY_MS), "noise_scale": (0.0, MAX_NOISE_SCALE),
             "friction_scale": (0.0, None)}
# The order of the uniform numbers drawn for a sample (one each, always all of them).
DRAWS = ("task", "friction_range", "friction_scale", "delay", "noise", "start",
         "rotation", "translation_x", "translation_y")


def controller_names() -> tuple[str, ...]:
    """The controllers ``mjdrift.controllers.make`` builds (the ``[controller] name``s)."""
    from mjdrift.control.controllers import CONTROLLERS

    return tuple(CONTROLLERS)


def reference_names() -> tuple[str, ...]:
    """The planner's reference methods (the ``[controller] reference``s)."""
    from mjdrift.datadriven import REFERENCE_METHODS

    return tuple(REFERENCE_METHODS)


class SweepConfigError(ValueError):
    """A sweep file that cannot be used: one line naming the file and the key."""


@dataclass(frozen=True)
class FrictionRange:
    """Friction scale uniform in [low, high], driven with ``library``."""

    low: float
    high: float
    library: str = NOMINAL  # "nominal", a shipped library folder's name, or an absolute path
    weight: float = 1.0


@dataclass(frozen=True)
class Range:
    """A uniform range [low, high] (low == high: a fixed value)."""

    low: float
    high: float

    def at(self, u: float) -> float:
        return self.low + u * (self.high - self.low) if self.high > self.low else self.low

    @property
    def varies(self) -> bool:
        return self.high > self.low


@dataclass(frozen=True)
class Placement:
    rotation_deg: Range = Range(0.0, 0.0)
    translation_x_m: Range = Range(0.0, 0.0)
    translation_y_m: Range = Range(0.0, 0.0)


@dataclass(frozen=True)
class Grid:
    """One ``[[grid]]`` map: ``runs`` runs of every (x, y) cell, ``fixed`` values set for all
    of them (axis names of :data:`GRID_AXES`, or ``sensing``)."""

    name: str
    x: str
    x_values: tuple[float, ...]
    y: str
    y_values: tuple[float, ...]
    runs: int = 1
    fixed: tuple[tuple[str, Any], ...] = ()

    @property
    def cells(self) -> list[tuple[float, float]]:
        """The (x, y) values of the cells, y outer, x inner."""
        return [(xv, yv) for yv in self.y_values for xv in self.x_values]

    def value(self, key: str) -> Any:
        """The grid's fixed value of ``key`` (None when it does not fix it)."""
        return dict(self.fixed).get(key)


@dataclass(frozen=True)
class Sample:
    """Everything that determines one run (the row's ``params``)."""

    index: int
    name: str
    task: str  # a built-in name or an absolute task file path
    laps: int
    controller: str
    reference: str
    library: str  # "nominal", a shipped library folder's name, or an absolute path
    friction_scale: float
    delay_ms: float | None  # None: params.toml's delays
    noise: bool  # the controller sees an estimate (sensing is not "ideal")
    seed: int
    start: str
    rotation_deg: float = 0.0
    translation_m: tuple[float, float] = (0.0, 0.0)
    max_time_s: float | None = None  # None: metrics.toml's time limit
    planner: str = "tuned"  # the planner variant (mjdrift.control.planner_variants.variant_overlay)
    sensing: str = "ideal"  # the sensing profile (mjdrift.sensing; noise alone: degraded)
    noise_scale: float = 1.0  # x the sensing profile's pose noise std (position and yaw)
    grid: str = ""  # the [[grid]] map the sample is a cell run of ("": none)
    # params.toml overrides ({section: {key: value}}: the sweep file's [params] and the case's)
    overrides: dict[str, dict[str, Any]] = field(default_factory=dict)

    __hash__ = None  # holds a dict

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["translation_m"] = list(self.translation_m)
        return out

    def overrides_text(self) -> str:
        """``planner.dwell=0.5, tyre.friction=0.3`` (empty without overrides)."""
        return overrides_text(self.overrides)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Sample:
        data = dict(data)
        data["translation_m"] = tuple(data.get("translation_m", (0.0, 0.0)))
        # Rows written before the sensing profiles: noise was the degraded profile.
        data.setdefault("sensing", "degraded" if data.get("noise") else "ideal")
        data["overrides"] = {k: dict(v) for k, v in (data.get("overrides") or {}).items()}
        return cls(**data)


def overrides_text(overrides: Mapping[str, Mapping[str, Any]]) -> str:
    """``planner.dwell=0.5, tyre.friction=0.3`` for an overlay (empty for none)."""
    import json

    return ", ".join(f"{section}.{key}={json.dumps(value)}"
                     for section, table in overrides.items() for key, value in table.items())


@dataclass(frozen=True)
class SweepConfig:
    """A validated sweep file (see the module docstring)."""

    name: str
    source: str
    runs: int
    seed: int
    tasks: tuple[str, ...]
    laps: int
    start: tuple[str, ...]
    controller: str
    reference: str
    planner: str = "tuned"  # the planner variant of every run
    friction: tuple[FrictionRange, ...] = (FrictionRange(1.0, 1.0),)
    delay_ms: Range | None = None
    noise_probability: float = 0.0
    noise_seed: int | None = None  # None: drawn per sample
    sensing: tuple[tuple[str, float], ...] = ()  # [sensing] profiles and weights (): [noise]
    placement: Placement = Placement()
    max_time_s: float | None = None
    goal: float = 0.98
    bins: int = 5
    save_runs: bool = False
    cases: tuple[Sample, ...] = field(default=())
    params: dict[str, dict[str, Any]] = field(default_factory=dict)  # [params] overrides
    grids: tuple[Grid, ...] = ()  # [[grid]] maps (their cells' runs are the samples)

    __hash__ = None  # holds a dict

    @property
    def fixed(self) -> bool:
        """A list of named runs rather than a distribution."""
        return bool(self.cases)

    def with_overrides(self, runs: int | None = None, seed: int | None = None) -> SweepConfig:
        """The config with ``--runs`` / ``--seed`` applied (SweepConfigError if unusable)."""
        changes: dict[str, Any] = {}
        if runs is not None:
            if isinstance(runs, bool) or not isinstance(runs, int) or runs < 1:
                raise SweepConfigError(f"runs must be a whole number >= 1, got {runs!r}")
            if self.fixed and runs > len(self.cases):
                raise SweepConfigError(f"{self.source}: lists {len(self.cases)} runs "
                                       f"([[case]]), cannot run {runs}")
            if self.grids and runs > grid_runs(self.grids):
                raise SweepConfigError(f"{self.source}: its [[grid]] cells hold "
                                       f"{grid_runs(self.grids)} runs, cannot run {runs}")
            changes["runs"] = runs
        if seed is not None:
            if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
                raise SweepConfigError(f"seed must be a whole number >= 0, got {seed!r}")
            changes["seed"] = seed
        return _replace(self, **changes)

    def samples(self, runs: int | None = None) -> list[Sample]:
        """Samples 0 .. runs-1 (default ``self.runs``)."""
        n = self.runs if runs is None else runs
        if self.fixed:
            return list(self.cases[:n])
        return [self.sample(i) for i in range(n)]

    def sample(self, index: int) -> Sample:
        """Sample ``index``: a function of (seed, index) and the distributions only."""
        if self.fixed:
            return self.cases[index]
        rng = np.random.default_rng([self.seed, index])
        u = dict(zip(DRAWS, rng.random(len(DRAWS)).tolist(), strict=True))
        drawn_seed = int(rng.integers(0, NOISE_SEED_LIMIT))
        task = self.tasks[_pick(u["task"], [1.0] * len(self.tasks))]
        friction = self.friction[_pick(u["friction_range"], [r.weight for r in self.friction])]
        noise = u["noise"] < self.noise_probability
        sensing = "degraded" if noise else "ideal"
        if self.sensing:  # drawn last: a sweep without [sensing] samples as before
            sensing = self.sensing[_pick(float(rng.random()), [w for _, w in self.sensing])][0]
            noise = sensing != "ideal"
        values: dict[str, Any] = {
            "friction_scale": Range(friction.low, friction.high).at(u["friction_scale"]),
            "delay_ms": None if self.delay_ms is None else self.delay_ms.at(u["delay"]),
            "noise_scale": 1.0, "sensing": sensing}
        grid = ""
        if self.grids:  # the cell's values in place of the drawn ones
            g, (xv, yv) = grid_cell(self.grids, index)
            values.update(dict(g.fixed))
            values.update({g.x: xv, g.y: yv})
            grid = g.name
            noise = values["sensing"] != "ideal"
        p = self.placement
        return Sample(
            index=index, name=f"s{index:05d}", task=task, laps=self.laps,
            controller=self.controller, reference=self.reference, planner=self.planner,
            library=friction.library,
            noise=noise,
            seed=(drawn_seed if self.noise_seed is None else self.noise_seed) if noise else 0,
            start=self.start[_pick(u["start"], [1.0] * len(self.start))],
            rotation_deg=p.rotation_deg.at(u["rotation"]),
            translation_m=(p.translation_x_m.at(u["translation_x"]),
                           p.translation_y_m.at(u["translation_y"])),
            max_time_s=self.max_time_s, overrides=_copy(self.params), grid=grid, **values)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready description (the sweep's manifest)."""
        out = asdict(self)
        out["cases"] = [c.to_dict() for c in self.cases]
        return out


def grid_runs(grids: Sequence[Grid]) -> int:
    """The runs of all the cells of ``grids``."""
    return sum(len(g.cells) * g.runs for g in grids)


def grid_cell(grids: Sequence[Grid], index: int) -> tuple[Grid, tuple[float, float]]:
    """(grid, (x, y)) of sample ``index``: round after round, in each one run of every cell
    of every grid with that many rounds (grids in order, cells as :attr:`Grid.cells`)."""
    if not 0 <= index < grid_runs(grids):
        raise IndexError(f"sample {index} is beyond the grids' {grid_runs(grids)} runs")
    left = index
    for round_ in range(max(g.runs for g in grids)):
        for g in grids:
            if round_ < g.runs:
                cells = g.cells
                if left < len(cells):
                    return g, cells[left]
                left -= len(cells)
    raise AssertionError("unreachable")


def _copy(overlay: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    return {section: dict(table) for section, table in overlay.items()}


def _replace(config: SweepConfig, **changes: Any) -> SweepConfig:
    values = {f.name: getattr(config, f.name) for f in fields(config)}
    values.update(changes)
    return SweepConfig(**values)


def _pick(u: float, weights: Sequence[float]) -> int:
    """The index whose share of the cumulative ``weights`` holds ``u`` in [0, 1)."""
    total = float(sum(weights))
    acc = 0.0
    for i, w in enumerate(weights):
        acc += w / total
        if u < acc:
            return i
    return len(weights) - 1


# --- reading and validating -----------------------------------------------------------------

class _Reader:
    """Checks of one sweep file's values; every error names the file and the key."""

    def __init__(self, source: str, base: Path):
        self.source = source
        self.base = base

    def fail(self, where: str, message: str) -> SweepConfigError:
        return SweepConfigError(f"{self.source}: {where}: {message}")

    def keys(self, table: Any, where: str, allowed: Sequence[str]) -> dict:
        if not isinstance(table, dict):
            raise self.fail(where, f"expected a table, got {type(table).__name__}")
        unknown = sorted(set(table) - set(allowed))
        if unknown:
            raise self.fail(f"{where}.{unknown[0]}" if where else unknown[0],
                            f"unknown key (valid: {', '.join(allowed)})")
        return table

    def number(self, value: Any, where: str, *, low: float | None = None,
               high: float | None = None, positive: bool = False) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float) \
                or not math.isfinite(value):
            raise self.fail(where, f"must be a finite number, got {value!r}")
        value = float(value)
        if positive and value <= 0:
            raise self.fail(where, f"must be > 0, got {value}")
        if (low is not None and value < low) or (high is not None and value > high):
            raise self.fail(where, f"must be between {low} and {high}, got {value}")
        return value

    def integer(self, value: Any, where: str, *, low: int = 0) -> int:
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise self.fail(where, f"must be a whole number >= {low}, got {value!r}")
        return value

    def string(self, value: Any, where: str, choices: Sequence[str] | None = None) -> str:
        if not isinstance(value, str) or not value:
            raise self.fail(where, f"must be a non-empty string, got {value!r}")
        if choices is not None and value not in choices:
            raise self.fail(where, f"must be one of {', '.join(choices)}, got {value!r}")
        return value

    def range(self, value: Any, where: str, **limits: Any) -> Range:
        if not isinstance(value, list) or len(value) != 2:
            raise self.fail(where, f"must be two numbers [low, high], got {value!r}")
        low = self.number(value[0], f"{where}[0]", **limits)
        high = self.number(value[1], f"{where}[1]", **limits)
        if high < low:
            raise self.fail(where, f"low {low} is above high {high}")
        return Range(low, high)

    def strings(self, value: Any, where: str, choices: Sequence[str] | None = None
                ) -> tuple[str, ...]:
        if isinstance(value, str):
            value = [value]
        if not isinstance(value, list) or not value:
            raise self.fail(where, f"must be a non-empty list of strings, got {value!r}")
        return tuple(self.string(v, f"{where}[{i}]", choices) for i, v in enumerate(value))

    def task(self, value: Any, where: str) -> str:
        from mjdrift.tasks import builtin_names

        name = self.string(value, where)
        if name in builtin_names():
            return name
        path = Path(name) if Path(name).is_absolute() else self.base / name
        if not path.is_file():
            raise self.fail(where, f"{name!r} is neither a built-in task "
                                   f"({', '.join(builtin_names())}) nor a task file")
        return str(path.resolve())

    def sensing(self, value: Any, where: str) -> str:
        return self.string(value, where, _profile_names())

    def library(self, value: Any, where: str) -> str:
        name = self.string(value, where)
        if name == NOMINAL:
            return name
        from mjdrift.resources import shipped_library_dir

        if "/" not in name and "\\" not in name and (shipped_library_dir() / name).is_dir():
            return name
        path = Path(name) if Path(name).is_absolute() else self.base / name
        if not path.is_dir():
            raise self.fail(where, f"{name!r} is neither {NOMINAL!r}, a shipped library "
                                   f"folder nor a library directory")
        return str(path.resolve())


SWEEP_KEYS = ("name", "runs", "seed", "tasks", "laps", "start", "max_time_s")
CONTROLLER_KEYS = ("name", "reference", "planner")
CASE_KEYS = ("name", "task", "laps", "controller", "reference", "library", "friction_scale",
             "delay_ms", "noise", "sensing", "noise_scale", "seed", "start", "rotation_deg",
             "translation_m", "max_time_s", "params")
TOP_KEYS = ("schema_version", "sweep", "controller", "friction", "delay", "noise", "sensing",
            "placement", "report", "output", "params", "case", "grid")
GRID_KEYS = ("name", "x", "y", "runs", "sensing", *GRID_AXES)
DISTRIBUTION_KEYS = ("friction", "delay", "noise", "sensing", "placement")


def load_sweep_config(path: str | Path | None = None) -> SweepConfig:
    """Read and validate a sweep file (default: the shipped ``default.toml``); raises
    :class:`SweepConfigError` naming the file and the key."""
    path = Path(path) if path is not None else DEFAULT_CONFIG
    if not path.is_file() and not path.suffix and len(path.parts) == 1 \
            and (SWEEPS_DIR / f"{path}.toml").is_file():
        path = SWEEPS_DIR / f"{path}.toml"  # a shipped sweep by name: --config envelope
    if not path.is_file():
        shipped = ", ".join(sorted(p.stem for p in SWEEPS_DIR.glob("*.toml")))
        raise SweepConfigError(f"sweep config not found: {path} (shipped, by name: "
                               f"{shipped})")
    try:
        with path.open("rb") as fh:
            data = tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise SweepConfigError(f"{path}: not valid TOML ({exc})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SweepConfigError(f"{path}: cannot read ({exc})") from None
    return sweep_config_from_dict(data, str(path), path.resolve().parent)


def sweep_config_from_dict(data: Mapping[str, Any], source: str = "<memory>",
                           base: Path | None = None) -> SweepConfig:
    """:func:`load_sweep_config` on a parsed file (task and library paths relative to
    ``base``, default the current directory)."""
    r = _Reader(source, base if base is not None else Path.cwd())
    data = r.keys(dict(data), "", TOP_KEYS)
    if data.get("schema_version") != SCHEMA_VERSION:
        raise r.fail("schema_version", f"must be {SCHEMA_VERSION}, got "
                                       f"{data.get('schema_version')!r}")
    sweep = r.keys(data.get("sweep", {}), "[sweep]", SWEEP_KEYS)
    runs, max_time, common = _sweep_section(r, sweep, source)
    common.update(_controller_section(r, data))
    common["max_time_s"] = max_time
    common.update(_report_sections(r, data))
    common["params"] = _params(r, data.get("params", {}), "[params]")
    if "case" in data:
        if "grid" in data:
            raise r.fail("[[grid]]", "a sweep of [[case]] runs has no grid: drop one of them")
        return _case_sweep(r, data, sweep, runs, common)
    friction = _friction_ranges(r, data)
    delay = _delay_range(r, data)
    noise = _sensing_section(r, data) if "sensing" in data else _noise_section(r, data)
    placement = _placement(r, data)
    grids = _grids(r, data, noise) if "grid" in data else ()
    if grids:
        total = grid_runs(grids)
        if "runs" in sweep and runs != total:
            raise r.fail("[sweep] runs", f"{runs} but the [[grid]] cells hold {total} runs "
                                         f"(drop it: a grid sweep runs them all)")
        runs = total
    return SweepConfig(runs=runs, friction=friction, delay_ms=delay, **noise,
                       placement=placement, grids=grids, **common)


def _sweep_section(r: _Reader, sweep: dict[str, Any], source: str
                   ) -> tuple[int, float | None, dict[str, Any]]:
    """([sweep] runs, max_time_s (s or None), the other SweepConfig fields of [sweep]: name,
    source, seed, tasks, laps, start)."""
    name = r.string(sweep.get("name", Path(source).stem), "[sweep] name")
    runs = r.integer(sweep.get("runs", 1), "[sweep] runs", low=1)
    seed = r.integer(sweep.get("seed", 0), "[sweep] seed")
    if "tasks" not in sweep:
        raise r.fail("[sweep] tasks", "missing (a list of task names or files)")
    tasks = tuple(r.task(t, f"[sweep] tasks[{i}]")
                  for i, t in enumerate(r.strings(sweep["tasks"], "[sweep] tasks")))
    laps = r.integer(sweep.get("laps", 1), "[sweep] laps", low=1)
    start = r.strings(sweep.get("start", ["rest"]), "[sweep] start", STARTS)
    max_time = None
    if "max_time_s" in sweep:
        max_time = r.number(sweep["max_time_s"], "[sweep] max_time_s", positive=True)
    return runs, max_time, dict(name=name, source=source, seed=seed, tasks=tasks, laps=laps,
                                start=start)


def _controller_section(r: _Reader, data: dict[str, Any]) -> dict[str, Any]:
    """The SweepConfig fields of [controller]: controller, reference, planner."""
    from mjdrift.control.planner_variants import variant_overlay

    ctl = r.keys(data.get("controller", {}), "[controller]", CONTROLLER_KEYS)
    controller = r.string(ctl.get("name", "planner"), "[controller] name", controller_names())
    reference = r.string(ctl.get("reference", "table"), "[controller] reference",
                         reference_names())
    planner = ctl.get("planner", "tuned")
    if not isinstance(planner, str):
        raise r.fail("[controller] planner", f"must be a planner variant name, got {planner!r}")
    try:
        variant_overlay(planner)
    except ValueError as err:
        raise r.fail("[controller] planner", str(err)) from None
    if planner != "tuned" and controller != "planner":
        raise r.fail("[controller] planner", f"names a variant of the planner, but the "
                                             f"controller is {controller!r}")
    return dict(controller=controller, reference=reference, planner=planner)


def _report_sections(r: _Reader, data: dict[str, Any]) -> dict[str, Any]:
    """The SweepConfig fields of [report] and [output]: goal, bins, save_runs."""
    report = r.keys(data.get("report", {}), "[report]", ("goal", "bins"))
    goal = r.number(report.get("goal", 0.98), "[report] goal", low=0.0, high=1.0)
    bins = r.integer(report.get("bins", 5), "[report] bins", low=1)
    output = r.keys(data.get("output", {}), "[output]", ("save_runs",))
    save_runs = output.get("save_runs", False)
    if not isinstance(save_runs, bool):
        raise r.fail("[output] save_runs", f"must be true or false, got {save_runs!r}")
    return dict(goal=goal, bins=bins, save_runs=save_runs)


def _case_sweep(r: _Reader, data: dict[str, Any], sweep: dict[str, Any], runs: int,
                common: dict[str, Any]) -> SweepConfig:
    """A sweep of the [[case]] runs (nothing sampled)."""
    given = [k for k in DISTRIBUTION_KEYS if k in data]
    if given:
        raise r.fail(given[0], "a sweep of [[case]] runs samples nothing: drop this table "
                               "(or the [[case]] tables)")
    cases = data["case"]
    if not isinstance(cases, list) or not cases:
        raise r.fail("[[case]]", "must be a non-empty array of tables")
    samples = tuple(_case(r, c, i, common) for i, c in enumerate(cases))
    names = [s.name for s in samples]
    dup = next((n for n in names if names.count(n) > 1), None)
    if dup is not None:
        raise r.fail(f"[[case]] name {dup!r}", "appears twice")
    if "runs" in sweep and runs != len(samples):
        raise r.fail("[sweep] runs", f"{runs} but {len(samples)} [[case]] tables")
    return SweepConfig(runs=len(samples), cases=samples, **common)


def _params(r: _Reader, table: Any, where: str,
            base: Mapping[str, Mapping[str, Any]] | None = None) -> dict[str, dict[str, Any]]:
    """A [params] table of parameter overrides (``SECTION.KEY = value``) merged onto
    ``base``: names checked as ``--set``'s, the values by loading params.toml with them."""
    from mjdrift.params import ParameterError, check_overlay, load_params, merge_overlays

    if not isinstance(table, dict):
        raise r.fail(where, "expected a table of SECTION.KEY = value overrides, got "
                            f"{type(table).__name__}")
    try:
        check_overlay(table, f"{r.source}: {where}")
        overlay = merge_overlays(base or {}, table)
        if table:
            load_params(overlay=overlay)
    except ParameterError as exc:
        text = str(exc)
        if not text.startswith(r.source):
            text = f"{r.source}: {where}: {text}"
        raise SweepConfigError(text) from None
    return overlay


def _friction_ranges(r: _Reader, data: dict[str, Any]) -> tuple[FrictionRange, ...]:
    """The [[friction]] ranges (tyre friction scale, library, weight; default the nominal
    friction)."""
    friction = data.get("friction", [{"scale": [1.0, 1.0]}])
    if not isinstance(friction, list) or not friction:
        raise r.fail("[[friction]]", "must be a non-empty array of tables")
    ranges = []
    for i, table in enumerate(friction):
        where = f"[[friction]] {i}"
        table = r.keys(table, where, ("scale", "library", "weight"))
        if "scale" not in table:
            raise r.fail(f"{where} scale", "missing ([low, high])")
        rng = r.range(table["scale"], f"{where} scale", positive=True)
        ranges.append(FrictionRange(rng.low, rng.high,
                                    r.library(table.get("library", NOMINAL), f"{where} library"),
                                    r.number(table.get("weight", 1.0), f"{where} weight",
                                             positive=True)))
    return tuple(ranges)


def _delay_range(r: _Reader, data: dict[str, Any]) -> Range | None:
    """The [delay] range (ms), or None."""
    if "delay" not in data:
        return None
    table = r.keys(data["delay"], "[delay]", ("ms",))
    if "ms" not in table:
        raise r.fail("[delay] ms", "missing ([low, high] in ms)")
    return r.range(table["ms"], "[delay] ms", low=0.0, high=MAX_DELAY_MS)


def _noise_section(r: _Reader, data: dict[str, Any]) -> dict[str, Any]:
    """The SweepConfig fields of [noise]: noise_probability, noise_seed (None: drawn)."""
    noise = r.keys(data.get("noise", {}), "[noise]", ("probability", "seed"))
    probability = r.number(noise.get("probability", 0.0), "[noise] probability",
                           low=0.0, high=1.0)
    noise_seed = noise.get("seed", "drawn")
    if noise_seed == "drawn":
        noise_seed = None
    else:
        noise_seed = r.integer(noise_seed, "[noise] seed (\"drawn\" or an integer)")
    return dict(noise_probability=probability, noise_seed=noise_seed)


def _sensing_section(r: _Reader, data: dict[str, Any]) -> dict[str, Any]:
    """The SweepConfig fields of [sensing]: sensing (profiles and weights), noise_probability
    (the weight of the profiles other than ideal), noise_seed."""
    if "noise" in data:
        raise r.fail("[noise]", "give either [noise] (the degraded profile) or [sensing]")
    table = r.keys(data["sensing"], "[sensing]", ("profile", "profiles", "seed"))
    if ("profile" in table) == ("profiles" in table):
        raise r.fail("[sensing]", "give one of profile (a name) or profiles (name = weight)")
    if "profile" in table:
        weights = {r.sensing(table["profile"], "[sensing] profile"): 1.0}
    else:
        profiles = r.keys(table["profiles"], "[sensing] profiles", _profile_names())
        if not profiles:
            raise r.fail("[sensing] profiles", "must name at least one profile")
        weights = {name: r.number(w, f"[sensing] profiles.{name}", positive=True)
                   for name, w in profiles.items()}
    total = sum(weights.values())
    seed = table.get("seed", "drawn")
    seed = None if seed == "drawn" else r.integer(seed, "[sensing] seed (\"drawn\" or an integer)")
    return dict(sensing=tuple(weights.items()), noise_seed=seed,
                noise_probability=sum(w for n, w in weights.items() if n != "ideal") / total)


def _grids(r: _Reader, data: dict[str, Any], noise: dict[str, Any]) -> tuple[Grid, ...]:
    """The [[grid]] maps (see the module docstring)."""
    tables = data["grid"]
    if not isinstance(tables, list) or not tables:
        raise r.fail("[[grid]]", "must be a non-empty array of tables")
    grids = []
    for i, table in enumerate(tables):
        table = r.keys(table, f"[[grid]] {i}", GRID_KEYS)
        if "name" not in table:
            raise r.fail(f"[[grid]] {i} name", "missing (the map's name)")
        name = r.string(table["name"], f"[[grid]] {i} name")
        where = f"[[grid]] {name!r}"
        if any(g.name == name for g in grids):
            raise r.fail(where, "appears twice")
        axes = []
        for axis in ("x", "y"):
            if axis not in table:
                raise r.fail(f"{where} {axis}", f"missing (one of {', '.join(GRID_AXES)})")
            key = r.string(table[axis], f"{where} {axis}", tuple(GRID_AXES))
            if key not in table:
                raise r.fail(f"{where} {key}", f"missing: the values of the {axis} axis")
            axes.append((key, _axis_values(r, table[key], f"{where} {key}", key)))
        if axes[0][0] == axes[1][0]:
            raise r.fail(f"{where} y", f"the same parameter as x ({axes[0][0]!r})")
        fixed: list[tuple[str, Any]] = []
        for key, (low, high) in GRID_AXES.items():
            if key in table and key not in (axes[0][0], axes[1][0]):
                fixed.append((key, r.number(table[key], f"{where} {key} (a fixed value)",
                                            low=low, high=high, positive=key == "friction_scale")))
        if "sensing" in table:
            fixed.append(("sensing", r.sensing(table["sensing"], f"{where} sensing")))
        grid = Grid(name=name, x=axes[0][0], x_values=axes[0][1], y=axes[1][0],
                    y_values=axes[1][1], runs=r.integer(table.get("runs", 1), f"{where} runs",
                                                        low=1), fixed=tuple(fixed))
        _check_grid_sensing(r, grid, where, noise)
        grids.append(grid)
    return tuple(grids)


def _axis_values(r: _Reader, value: Any, where: str, key: str) -> tuple[float, ...]:
    low, high = GRID_AXES[key]
    if not isinstance(value, list) or not value:
        raise r.fail(where, f"must be a non-empty list of numbers (the axis' values), got "
                            f"{value!r}")
    values = tuple(r.number(v, f"{where}[{k}]", low=low, high=high,
                            positive=key == "friction_scale") for k, v in enumerate(value))
    if len(set(values)) != len(values):
        raise r.fail(where, f"lists a value twice: {list(values)}")
    return values


def _check_grid_sensing(r: _Reader, grid: Grid, where: str, noise: dict[str, Any]) -> None:
    """A grid that scales the pose noise must run every cell on a pose profile, within the
    sensing file's limits of the scaled std."""
    from mjdrift.sensing import LIMITS, SensingError, profile

    scales = list(grid.x_values if grid.x == "noise_scale" else
                  grid.y_values if grid.y == "noise_scale" else ())
    if grid.value("noise_scale") is not None:
        scales.append(grid.value("noise_scale"))
    if not scales or scales == [1.0]:
        return
    if grid.value("sensing") is not None:
        names = {grid.value("sensing")}
    elif noise.get("sensing"):
        names = {n for n, _ in noise.get("sensing")}
    else:
        p = noise["noise_probability"]
        names = {"degraded"} if p == 1.0 else {"ideal"} if p == 0.0 else {"ideal", "degraded"}
    try:
        profiles = [profile(n) for n in sorted(names)]
    except SensingError as exc:
        raise SweepConfigError(str(exc)) from None
    for prof in profiles:
        if not prof.estimated:
            raise r.fail(f"{where} noise_scale", f"scales the pose noise, but its runs may "
                                                 f"have sensing {prof.name!r} (the true state, "
                                                 f"no noise): give [sensing] profile = "
                                                 f"\"degraded\" (or the grid's sensing)")
        for key in ("pos_noise_std", "yaw_noise_std"):
            top = max(scales) * getattr(prof, key)
            if top > LIMITS[key][1]:
                raise r.fail(f"{where} noise_scale", f"{max(scales):g} x {prof.name}'s "
                                                     f"{key} is {top:g}, beyond "
                                                     f"{LIMITS[key][1]:g}")


def _profile_names() -> tuple[str, ...]:
    from mjdrift.sensing import SensingError, profile_names

    try:
        return profile_names()
    except SensingError as exc:
        raise SweepConfigError(str(exc)) from None


def _placement(r: _Reader, data: dict[str, Any]) -> Placement:
    """The [placement] ranges (rotation deg, translation m), default none."""
    if "placement" not in data:
        return Placement()
    table = r.keys(data["placement"], "[placement]", ("rotation_deg", "translation_m"))
    rot = r.range(table.get("rotation_deg", [0.0, 0.0]), "[placement] rotation_deg",
                  low=-360.0, high=360.0)
    tr = table.get("translation_m", [[0.0, 0.0], [0.0, 0.0]])
    if not isinstance(tr, list) or len(tr) != 2:
        raise r.fail("[placement] translation_m",
                     f"must be [[xlow, xhigh], [ylow, yhigh]], got {tr!r}")
    return Placement(rot, r.range(tr[0], "[placement] translation_m[0]"),
                     r.range(tr[1], "[placement] translation_m[1]"))


def _case(r: _Reader, table: Any, index: int, common: dict) -> Sample:
    where = f"[[case]] {index}"
    table = r.keys(table, where, CASE_KEYS)
    if "name" not in table:
        raise r.fail(f"{where} name", "missing")
    name = r.string(table["name"], f"{where} name")
    where = f"[[case]] {name!r}"
    delay = table.get("delay_ms")
    noise = table.get("noise", False)
    if not isinstance(noise, bool):
        raise r.fail(f"{where} noise", f"must be true or false, got {noise!r}")
    sensing = "degraded" if noise else "ideal"
    if "sensing" in table:
        sensing = r.sensing(table["sensing"], f"{where} sensing")
        if noise and sensing != "degraded":
            raise r.fail(f"{where} noise", f"noise = true is sensing \"degraded\": it "
                                           f"contradicts sensing {sensing!r}")
        noise = sensing != "ideal"
    noise_scale = r.number(table.get("noise_scale", 1.0), f"{where} noise_scale", low=0.0,
                           high=MAX_NOISE_SCALE)
    if noise_scale != 1.0 and not noise:
        raise r.fail(f"{where} noise_scale", "scales the pose noise of a run without any "
                                             "(give sensing, a pose profile, or noise = true)")
    tr = table.get("translation_m", [0.0, 0.0])
    if not isinstance(tr, list) or len(tr) != 2:
        raise r.fail(f"{where} translation_m", f"must be [x, y] in m, got {tr!r}")
    max_time = table.get("max_time_s", common["max_time_s"])
    overrides = _params(r, table.get("params", {}), f"{where} params", common["params"])
    return Sample(
        index=index, name=name,
        task=r.task(table["task"], f"{where} task") if "task" in table
        else common["tasks"][0],
        laps=r.integer(table.get("laps", common["laps"]), f"{where} laps", low=1),
        controller=r.string(table.get("controller", common["controller"]),
                            f"{where} controller", controller_names()),
        reference=r.string(table.get("reference", common["reference"]), f"{where} reference",
                           reference_names()),
        planner=common["planner"],
        library=r.library(table.get("library", NOMINAL), f"{where} library"),
        friction_scale=r.number(table.get("friction_scale", 1.0), f"{where} friction_scale",
                                positive=True),
        delay_ms=None if delay is None else r.number(delay, f"{where} delay_ms", low=0.0,
                                                     high=MAX_DELAY_MS),
        noise=noise, sensing=sensing, noise_scale=noise_scale,
        seed=r.integer(table.get("seed", 0), f"{where} seed"),
        start=r.string(table.get("start", common["start"][0]), f"{where} start", STARTS),
        rotation_deg=r.number(table.get("rotation_deg", 0.0), f"{where} rotation_deg",
                              low=-360.0, high=360.0),
        translation_m=(r.number(tr[0], f"{where} translation_m[0]"),
                       r.number(tr[1], f"{where} translation_m[1]")),
        max_time_s=None if max_time is None else r.number(max_time, f"{where} max_time_s",
                                                          positive=True),
        overrides=overrides)
