"""The primitive library on disk: save, manifest, load and validate.

Layout of a library directory (default ``primitives/`` at the repository root)::

    manifest.json                      schema version, provenance, list of files + sha256
    README.md                          this format, in words (written on every save)
    ideal/<direction>_r<r0>_b<beta0>_v<V0>.json   bicycle-model primitives (trajopt)
    real/<direction>_r<r0>_b<beta0>_v<V0>.json    primitives recorded on the MuJoCo car

e.g. ``ideal/ccw_to_cw_r1.9_b-1.0_v1.9.json`` (the nominal grid point, 1 decimal at least).
Each primitive file is one JSON object (UTF-8)::

    schema_version  int, LIBRARY_SCHEMA_VERSION
    kind            "ideal" | "real"
    direction       "ccw_to_cw" | "cw_to_ccw"
    grid_point      [r0 rad/s, beta0 rad, V0 m/s], nominal initial reduced state
    dt              s, sample period of tau (the control period)
    columns         ["r", "beta", "V", "omega", "delta"]
    tau             T rows of those columns (rad/s, rad, m/s, rad/s, rad)
    dx_b, dy_b      m, end-minus-start CoM position in the initial body frame (x fwd, y left)
    dpsi            rad, yaw change
    info            free-form diagnostics (solver status, cost, knots, calibration results)

Floats are written with Python's shortest round-trip repr, so a load gives back the exact
doubles.  ``manifest.json`` holds ``schema_version``, ``created_utc``, ``provenance`` (sha256 of
the car and scene models, whole-file sha256 of params/bicycle/trajopt.toml in ``config_sha256``,
per-section sha256 of those and calibration.toml in ``config_section_sha256``, tyre friction,
tool versions, any caller fields) and ``files``: [{path, sha256, kind, direction,
grid_point}].  Only files listed there are loaded; every write goes to a temporary sibling
first and is moved into place with ``os.replace``, so an interrupted run leaves either the old
or the new file, never half of one.

:func:`load_library` checks all of it and raises :class:`LibraryError` naming the file and the
fix; a library built for other models (models/*.xml changed) is refused: re-run
``python scripts/calibrate.py``.  The hashes only prove that nothing changed since the
manifest was written, so the content is checked too (:func:`check_primitive`): the path is a
``<kind>/<name>.json`` inside the library named after the primitive's own direction and grid
point (and agreeing with its manifest entry), ``dt`` is the control period of params.toml,
every sample within plausible ranges (speed, yaw rate, the actuator limits of params.toml),
the displacements within what the speeds allow, the sideslip signs those of the direction
(counter-clockwise start of ``ccw_to_cw``: beta < 0 < r at the grid point and the first
sample, clockwise end), the first sample at the grid point (ideal) or within the gap the
calibration recorded (real), and no two primitives identical.  A changed config is not an
error but reported (:attr:`Library.stale`), judged only on the sections the primitives depend on
(:data:`LIBRARY_DEPENDENCIES`): a comment or a planner gain in params.toml does not make a
library stale.  :func:`upgrade_provenance` adds the section hashes to a library built before
they were recorded.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import math
import os
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mjdrift import params as _params
from mjdrift.files import atomic_write as _atomic_write
from mjdrift.files import package_version
from mjdrift.primitives.primitive import COLUMNS, DIRECTIONS, KINDS, Primitive
from mjdrift.resources import shipped_library_dir
from mjdrift.sim import CAR_FILE, SCENE_FILE

__all__ = [
    "LIBRARY_SCHEMA_VERSION",
    "DEFAULT_DIR",
    "LibraryError",
    "Library",
    "primitive_filename",
    "save_primitive",
    "default_provenance",
    "write_manifest",
    "load_library",
    "check_library",
    "LIBRARY_DEPENDENCIES",
    "config_section_hashes",
    "config_record",
    "config_changes",
    "read_manifest",
    "upgrade_provenance",
]

LIBRARY_SCHEMA_VERSION = 1
DEFAULT_DIR = shipped_library_dir()
MANIFEST = "manifest.json"
MODEL_FILES = (CAR_FILE, SCENE_FILE)
_CONFIG_FILES = ("params.toml", "bicycle.toml", "trajopt.toml")  # whole-file config_sha256
_FIX = "re-run `python scripts/calibrate.py`"

SECTION_HASHES = "config_section_sha256"  # provenance key: {file: {section: sha256}}
ALL_SECTIONS = "*"  # every top-level key of the file is a dependency
UNKNOWN = "unknown"  # recorded instead of a file's sections when the build's are not known
_UNREADABLE = "unreadable"  # a config file that is not valid TOML now

# The config sections each kind of primitive is computed from: the one source of truth for
# Library.stale, check_library and the pipeline's reuse decisions (pipeline.py).  A section is
# a top-level key of the TOML file (a table, or a scalar such as schema_version, which may
# change what every value means).  params.toml, in (read via trajopt.load_trajopt_config, or
# by the MuJoCo car, the guide and the tracker in calibration.py):
#   sim         dt of the primitives (control_dt) for both kinds; physics_dt, gravity of the car
#   steering    max_angle bounds trajopt's delta; lag, delay, servo gains of the car
#   drive       omega_max bounds trajopt's omega; lag, delay, motor of the car
#   tyre        real only: friction of the car's wheel contacts
#   checks      real only: speed/tilt limits whose SimulationError rejects a calibration
#   sustained   real only: the guide holds the drift with the sustained-drift controller
# params.toml, out:
#   estimation  calibration sees the true state (Simulator without noise: no Kalman filter)
#   entry       the guide resets the car onto the drift; no start from rest
#   settle      the guide has its own settle bounds (calibration.toml [guide])
#   planner     read by the planner only (tracking_yaw_gain: calibration tracks without it)
# bicycle.toml, trajopt.toml (all sections): the design model and optimiser of the ideal
# primitives and of the calibration's re-solves.  calibration.toml (all sections, real only):
# tracking gains, guide, metric, acceptance and iteration settings.
LIBRARY_DEPENDENCIES: dict[str, dict[str, tuple[str, ...] | str]] = {
    "ideal": {
        "params.toml": ("schema_version", "sim", "steering", "drive"),
        "bicycle.toml": ALL_SECTIONS,
        "trajopt.toml": ALL_SECTIONS,
    },
    "real": {
        "params.toml": ("schema_version", "sim", "steering", "drive", "tyre", "checks",
                        "sustained"),
        "bicycle.toml": ALL_SECTIONS,
        "trajopt.toml": ALL_SECTIONS,
        "calibration.toml": ALL_SECTIONS,
    },
}
_SECTION_FILES = tuple(dict.fromkeys(f for deps in LIBRARY_DEPENDENCIES.values() for f in deps))


class LibraryError(ValueError):
    """The primitive library is missing, corrupt, or was built for another car."""


# Plausible content of a primitive: sanity bounds far outside any drift of the 1/10 car (the
# shipped libraries: |r| <= 3.7 rad/s, V <= 2.7 m/s, 2.6-3.0 s, recorded grid gaps <= 1.4),
# inside what the planner's arithmetic survives. The actuator limits and the sample period
# come from params.toml.
MAX_YAW_RATE = 20.0  # rad/s
MAX_SPEED = 20.0  # m/s (params.toml [checks] max_speed calls a faster chassis a blow-up)
DURATION_RANGE = (0.1, 30.0)  # s, (T - 1) dt
MAX_GRID_GAP = 3.0  # scaled distance of a real primitive's first sample from its grid point
_EXACT = 1e-9  # an ideal primitive starts at its grid point (to rounding)
_PATH = re.compile(r"(ideal|real)/[A-Za-z0-9_.+-]+\.json")


@dataclass(frozen=True)
class ContentLimits:
    """What a primitive's content is checked against (:func:`check_primitive`): the control
    period (s), the steering limit (rad) and the wheel-speed limit (rad/s) of the platform,
    and the scales (r, beta, V) of calibration.toml's metric (None: unknown)."""

    control_dt: float
    max_angle: float
    omega_max: float
    metric: tuple[float, float, float] | None = None

    @classmethod
    def current(cls, control_dt: float | None = None) -> ContentLimits:
        """From the config directory's params.toml (``control_dt`` replaces its period, for a
        run with other parameters) and calibration.toml (if it loads).  Only the three values
        are read (a params.toml that is stale in other ways still tells them)."""
        path = _params.CONFIG_DIR / "params.toml"
        try:
            data = _params.read_toml(path)
            values = [data[section][key] for section, key in (
                ("sim", "control_dt"), ("steering", "max_angle"), ("drive", "omega_max"))]
        except (_params.ParameterError, KeyError, TypeError) as exc:
            raise LibraryError(f"cannot check the primitives against the platform: {path}: "
                               f"{exc}") from None
        if not all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
                   and v > 0 for v in values):
            raise LibraryError(f"cannot check the primitives against the platform: {path}: "
                               f"control_dt, max_angle and omega_max must be positive numbers")
        period, max_angle, omega_max = (float(v) for v in values)
        metric = None
        try:
            from mjdrift.primitives.calibration import load_calibration_config

            m = load_calibration_config(_params.CONFIG_DIR / "calibration.toml").metric
            metric = (m.scale_r, m.scale_beta, m.scale_V)
        except _params.ParameterError:
            pass  # the first-sample check then compares with the recorded reached state
        return cls(period if control_dt is None else float(control_dt), max_angle, omega_max,
                   metric)


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------


