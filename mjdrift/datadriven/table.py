"""Pre-computed lookup table of averaged primitives (paper section IV-B).

For each direction, a regular grid of initial reduced states (r rad/s, beta rad, V m/s) over
the box spanned by the library's initial states; for each grid point the min-norm convex
weights (:class:`~mjdrift.datadriven.weights.WeightSolver`, projected onto the hull when the
point is outside it) and the weighted soft-DTW average of the library's primitives
(:func:`~mjdrift.datadriven.barycenter.softdtw_average`, one :class:`ChannelScaler` per
direction, as :class:`~mjdrift.datadriven.reference.PrimitiveSet` does). A query is then
answered by the nearest grid point: index arithmetic, no search, no optimisation.

- :func:`build_table` computes it (parallel, resumable) next to the library, by default
  ``<library_dir>/table/``.
- :func:`load_table` validates it and returns a :class:`LookupTable`;
  :meth:`LookupTable.query` returns ``(Primitive, info)``.

Layout of a table directory::

    table.json           schema version, library manifest sha256, grid, config (+ sha256),
                         date, tool versions, and per direction: file, sha256, counts, scaler
    <direction>.npz      numpy arrays of that direction (format in README.md / _README below)
    README.md            the format in words
    .partial/            only during a build: header.json + finished entries in chunk files

Settings: ``mjdrift/config/table.toml`` (:func:`load_table_config`) and ``datadriven.toml``.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import hashlib
import io
import json
import math
import multiprocessing as mp
import os
import platform
import shutil
import sys
import time
import zipfile
import zlib
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mjdrift.datadriven import DataDrivenConfig, load_datadriven_config
from mjdrift.files import atomic_write as _atomic_write
from mjdrift.params import CONFIG_DIR, ParameterError, build_section, check_schema, read_toml
from mjdrift.primitives.library import Library, LibraryError, load_library
from mjdrift.primitives.primitive import COLUMNS, DIRECTIONS, Primitive

__all__ = [
    "TABLE_SCHEMA_VERSION", "TABLE_FILE", "TableError", "TableParams", "TableConfig",
    "load_table_config", "build_table", "load_table", "LookupTable",
]

# 2: trajectories stored as float32 byte planes, compressed (1: float64, uncompressed).
TABLE_SCHEMA_VERSION = 2
_READABLE = (1, 2)  # schema versions load_table reads
TABLE_FILE = CONFIG_DIR / "table.toml"
MANIFEST = "table.json"
PARTIAL = ".partial"
AXES = ("r", "beta", "V")
_FIX = "re-run `python scripts/calibrate.py`"
_FLAT = 1e-9  # scaled: an axis narrower than this has a single grid point
_EDGE = 1e-9  # scaled: a query this far outside the grid box still counts as inside (round-off)
# Keys of every chunk .npz (with "indices"); see _README. A direction's .npz of schema 2
# stores "tau" as "tau_planes" (_planes).
_ENTRY_KEYS = ("points", "query_used", "weights", "projected", "distance", "T", "dx_b",
               "dy_b", "dpsi", "offsets", "tau")
_BYTES = 4  # bytes of a stored trajectory value (float32)


class TableError(LibraryError):
    """The lookup table is missing, incomplete, corrupt, or was built for another library."""


# --------------------------------------------------------------------------------------------
# Settings
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TableParams:
    """``[table]`` of table.toml: grid points per axis, box margin (metric-scale units), build
    workers, entries per chunk file, and the worker-seconds an entry takes (only for the
    duration a build announces)."""

    points: float
    margin: float
    workers: float
    chunk: float
    entry_seconds: float

    def validate(self, where: str) -> None:
        for name, low in (("points", 2), ("workers", 1), ("chunk", 1)):
            value = getattr(self, name)
            if value < low or value != math.floor(value):
                raise ParameterError(f"{where}.{name}: must be a whole number >= {low}, "
                                     f"got {value}")
        if not 0 <= self.margin <= 3:
            raise ParameterError(f"{where}.margin: must be in [0, 3], got {self.margin}")
        if not 0 < self.entry_seconds <= 600:
            raise ParameterError(f"{where}.entry_seconds: must be in (0, 600], "
                                 f"got {self.entry_seconds}")


@dataclass(frozen=True)
class TableConfig:
    """Everything in ``table.toml``."""

    table: TableParams
    source: str = "<memory>"

    @classmethod
    def make(cls, points: int = 9, margin: float = 0.0, workers: int = 2,
             chunk: int = 32, entry_seconds: float = 0.5) -> TableConfig:
        """A validated config without a file (tests, scripts)."""
        params = TableParams(float(points), float(margin), float(workers), float(chunk),
                             float(entry_seconds))
        params.validate("TableConfig.make")
        return cls(params)


def load_table_config(path: str | Path | None = None) -> TableConfig:
    """Load and validate ``table.toml`` (default: the packaged file)."""
    path = Path(path) if path is not None else TABLE_FILE
    data = read_toml(path)
    check_schema(data, path)
    unknown = sorted(set(data) - {"table", "schema_version"})
    if unknown:
        raise ParameterError(f"{path}: unknown section(s) {', '.join(unknown)}")
    if "table" not in data:
        raise ParameterError(f"{path}: missing section [table]")
    return TableConfig(build_section(TableParams, data["table"], f"{path}[table]"), str(path))


def _config_doc(dd: DataDrivenConfig, tc: TableConfig) -> dict[str, Any]:
    """The settings that determine the entries (not workers/chunk, which do not)."""
    weights = asdict(dd.weights)
    if weights["locality"] == 0.0:
        # The paper's weights, which every table built before the setting existed used: their
        # recorded settings (and sha256) stay those of today's.
        del weights["locality"]
    return {"metric": asdict(dd.metric), "weights": weights,
            "barycenter": asdict(dd.barycenter),
            "table": {"points": int(tc.table.points), "margin": tc.table.margin}}


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _json_sha(doc: Any) -> str:
    return _sha256(json.dumps(doc, sort_keys=True, separators=(",", ":")).encode())


# --------------------------------------------------------------------------------------------
# Grid
# --------------------------------------------------------------------------------------------


def _grid(states: np.ndarray, scale: np.ndarray, points: int, margin: float) -> dict:
    """Grid definition {lo, hi, n} (per axis r, beta, V) over the bounding box of ``states``
    (n, 3), widened by ``margin`` metric scales on each side."""
    lo = states.min(axis=0) - margin * scale
    hi = states.max(axis=0) + margin * scale
    n = [1 if (b - a) <= _FLAT * s else points for a, b, s in zip(lo, hi, scale, strict=True)]
    return {"lo": lo.tolist(), "hi": hi.tolist(), "n": n}


def _axes(grid: dict) -> list[np.ndarray]:
    return [np.linspace(lo, hi, n) if n > 1 else np.array([0.5 * (lo + hi)])
            for lo, hi, n in zip(grid["lo"], grid["hi"], grid["n"], strict=True)]


def _grid_points(grid: dict) -> np.ndarray:
    """(N, 3) grid points in C order: flat index = (i_r * n_beta + i_beta) * n_V + i_V."""
    mesh = np.meshgrid(*_axes(grid), indexing="ij")
    return np.stack([m.ravel() for m in mesh], axis=1)


# --------------------------------------------------------------------------------------------
# Entry computation (runs in the workers)
# --------------------------------------------------------------------------------------------

_STATE: dict[str, Any] = {}


def _init_worker(state: dict[str, Any], single_thread: bool) -> None:
    """Pool initializer: the per-direction primitives, solvers, scalers and grid points."""
    _STATE.clear()
    _STATE.update(state)
    if single_thread:
        # tslearn's soft-DTW kernels are numba-parallel: 2 workers x 2 numba threads would
        # oversubscribe the 2 cores.
        with contextlib.suppress(Exception):
            import numba
            numba.set_num_threads(1)


def _make_state(prims: dict[str, list[Primitive]], grids: dict[str, dict],
                dd: DataDrivenConfig) -> dict[str, Any]:
    from mjdrift.datadriven.barycenter import ChannelScaler
    from mjdrift.datadriven.weights import WeightSolver

    state: dict[str, Any] = {"params": dd.barycenter}
    for d in DIRECTIONS:
        P = np.array([p.initial_state for p in prims[d]])
        state[d] = {"prims": prims[d], "solver": WeightSolver.from_config(P, dd),
                    "scaler": ChannelScaler.fit(prims[d]), "points": _grid_points(grids[d])}
    return state


def _compute_entry(task: tuple[str, int]) -> tuple[str, int, dict[str, Any]]:
    """Weights and soft-DTW average for grid point ``index`` of ``direction``."""
    from mjdrift.datadriven.barycenter import softdtw_average

    direction, index = task
    s = _STATE[direction]
    point = s["points"][index]
    res = s["solver"].solve(point)
    avg = softdtw_average(s["prims"], res.weights, s["scaler"], _STATE["params"],
                          grid_point=tuple(float(v) for v in point))
    return direction, index, {
        "point": point, "query_used": res.query_used, "weights": res.weights,
        "projected": res.projected, "distance": res.distance, "T": avg.T, "dx_b": avg.dx_b,
        "dy_b": avg.dy_b, "dpsi": avg.dpsi, "tau": avg.tau,
    }


# --------------------------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------------------------


def _pack(entries: list[dict[str, Any]]) -> dict[str, np.ndarray]:
    """Entries -> the arrays of an .npz (trajectories concatenated, split by ``offsets``)."""
    T = np.array([e["T"] for e in entries], dtype=np.int64)
    return {
        "points": np.array([e["point"] for e in entries], dtype=float).reshape(-1, 3),
        "query_used": np.array([e["query_used"] for e in entries], dtype=float).reshape(-1, 3),
        "weights": np.array([e["weights"] for e in entries], dtype=float),
        "projected": np.array([e["projected"] for e in entries], dtype=bool),
        "distance": np.array([e["distance"] for e in entries], dtype=float),
        "T": T,
        "dx_b": np.array([e["dx_b"] for e in entries], dtype=float),
        "dy_b": np.array([e["dy_b"] for e in entries], dtype=float),
        "dpsi": np.array([e["dpsi"] for e in entries], dtype=float),
        "offsets": np.concatenate([[0], np.cumsum(T)]).astype(np.int64),
        "tau": np.concatenate([e["tau"] for e in entries], axis=0).reshape(-1, len(COLUMNS)),
    }


def _unpack(arrays: dict[str, np.ndarray]) -> list[dict[str, Any]]:
    off = arrays["offsets"]
    return [{
        "point": arrays["points"][i], "query_used": arrays["query_used"][i],
        "weights": arrays["weights"][i], "projected": bool(arrays["projected"][i]),
        "distance": float(arrays["distance"][i]), "T": int(arrays["T"][i]),
        "dx_b": float(arrays["dx_b"][i]), "dy_b": float(arrays["dy_b"][i]),
        "dpsi": float(arrays["dpsi"][i]), "tau": arrays["tau"][off[i]:off[i + 1]],
    } for i in range(len(arrays["T"]))]  # fmt: skip


def _npz_bytes(arrays: dict[str, np.ndarray], compressed: bool = False) -> bytes:
    # Chunks (a build's intermediate files) uncompressed and in float64: exact and fast.
    buf = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(buf, **arrays)
    return buf.getvalue()


def _planes(tau: np.ndarray) -> np.ndarray:
    """Trajectories (rows, 5) as float32 byte planes (5, 4, rows) uint8: per column, plane k
    holds byte k of every value. Along a smooth trajectory the sign, exponent and high
    mantissa bytes barely change, so deflate packs these planes to 2/3 of the float32 values
    as they are (the shipped table: 4.4 MB instead of 6.6 MB; float64 uncompressed: 14 MB).
    float32 keeps 7 significant digits: 1e-7 rad/s, rad and m/s, 4e-6 rad/s of omega."""
    f = np.ascontiguousarray(np.asarray(tau).T, dtype="<f4")  # (5, rows)
    return np.ascontiguousarray(f.view(np.uint8).reshape(f.shape[0], -1, _BYTES)
                                .transpose(0, 2, 1))


def _from_planes(path: Path, planes: np.ndarray, fix: str) -> np.ndarray:
    """The (rows, 5) float64 trajectories of :func:`_planes`."""
    if planes.dtype != np.uint8 or planes.ndim != 3 or planes.shape[:2] != (len(COLUMNS),
                                                                            _BYTES):
        raise TableError(f"{path}: tau_planes is {planes.dtype} {planes.shape}, expected "
                         f"uint8 ({len(COLUMNS)}, {_BYTES}, rows); {fix}")
    f = np.ascontiguousarray(planes.transpose(0, 2, 1)).view("<f4")[..., 0]  # (5, rows)
    return np.ascontiguousarray(f.T, dtype=np.float64)


def _read_npz(path: Path, data: bytes, keys: tuple[str, ...],
              fix: str = _FIX) -> dict[str, np.ndarray]:
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as npz:
            missing = [k for k in keys if k not in npz.files]
            if missing:
                raise TableError(f"{path}: missing array(s) {', '.join(missing)}; {fix}")
            return {k: npz[k] for k in keys}
    except TableError:
        raise
    except (zipfile.BadZipFile, zlib.error, ValueError, OSError, EOFError, KeyError) as exc:
        raise TableError(f"{path}: corrupt or truncated ({exc}); {fix}") from None


def _check_arrays(path: Path, a: dict[str, np.ndarray], n_entries: int, n_prims: int,
                  fix: str = _FIX) -> None:
    """Shapes, offsets and finiteness of one direction's (or chunk's) arrays."""
    shapes = {"points": (n_entries, 3), "query_used": (n_entries, 3),
              "weights": (n_entries, n_prims), "projected": (n_entries,),
              "distance": (n_entries,), "T": (n_entries,), "dx_b": (n_entries,),
              "dy_b": (n_entries,), "dpsi": (n_entries,), "offsets": (n_entries + 1,)}
    for key, shape in shapes.items():
        if a[key].shape != shape:
            raise TableError(f"{path}: {key} has shape {a[key].shape}, expected {shape}; {fix}")
    off, T, tau = a["offsets"], a["T"], a["tau"]
    if (tau.ndim != 2 or tau.shape[1] != len(COLUMNS) or off[0] != 0
            or off[-1] != tau.shape[0] or np.any(T < 2) or np.any(np.diff(off) != T)):
        raise TableError(f"{path}: trajectories (tau {tau.shape}, T, offsets) are "
                         f"inconsistent; {fix}")
    for key in ("points", "query_used", "weights", "distance", "dx_b", "dy_b", "dpsi", "tau"):
        if not np.all(np.isfinite(a[key])):
            raise TableError(f"{path}: {key} contains NaN or inf; {fix}")


def _versions() -> dict[str, str | None]:
    import importlib.metadata as md

    out: dict[str, str | None] = {"python": platform.python_version()}
    for name in ("mjdrift", "numpy", "scipy", "tslearn", "numba"):
        try:
            out[name] = md.version(name)
        except md.PackageNotFoundError:
            out[name] = None
    return out


# --------------------------------------------------------------------------------------------
# Build
# --------------------------------------------------------------------------------------------


def build_table(library_dir: str | Path, kind: str = "real", out_dir: str | Path | None = None,
                workers: int | None = None, resume: bool = True, progress: bool = True, *,
                config: TableConfig | None = None, datadriven: DataDrivenConfig | None = None,
                chunk: int | None = None, note: str = "") -> Path:
    """Build (or finish) the lookup table of the ``kind`` primitives in ``library_dir``.

    Writes into ``out_dir`` (default ``<library_dir>/table``) and returns it. ``workers``
    (default table.toml, 2) processes compute the entries; finished entries go to
    ``.partial/`` in chunk files of ``chunk`` entries, written atomically, so an interrupted
    build loses at most the unflushed entries; with ``resume`` a later call computes only the
    missing ones (or returns at once when the table is complete and up to date). Chunks from
    another library, grid or config are discarded. ``config``/``datadriven`` default to
    table.toml/datadriven.toml. With ``progress``, one line says what is built, where and
    about how long it takes (``note`` appended: why it is built), then a progress bar.
    Raises LibraryError for an invalid library.
    """
    library_dir = Path(library_dir)
    tc = config if config is not None else load_table_config()
    dd = datadriven if datadriven is not None else load_datadriven_config()
    workers = int(tc.table.workers if workers is None else workers)
    chunk = int(tc.table.chunk if chunk is None else chunk)
    if workers < 1 or chunk < 1:
        raise ValueError(f"workers and chunk must be >= 1, got {workers}, {chunk}")
    out = Path(out_dir) if out_dir is not None else library_dir / "table"
    lib = load_library(library_dir, kind)
    prims = {d: lib.primitives(d) for d in DIRECTIONS}
    scale = np.array(dd.metric.as_tuple())
    grids = {d: _grid(np.array([p.initial_state for p in prims[d]]), scale,
                      int(tc.table.points), tc.table.margin)
             for d in DIRECTIONS}
    header = {
        "schema_version": TABLE_SCHEMA_VERSION, "kind": kind,
        "library_manifest_sha256": _sha256((library_dir / "manifest.json").read_bytes()),
        "config_sha256": _json_sha(_config_doc(dd, tc)), "grids": grids,
        "n_primitives": {d: len(prims[d]) for d in DIRECTIONS},
    }
    header_sha = _json_sha(header)
    if resume and _up_to_date(out, header_sha):
        _say(progress, f"lookup table {out} is complete and up to date")
        return out

    partial = out / PARTIAL
    done = _read_partial(partial, header_sha, header) if resume else None
    if done is None:  # fresh start: nothing reusable
        shutil.rmtree(partial, ignore_errors=True)
        _atomic_write(partial / "header.json", _dump(header))
        done = {d: {} for d in DIRECTIONS}
    totals = {d: int(np.prod(grids[d]["n"])) for d in DIRECTIONS}
    tasks = [(d, i) for d in DIRECTIONS for i in range(totals[d]) if i not in done[d]]
    n_done = sum(len(v) for v in done.values())
    start = time.perf_counter()
    if tasks:
        eta = len(tasks) * tc.table.entry_seconds / workers
        _say(progress, f"lookup table of {library_dir} into {out}: {len(tasks)} of "
                       f"{sum(totals.values())} entries to compute ({n_done} already done) with "
                       f"{workers} worker(s), about {_duration(eta)}{note}")
        _run(tasks, _make_state(prims, grids, dd), workers, chunk, partial, header_sha, done,
             progress, sum(totals.values()), n_done)
    elapsed = time.perf_counter() - start
    # The library may be rewritten while the entries are computed (a calibration running
    # alongside): never label entries of the old library with the new one.
    if _sha256((library_dir / "manifest.json").read_bytes()) != header["library_manifest_sha256"]:
        raise TableError(f"{library_dir / 'manifest.json'} changed during the table build; "
                         f"build again (finished entries of the old library are discarded)")
    _finish(out, header, header_sha, done, prims, lib, dd, tc, workers, elapsed)
    shutil.rmtree(partial, ignore_errors=True)
    return out


def _duration(seconds: float) -> str:
    """``seconds`` as a rough duration for people ("40 s", "4 min")."""
    return f"{seconds:.0f} s" if seconds < 90 else f"{seconds / 60:.0f} min"


def _say(progress: bool, text: str) -> None:
    if progress:
        print(text, file=sys.stderr, flush=True)


def _dump(doc: Any) -> bytes:
    return (json.dumps(doc, indent=1, allow_nan=False) + "\n").encode()


def _up_to_date(out: Path, header_sha: str) -> bool:
    path = out / MANIFEST
    if not path.is_file():
        return False
    try:
        doc = json.loads(path.read_text())
        if doc.get("header_sha256") != header_sha:
            return False
        for info in doc["directions"].values():
            if _sha256((out / info["file"]).read_bytes()) != info["sha256"]:
                return False
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return False  # anything unreadable: rebuild rather than trust it
    return True


def _read_partial(partial: Path, header_sha: str,
                  header: dict) -> dict[str, dict[int, dict]] | None:
    """Entries of earlier runs with the same header, or None when there is nothing to reuse."""
    try:
        if json.loads((partial / "header.json").read_text()) != header:
            return None
    except (OSError, ValueError):
        return None
    done: dict[str, dict[int, dict]] = {d: {} for d in DIRECTIONS}
    for path in sorted(partial.glob("*.npz")):
        direction = path.name.rsplit("_", 1)[0]
        try:
            if direction not in DIRECTIONS:
                raise TableError(f"{path}: not a chunk of a known direction")
            a = _read_npz(path, path.read_bytes(), (*_ENTRY_KEYS, "indices", "header_sha256"))
            if str(a["header_sha256"]) != header_sha:
                raise TableError(f"{path}: chunk of another build")
            _check_arrays(path, a, len(a["indices"]), header["n_primitives"][direction])
        except TableError as exc:
            # Atomic writes make this unlikely; its entries are simply computed again.
            print(f"lookup table: ignoring {path.name} ({exc})", file=sys.stderr)
            continue
        for i, entry in zip(a["indices"].tolist(), _unpack(a), strict=True):
            done[direction][int(i)] = entry
    return done


def _run(tasks, state, workers, chunk, partial, header_sha, done, progress, total, n_done):
    """Compute ``tasks``, flushing finished entries to chunk files every ``chunk`` entries and
    on the way out (also on an exception or Ctrl-C, so finished work is never lost)."""
    from tqdm import tqdm

    buffer: dict[str, list[tuple[int, dict]]] = {d: [] for d in DIRECTIONS}
    seq = [len(list(partial.glob("*.npz")))]

    def flush(direction: str) -> None:
        items = buffer[direction]
        if not items:
            return
        arrays = _pack([e for _, e in items])
        arrays["indices"] = np.array([i for i, _ in items], dtype=np.int64)
        arrays["header_sha256"] = np.array(header_sha)
        while (partial / f"{direction}_{seq[0]:05d}.npz").exists():
            seq[0] += 1
        _atomic_write(partial / f"{direction}_{seq[0]:05d}.npz", _npz_bytes(arrays))
        buffer[direction] = []

    pool = None
    bar = None
    try:
        if workers > 1:
            # fork: the workers inherit the state (and any numba code compiled here) without
            # pickling or re-importing; spawn where fork does not exist.
            method = "fork" if "fork" in mp.get_all_start_methods() else "spawn"
            pool = mp.get_context(method).Pool(workers, initializer=_init_worker,
                                               initargs=(state, True))
            results = pool.imap_unordered(_compute_entry, tasks, chunksize=1)
        else:
            _init_worker(state, False)
            results = (_compute_entry(t) for t in tasks)
        # After the fork: tqdm starts a monitor thread, which the workers need not inherit.
        bar = tqdm(total=total, initial=n_done, desc="lookup table", unit="pt",
                   disable=not progress, smoothing=0.1)
        for direction, index, entry in results:
            done[direction][index] = entry
            buffer[direction].append((index, entry))
            # Count both directions together: a direction's tail must not wait in memory
            # until the end of the whole build.
            if sum(len(v) for v in buffer.values()) >= chunk:
                for d in DIRECTIONS:
                    flush(d)
            bar.update(1)
    finally:
        for d in DIRECTIONS:
            flush(d)
        if bar is not None:
            bar.close()
        if pool is not None:
            pool.terminate()
            pool.join()


def _finish(out, header, header_sha, done, prims, lib, dd, tc, workers, elapsed) -> None:
    """Assemble the chunks into one .npz per direction, then write table.json (last: it is
    what makes the table valid)."""
    from mjdrift.datadriven.barycenter import ChannelScaler

    (out / MANIFEST).unlink(missing_ok=True)  # a crash below leaves "incomplete", not a mix
    directions = {}
    for d in DIRECTIONS:
        n = int(np.prod(header["grids"][d]["n"]))
        entries = [done[d][i] for i in range(n)]
        arrays = _pack(entries)
        for name, axis in zip(AXES, _axes(header["grids"][d]), strict=True):
            arrays[f"axis_{name}"] = axis
        arrays["library_states"] = np.array([p.initial_state for p in prims[d]])
        arrays["library_grid_points"] = np.array([p.grid_point for p in prims[d]])
        # Small enough to ship with the library (everything else stays float64).
        arrays["tau_planes"] = _planes(arrays.pop("tau"))
        data = _npz_bytes(arrays, compressed=True)
        _atomic_write(out / f"{d}.npz", data)
        directions[d] = {
            "file": f"{d}.npz", "sha256": _sha256(data), "entries": n,
            "projected": int(arrays["projected"].sum()),
            "max_distance": float(arrays["distance"].max()),
            "primitives": len(prims[d]), "dt": prims[d][0].dt,
            "scaler": ChannelScaler.fit(prims[d]).to_dict(),
        }
    lib_dir = lib.directory.resolve()
    manifest = {
        "schema_version": TABLE_SCHEMA_VERSION,
        "created_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "header_sha256": header_sha,
        "library": {
            # Relative, so a table inside its library survives moving or cloning both.
            "directory": os.path.relpath(lib_dir, out.resolve()),
            "kind": header["kind"], "manifest_sha256": header["library_manifest_sha256"],
            "created_utc": lib.created_utc, "provenance": lib.provenance,
        },
        "grid": {d: {**header["grids"][d], "axes": list(AXES)} for d in DIRECTIONS},
        "columns": list(COLUMNS),
        "config_sha256": header["config_sha256"],
        "config": _config_doc(dd, tc),
        "versions": _versions(),
        "build": {"workers": workers, "seconds_this_run": round(elapsed, 1)},
        "directions": directions,
    }
    _atomic_write(out / "README.md", _README.encode())
    _atomic_write(out / MANIFEST, _dump(manifest))


# --------------------------------------------------------------------------------------------
# Load and query
# --------------------------------------------------------------------------------------------


class LookupTable:
    """A loaded, validated table. :meth:`query` answers in microseconds."""

    def __init__(self, directory: Path, manifest: dict, arrays: dict[str, dict], kind: str,
                 stale: list[str]):
        self.directory = directory
        self.manifest = manifest
        self.kind = kind
        self.stale = stale  # settings changed since the build (not an error; see load_table)
        self.arrays = arrays  # per direction: the .npz arrays (read-only)
        scale = manifest["config"]["metric"]
        self.scale = (float(scale["r"]), float(scale["beta"]), float(scale["V"]))
        self._grid = {}
        self._entries = {}
        for d in DIRECTIONS:
            g = manifest["grid"][d]
            # Per axis: (lo, step, n, hi, scale) as Python floats: on 3 numbers, plain float
            # arithmetic is ~10x faster than numpy calls.
            self._grid[d] = tuple(
                (float(lo), (float(hi) - float(lo)) / (n - 1) if n > 1 else 0.0, int(n),
                 float(hi), s)
                for lo, hi, n, s in zip(g["lo"], g["hi"], g["n"], self.scale, strict=True))
            self._entries[d] = self._make_entries(d, arrays[d], float(
                manifest["directions"][d]["dt"]))
        # Per direction, per entry: T, dx_b, dy_b, dpsi and the terminal (r, beta, V), for the
        # blended predictions of every control step (no trajectory needed there).
        self._outcomes = {d: np.array([[p.T, *p.displacement, *p.terminal_state]
                                       for p, *_ in self._entries[d]]) for d in DIRECTIONS}
        # Per (direction, entry), filled at first use: the entry's unit time grid and its
        # channels as contiguous rows, so a switch's blend (one control step) does not rebuild
        # them: 0.75 ms -> ~0.3 ms per blend.
        self._channels: dict[tuple[str, int], tuple[np.ndarray, np.ndarray]] = {}

    def _make_entries(self, d: str, a: dict, dt: float) -> list[tuple[Primitive, tuple, bool,
                                                                       float]]:
        off = a["offsets"]
        out = []
        for i in range(len(a["T"])):
            gp = tuple(float(v) for v in a["points"][i])
            prim = Primitive(
                direction=d, kind=self.kind, dt=dt, tau=a["tau"][off[i]:off[i + 1]],
                dx_b=float(a["dx_b"][i]), dy_b=float(a["dy_b"][i]), dpsi=float(a["dpsi"][i]),
                grid_point=gp,
                info={"method": "table", "table_index": i,
                      "projected": bool(a["projected"][i]),
                      "hull_distance": float(a["distance"][i])})  # fmt: skip
            out.append((prim, gp, bool(a["projected"][i]), float(a["distance"][i])))
        return out

    def grid(self, direction: str) -> list[np.ndarray]:
        """The axes (r rad/s, beta rad, V m/s) of ``direction``'s grid."""
        return [self.arrays[direction][f"axis_{a}"] for a in AXES]

    def shape(self, direction: str) -> tuple[int, int, int]:
        return tuple(ax[2] for ax in self._grid[direction])

    def query(self, direction: str, state) -> tuple[Primitive, dict[str, Any]]:
        """The stored average primitive of the grid point nearest to reduced ``state``
        (r rad/s, beta rad, V m/s), in the scaled metric (per-axis rounding: on a regular
        grid the nearest point of a diagonal metric is the per-axis nearest).

        ``info``: ``index`` (i_r, i_beta, i_V), ``grid_point``, ``distance`` (scaled, query to
        grid point), ``outside`` (the query is outside the grid box and was clamped to it),
        ``outside_distance`` (scaled, query to the box), ``projected`` and ``hull_distance``
        (the grid point was outside the library's hull; its weights are those of its
        projection). The Primitive is shared and read-only. Raises ValueError for an unknown
        direction or a non-finite or malformed state."""
        grid, x = self._checked(direction, state)
        flat = 0
        index = []
        d2 = 0.0
        out2 = 0.0
        for xa, (lo, step, n, hi, s) in zip(x, grid, strict=True):
            if n > 1:
                k = int(math.floor((xa - lo) / step + 0.5))
                k = 0 if k < 0 else (n - 1 if k >= n else k)
                g = lo + k * step
            else:  # flat axis: its single point is the box centre
                k, g = 0, 0.5 * (lo + hi)
            index.append(k)
            flat = flat * n + k
            d2 += ((xa - g) / s) ** 2
            edge = lo - xa if xa < lo else (xa - hi if xa > hi else 0.0)
            out2 += (edge / s) ** 2
        prim, gp, projected, hull_distance = self._entries[direction][flat]
        outside = math.sqrt(out2)
        return prim, {
            "index": tuple(index), "grid_point": gp, "distance": math.sqrt(d2),
            "outside": outside > _EDGE, "outside_distance": outside, "projected": projected,
            "hull_distance": hull_distance,
        }

    def _checked(self, direction: str, state) -> tuple[tuple, tuple[float, float, float]]:
        """The grid of ``direction`` and ``state`` as three finite floats (ValueError
        otherwise)."""
        grid = self._grid.get(direction)
        if grid is None:
            raise ValueError(f"direction must be one of {DIRECTIONS}, got {direction!r}")
        try:
            x0, x1, x2 = state
            x = (float(x0), float(x1), float(x2))
        except (TypeError, ValueError):
            raise ValueError(f"state must be (r, beta, V), got {state!r}") from None
        if not math.isfinite(x[0] + x[1] + x[2]):  # NaN or inf anywhere
            raise ValueError(f"state (r, beta, V) must be finite, got {x}")
        return grid, x

    def corners(self, direction: str, state) -> list[tuple[int, float]]:
        """The grid points around reduced ``state`` (clamped to the grid box) and their
        trilinear weights, as (flat entry index, weight) pairs with the weights summing to 1;
        one point per flat axis, two per other axis (state validated as by :meth:`query`)."""
        grid, x = self._checked(direction, state)
        parts: list[list[tuple[int, float]]] = []
        for xa, (lo, step, n, _hi, _s) in zip(x, grid, strict=True):
            if n == 1:
                parts.append([(0, 1.0)])
                continue
            u = min(max((xa - lo) / step, 0.0), n - 1.0)
            k = min(int(u), n - 2)
            f = u - k
            parts.append([(k, 1.0 - f), (k + 1, f)])
        _, nj, nk = self.shape(direction)
        return [((i * nj + j) * nk + k, wi * wj * wk)
                for i, wi in parts[0] for j, wj in parts[1] for k, wk in parts[2]
                if wi * wj * wk > 0.0]

    def _blend_outcome(self, direction: str, corners: list[tuple[int, float]]
                       ) -> tuple[int, tuple[float, float, float], np.ndarray]:  # fmt: skip
        """The blended T (samples), displacement (dx_b m, dy_b m, dpsi rad) and terminal
        (r, beta, V) of the table entries ``corners`` (index, weight)."""
        rows = self._outcomes[direction][[i for i, _ in corners]]
        v = np.array([w for _, w in corners]) @ rows
        T = max(2, int(round(float(v[0]))))
        return T, (float(v[1]), float(v[2]), float(v[3])), v[4:7]

    def blend(self, direction: str, state) -> Primitive:
        """The stored averages around reduced ``state`` blended trilinearly: T, displacement
        and, after each is resampled onto the blended length (start and end kept), the
        trajectories. Neighbouring entries are a quarter of a library spacing apart and
        nearly alike, so the blend is smooth in the state where :meth:`query` steps."""
        entries = self._entries[direction]
        corners = self.corners(direction, state)
        T, disp, _ = self._blend_outcome(direction, corners)
        prims = [entries[i][0] for i, _ in corners]
        w = np.array([wi for _, wi in corners])
        grid = np.linspace(0.0, 1.0, T)
        tau = np.zeros((T, prims[0].tau.shape[1]))
        for wi, (i, _) in zip(w, corners, strict=True):
            src, rows = self._entry_channels(direction, i)
            for c, row in enumerate(rows):
                tau[:, c] += wi * np.interp(grid, src, row)
        return Primitive(direction=direction, kind=self.kind, dt=prims[0].dt, tau=tau,
                         dx_b=disp[0], dy_b=disp[1], dpsi=disp[2],
                         grid_point=tuple(float(v) for v in state),
                         info={"method": "table (blended)",
                               "table_indices": [i for i, _ in corners],
                               "table_weights": w.tolist()})

    def _entry_channels(self, direction: str, index: int) -> tuple[np.ndarray, np.ndarray]:
        """Entry ``index``'s unit time grid (T,) and its channels as rows (channels, T)."""
        key = (direction, index)
        cached = self._channels.get(key)
        if cached is None:
            tau = self._entries[direction][index][0].tau
            cached = (np.linspace(0.0, 1.0, len(tau)), np.ascontiguousarray(tau.T))
            self._channels[key] = cached
        return cached

    def weights(self, direction: str, index: tuple[int, int, int]) -> np.ndarray:
        """Weights of grid point ``index`` over the candidate primitives it was built on (the
        library's order, initial states in ``arrays[direction]["library_states"]``)."""
        ni, nj, nk = self.shape(direction)
        i, j, k = index
        return self.arrays[direction]["weights"][(i * nj + j) * nk + k]


