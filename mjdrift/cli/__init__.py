"""Command-line conventions shared by the scripts: bad input is reported as one line naming the
problem (exit status 2), never as argparse's usage dump or a traceback."""

from __future__ import annotations

import argparse
import math
from pathlib import Path


class UsageError(Exception):
    """Bad input: reported as one line, exit status 2."""


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose errors raise :class:`UsageError` instead of exiting."""

    def error(self, message: str) -> None:
        raise UsageError(message)


def check_run_options(laps: int, max_time: float | None, out: Path | None) -> None:
    """The options every closed-loop script shares: --laps >= 1, --max-time a positive number
    of seconds (or None: the default), --out not an existing non-directory (UsageError)."""
    if laps < 1:
        raise UsageError(f"--laps must be >= 1, got {laps}")
    if max_time is not None and not (math.isfinite(max_time) and max_time > 0):
        raise UsageError(f"--max-time must be a positive number of seconds, got {max_time}")
    if out is not None and out.exists() and not out.is_dir():
        raise UsageError(f"--out: {out} exists and is not a directory")