def _sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _sha256_file(path: Path) -> str:
    return _sha256_bytes(Path(path).read_bytes())


def _num(v: float) -> str:
    """Grid value for a file name: at least one decimal, no trailing zeros (1.9, -1.0, 2.25)."""
    text = f"{v:.6f}".rstrip("0")
    return text + "0" if text.endswith(".") else text


def primitive_filename(primitive: Primitive) -> str:
    """Path of a primitive's file relative to the library directory."""
    r, b, v = primitive.grid_point
    return f"{primitive.kind}/{primitive.direction}_r{_num(r)}_b{_num(b)}_v{_num(v)}.json"


def _primitive_json(primitive: Primitive) -> bytes:
    doc = {
        "schema_version": LIBRARY_SCHEMA_VERSION,
        "kind": primitive.kind,
        "direction": primitive.direction,
        "grid_point": [float(v) for v in primitive.grid_point],
        "dt": float(primitive.dt),
        "columns": list(COLUMNS),
        "tau": primitive.tau.tolist(),
        "dx_b": float(primitive.dx_b),
        "dy_b": float(primitive.dy_b),
        "dpsi": float(primitive.dpsi),
        "info": primitive.info,
    }
    try:
        # allow_nan=False: NaN/inf are not JSON and would not load back elsewhere.
        text = json.dumps(doc, allow_nan=False, separators=(",", ":"))
    except (TypeError, ValueError) as exc:
        raise LibraryError(f"primitive {primitive_filename(primitive)}: info is not JSON-ready "
                           f"({exc})") from None  # fmt: skip
    return (text + "\n").encode("utf-8")


