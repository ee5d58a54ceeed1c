"""Rebuild the inertia-drift primitive library for the car: trajectory optimisation on the
bicycle model, calibration on the MuJoCo car, library on disk.

    mjdrift calibrate [--out DIR] [--workers N] [--no-resume] [--overwrite] [--no-table]
                      [--friction-scale F] [--bicycle FILE]
    mjdrift calibrate --check [DIR]

(``python scripts/calibrate.py ...`` is the same.) The default ``--out`` is the shipped library
in a checkout (``primitives/``) and ``~/.local/share/mjdrift/primitives`` for an installed copy
(:func:`mjdrift.resources.default_calibration_out`); an installed copy's own package is never
written.

Each primitive is calibrated iteratively (mjdrift/config/calibration.toml [iteration]): the
optimiser's target is moved against the car's terminal miss and the rollout nearest the target
is kept (see mjdrift/primitives/calibration.py). Resumable: finished primitives are kept (see
mjdrift/primitives/build.py; a change of a value they were built from redoes them), so an
interrupted run (Ctrl-C or SIGTERM: exit 130 / 143, one line) continues where it stopped and
builds the same library. ``--out`` is checked before any work (a folder holding another
command's outputs is refused; ``--overwrite`` deletes a library there first instead of
resuming it) and locked while the build writes.

``--friction-scale F`` calibrates on a car with F times the tyre friction (only the MuJoCo car
changes) into its own ``--out``. Its design model is ``--bicycle FILE`` (a bicycle.toml written
by ``mjdrift identify --friction-scale F``) or, without it, identified on that car inside the
build (about a minute on 2 cores, kept in ``<out>/identification/``). ``--bicycle FILE`` also
works at F = 1 (default: the packaged bicycle.toml).

``--check`` validates a library without changing it (every file's hash and content, and what
the planner needs): exit 0 with a one-line summary that names the configuration values changed
since the build (stale), or exit 2 naming the file and the problem. An overlay written by
``mjdrift run --adapt`` (mjdrift.primitives.overlay) is validated the same way, file by file,
and against the library it was recorded on.
"""

import argparse
import json
import os
import sys

from mjdrift import interrupts
from mjdrift.cli import (
    EXIT_BAD_INPUT,
    OneLineParser,
    UsageError,
    check_friction_scale,
    check_workers,
    guard,
    main_guarded,
)
from mjdrift.params import ParameterError
from mjdrift.primitives.library import DEFAULT_DIR, LibraryError
from mjdrift.resources import default_calibration_out

PROG = "calibrate.py"  # the name in messages when not run as `mjdrift calibrate`


def build_parser(prog: str = PROG) -> argparse.ArgumentParser:
    out = default_calibration_out()
    summary = " ".join(__doc__.split("\n\n")[0].split())  # the docstring's first sentence
    parser = OneLineParser(prog=prog, description=summary)
    parser.add_argument("--out", type=guard.path_arg, default=out,
                        help=f"library directory (default {out})")
    parser.add_argument("--workers", type=int, default=min(os.cpu_count() or 1, 64),
                        help="parallel calibration processes (default: number of cores)")
    parser.add_argument("--no-resume", action="store_true",
                        help="recompute everything instead of finishing what is missing")
    parser.add_argument("--overwrite", action="store_true",
                        help="delete a library in --out first (a fresh build; without it an "
                             "existing library there is resumed)")
    parser.add_argument("--no-table", action="store_true",
                        help="skip the lookup table (the planner's 'table' reference then "
                             "builds it into the user cache at first use)")
    parser.add_argument("--friction-scale", type=float, default=1.0, metavar="F",
                        help="calibrate on a car with F times the tyre friction of params.toml, "
                             "in [0.2, 5] (default 1; use a separate --out)")
    parser.add_argument("--bicycle", type=guard.path_arg, metavar="FILE",
                        help="design model (a bicycle.toml written by mjdrift identify) instead "
                             "of the packaged one, or of identifying the car of --friction-scale")
    parser.add_argument("--check", nargs="?", const=DEFAULT_DIR, type=guard.path_arg,
                        metavar="DIR",
                        help="validate the library in DIR (default %(const)s) and exit")
    return parser


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    return main_guarded(_main, argv, prog, '; nothing written',
                        resume="run the same command again to resume")


