"""The overlay of a primitive library: flips the car itself drove, admitted as real primitives.

``mjdrift run ... --adapt`` (:mod:`mjdrift.control.adaptation`) records every executed
inertia drift from the state the controller saw (the estimator's, never the simulator's
truth) and admits the ones that pass the library's acceptance test. The admitted flips are
kept here, in the library's own file format (:mod:`mjdrift.primitives.library`), so that a
later run starts from them and ``mjdrift calibrate --check DIR`` validates them::

    manifest.json     schema version, provenance (below), files + sha256 (as a library's)
    README.md         the library format in words
    real/<direction>_r<r0>_b<beta0>_v<V0>.json   one admitted flip each

An overlay primitive's ``grid_point`` is its own first sample (the estimated reduced state at
the switch, r rad/s, beta rad, V m/s), so two flips never share a file; the library cell it
belongs to is ``info.adaptation.cell`` (the grid point of the base library's primitive whose
initial state is nearest in the scaled metric of primitive.toml [scale]). ``info.adaptation``
also holds its sequence number, the run and time it was driven, its landing gap (m), terminal
error (scaled) and the wheel-speed correction it was driven with (rad/s).

``provenance.overlay`` (on top of the models' hashes and tool versions of every library):
``base_library`` (the library directory it adapts), ``base_manifest_sha256`` (sha256 of that
library's manifest.json: an overlay is only used on the library it was recorded on),
``car`` (what the run knew of the car: friction scale, actuator delays, sensing profile),
``runs`` (one record per run that added to it: command line, time, flips recorded and
admitted) and ``rule`` (the admission and forgetting settings).
"""

from __future__ import annotations

import hashlib
import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mjdrift.primitives import library as lib
from mjdrift.primitives.primitive import DIRECTIONS, Primitive

__all__ = ["OverlayError", "OverlayEntry", "Overlay", "OVERLAY_KEY", "manifest_sha256",
           "save_overlay", "load_overlay", "is_overlay", "check_overlay"]

OVERLAY_KEY = "overlay"  # provenance key that marks a library directory as an overlay
_FIX = "delete it or pass another --overlay DIR"
_NOT = "pass an overlay written by `mjdrift run --adapt`, or a new folder"


class OverlayError(lib.LibraryError):
    """An overlay directory is corrupt, not an overlay, or was recorded on another library."""


@dataclass(frozen=True)
class OverlayEntry:
    """One admitted flip: the primitive (kind "real", ``grid_point`` its own start) and the
    base library's cell (grid point, r0 rad/s, beta0 rad, V0 m/s) it belongs to."""

    primitive: Primitive
    cell: tuple[float, float, float]
    seq: int  # admission order over the overlay's life (0 first)

    @property
    def direction(self) -> str:
        return self.primitive.direction


@dataclass
class Overlay:
    """The admitted flips of one library (``base``) and where they came from."""

    base: Path
    base_sha256: str
    entries: list[OverlayEntry] = field(default_factory=list)
    runs: list[dict[str, Any]] = field(default_factory=list)
    car: dict[str, Any] = field(default_factory=dict)
    rule: dict[str, Any] = field(default_factory=dict)

    def next_seq(self) -> int:
        return 1 + max((e.seq for e in self.entries), default=-1)

    def of_cell(self, direction: str, cell) -> list[OverlayEntry]:
        """The entries of one cell, oldest first."""
        key = tuple(float(v) for v in cell)
        return sorted((e for e in self.entries if e.direction == direction and e.cell == key),
                      key=lambda e: e.seq)


def manifest_sha256(library_dir: str | Path) -> str:
    """sha256 of a library's manifest.json (the library's identity: every file's hash is in
    it). Raises LibraryError when it cannot be read."""
    path = Path(library_dir) / lib.MANIFEST
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError as exc:
        raise lib.LibraryError(f"{path}: cannot read ({exc.strerror or exc})") from None


def save_overlay(overlay: Overlay, directory: str | Path) -> Path:
    """Write ``overlay`` to ``directory`` in the library format (atomically file by file;
    primitive files of entries no longer kept are removed). Returns the manifest path."""
    directory = Path(directory)
    real = directory / "real"
    keep = set()
    for entry in overlay.entries:
        keep.add(lib.save_primitive(directory, entry.primitive).name)
    if real.is_dir():
        for path in real.glob("*.json"):
            if path.name not in keep:
                path.unlink()
    provenance = {OVERLAY_KEY: {
        "base_library": str(overlay.base),
        "base_manifest_sha256": overlay.base_sha256,
        "car": overlay.car,
        "runs": overlay.runs,
        "rule": overlay.rule,
    }}
    return lib.write_manifest(directory, provenance, kinds=("real",))


def is_overlay(directory: str | Path) -> bool:
    """True if ``directory`` holds a manifest whose provenance marks an overlay (no check)."""
    try:
        doc = json.loads((Path(directory) / lib.MANIFEST).read_text("utf-8"))
        return isinstance(doc, dict) and OVERLAY_KEY in doc.get("provenance", {})
    except (OSError, ValueError, AttributeError):
        return False


def _cells(base: lib.Library) -> dict[str, set[tuple[float, float, float]]]:
    return {d: {tuple(float(v) for v in p.grid_point) for p in base.primitives(d)}
            for d in DIRECTIONS}