def save_primitive(directory: str | Path, primitive: Primitive) -> Path:
    """Write one primitive (atomically) under ``directory``; returns its path.  Also writes
    the directory's ``README.md`` describing the format."""
    directory = Path(directory)
    path = directory / primitive_filename(primitive)
    _atomic_write(path, _primitive_json(primitive))
    _write_readme(directory)
    return path


def _write_readme(directory: Path) -> None:
    path = directory / "README.md"
    text = _README.encode("utf-8")
    if not path.is_file() or path.read_bytes() != text:
        _atomic_write(path, text)


def _section_sha256(value: Any) -> str:
    """sha256 of a parsed TOML value as canonical JSON (sorted keys, no whitespace): comments,
    layout and key order of the file do not change it."""
    text = json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=False,
                      default=str)  # TOML dates and times as their ISO text
    return _sha256_bytes(text.encode("utf-8"))


def _sections_of(data: bytes, where: str) -> dict[str, str]:
    """{top-level key: sha256} of a TOML file's content; raises ParameterError if not TOML."""
    try:
        doc = tomllib.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise _params.ParameterError(f"{where}: not valid TOML ({exc})") from None
    return {key: _section_sha256(value) for key, value in doc.items()}


def config_section_hashes() -> dict[str, dict[str, str] | str | None]:
    """{file: {section: sha256}} of every config file a library depends on, as they are now
    (None for a missing file, ``"unreadable"`` for one that is not valid TOML)."""
    hashes: dict[str, dict[str, str] | str | None] = {}
    for name in _SECTION_FILES:
        path = _params.CONFIG_DIR / name
        if not path.is_file():
            hashes[name] = None
            continue
        try:
            hashes[name] = _sections_of(path.read_bytes(), str(path))
        except _params.ParameterError:
            hashes[name] = _UNREADABLE
    return hashes


def config_record() -> dict[str, Any]:
    """The provenance fields describing the config files now: whole-file ``config_sha256``
    (params/bicycle/trajopt.toml, for readers) and per-section ``config_section_sha256``
    (what staleness is judged on)."""
    whole = {}
    for name in _CONFIG_FILES:
        path = _params.CONFIG_DIR / name
        whole[name] = _sha256_file(path) if path.is_file() else None
    return {"config_sha256": whole, SECTION_HASHES: config_section_hashes()}


def default_provenance(params: _params.Params | None = None) -> dict[str, Any]:
    """Hashes of the models and config files (:func:`config_record`), tyre friction and tool
    versions (JSON-ready)."""
    params = params if params is not None else _params.load_params()
    return {
        "model_sha256": _model_hashes(),
        **config_record(),
        "friction": params.tyre.friction,
        "versions": {name: package_version(name)
                     for name in ("mjdrift", "mujoco", "casadi", "numpy")},
    }


def _model_hashes() -> dict[str, str]:
    return {path.name: _sha256_file(path) for path in MODEL_FILES}


def write_manifest(
    directory: str | Path,
    provenance: dict[str, Any] | None = None,
    *,
    kinds: tuple[str, ...] = KINDS,
) -> Path:
    """Write ``manifest.json`` listing every primitive file of ``kinds`` now in ``directory``.

    ``provenance`` extends (and may override) :func:`default_provenance`.  Listing only some
    kinds drops the others from the library (e.g. a rebuilt ideal set invalidates old real
    primitives).  Returns the manifest path."""
    directory = Path(directory)
    prov = default_provenance()
    prov.update(provenance or {})
    files = []
    for kind in kinds:
        if kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
        for path in sorted((directory / kind).glob("*.json")):
            data = path.read_bytes()
            doc = _parse(path, data)
            files.append({
                "path": f"{kind}/{path.name}",
                "sha256": _sha256_bytes(data),
                "kind": doc.get("kind"),
                "direction": doc.get("direction"),
                "grid_point": doc.get("grid_point"),
            })  # fmt: skip
    manifest = {
        "schema_version": LIBRARY_SCHEMA_VERSION,
        "created_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "provenance": prov,
        "files": files,
    }
    path = directory / MANIFEST
    _atomic_write(path, _manifest_bytes(manifest))
    _write_readme(directory)
    return path


def _manifest_bytes(manifest: dict[str, Any]) -> bytes:
    return (json.dumps(manifest, indent=1, allow_nan=False) + "\n").encode()


# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------


@dataclass
class Library:
    """Primitives of one kind, both directions, with the manifest's provenance."""

    directory: Path
    kind: str
    provenance: dict[str, Any]
    created_utc: str
    _by_direction: dict[str, list[Primitive]] = field(repr=False)
    # Config sections this kind depends on (LIBRARY_DEPENDENCIES) changed since the build,
    # e.g. "params.toml[tyre]"; whole files ("params.toml") for a library that recorded only
    # whole-file hashes.  Not an error (the primitives still load), but worth reporting.
    stale: list[str] = field(default_factory=list)
    # Config files this kind depends on whose content at the build is not known (recorded
    # as "unknown", or never recorded): not judged stale, but they cannot be vouched for.
    unverified: list[str] = field(default_factory=list)

    def primitives(self, direction: str) -> list[Primitive]:
        """The primitives starting in ``direction`` (a new list), sorted by grid point with
        r0, beta0 mirrored for cw_to_ccw, so index i of both directions are mirror images."""
        if direction not in DIRECTIONS:
            raise ValueError(f"direction must be one of {DIRECTIONS}, got {direction!r}")
        return list(self._by_direction[direction])

    def initial_states(self, direction: str) -> np.ndarray:
        """(n, 3) first samples (r, beta, V) of :meth:`primitives` (``direction``)."""
        return np.array([p.initial_state for p in self._by_direction[direction]]).reshape(-1, 3)

    def __len__(self) -> int:
        return sum(len(v) for v in self._by_direction.values())