def _error(prog: str, message: str) -> int:
    print(f"{prog}: error: {message}", file=sys.stderr)
    return EXIT_BAD_INPUT


def _main(argv: list[str] | None, prog: str) -> int:
    try:
        args = build_parser(prog).parse_args(argv)
    except UsageError as exc:
        return _error(prog, str(exc))
    if args.check is not None:
        from mjdrift.primitives.check import check_library
        from mjdrift.primitives.overlay import check_overlay, is_overlay

        try:
            # An overlay (mjdrift run --adapt) is checked as a library, on the library it
            # was recorded on.
            print(check_overlay(args.check) if is_overlay(args.check)
                  else check_library(args.check))
        except LibraryError as exc:
            return _error(prog, f"--check: {exc}")
        return 0
    try:
        check_workers(args.workers)
        check_friction_scale(args.friction_scale)
        nominal = {DEFAULT_DIR.resolve(), default_calibration_out().resolve()}
        if args.friction_scale != 1.0 and args.out.resolve() in nominal:
            raise UsageError("--friction-scale needs its own --out DIR (the default library "
                             "is the nominal car's)")
        if args.bicycle is not None:
            _check_bicycle(args.bicycle)
        folder = guard.OutputFolder("calibrate", args.out, overwrite=args.overwrite)
        folder.check()
        with folder:  # created, locked; with --overwrite the old library deleted
            return _build(args, prog)
    except UsageError as exc:
        return _error(prog, str(exc))


def _check_bicycle(path) -> None:
    """A --bicycle file must be a bicycle model file that loads (UsageError otherwise)."""
    from mjdrift.design.bicycle import load_bicycle

    try:
        load_bicycle(path)
    except ParameterError as exc:
        raise UsageError(f"--bicycle: {exc} (write one with mjdrift identify --bicycle-out "
                         f"FILE)") from None


def _build(args: argparse.Namespace, prog: str) -> int:
    from mjdrift.primitives.build import STATE_FILE, BuildError, calibrate_library

    progress = sys.stderr.isatty()
    try:
        report = calibrate_library(args.out, workers=args.workers, resume=not args.no_resume,
                                   table=not args.no_table, progress=progress,
                                   friction_scale=args.friction_scale, bicycle=args.bicycle)
    except KeyboardInterrupt as exc:
        try:
            done = len(json.loads((args.out / STATE_FILE).read_text()))
        except (OSError, ValueError, TypeError):
            done = 0
        print(f"{prog}: interrupted by {interrupts.signal_name(getattr(exc, 'signum', None))}: "
              f"{done} calibration(s) finished and saved in {args.out}; run the same command "
              f"again to resume", file=sys.stderr)
        return interrupts.exit_status(exc)
    except BuildError as exc:
        print(f"{prog}: build failed: {exc}", file=sys.stderr)
        return 1
    print(f"{report['accepted']}/{report['total']} primitives accepted in "
          f"{report['wall_time_s']:.0f} s; report {args.out / 'calibration_report.json'}")
    it, term = report["iteration"], report["terminal_error"]["median"]
    first = it["first_terminal_error"]["median"]
    if term is not None and first is not None:
        print(f"  median terminal error {term:.3f} (first rollout {first:.3f}; "
              f"{it['iterations']} re-solve(s) at gain {it['gain']:g})")
    for rej in report["rejected"][:10]:
        print(f"  rejected {rej['direction']} {rej['grid_point']}: {rej['reason']}")
    if len(report["rejected"]) > 10:
        print(f"  ... and {len(report['rejected']) - 10} more (see the report)")
    return 0 if report["accepted"] else 1


if __name__ == "__main__":
    sys.exit(main(prog="python -m mjdrift.cli.calibrate"))
