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
the car and scene models in ``model_sha256``, tool versions, and whatever the builder records:
:mod:`mjdrift.primitives.build` records the configuration values it consumed under
``inputs``) and ``files``: [{path, sha256, kind, direction, grid_point}].  Only files listed
there are loaded; every write goes to a temporary sibling first and is moved into place with
``os.replace``, so an interrupted run leaves either the old or the new file, never half of one.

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
calibration recorded (real; in the metric the build recorded), and no two primitives
identical.

This module is I/O only: whether a library is stale (built from other configuration values
than a build would consume now) is decided above it, by :mod:`mjdrift.primitives.build`.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mjdrift import params as _params
from mjdrift.files import atomic_write as _atomic_write
from mjdrift.files import package_version
from mjdrift.primitives.primitive import COLUMNS, DIRECTIONS, KINDS, Primitive
from mjdrift.resources import shipped_library_dir
from mjdrift.sim.simulator import CAR_FILE, SCENE_FILE

__all__ = [
    "LIBRARY_SCHEMA_VERSION",
    "DEFAULT_DIR",
    "MANIFEST",
    "INPUTS",
    "LibraryError",
    "Library",
    "primitive_filename",
    "save_primitive",
    "default_provenance",
    "write_manifest",
    "load_library",
    "load_all",
    "read_manifest",
    "manifest_kinds",
]