def _parse(path: Path, data: bytes) -> dict[str, Any]:
    try:
        doc = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise LibraryError(f"{path}: corrupt or truncated JSON ({exc}); {_FIX}") from None
    if not isinstance(doc, dict):
        raise LibraryError(f"{path}: expected a JSON object; {_FIX}")
    return doc


def read_manifest(directory: str | Path) -> dict[str, Any]:
    """The parsed ``manifest.json`` of ``directory``, checked for schema, the provenance and
    files fields and the models' hashes (not the files themselves); raises LibraryError."""
    return _read_manifest(Path(directory))


def _read_manifest(directory: Path) -> dict[str, Any]:
    if os.path.lexists(directory) and not directory.exists():
        raise LibraryError(f"primitive library {directory}: a broken symbolic link or a "
                           f"symlink loop")
    if directory.exists() and not directory.is_dir():
        raise LibraryError(f"primitive library {directory} is not a directory")
    if not directory.is_dir():
        raise LibraryError(f"primitive library {directory} not found; build it: {_FIX}")
    path = directory / MANIFEST
    if not os.path.lexists(path):
        raise LibraryError(
            f"{path} is missing: the library in {directory} is incomplete (an interrupted "
            f"build?); {_FIX}"
        )
    manifest = _parse(path, _read_file(path))
    version = manifest.get("schema_version")
    if version != LIBRARY_SCHEMA_VERSION:
        raise LibraryError(
            f"{path}: schema_version {version!r}, this mjdrift reads {LIBRARY_SCHEMA_VERSION}; "
            f"rebuild the library: {_FIX}"
        )
    for key, kind in (("provenance", dict), ("files", list)):
        if not isinstance(manifest.get(key), kind):
            raise LibraryError(f"{path}: '{key}' missing or not a {kind.__name__}; {_FIX}")
    recorded = manifest["provenance"].get("model_sha256")
    current = _model_hashes()
    if recorded != current:
        changed = sorted(
            name for name in current if not isinstance(recorded, dict)
            or recorded.get(name) != current[name]
        )  # fmt: skip
        raise LibraryError(
            f"{path}: the library was calibrated for a different car: "
            f"{', '.join(changed)} in {CAR_FILE.parent} changed since it was built; {_FIX}"
        )
    return manifest


def _primitive_from_doc(path: Path, doc: dict[str, Any]) -> Primitive:
    if doc.get("schema_version") != LIBRARY_SCHEMA_VERSION:
        raise LibraryError(
            f"{path}: schema_version {doc.get('schema_version')!r}, expected "
            f"{LIBRARY_SCHEMA_VERSION}; {_FIX}"
        )
    missing = [k for k in ("kind", "direction", "grid_point", "dt", "tau", "dx_b", "dy_b",
                           "dpsi") if k not in doc]  # fmt: skip
    if missing:
        raise LibraryError(f"{path}: missing field(s) {', '.join(missing)}; {_FIX}")
    if doc.get("columns", list(COLUMNS)) != list(COLUMNS):
        raise LibraryError(f"{path}: columns {doc.get('columns')}, expected {list(COLUMNS)}")
    try:
        tau = np.array(doc["tau"], dtype=float)
        grid = np.array(doc["grid_point"], dtype=float)
    except (TypeError, ValueError) as exc:
        raise LibraryError(
            f"{path}: tau/grid_point are not numeric arrays ({exc}); {_FIX}"
        ) from None
    if tau.ndim != 2 or tau.shape[1] != len(COLUMNS) or tau.shape[0] < 2:
        raise LibraryError(
            f"{path}: tau has shape {tau.shape}, expected (T >= 2, {len(COLUMNS)}); {_FIX}"
        )
    if grid.shape != (3,):
        raise LibraryError(f"{path}: grid_point has shape {grid.shape}, expected (3,); {_FIX}")
    scalars = [doc[k] for k in ("dt", "dx_b", "dy_b", "dpsi")]
    if any(isinstance(v, bool) or not isinstance(v, int | float) for v in scalars):
        raise LibraryError(f"{path}: dt, dx_b, dy_b, dpsi must be numbers; {_FIX}")
    info = doc.get("info", {})
    if not isinstance(info, dict):
        raise LibraryError(f"{path}: info must be an object; {_FIX}")
    try:
        return Primitive(
            direction=doc["direction"],
            kind=doc["kind"],
            dt=float(doc["dt"]),
            tau=tau,
            dx_b=float(doc["dx_b"]),
            dy_b=float(doc["dy_b"]),
            dpsi=float(doc["dpsi"]),
            grid_point=tuple(grid),
            info=info,
        )
    except ValueError as exc:
        raise LibraryError(f"{path}: invalid primitive ({exc}); {_FIX}") from None


