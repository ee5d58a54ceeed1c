"""Crash-safe file writing and provenance helpers shared by everything that stores data
(library, table, progress, run summaries)."""

from __future__ import annotations

import contextlib
import hashlib
import importlib.metadata
import os
import secrets
import tempfile
from collections.abc import Iterator
from pathlib import Path

# The marker in the name of a file being written: ``.<name>.<random>.partial<suffix>`` next to
# ``<name>``; what an interrupted writer leaves (only when killed outright) is named so.
PARTIAL = "partial"


def atomic_write(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary sibling and ``os.replace``: a reader (or
    an interrupted run) sees the old file or the new one, never half of one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; these files are shared data
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)  # never leave a stray temporary behind
        raise


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """For writers that want a file name (matplotlib, ffmpeg): yields a temporary sibling
    ``.<name>.<random>.partial<suffix>`` (same suffix, so the format is still inferred), moved
    onto ``path`` with ``os.replace`` when the block ends normally and deleted when it raises
    (an interrupt included): ``path`` is the old file or the complete new one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.{PARTIAL}{path.suffix}")
    try:
        yield tmp
        if not tmp.is_file():
            raise FileNotFoundError(f"{tmp}: the writer produced no file")
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def is_partial(name: str) -> bool:
    """Whether ``name`` is a temporary of :func:`atomic_write` or :func:`atomic_path`."""
    return name.startswith(".") and (f".{PARTIAL}" in name or name.endswith(".tmp"))


def json_ready(obj):
    """A JSON-safe copy of ``obj``: numpy arrays and scalars become Python values, dict keys
    strings, and non-finite floats None (JSON has no NaN), recursively."""
    import math

    import numpy as np

    if isinstance(obj, dict):
        return {str(k): json_ready(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_ready(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_ready(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def file_sha256(path: str | Path) -> str | None:
    """Hex sha256 of the file at ``path``, or None if there is no such file (provenance)."""
    path = Path(path)
    return hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else None


def package_version(package: str) -> str | None:
    """The installed version of ``package``, or None if it is not installed (provenance)."""
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return None
