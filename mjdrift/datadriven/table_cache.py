"""The lookup table of a library wherever it is: beside the library, in the user's cache, or
built into that cache at first use.

:func:`table_for` is what the planner's ``"table"`` reference loads. It returns

1. ``<library>/table`` when it loads and belongs to this library (:func:`load_table` checks
   the library's manifest sha256 and every file's recorded sha256): the table a calibration
   writes, or the shipped one; one that exists but does not load is refused (a
   :class:`TableError` naming the file) unless the caller asks for a rebuild;
2. else the cached table, :func:`cache_dir_for` (``<user cache>/tables/<key>/``, the user
   cache of :func:`mjdrift.resources.user_cache_dir`, the key the first 16 hex digits of the
   sha256 of the library's ``manifest.json``, so a rebuilt library gets a new folder);
3. else it builds that cached table first (:func:`build_table`: minutes, announced on one
   line with a progress bar; chunked, so an interrupted build resumes at the next use).

A cached table that does not load, or was built with other table/data-driven settings, is a
:class:`TableError` naming its folder and the fix (delete the folder: it is rebuilt at the
next use); it is never silently rebuilt or used.
"""

from __future__ import annotations

import contextlib
import hashlib
import multiprocessing as mp
import sys
from collections.abc import Iterator
from pathlib import Path

from mjdrift.datadriven import DataDrivenConfig
from mjdrift.datadriven.table import (
    MANIFEST,
    LookupTable,
    TableConfig,
    TableError,
    build_table,
    load_table,
)
from mjdrift.resources import user_cache_dir

__all__ = ["cache_dir_for", "table_for"]

# Hex digits of the library manifest's sha256 that name its cache folder: 64 bits, far
# beyond collisions among one user's libraries, and a short path.
KEY_DIGITS = 16


def cache_dir_for(library_dir: str | Path) -> Path:
    """The cache folder of the lookup table of the library in ``library_dir``."""
    manifest = Path(library_dir) / "manifest.json"
    try:
        data = manifest.read_bytes()
    except OSError as exc:
        raise TableError(f"{manifest}: cannot be read ({exc}): not a primitive library") \
            from None
    return user_cache_dir() / "tables" / hashlib.sha256(data).hexdigest()[:KEY_DIGITS]


def table_for(library_dir: str | Path | None = None, progress: bool = True, *,
              config: TableConfig | None = None, datadriven: DataDrivenConfig | None = None,
              workers: int | None = None, rebuild: bool = False) -> LookupTable:
    """The loaded lookup table of the real primitives of ``library_dir`` (default: the shipped
    library), found or built as the module docstring says. ``progress``: the lines saying
    what happens (stderr) and the build's progress bar. ``config``/``datadriven`` (default
    table.toml/datadriven.toml) and ``workers`` (default table.toml) go to the build.

    A table beside the library that does not load (a damaged or foreign file) is refused with
    a :class:`TableError` naming it, unless ``rebuild``: then the cached table is used, or
    built (minutes), in its place.

    Raises :class:`TableError` (a LibraryError) for an unusable table, a failed build or a
    library that does not load."""
    if library_dir is None:
        from mjdrift.primitives.library import DEFAULT_DIR

        library_dir = DEFAULT_DIR
    library_dir = Path(library_dir)
    own = library_dir / "table"
    if own.exists():
        try:
            table = load_table(own, library_dir, config=config, datadriven=datadriven)
        except TableError as exc:
            if not rebuild:
                raise TableError(f"the library's lookup table is unusable: {exc}; or build a "
                                 f"replacement into the user cache (minutes) with "
                                 f"--rebuild-table") from None
            _say(progress, f"not using {own} ({exc}): --rebuild-table, the cached table "
                           f"instead")
        else:
            if table.stale:
                _say(progress, f"note: {own} was built with other settings "
                               f"({', '.join(table.stale)}); its averages are those of the "
                               f"old settings (rebuild it: python scripts/calibrate.py)")
            return table
    cache = cache_dir_for(library_dir)
    if not (cache / MANIFEST).is_file():
        with _exclusive(cache.with_name(cache.name + ".lock"), cache, progress):
            if not (cache / MANIFEST).is_file():  # or another process built it meanwhile
                if workers is None and mp.current_process().daemon:
                    # A daemonic process (a Dask or multiprocessing worker) cannot start the
                    # build's worker pool.
                    workers = 1
                build_table(library_dir, "real", out_dir=cache, workers=workers, resume=True,
                            progress=progress, config=config, datadriven=datadriven,
                            note=" (once for this library; an interrupted build resumes "
                                 "at the next use)")
    return _load_cached(cache, library_dir, config, datadriven)


def _load_cached(cache: Path, library_dir: Path, config: TableConfig | None,
                 datadriven: DataDrivenConfig | None) -> LookupTable:
    fix = f"delete {cache} (it is rebuilt at the next use)"
    try:
        table = load_table(cache, library_dir, config=config, datadriven=datadriven, fix=fix)
    except TableError as exc:
        raise TableError(f"cached lookup table {cache} is unusable: {exc}") from None
    except (OSError, ValueError, TypeError, KeyError) as exc:  # what the checks do not name
        raise TableError(f"cached lookup table {cache} is unreadable "
                         f"({type(exc).__name__}: {exc}); {fix}") from None
    if table.stale:
        raise TableError(f"cached lookup table {cache} was built with other settings "
                         f"({', '.join(table.stale)}); {fix}")
    return table


@contextlib.contextmanager
def _exclusive(lock: Path, what: Path, progress: bool) -> Iterator[None]:
    """Hold an exclusive lock on file ``lock`` (waiting for it): two processes building the
    same table at once would both compute every entry and overwrite each other's files."""
    try:
        import fcntl
    except ImportError:  # not POSIX: builds are not serialised
        fcntl = None
    lock.parent.mkdir(parents=True, exist_ok=True)
    with open(lock, "a") as handle:
        if fcntl is not None:
            try:
                fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                _say(progress, f"waiting for another process building {what}")
                fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            if fcntl is not None:
                fcntl.flock(handle, fcntl.LOCK_UN)


def _say(progress: bool, text: str) -> None:
    if progress:
        print(text, file=sys.stderr, flush=True)
