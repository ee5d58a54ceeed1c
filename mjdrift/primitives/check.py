"""``mjdrift calibrate --check``: is a library on disk intact, usable by the planner, and
built from the configuration values a build would consume now?

Sits above :mod:`mjdrift.primitives.library` (file and content validation) and
:mod:`mjdrift.primitives.build` (what a build consumes now, :func:`~mjdrift.primitives.build.
library_staleness`).
"""

from __future__ import annotations

from pathlib import Path
from statistics import median

from mjdrift.primitives import library as lib
from mjdrift.primitives.build import library_staleness
from mjdrift.primitives.primitive import DIRECTIONS, path_deviation
from mjdrift.primitives.target import library_target, target_radius

__all__ = ["check_library"]


def _target_radius(provenance: dict) -> float:
    """m, the circle of the library's target drift |V / r| (its recorded design target, else
    the packaged primitive.toml's): the tasks' circles the primitives are built for."""
    return target_radius(library_target(provenance))


def _table_summary(directory: Path) -> str:
    """The lookup table beside the library, validated as a run loads it (every file's sha256
    recorded at build, arrays, shapes, grid, the library it was built for): its part of the
    summary, or a TableError (a LibraryError) naming the damaged file."""
    from mjdrift.datadriven.table import TableError, load_table

    own = directory / "table"
    if not own.exists():
        return ("; no lookup table (the first run with the 'table' reference builds one into "
                "the user cache: minutes; mjdrift calibrate writes one beside the library)")
    try:
        table = load_table(own, directory)
    except TableError as exc:
        raise TableError(f"lookup table: {exc}") from None
    except (OSError, ValueError, TypeError, KeyError) as exc:  # what the checks do not name
        raise TableError(f"lookup table {own} is unreadable ({type(exc).__name__}: {exc}); "
                         f"re-run `python scripts/calibrate.py`") from None
    grids = "; ".join(f"{d} {'x'.join(str(n) for n in table.shape(d))}"
                      for d in DIRECTIONS)
    note = f"; table {own.name}/ matches (grid {grids})"
    if table.stale:
        note += f", built with other settings ({', '.join(table.stale)})"
    return note


def check_library(directory: str | Path | None = None, *, planner: bool = True) -> str:
    """Validate every kind listed in the manifest (every file, as
    :func:`~mjdrift.primitives.library.load_library`); a one-line summary naming what changed
    since the build (stale is reported, not an error), or LibraryError. With ``planner`` the
    library must also hold what the planner needs: real primitives in both directions."""
    directory = Path(directory) if directory is not None else lib.DEFAULT_DIR
    manifest, libraries = lib.load_all(directory)
    if planner and "real" not in libraries:
        raise lib.LibraryError(f"{directory / lib.MANIFEST}: lists no real primitives, which "
                               f"the planner needs (an unfinished build?); {lib.FIX}")
    radius = _target_radius(manifest["provenance"])
    parts = []
    optima = {(p.direction, p.grid_point): p for d in DIRECTIONS
              for p in (libraries["ideal"].primitives(d) if "ideal" in libraries else [])}
    for kind, library in libraries.items():
        if planner and kind == "real":
            for direction in DIRECTIONS:
                if not library.primitives(direction):
                    raise lib.LibraryError(f"{directory / lib.MANIFEST}: no real {direction} "
                                           f"primitive, which the planner needs; {lib.FIX}")
        counts = "/".join(str(len(library.primitives(d))) for d in DIRECTIONS)
        prims = [p for d in DIRECTIONS for p in library.primitives(d)]
        durations = [p.duration for p in prims]
        gaps = sorted(p.landing_gap(radius) for p in prims)
        part = (f"{len(library)} {kind} ({counts} {'/'.join(DIRECTIONS)}, "
                f"T {min(durations):.2f}-{max(durations):.2f} s, landing gap "
                f"{gaps[0]:+.2f}/{median(gaps):+.2f}/{gaps[-1]:+.2f} m, mean speed median "
                f"{median(float(p.tau[:, 2].mean()) for p in prims):.2f} m/s")  # fmt: skip
        pairs = [(p, optima[(p.direction, p.grid_point)]) for p in prims
                 if kind != "ideal" and (p.direction, p.grid_point) in optima]
        if pairs:
            devs = sorted(path_deviation(p, o) for p, o in pairs)
            part += f", path off its optimum median/max {median(devs):.2f}/{devs[-1]:.2f} m"
        parts.append(part + ")")
    summary = f"{directory}: " + ", ".join(parts) + f"; built {manifest.get('created_utc')}"
    summary += f" (landing gap min/median/max on touching {radius:g} m circles: > 0 lands outside)"
    summary += "; models match"
    summary += _table_summary(directory)
    stale = library_staleness(manifest["provenance"], list(libraries))
    if stale:
        summary += f"; stale (rebuild with mjdrift calibrate): {', '.join(stale)}"
    return summary