def _load_entries(directory: Path, manifest: dict[str, Any], kind: str,
                  limits: ContentLimits) -> list[Primitive]:
    prims = []
    listed: set[str] = set()
    seen: dict[bytes, str] = {}  # sha256 of tau -> path: no two primitives identical
    root = directory.resolve()
    for entry in manifest["files"]:
        if not isinstance(entry, dict) or not {"path", "sha256"} <= set(entry):
            raise LibraryError(f"{directory / MANIFEST}: malformed file entry {entry!r}; {_FIX}")
        rel = str(entry["path"])
        if not _PATH.fullmatch(rel):
            raise LibraryError(f"{directory / MANIFEST}: file entry {rel!r} is not a "
                               f"'<ideal|real>/<name>.json' path inside the library; {_FIX}")
        if rel in listed:
            raise LibraryError(f"{directory / MANIFEST}: {rel} is listed twice; {_FIX}")
        listed.add(rel)
        if not rel.startswith(f"{kind}/"):
            continue
        path = directory / rel
        data = _read_file(path, "listed in the manifest but")
        if not path.resolve().is_relative_to(root):
            raise LibraryError(f"{path}: a link out of the library {directory}; {_FIX}")
        if _sha256_bytes(data) != entry["sha256"]:
            raise LibraryError(
                f"{path}: sha256 does not match the manifest (file edited or truncated "
                f"after the build); {_FIX}"
            )
        doc = _parse(path, data)
        prim = _primitive_from_doc(path, doc)
        if prim.kind != kind:
            raise LibraryError(f"{path}: kind {prim.kind!r} stored under {kind}/; {_FIX}")
        check_primitive(prim, limits, path=path, rel=rel, entry=entry)
        key = hashlib.sha256(np.ascontiguousarray(prim.tau).tobytes()).digest()
        if key in seen:
            raise LibraryError(f"{path}: the same samples as {seen[key]} (a duplicate, not a "
                               f"primitive of its own); {_FIX}")
        seen[key] = rel
        prims.append(prim)
    return prims


def _read_file(path: Path, missing: str = "") -> bytes:
    """The bytes of ``path``, or LibraryError naming it and what the OS said."""
    if os.path.lexists(path) and not path.exists():
        raise LibraryError(f"{path}: a broken symbolic link or a symlink loop; {_FIX}")
    if not path.exists():
        raise LibraryError(f"{path}: {missing + ' ' if missing else ''}missing; {_FIX}")
    if path.is_dir():
        raise LibraryError(f"{path}: a directory, expected a file; {_FIX}")
    try:
        return path.read_bytes()
    except OSError as exc:
        raise LibraryError(f"{path}: cannot read ({exc.strerror or exc})") from None


def check_primitive(prim: Primitive, limits: ContentLimits, *, path: Path | str | None = None,
                    rel: str | None = None, entry: dict[str, Any] | None = None) -> None:
    """Raise :class:`LibraryError` (naming ``path`` and the reason) unless the content of
    ``prim`` is plausible (module doc). ``rel`` is its path in the library and ``entry`` its
    manifest entry, each checked against the content when given."""
    where = str(path) if path is not None else primitive_filename(prim)

    def bad(reason: str) -> LibraryError:
        return LibraryError(f"{where}: {reason}; {_FIX}")

    name = primitive_filename(prim)
    if rel is not None and rel != name:
        raise bad(f"the file name says {rel}, the content is a {prim.direction} primitive at "
                  f"grid point {list(prim.grid_point)} ({name})")
    if entry is not None:
        for key, value in (("kind", prim.kind), ("direction", prim.direction),
                           ("grid_point", list(prim.grid_point))):
            if key in entry and entry[key] != value:
                raise bad(f"the manifest lists {key} {entry[key]!r}, the file has {value!r}")
    if not math.isclose(prim.dt, limits.control_dt, rel_tol=1e-9, abs_tol=0.0):
        raise bad(f"dt {prim.dt:g} s is not the control period {limits.control_dt:g} s "
                  f"([sim] control_dt)")
    lo, hi = DURATION_RANGE
    if not lo <= prim.duration <= hi:
        raise bad(f"lasts {prim.duration:g} s ({prim.T} samples), outside the plausible "
                  f"{lo:g}-{hi:g} s")
    tau = prim.tau
    r, beta, v, omega, delta = (tau[:, i] for i in range(5))
    checks = (
        ("r", np.abs(r), MAX_YAW_RATE, "rad/s", "the plausible yaw rate"),
        ("beta", np.abs(beta), math.pi * (1 + 1e-12), "rad", "pi"),
        ("V", np.abs(v), MAX_SPEED, "m/s", "the plausible speed"),
        ("delta", np.abs(delta), limits.max_angle * (1 + 1e-9), "rad",
         "params.toml [steering] max_angle"),
        ("omega", omega, limits.omega_max * (1 + 1e-9), "rad/s",
         "params.toml [drive] omega_max"),
    )
    for column, values, limit, unit, what in checks:
        worst = float(values.max())
        if worst > limit:
            raise bad(f"|{column}| reaches {worst:g} {unit}, beyond {what} ({limit:g} {unit})")
    # The optimiser meets its bound omega >= 0 to its tolerance (-1.4e-6 rad/s seen).
    if float(v.min()) < 0 or float(omega.min()) < -1e-6 * limits.omega_max:
        raise bad(f"V and omega must be >= 0 (min V {float(v.min()):g} m/s, min omega "
                  f"{float(omega.min()):g} rad/s)")
    r0, b0, v0 = prim.grid_point
    if abs(r0) > MAX_YAW_RATE or abs(b0) >= math.pi / 2 or not 0 < v0 <= MAX_SPEED:
        raise bad(f"grid point {list(prim.grid_point)} is not a plausible drift "
                  f"(|r0| <= {MAX_YAW_RATE:g} rad/s, |beta0| < pi/2, 0 < V0 <= {MAX_SPEED:g} m/s)")
    # Counter-clockwise drift: beta < 0 < r; ccw_to_cw starts so and ends clockwise.
    start = -1.0 if prim.direction == "ccw_to_cw" else 1.0  # the sign of beta at the start
    if not (b0 * start > 0 and r0 * start < 0):
        raise bad(f"grid point {list(prim.grid_point)} is not a "
                  f"{'counter-clockwise' if start < 0 else 'clockwise'} drift "
                  f"(sign of beta0 {'-' if start < 0 else '+'}, of r0 the other), as "
                  f"{prim.direction} starts")
    if not beta[0] * start > 0:
        raise bad(f"the first sample's sideslip {beta[0]:g} rad has the wrong sign for "
                  f"{prim.direction}")
    if not (beta[-1] * start < 0 and r[-1] * start > 0):
        raise bad(f"the last sample (r {r[-1]:g} rad/s, beta {beta[-1]:g} rad) is not the "
                  f"{'clockwise' if start < 0 else 'counter-clockwise'} drift {prim.direction} "
                  f"ends in")
    # The path is at most the plausible speed (yaw rate) times the duration long.
    if math.hypot(prim.dx_b, prim.dy_b) > MAX_SPEED * prim.duration:
        raise bad(f"displacement ({prim.dx_b:g}, {prim.dy_b:g}) m is longer than "
                  f"{MAX_SPEED:g} m/s allow in {prim.duration:g} s")
    if abs(prim.dpsi) > MAX_YAW_RATE * prim.duration:
        raise bad(f"yaw change {prim.dpsi:g} rad is more than {MAX_YAW_RATE:g} rad/s allow in "
                  f"{prim.duration:g} s")
    _check_start(prim, limits, bad)


