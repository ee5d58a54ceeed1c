"""Command-line conventions shared by the commands: bad input is reported as one line naming
the problem (exit status 2), never as argparse's usage dump or a traceback; an interrupt
(SIGINT, SIGTERM) stops a command with exit status 130 / 143 and one line
(:mod:`mjdrift.interrupts`); :mod:`mjdrift.cli.guard` checks and locks the output folders."""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path

EXIT_BAD_INPUT = 2
MAX_LAPS = 1000  # laps of one closed-loop run (the 8-shape: about 8 h simulated)
MAX_TIME_S = 36_000.0  # s, --max-time (10 h simulated)
MAX_WORKERS = 64  # processes of the parallel commands
FRICTION_SCALE = (0.2, 5.0)  # --friction-scale range of every command


class UsageError(Exception):
    """Bad input: reported as one line, exit status 2."""


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose errors raise :class:`UsageError` instead of exiting."""

    def error(self, message: str) -> None:
        raise UsageError(message)


def check_run_options(laps: int, max_time: float | None, out: Path | None) -> None:
    """The options every closed-loop script shares: 1 <= --laps <= MAX_LAPS, --max-time a
    positive number of seconds up to MAX_TIME_S (or None: the default), --out not an existing
    non-directory (UsageError)."""
    if not 1 <= laps <= MAX_LAPS:
        raise UsageError(f"--laps must be >= 1 and at most {MAX_LAPS}, got {laps}")
    if max_time is not None and not (math.isfinite(max_time) and 0 < max_time <= MAX_TIME_S):
        raise UsageError(f"--max-time must be a positive number of seconds up to "
                         f"{MAX_TIME_S:g}, got {max_time}")
    if out is not None and out.exists() and not out.is_dir():
        raise UsageError(f"--out: {out} exists and is not a directory")


def add_cluster_options(parser: argparse.ArgumentParser,
                        quiet_help: str = "no progress bar") -> None:
    """``--scheduler ADDRESS | --workers N`` and ``--quiet`` of the commands that run on Dask
    (sweep, robustness, ablation); :func:`check_cluster_options` checks them."""
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--scheduler", default=None, metavar="ADDRESS",
                       help="address of a running Dask scheduler (tcp://host:port) instead "
                            "of a LocalCluster")
    where.add_argument("--workers", type=int, default=None, metavar="N",
                       help="worker processes of the LocalCluster (default: one per core)")
    parser.add_argument("--quiet", action="store_true", help=quiet_help)


def check_cluster_options(args: argparse.Namespace) -> None:
    """--workers >= 1, a non-empty --scheduler and an --out that is a folder if it exists
    (UsageError)."""
    if args.workers is not None and args.workers < 1:
        raise UsageError(f"--workers must be >= 1, got {args.workers}")
    if args.scheduler is not None and not args.scheduler.strip():
        raise UsageError("--scheduler needs an address (tcp://host:port)")
    out = getattr(args, "out", None)
    if out is not None and out.exists() and not out.is_dir():
        raise UsageError(f"--out: {out} exists and is not a directory")


def check_workers(workers: int, option: str = "--workers") -> None:
    """1 <= workers <= MAX_WORKERS (UsageError)."""
    if not 1 <= workers <= MAX_WORKERS:
        raise UsageError(f"{option} must be between 1 and {MAX_WORKERS}, got {workers}")


def check_friction_scale(value: float, option: str = "--friction-scale") -> None:
    lo, hi = FRICTION_SCALE
    if not (math.isfinite(value) and lo <= value <= hi):
        raise UsageError(f"{option} must be in [{lo:g}, {hi:g}], got {value}")


def check_seed(seed: int, option: str = "--seed") -> None:
    if not 0 <= seed < 2 ** 32:
        raise UsageError(f"{option} must be between 0 and 2**32 - 1, got {seed}")


def check_input_dir(path: Path, option: str) -> None:
    """An existing, readable directory given as input (UsageError naming why not)."""
    if os.path.lexists(path) and not path.exists():
        raise UsageError(f"{option}: {path} is a broken symbolic link or a symlink loop")
    if not path.exists():
        raise UsageError(f"{option}: no such directory: {path}")
    if not path.is_dir():
        raise UsageError(f"{option}: {path} is not a directory")
    if not os.access(path, os.R_OK | os.X_OK):
        raise UsageError(f"{option}: {path} is not readable (permission denied)")


def main_guarded(body, argv, prog: str, kept: str, resume: str = "") -> int:
    """Run a command's ``body(argv, prog)`` under :func:`mjdrift.interrupts.handling_signals`:
    an interrupt (also one that surfaced out of a C extension) ends it with its exit status
    (130 / 143) and one line saying what was ``kept`` (e.g. "nothing written"); ``resume``
    is how to go on after the watchdog had to stop it at once (a resumable command's)."""
    import sys

    from mjdrift import interrupts

    with interrupts.handling_signals(prog, resume=resume):
        try:
            return body(argv, prog)
        except BaseException as exc:  # SystemError out of a C extension too
            if not interrupts.is_interrupt(exc):
                raise
            name = interrupts.signal_name(getattr(exc, "signum", None))
            print(f"{prog}: interrupted by {name}{kept}", file=sys.stderr)
            return interrupts.exit_status(exc)