def load_overlay(directory: str | Path, base_dir: str | Path | None = None,
                 base: lib.Library | None = None) -> Overlay:
    """Load and validate the overlay in ``directory`` (every file as a library's:
    :func:`~mjdrift.primitives.library.load_library`'s checks) for the library ``base_dir``
    (default: the one its provenance names; ``base``: that library already loaded).

    Raises :class:`OverlayError` (one line naming the directory and the problem) for a
    directory that is not an overlay, a corrupt file, an overlay recorded on another library
    (its base manifest's sha256 differs) or an entry whose cell is not one of the base's."""
    directory = Path(directory)
    try:
        manifest = lib.read_manifest(directory)
    except lib.LibraryError as exc:
        raise OverlayError(f"overlay: {str(exc).replace(lib.FIX, _FIX)}") from None
    record = manifest["provenance"].get(OVERLAY_KEY) if isinstance(
        manifest["provenance"], dict) else None
    if not isinstance(record, dict):
        raise OverlayError(f"{directory}: not an overlay (its manifest.json has no "
                           f"provenance.{OVERLAY_KEY}: a library, or another folder); {_NOT}")
    try:
        recorded_base = Path(str(record["base_library"]))
        recorded_sha = str(record["base_manifest_sha256"])
        runs, car, rule = (list(record.get("runs", [])), dict(record.get("car", {})),
                           dict(record.get("rule", {})))
    except (KeyError, TypeError, ValueError):
        raise OverlayError(f"{directory / lib.MANIFEST}: provenance.{OVERLAY_KEY} lacks "
                           f"base_library / base_manifest_sha256; {_FIX}") from None
    base_dir = Path(base_dir) if base_dir is not None else recorded_base
    sha = manifest_sha256(base_dir)
    if sha != recorded_sha:
        raise OverlayError(f"{directory}: an overlay of another library (recorded on "
                           f"{recorded_base}, manifest sha256 {recorded_sha[:12]}; "
                           f"{base_dir} has {sha[:12]}); {_FIX}")
    if base is None:
        base = lib.load_library(base_dir, "real")
    limits = lib.ContentLimits.current(None, lib.recorded_metric(manifest["provenance"]))
    try:
        prims = lib._load_entries(directory, manifest, "real", limits)
    except lib.LibraryError as exc:
        raise OverlayError(f"overlay: {str(exc).replace(lib.FIX, _FIX)}") from None
    cells = _cells(base)
    entries = []
    for prim in prims:
        info = prim.info.get("adaptation") if isinstance(prim.info, dict) else None
        try:
            cell = tuple(float(v) for v in info["cell"])
            seq = int(info["seq"])
        except (KeyError, TypeError, ValueError):
            raise OverlayError(f"{directory}/{lib.primitive_filename(prim)}: no "
                               f"info.adaptation.cell / seq (not an admitted flip); "
                               f"{_FIX}") from None
        if len(cell) != 3 or cell not in cells[prim.direction]:
            raise OverlayError(f"{directory}/{lib.primitive_filename(prim)}: cell "
                               f"{list(cell)} is not a {prim.direction} grid point of "
                               f"{base_dir}; {_FIX}")
        entries.append(OverlayEntry(prim, cell, seq))  # type: ignore[arg-type]
    entries.sort(key=lambda e: e.seq)
    return Overlay(base_dir, sha, entries, runs, car, rule)


def check_overlay(directory: str | Path) -> str:
    """``mjdrift calibrate --check`` for an overlay: validated as :func:`load_overlay` does
    (on the base library its provenance names, itself checked); a one-line summary, or
    OverlayError."""
    from mjdrift.primitives.primitive import DIRECTIONS as _D
    from mjdrift.primitives.target import target_radius

    directory = Path(directory)
    overlay = load_overlay(directory)
    manifest = lib.read_manifest(directory)
    if not overlay.entries:
        return (f"{directory}: overlay of {overlay.base} with no admitted flip yet; "
                f"built {manifest.get('created_utc')}; models match")
    counts = "/".join(str(sum(e.direction == d for e in overlay.entries)) for d in _D)
    cells = len({(e.direction, e.cell) for e in overlay.entries})
    try:
        radius = target_radius(lib.read_manifest(overlay.base)["provenance"]["inputs"][
            "trajopt"]["target"])
    except (KeyError, TypeError, ValueError, lib.LibraryError):
        radius = 1.0
    gaps = np.array([e.primitive.landing_gap(radius) for e in overlay.entries])
    return (f"{directory}: overlay of {overlay.base} (base manifest sha256 "
            f"{overlay.base_sha256[:12]} matches): {len(overlay.entries)} admitted flips "
            f"({counts} {'/'.join(_D)}) in {cells} cells, landing gap min/median/max "
            f"{gaps.min():+.2f}/{np.median(gaps):+.2f}/{gaps.max():+.2f} m, from "
            f"{len(overlay.runs)} run(s); built {manifest.get('created_utc')}; models match")


def clear_overlay_files(directory: str | Path) -> None:
    """Remove the primitive files and manifest of an overlay directory (tests, rebuilds)."""
    directory = Path(directory)
    shutil.rmtree(directory / "real", ignore_errors=True)
    (directory / lib.MANIFEST).unlink(missing_ok=True)
