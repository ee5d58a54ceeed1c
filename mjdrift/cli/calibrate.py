"""Rebuild the inertia-drift primitive library for the car: trajectory optimisation on the
bicycle model, calibration on the MuJoCo car, library on disk.

    mjdrift calibrate [--out DIR] [--workers N] [--no-resume] [--overwrite] [--no-table]
                      [--friction-scale F]
    mjdrift calibrate --check [DIR]
    mjdrift calibrate --upgrade-provenance DIR [--build-config CONFIG_DIR]

(``python scripts/calibrate.py ...`` is the same.) The default ``--out`` is the shipped library
in a checkout (``primitives/``) and ``~/.local/share/mjdrift/primitives`` for an installed copy
(:func:`mjdrift.resources.default_calibration_out`); an installed copy's own package is never
written.

Each primitive is calibrated iteratively (mjdrift/config/calibration.toml [iteration]): the
optimiser's target is moved against the car's terminal miss and the rollout nearest the target
is kept (see mjdrift/primitives/calibration.py). Resumable: finished primitives are kept (see
mjdrift/primitives/pipeline.py; a change of the calibration settings redoes them), so an
interrupted run (Ctrl-C or SIGTERM: exit 130 / 143, one line) continues where it stopped and
builds the same library. ``--out`` is checked before any work (a folder holding another
command's outputs is refused; ``--overwrite`` deletes a library there first instead of
resuming it) and locked while the build writes. ``--check`` validates a library without
changing it (every file's hash and content, and what the planner needs): exit 0 with a
one-line summary, or exit 2 naming the file and the problem.
``--upgrade-provenance`` adds per-section config hashes to the manifest of a library built
before they were recorded, so that it is judged stale only by the config sections it depends on
(mjdrift.primitives.library.upgrade_provenance): only if each recorded whole-file sha256 equals
that of the current config file, or of the file of that name in ``--build-config`` (the build's
files, e.g. from ``git show <commit>:mjdrift/config/params.toml``); exit 2 otherwise.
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
from mjdrift.primitives.library import (
    DEFAULT_DIR,
    LibraryError,
    check_library,
    upgrade_provenance,
)
from mjdrift.resources import default_calibration_out

PROG = "calibrate.py"  # the name in messages when not run as `mjdrift calibrate`
# What the provenance of an upgraded library names as its author, per prog.
_BY = {PROG: "scripts/calibrate.py"}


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
                        help="skip the lookup table (the planner then needs --reference online)")
    parser.add_argument("--friction-scale", type=float, default=1.0, metavar="F",
                        help="calibrate on a car with F times the tyre friction of params.toml, "
                             "in [0.2, 5] (default 1; use a separate --out)")
    parser.add_argument("--check", nargs="?", const=DEFAULT_DIR, type=guard.path_arg,
                        metavar="DIR",
                        help="validate the library in DIR (default %(const)s) and exit")
    parser.add_argument("--upgrade-provenance", type=guard.path_arg, metavar="DIR",
                        help="add per-section config hashes to the manifest of the library in "
                             "DIR (built before they were recorded) and exit")
    parser.add_argument("--build-config", type=guard.path_arg, metavar="CONFIG_DIR",
                        help="with --upgrade-provenance: config files the library was built "
                             "from, used instead of mjdrift/config/ where present (each must "
                             "have the sha256 the manifest recorded)")
    return parser


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    return main_guarded(_main, argv, prog, '; nothing written')


def _error(prog: str, message: str) -> int:
    print(f"{prog}: error: {message}", file=sys.stderr)
    return EXIT_BAD_INPUT


def _main(argv: list[str] | None, prog: str) -> int:
    try:
        args = build_parser(prog).parse_args(argv)
    except UsageError as exc:
        return _error(prog, str(exc))
    if args.build_config is not None and args.upgrade_provenance is None:
        return _error(prog, "--build-config needs --upgrade-provenance")
    if args.upgrade_provenance is not None:
        if args.build_config is not None and not args.build_config.is_dir():
            return _error(prog, f"--build-config {args.build_config} is not a directory")
        try:
            print(upgrade_provenance(args.upgrade_provenance, build_config=args.build_config,
                                     by=f"{_BY.get(prog, prog)} --upgrade-provenance"))
            print(check_library(args.upgrade_provenance, planner=False))
        except LibraryError as exc:
            return _error(prog, f"--upgrade-provenance: {exc}")
        return 0
    if args.check is not None:
        try:
            print(check_library(args.check))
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
        folder = guard.OutputFolder("calibrate", args.out, overwrite=args.overwrite)
        folder.check()
        with folder:  # created, locked; with --overwrite the old library deleted
            return _build(args, prog)
    except UsageError as exc:
        return _error(prog, str(exc))


def _build(args: argparse.Namespace, prog: str) -> int:
    from mjdrift.primitives.pipeline import STATE_FILE, calibrate_library

    progress = sys.stderr.isatty()
    try:
        report = calibrate_library(args.out, workers=args.workers, resume=not args.no_resume,
                                   table=not args.no_table, progress=progress,
                                   friction_scale=args.friction_scale)
    except KeyboardInterrupt as exc:
        try:
            done = len(json.loads((args.out / STATE_FILE).read_text()))
        except (OSError, ValueError, TypeError):
            done = 0
        print(f"{prog}: interrupted by {interrupts.signal_name(getattr(exc, 'signum', None))}: "
              f"{done} calibration(s) finished and saved in {args.out}; run the same command "
              f"again to resume", file=sys.stderr)
        return interrupts.exit_status(exc)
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