def _check_start(prim: Primitive, limits: ContentLimits, bad) -> None:
    """The first sample is the grid point (ideal) or within the gap its calibration recorded
    (``info.calibration.distance_from_grid``; a real primitive without that record: within
    :data:`MAX_GRID_GAP`)."""
    first = prim.tau[0, :3]
    grid = np.asarray(prim.grid_point)
    record = prim.info.get("calibration") if isinstance(prim.info, dict) else None
    gap = record.get("distance_from_grid") if isinstance(record, dict) else None
    if prim.kind == "ideal":
        if np.max(np.abs(first - grid)) > _EXACT:
            raise bad(f"the first sample {first.tolist()} is not its grid point "
                      f"{grid.tolist()}")
        return
    if gap is None:
        record, gap = {}, MAX_GRID_GAP
    if isinstance(gap, bool) or not isinstance(gap, int | float) or not (
            0 <= gap <= MAX_GRID_GAP):
        raise bad(f"the recorded distance_from_grid {gap!r} is not a plausible gap "
                  f"(0-{MAX_GRID_GAP:g})")
    reached = record.get("reached_state")
    if reached is not None and (not isinstance(reached, list) or len(reached) != 3
                                or np.max(np.abs(first - np.asarray(reached, float))) > _EXACT):
        raise bad(f"the first sample {first.tolist()} is not the recorded reached_state "
                  f"{reached}")
    if limits.metric is not None:
        distance = float(np.linalg.norm((first - grid) / np.asarray(limits.metric)))
        if distance > gap + 1e-6:
            raise bad(f"the first sample is {distance:.3g} (scaled) from grid point "
                      f"{grid.tolist()}, the calibration recorded {gap:.3g}")


def _dependencies(kinds: tuple[str, ...] | list[str]) -> dict[str, tuple[str, ...] | str]:
    """{file: sections} the primitives of ``kinds`` depend on, merged (in declaration order)."""
    merged: dict[str, tuple[str, ...] | str] = {}
    for kind in kinds:
        for name, sections in LIBRARY_DEPENDENCIES[kind].items():
            before = merged.get(name, ())
            if ALL_SECTIONS in (before, sections):
                merged[name] = ALL_SECTIONS
            else:
                merged[name] = tuple(dict.fromkeys((*before, *sections)))
    return merged


def config_changes(provenance: dict[str, Any],
                   kinds: tuple[str, ...] | list[str] = KINDS) -> tuple[list[str], list[str]]:
    """(stale, unverified) config dependencies of the ``kinds`` primitives of a library with
    ``provenance``, against the config files now.

    stale: sections whose hash differs, as ``"params.toml[tyre]"`` (``"calibration.toml"``
    alone if that file is missing or unreadable now).  A library whose provenance has no
    section hashes (built before they were recorded) is judged on whole files, as then:
    ``"params.toml"``.  unverified: files recorded as ``"unknown"`` or not at all; not
    stale, reported so that nobody takes them for checked."""
    deps = _dependencies(kinds)
    recorded = provenance.get(SECTION_HASHES)
    if not isinstance(recorded, dict):
        return _whole_file_changes(provenance, deps)
    current = config_section_hashes()
    stale: list[str] = []
    unverified: list[str] = []
    for name, wanted in deps.items():
        then = recorded.get(name, UNKNOWN)
        if then == UNKNOWN:
            unverified.append(name)
            continue
        now = current.get(name)
        if not (isinstance(then, dict) and isinstance(now, dict)):
            if then != now:  # the file appeared, disappeared or is unreadable
                stale.append(name if now is not None else f"{name} (missing)")
            continue
        keys = (list(dict.fromkeys((*now, *then))) if wanted == ALL_SECTIONS else wanted)
        stale.extend(f"{name}[{key}]" for key in keys if then.get(key) != now.get(key))
    return stale, unverified


def _whole_file_changes(provenance: dict[str, Any],
                        deps: dict[str, tuple[str, ...] | str]) -> tuple[list[str], list[str]]:
    """The rule of libraries with only whole-file ``config_sha256``: any byte of a recorded
    file changed makes it stale; a dependency not recorded (calibration.toml) is unverified."""
    recorded = provenance.get("config_sha256")
    recorded = recorded if isinstance(recorded, dict) else {}
    stale, unverified = [], []
    for name in deps:
        if name not in recorded:
            unverified.append(name)
            continue
        path = _params.CONFIG_DIR / name
        now = _sha256_file(path) if path.is_file() else None
        if recorded[name] != now:
            stale.append(name)
    return stale, unverified