def load_table(directory: str | Path, library_dir: str | Path | None = None, *,
               config: TableConfig | None = None,
               datadriven: DataDrivenConfig | None = None, fix: str = _FIX) -> LookupTable:
    """Load and validate the table in ``directory``.

    Checks table.json (schema, fields), each direction's file (present, sha256, arrays,
    shapes, grid) and the library it was built from (``library_dir``, default the one recorded
    in table.json, relative to ``directory``): its manifest sha256 must match and it must
    itself load (models unchanged). Any failure raises :class:`TableError` naming the file and
    the fix (``fix``: what to do about it, default re-running the calibration). Changed
    settings (table.toml/datadriven.toml since the build) are not an error: they are listed in
    :attr:`LookupTable.stale`.
    """
    directory = Path(directory)
    path, manifest = _read_table_manifest(directory, fix)
    kind, recorded_sha, grids, files = _manifest_fields(path, manifest, fix)
    lib = _built_for_library(path, directory, manifest, library_dir, kind, recorded_sha, fix)
    version = manifest.get("schema_version")
    arrays = {d: _direction_arrays(directory, files[d], grids[d], version,
                                   len(lib.primitives(d)), fix) for d in DIRECTIONS}
    stale = _stale_settings(manifest, config, datadriven)
    return LookupTable(directory, manifest, arrays, kind, stale)