LIBRARY_SCHEMA_VERSION = 1
DEFAULT_DIR = shipped_library_dir()
MANIFEST = "manifest.json"
MODEL_FILES = (CAR_FILE, SCENE_FILE)
FIX = "re-run `python scripts/calibrate.py`"
# Provenance key of the configuration values a build consumed (written by
# mjdrift.primitives.build); this module reads only the distance scales there, to check a
# real primitive's recorded grid gap in the metric it was measured in.
INPUTS = "inputs"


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
    and the scales (r, beta, V) of the reduced-state distance (primitive.toml [scale], as
    the build recorded them; None: unknown)."""

    control_dt: float
    max_angle: float
    omega_max: float
    metric: tuple[float, float, float] | None = None

    @classmethod
    def current(cls, control_dt: float | None = None,
                metric: tuple[float, float, float] | None = None) -> ContentLimits:
        """From the config directory's params.toml (``control_dt`` replaces its period, for a
        run with other parameters); ``metric``: the scales (r, beta, V) the calibration
        measured grid gaps in (None: unknown).  Only the three values of params.toml are read
        (a params.toml that is stale in other ways still tells them)."""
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
        return cls(period if control_dt is None else float(control_dt), max_angle, omega_max,
                   metric)


def recorded_metric(provenance: dict[str, Any]) -> tuple[float, float, float] | None:
    """The scales (r, beta, V) of the reduced-state distance the build recorded in
    ``provenance`` (``inputs.trajopt.scale``, primitive.toml [scale]: the calibration measures
    grid gaps in them), or None (a library built before the values were recorded: the
    first-sample check then uses the recorded reached state)."""
    try:
        scales = tuple(float(v) for v in provenance[INPUTS]["trajopt"]["scale"])
    except (KeyError, TypeError, ValueError):
        return None
    if len(scales) != 3 or not all(math.isfinite(v) and v > 0 for v in scales):
        return None
    return scales[0], scales[1], scales[2]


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


def default_provenance() -> dict[str, Any]:
    """Hashes of the models (``model_sha256``, checked on every load) and tool versions
    (JSON-ready)."""
    return {
        "model_sha256": model_hashes(),
        "versions": {name: package_version(name)
                     for name in ("mjdrift", "mujoco", "casadi", "numpy")},
    }


def model_hashes() -> dict[str, str]:
    """sha256 of the car and scene models by file name (``rc_car.xml``, ``scene.xml``)."""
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
        raise LibraryError(f"{path}: corrupt or truncated JSON ({exc}); {FIX}") from None
    if not isinstance(doc, dict):
        raise LibraryError(f"{path}: expected a JSON object; {FIX}")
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
        raise LibraryError(f"primitive library {directory} not found; build it: {FIX}")
    path = directory / MANIFEST
    if not os.path.lexists(path):
        raise LibraryError(
            f"{path} is missing: the library in {directory} is incomplete (an interrupted "
            f"build?); {FIX}"
        )
    manifest = _parse(path, _read_file(path))
    version = manifest.get("schema_version")
    if version != LIBRARY_SCHEMA_VERSION:
        raise LibraryError(
            f"{path}: schema_version {version!r}, this mjdrift reads {LIBRARY_SCHEMA_VERSION}; "
            f"rebuild the library: {FIX}"
        )
    for key, kind in (("provenance", dict), ("files", list)):
        if not isinstance(manifest.get(key), kind):
            raise LibraryError(f"{path}: '{key}' missing or not a {kind.__name__}; {FIX}")
    recorded = manifest["provenance"].get("model_sha256")
    current = model_hashes()
    if recorded != current:
        changed = sorted(
            name for name in current if not isinstance(recorded, dict)
            or recorded.get(name) != current[name]
        )  # fmt: skip
        raise LibraryError(
            f"{path}: the library was calibrated for a different car: "
            f"{', '.join(changed)} in {CAR_FILE.parent} changed since it was built; {FIX}"
        )
    return manifest


def _primitive_from_doc(path: Path, doc: dict[str, Any]) -> Primitive:
    if doc.get("schema_version") != LIBRARY_SCHEMA_VERSION:
        raise LibraryError(
            f"{path}: schema_version {doc.get('schema_version')!r}, expected "
            f"{LIBRARY_SCHEMA_VERSION}; {FIX}"
        )
    missing = [k for k in ("kind", "direction", "grid_point", "dt", "tau", "dx_b", "dy_b",
                           "dpsi") if k not in doc]  # fmt: skip
    if missing:
        raise LibraryError(f"{path}: missing field(s) {', '.join(missing)}; {FIX}")
    if doc.get("columns", list(COLUMNS)) != list(COLUMNS):
        raise LibraryError(f"{path}: columns {doc.get('columns')}, expected {list(COLUMNS)}")
    try:
        tau = np.array(doc["tau"], dtype=float)
        grid = np.array(doc["grid_point"], dtype=float)
    except (TypeError, ValueError) as exc:
        raise LibraryError(
            f"{path}: tau/grid_point are not numeric arrays ({exc}); {FIX}"
        ) from None
    if tau.ndim != 2 or tau.shape[1] != len(COLUMNS) or tau.shape[0] < 2:
        raise LibraryError(
            f"{path}: tau has shape {tau.shape}, expected (T >= 2, {len(COLUMNS)}); {FIX}"
        )
    if grid.shape != (3,):
        raise LibraryError(f"{path}: grid_point has shape {grid.shape}, expected (3,); {FIX}")
    scalars = [doc[k] for k in ("dt", "dx_b", "dy_b", "dpsi")]
    if any(isinstance(v, bool) or not isinstance(v, int | float) for v in scalars):
        raise LibraryError(f"{path}: dt, dx_b, dy_b, dpsi must be numbers; {FIX}")
    info = doc.get("info", {})
    if not isinstance(info, dict):
        raise LibraryError(f"{path}: info must be an object; {FIX}")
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
        raise LibraryError(f"{path}: invalid primitive ({exc}); {FIX}") from None


def _load_entries(directory: Path, manifest: dict[str, Any], kind: str,
                  limits: ContentLimits) -> list[Primitive]:
    prims = []
    listed: set[str] = set()
    seen: dict[bytes, str] = {}  # sha256 of tau -> path: no two primitives identical
    root = directory.resolve()
    for entry in manifest["files"]:
        if not isinstance(entry, dict) or not {"path", "sha256"} <= set(entry):
            raise LibraryError(f"{directory / MANIFEST}: malformed file entry {entry!r}; {FIX}")
        rel = str(entry["path"])
        if not _PATH.fullmatch(rel):
            raise LibraryError(f"{directory / MANIFEST}: file entry {rel!r} is not a "
                               f"'<ideal|real>/<name>.json' path inside the library; {FIX}")
        if rel in listed:
            raise LibraryError(f"{directory / MANIFEST}: {rel} is listed twice; {FIX}")
        listed.add(rel)
        if not rel.startswith(f"{kind}/"):
            continue
        path = directory / rel
        data = _read_file(path, "listed in the manifest but")
        if not path.resolve().is_relative_to(root):
            raise LibraryError(f"{path}: a link out of the library {directory}; {FIX}")
        if _sha256_bytes(data) != entry["sha256"]:
            raise LibraryError(
                f"{path}: sha256 does not match the manifest (file edited or truncated "
                f"after the build); {FIX}"
            )
        doc = _parse(path, data)
        prim = _primitive_from_doc(path, doc)
        if prim.kind != kind:
            raise LibraryError(f"{path}: kind {prim.kind!r} stored under {kind}/; {FIX}")
        check_primitive(prim, limits, path=path, rel=rel, entry=entry)
        key = hashlib.sha256(np.ascontiguousarray(prim.tau).tobytes()).digest()
        if key in seen:
            raise LibraryError(f"{path}: the same samples as {seen[key]} (a duplicate, not a "
                               f"primitive of its own); {FIX}")
        seen[key] = rel
        prims.append(prim)
    return prims


def _read_file(path: Path, missing: str = "") -> bytes:
    """The bytes of ``path``, or LibraryError naming it and what the OS said."""
    if os.path.lexists(path) and not path.exists():
        raise LibraryError(f"{path}: a broken symbolic link or a symlink loop; {FIX}")
    if not path.exists():
        raise LibraryError(f"{path}: {missing + ' ' if missing else ''}missing; {FIX}")
    if path.is_dir():
        raise LibraryError(f"{path}: a directory, expected a file; {FIX}")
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
        return LibraryError(f"{where}: {reason}; {FIX}")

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
    limits = ContentLimits.current(control_dt, recorded_metric(manifest["provenance"]))
    prims = _load_entries(directory, manifest, kind, limits)
    by_direction: dict[str, list[Primitive]] = {d: [] for d in DIRECTIONS}
    for prim in prims:
        by_direction[prim.direction].append(prim)
    empty = [d for d, v in by_direction.items() if not v]
    if empty:
        raise LibraryError(
            f"{directory / MANIFEST}: no {kind} primitives for {', '.join(empty)}; {FIX}"
        )
    # Same order in both directions (by the ccw_to_cw grid point): entry i of one direction is
    # the mirror image of entry i of the other, whenever both exist.
    for direction, values in by_direction.items():
        sign = (1.0, 1.0, 1.0) if direction == DIRECTIONS[0] else (-1.0, -1.0, 1.0)
        values.sort(key=lambda p, s=sign: tuple(a * b for a, b in zip(p.grid_point, s,
                                                                      strict=True)))
    return Library(
        directory=directory,
        kind=kind,
        provenance=manifest["provenance"],
        created_utc=str(manifest.get("created_utc", "")),
        _by_direction=by_direction,
    )


def manifest_kinds(manifest: dict[str, Any]) -> list[str]:
    """The kinds (sorted) of the files a parsed manifest lists."""
    return sorted({str(e.get("path", "")).split("/")[0] for e in manifest["files"]
                   if isinstance(e, dict)} & set(KINDS))  # fmt: skip


def load_all(directory: str | Path | None = None) -> tuple[dict[str, Any], dict[str, Library]]:
    """(manifest, {kind: Library}) of every kind the manifest lists, each file validated as by
    :func:`load_library`, every entry's path checked too (also of kinds nobody loads).
    Raises LibraryError, also for a manifest that lists no primitive files."""
    directory = Path(directory) if directory is not None else DEFAULT_DIR
    manifest = _read_manifest(directory)
    kinds = manifest_kinds(manifest)
    if not kinds:
        raise LibraryError(f"{directory / MANIFEST}: lists no primitive files; {FIX}")
    for entry in manifest["files"]:
        rel = str(entry.get("path", "")) if isinstance(entry, dict) else ""
        if not _PATH.fullmatch(rel):
            raise LibraryError(f"{directory / MANIFEST}: file entry {rel or entry!r} is not "
                               f"an '<ideal|real>/<name>.json' path inside the library; {FIX}")
    period = ContentLimits.current().control_dt
    return manifest, {kind: load_library(directory, kind, control_dt=period) for kind in kinds}


_README = """\
# mjdrift primitive library

Written by `mjdrift.primitives.library` (do not edit by hand: every file is checked against
`manifest.json` on load).

- `manifest.json`: `schema_version`, `created_utc`, `provenance` (`model_sha256`: sha256 of
  `models/rc_car.xml` and `models/scene.xml`; `inputs`: the configuration values the build
  consumed: `design` (the bicycle design model), `trajopt`, `calibration` and `car` (the
  `params.toml` sections of the MuJoCo car, guide and tracker, tyre friction scaled);
  `design_model`: where the design model came from; tool versions, builder fields) and
  `files`: a list of `{path, sha256, kind, direction, grid_point}`. Only listed files are
  part of the library.
- A library is stale when those values differ from what `mjdrift calibrate` would consume
  now (a comment, or a value the build does not read such as `params.toml [planner]`, does
  not count); `mjdrift calibrate --check DIR` names the differences. Stale is reported, not
  refused.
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