def load_library(directory: str | Path | None = None, kind: str = "real", *,
                 control_dt: float | None = None) -> Library:
    """Load and validate the ``kind`` primitives of the library in ``directory`` (default
    :data:`DEFAULT_DIR`).  Raises :class:`LibraryError` for a missing directory or manifest,
    a schema mismatch, a models/ hash mismatch, a missing, edited, truncated or malformed file,
    implausible content (:func:`check_primitive`; ``control_dt`` replaces params.toml's
    control period, for a run with other parameters), or no primitive of ``kind`` in either
    direction."""
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    directory = Path(directory) if directory is not None else DEFAULT_DIR
    manifest = _read_manifest(directory)
    prims = _load_entries(directory, manifest, kind, ContentLimits.current(control_dt))
    by_direction: dict[str, list[Primitive]] = {d: [] for d in DIRECTIONS}
    for prim in prims:
        by_direction[prim.direction].append(prim)
    empty = [d for d, v in by_direction.items() if not v]
    if empty:
        raise LibraryError(
            f"{directory / MANIFEST}: no {kind} primitives for {', '.join(empty)}; {_FIX}"
        )
    # Same order in both directions (by the ccw_to_cw grid point): entry i of one direction is
    # the mirror image of entry i of the other, whenever both exist.
    for direction, values in by_direction.items():
        sign = (1.0, 1.0, 1.0) if direction == DIRECTIONS[0] else (-1.0, -1.0, 1.0)
        values.sort(key=lambda p, s=sign: tuple(a * b for a, b in zip(p.grid_point, s,
                                                                      strict=True)))
    provenance = manifest["provenance"]
    stale, unverified = config_changes(provenance, (kind,))
    return Library(
        directory=directory,
        kind=kind,
        provenance=provenance,
        created_utc=str(manifest.get("created_utc", "")),
        _by_direction=by_direction,
        stale=stale,
        unverified=unverified,
    )


def check_library(directory: str | Path | None = None, *, planner: bool = True) -> str:
    """Validate every kind listed in the manifest (every file, as :func:`load_library`); a
    one-line summary, or LibraryError.  With ``planner`` the library must also hold what the
    planner needs: real primitives in both directions, each direction with at least one that
    may enter its averages (``datadriven.toml [candidates]``)."""
    directory = Path(directory) if directory is not None else DEFAULT_DIR
    manifest = _read_manifest(directory)
    kinds = sorted({str(e.get("path", "")).split("/")[0] for e in manifest["files"]
                    if isinstance(e, dict)} & set(KINDS))  # fmt: skip
    if not kinds:
        raise LibraryError(f"{directory / MANIFEST}: lists no primitive files; {_FIX}")
    if planner and "real" not in kinds:
        raise LibraryError(f"{directory / MANIFEST}: lists no real primitives, which the "
                           f"planner needs (an unfinished build?); {_FIX}")
    limits = ContentLimits.current()
    for entry in manifest["files"]:  # every entry, also of kinds nobody loads
        rel = str(entry.get("path", "")) if isinstance(entry, dict) else ""
        if not _PATH.fullmatch(rel):
            raise LibraryError(f"{directory / MANIFEST}: file entry {rel or entry!r} is not "
                               f"an '<ideal|real>/<name>.json' path inside the library; {_FIX}")
    parts = []
    for kind in kinds:
        lib = load_library(directory, kind, control_dt=limits.control_dt)
        if planner and kind == "real":
            _check_candidates(directory, lib)
        counts = "/".join(str(len(lib.primitives(d))) for d in DIRECTIONS)
        durations = [p.duration for d in DIRECTIONS for p in lib.primitives(d)]
        parts.append(f"{len(lib)} {kind} ({counts} {'/'.join(DIRECTIONS)}, "
                     f"T {min(durations):.2f}-{max(durations):.2f} s)")  # fmt: skip
    stale, unverified = config_changes(manifest["provenance"], kinds)
    summary = f"{directory}: " + ", ".join(parts) + f"; built {manifest.get('created_utc')}"
    summary += "; models match"
    if stale:
        summary += f"; changed since the build: {', '.join(stale)}"
    if unverified:
        summary += (f"; not verified (content at the build unknown): "
                    f"{', '.join(unverified)}")
    return summary


def _check_candidates(directory: Path, lib: Library) -> None:
    from mjdrift.datadriven import load_datadriven_config

    try:
        candidates = load_datadriven_config().candidates
    except _params.ParameterError as exc:
        raise LibraryError(f"cannot judge the planner's candidates: {exc}") from None
    for direction in DIRECTIONS:
        if not any(candidates.admits(p) for p in lib.primitives(direction)):
            raise LibraryError(
                f"{directory / MANIFEST}: no real {direction} primitive keeps its speed >= "
                f"{candidates.min_speed:g} m/s (datadriven.toml [candidates]): the planner has "
                f"nothing to average; {_FIX}")


_CALIBRATION_FILE = "calibration.toml"  # a dependency never hashed by the old provenance
_ROOT = Path(_params.__file__).resolve().parents[1]  # the checkout, or site-packages


def _shown(path: Path) -> str:
    """``path`` relative to the repository if inside it (provenance stays machine-neutral)."""
    try:
        return str(path.resolve().relative_to(_ROOT))
    except ValueError:
        return str(path)