def _read_table_manifest(directory: Path, fix: str) -> tuple[Path, dict[str, Any]]:
    """(the path of ``directory``'s table.json, its parsed content of a readable schema)."""
    if not directory.is_dir():
        raise TableError(f"lookup table {directory} not found; build it: {fix}")
    path = directory / MANIFEST
    if not path.is_file():
        partial = " (an interrupted build: resume it)" if (directory / PARTIAL).is_dir() else ""
        raise TableError(f"{path} is missing: the table in {directory} is incomplete"
                         f"{partial}; {fix}")
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise TableError(f"{path}: corrupt or truncated JSON ({exc}); {fix}") from None
    if not isinstance(manifest, dict):
        raise TableError(f"{path}: expected a JSON object; {fix}")
    version = manifest.get("schema_version")
    if version not in _READABLE:
        raise TableError(f"{path}: schema_version {version!r}, this mjdrift reads "
                         f"{' and '.join(map(str, _READABLE))}; rebuild the table: {fix}")
    return path, manifest


def _manifest_fields(path: Path, manifest: dict[str, Any], fix: str
                     ) -> tuple[str, str, dict[str, Any], dict[str, Any]]:
    """(library kind, its manifest's sha256, each direction's grid, each direction's file
    entry), every field the load needs checked present."""
    try:
        kind = manifest["library"]["kind"]
        recorded_sha = manifest["library"]["manifest_sha256"]
        grids = {d: manifest["grid"][d] for d in DIRECTIONS}
        files = {d: manifest["directions"][d] for d in DIRECTIONS}
        scale = manifest["config"]["metric"]
        for d in DIRECTIONS:
            if len(grids[d]["lo"]) != 3 or len(grids[d]["hi"]) != 3 or len(grids[d]["n"]) != 3:
                raise ValueError(f"grid of {d} is not 3-dimensional")
            _ = (files[d]["file"], files[d]["sha256"], files[d]["dt"], files[d]["primitives"])
        _ = (scale["r"], scale["beta"], scale["V"])
    except (KeyError, TypeError, ValueError) as exc:
        raise TableError(f"{path}: missing or malformed field ({exc!r}); {fix}") from None
    return kind, recorded_sha, grids, files


def _built_for_library(path: Path, directory: Path, manifest: dict[str, Any],
                       library_dir: str | Path | None, kind: str, recorded_sha: str,
                       fix: str) -> Library:
    """The library the table was built for (``library_dir``, default the recorded one),
    unchanged since (its manifest's sha256) and loading."""
    lib_dir = Path(library_dir) if library_dir is not None else (
        directory / str(manifest["library"].get("directory", "..")))
    lib_manifest = lib_dir / "manifest.json"
    if not lib_manifest.is_file():
        raise TableError(f"{path}: its library {lib_dir} has no manifest.json (moved or "
                         f"deleted?); pass library_dir or {fix}")
    if _sha256(lib_manifest.read_bytes()) != recorded_sha:
        raise TableError(f"{path}: built for another library: {lib_manifest} has changed "
                         f"since the table was built; {fix}")
    try:
        return load_library(lib_dir, kind)
    except LibraryError as exc:
        raise TableError(f"{path}: its library does not load: {exc}") from None


def _direction_arrays(directory: Path, entry: dict[str, Any], grid: dict[str, Any],
                      version: int, n_prims: int, fix: str) -> dict[str, np.ndarray]:
    """One direction's arrays (read-only), checked against its file ``entry`` (sha256,
    primitive count ``n_prims`` of the library) and its ``grid`` (shapes, axes)."""
    fpath = directory / entry["file"]
    if not fpath.is_file():
        raise TableError(f"{fpath}: listed in {MANIFEST} but missing; {fix}")
    data = fpath.read_bytes()
    if _sha256(data) != entry["sha256"]:
        raise TableError(f"{fpath}: sha256 does not match {MANIFEST} (truncated or edited "
                         f"after the build); {fix}")
    stored = _ENTRY_KEYS if version == 1 else (*_ENTRY_KEYS[:-1], "tau_planes")
    a = _read_npz(fpath, data, (*stored, *(f"axis_{x}" for x in AXES),
                                "library_states"), fix)
    if version != 1:
        a["tau"] = _from_planes(fpath, a.pop("tau_planes"), fix)
    n = [int(v) for v in grid["n"]]
    if entry["primitives"] != n_prims:
        raise TableError(f"{fpath}: built on {entry['primitives']} primitives, the "
                         f"library has {n_prims}; {fix}")
    _check_arrays(fpath, a, int(np.prod(n)), n_prims, fix)
    for name, axis in zip(AXES, _axes(grid), strict=True):
        if a[f"axis_{name}"].shape != axis.shape or not np.allclose(a[f"axis_{name}"],
                                                                   axis, 0, 1e-12):
            raise TableError(f"{fpath}: axis {name} does not match the grid in "
                             f"{MANIFEST}; {fix}")
    for v in a.values():
        v.flags.writeable = False  # entries are shared by every query
    return a