def upgrade_provenance(directory: str | Path, *, build_config: str | Path | None = None,
                       by: str = "mjdrift.primitives.library.upgrade_provenance") -> str:
    """Add per-section config hashes to the manifest of a library built before they were
    recorded (only whole-file ``config_sha256``); returns a one-line summary.

    Only content proven to be the build's is hashed: for params/bicycle/trajopt.toml the
    current config file, or ``build_config/<name>`` if that exists (e.g. the committed file
    from ``git show`` when the working copy has moved on), and only if its sha256 equals the
    recorded one.  calibration.toml was never hashed: its current sections are recorded only
    if the library proves them (:func:`mjdrift.primitives.pipeline.calibration_settings_match`:
    the calibration state's settings sha256 and the real primitives' info), else
    ``"unknown"`` (not judged, reported by :func:`check_library`).  What was done is recorded
    in ``provenance["section_hashes_added"]``.  Only ``manifest.json`` is rewritten: it lists
    the primitive files' sha256, not its own, so the library loads as before.  Raises
    LibraryError, changing nothing, if the library does not load or a file is not proven."""
    directory = Path(directory)
    check_library(directory, planner=False)  # every listed file intact before the manifest
    manifest = _read_manifest(directory)
    path = directory / MANIFEST
    prov = manifest["provenance"]
    if isinstance(prov.get(SECTION_HASHES), dict):
        return f"{path}: already records config section hashes; unchanged"
    recorded = prov.get("config_sha256")
    recorded = recorded if isinstance(recorded, dict) else {}
    sections: dict[str, Any] = {}
    sources: dict[str, str] = {}
    problems = []
    for name in _CONFIG_FILES:
        supplied = Path(build_config) / name if build_config is not None else None
        source = supplied if supplied is not None and supplied.is_file() else (
            _params.CONFIG_DIR / name)
        if name not in recorded:
            problems.append(f"{name}: no sha256 recorded at the build")
            continue
        data = source.read_bytes() if source.is_file() else None
        sha = _sha256_bytes(data) if data is not None else None
        if sha != recorded[name]:
            problems.append(f"{source} has sha256 {sha}, the build recorded {recorded[name]}")
            continue
        try:
            sections[name] = _sections_of(data, str(source)) if data is not None else None
        except _params.ParameterError as exc:
            problems.append(str(exc))
            continue
        sources[name] = _shown(source)
    if problems:
        raise LibraryError(
            f"{path}: cannot add config section hashes: {'; '.join(problems)}.  Only a file "
            f"whose sha256 equals the recorded one proves what the library was built from: "
            f"pass the build's files as build_config (e.g. extracted with `git show "
            f"<commit>:mjdrift/config/params.toml`) or {_FIX}"
        )
    # Lazy import: the pipeline imports this module.
    from mjdrift.primitives.pipeline import calibration_settings_match

    verified, detail = calibration_settings_match(directory, manifest)
    sections[_CALIBRATION_FILE] = (config_section_hashes()[_CALIBRATION_FILE] if verified
                                   else UNKNOWN)
    prov[SECTION_HASHES] = sections
    prov["section_hashes_added"] = {
        "by": by,
        "utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "from": {name: f"{src} (sha256 equals config_sha256)" for name, src in sources.items()},
        _CALIBRATION_FILE: ("current file, verified: " if verified else "unknown: ") + detail,
    }
    _atomic_write(path, _manifest_bytes(manifest))
    return (f"{path}: added config section hashes ({', '.join(_CONFIG_FILES)} proven by their "
            f"recorded sha256; {_CALIBRATION_FILE} "
            f"{'verified' if verified else 'recorded as unknown'}: {detail})")


_README = """\
# mjdrift primitive library

Written by `mjdrift.primitives.library` (do not edit by hand: every file is checked against
`manifest.json` on load).

- `manifest.json`: `schema_version`, `created_utc`, `provenance` (sha256 of `models/rc_car.xml`
  and `models/scene.xml`; `config_sha256`: whole-file sha256 of `params.toml`, `bicycle.toml`,
  `trajopt.toml`; `config_section_sha256`: sha256 of each top-level section of those and of
  `calibration.toml`, as canonical JSON, or `"unknown"`; tyre friction, tool versions, builder
  fields) and `files`: a list of `{path, sha256, kind, direction, grid_point}`. Only listed
  files are part of the library.
- A config change is reported, not refused, and judged only on the sections the primitives
  depend on (`LIBRARY_DEPENDENCIES` in `mjdrift/primitives/library.py`; e.g. not
  `params.toml [planner]`, nor comments). `python scripts/calibrate.py --upgrade-provenance
  DIR` adds the section hashes to a library built before they were recorded.
- `ideal/*.json`: primitives optimised on the bicycle model; `real/*.json`: the same manoeuvres
  recorded on the MuJoCo car. Name: `<direction>_r<r0>_b<beta0>_v<V0>.json`.
- Calibration iterates (`calibration.toml [iteration]`): the optimiser's target is moved
  against the car's terminal miss, the new reference is tracked from the same start, and the
  rollout nearest the target becomes the real primitive. `info.calibration.iteration` holds
  every rollout, `info.calibration.reference` the re-solved reference (target and knots);
  `ideal/` always holds the original optimiser primitives.
- Each primitive file is a JSON object: `schema_version`, `kind` ("ideal"/"real"),
  `direction` ("ccw_to_cw"/"cw_to_ccw"), `grid_point` [r0 rad/s, beta0 rad, V0 m/s], `dt` (s),
  `columns` ["r", "beta", "V", "omega", "delta"], `tau` (T rows of those columns in rad/s, rad,
  m/s, rad/s, rad, one per `dt`), `dx_b`, `dy_b` (m, end-minus-start position in the initial
  body frame, x forward, y left), `dpsi` (rad, yaw change), `info` (diagnostics).

A library built for other models is refused; rebuild with `python scripts/calibrate.py`.
"""