def _stale_settings(manifest: dict[str, Any], config: TableConfig | None,
                    datadriven: DataDrivenConfig | None) -> list[str]:
    """The settings changed since the build (table.toml/datadriven.toml), or why they could
    not be read."""
    stale = []
    try:
        tc = config if config is not None else load_table_config()
        dd = datadriven if datadriven is not None else load_datadriven_config()
        if _json_sha(_config_doc(dd, tc)) != manifest.get("config_sha256"):
            stale.append("table.toml/datadriven.toml")
    except ParameterError as exc:
        stale.append(f"settings unreadable: {exc}")
    return stale


_README = """\
# mjdrift lookup table

Written by `mjdrift.datadriven.table.build_table` (do not edit: every file is checked against
`table.json` on load; rebuild with `python scripts/calibrate.py`).

- `table.json`: `schema_version`, `created_utc`, `library` (directory relative to this one,
  kind, sha256 of its `manifest.json`, its provenance), `grid` per direction (`lo`, `hi`, `n`
  for the axes r rad/s, beta rad, V m/s: `n` points from `lo` to `hi`, both included),
  `config` (metric scales, weights, barycenter and table settings) and its `config_sha256`,
  `versions`, `build`, and `directions`: per direction its file, sha256, entry and projected
  counts, sample period `dt` (s) and the channel scaler used by the soft-DTW average.
- `<direction>.npz` (numpy, compressed), N = n_r * n_beta * n_V entries, entry
  (i_r * n_beta + i_beta) * n_V + i_V for grid index (i_r, i_beta, i_V):
  `points` (N, 3) grid point; `query_used` (N, 3) the point the weights reproduce (its
  projection onto the hull of the library's initial states when `projected`); `weights`
  (N, n) over the library's primitives (order of `library_states` (n, 3));
  `projected` (N,) bool; `distance` (N,) scaled distance to the hull; `T` (N,) samples;
  `dx_b`, `dy_b` (N,) m and `dpsi` (N,) rad; the trajectories one after the other, columns
  r, beta, V, omega, delta (rad/s, rad, m/s, rad/s, rad), entry i in rows
  `offsets[i]:offsets[i+1]`, stored as `tau_planes` (5, 4, sum T) uint8: the float32
  little-endian values of column c, byte k of each in `tau_planes[c, k]` (so `tau` (sum T, 5)
  = `tau_planes.transpose(0, 2, 1).copy().view("<f4")[..., 0].T`); `axis_r`, `axis_beta`,
  `axis_V` the grid axes; `library_states` (n, 3) and `library_grid_points` (n, 3).
- `.partial/` exists only while a build is unfinished: `header.json` and chunk files of
  finished entries (uncompressed, `tau` (rows, 5) float64, plus `indices`), reused by a
  resumed build.
"""
