"""Rebuild the inertia-drift primitive library for the car: trajectory optimisation on the
bicycle model, calibration on the MuJoCo car, library on disk.

    mjdrift calibrate [--out DIR] [--workers N] [--no-resume] [--no-table] [--friction-scale F]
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
interrupted run (Ctrl-C, kill) continues where it stopped. ``--check`` validates a library
without changing it: exit 0 with a one-line summary, or exit 2 naming the problem.
``--upgrade-provenance`` adds per-section config hashes to the manifest of a library built
before they were recorded, so that it is judged stale only by the config sections it depends on
(mjdrift.primitives.library.upgrade_provenance): only if each recorded whole-file sha256 equals
that of the current config file, or of the file of that name in ``--build-config`` (the build's
files, e.g. from ``git show <commit>:mjdrift/config/params.toml``); exit 2 otherwise.
"""

import argparse
import os
import sys
from pathlib import Path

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
    parser = argparse.ArgumentParser(prog=prog, description=summary)
    parser.add_argument("--out", type=Path, default=out,
                        help=f"library directory (default {out})")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                        help="parallel calibration processes (default: number of cores)")
    parser.add_argument("--no-resume", action="store_true",
                        help="recompute everything instead of finishing what is missing")
    parser.add_argument("--no-table", action="store_true",
                        help="skip the lookup table (the planner then needs --reference online)")
    parser.add_argument("--friction-scale", type=float, default=1.0, metavar="F",
                        help="calibrate on a car with F times the tyre friction of params.toml "
                             "(default 1; use a separate --out)")
    parser.add_argument("--check", nargs="?", const=DEFAULT_DIR, type=Path, metavar="DIR",
                        help="validate the library in DIR (default %(const)s) and exit")
    parser.add_argument("--upgrade-provenance", type=Path, metavar="DIR",
                        help="add per-section config hashes to the manifest of the library in "
                             "DIR (built before they were recorded) and exit")
    parser.add_argument("--build-config", type=Path, metavar="CONFIG_DIR",
                        help="with --upgrade-provenance: config files the library was built "
                             "from, used instead of mjdrift/config/ where present (each must "
                             "have the sha256 the manifest recorded)")
    return parser


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    args = build_parser(prog).parse_args(argv)
    if args.build_config is not None and args.upgrade_provenance is None:
        print(f"{prog}: --build-config needs --upgrade-provenance", file=sys.stderr)
        return 2
    if args.upgrade_provenance is not None:
        if args.build_config is not None and not args.build_config.is_dir():
            print(f"{prog}: --build-config {args.build_config} is not a directory",
                  file=sys.stderr)
            return 2
        try:
            print(upgrade_provenance(args.upgrade_provenance, build_config=args.build_config,
                                     by=f"{_BY.get(prog, prog)} --upgrade-provenance"))
            print(check_library(args.upgrade_provenance))
        except LibraryError as exc:
            print(f"{prog} --upgrade-provenance: {exc}", file=sys.stderr)
            return 2
        return 0
    if args.check is not None:
        try:
            print(check_library(args.check))
        except LibraryError as exc:
            print(f"{prog} --check: {exc}", file=sys.stderr)
            return 2
        return 0
    if args.workers < 1:
        print(f"{prog}: --workers must be >= 1, got {args.workers}", file=sys.stderr)
        return 2
    if not 0.2 <= args.friction_scale <= 5.0:
        print(f"{prog}: --friction-scale must be in [0.2, 5], got {args.friction_scale}",
              file=sys.stderr)
        return 2
    nominal = {DEFAULT_DIR.resolve(), default_calibration_out().resolve()}
    if args.friction_scale != 1.0 and args.out.resolve() in nominal:
        print(f"{prog}: --friction-scale needs its own --out DIR (the default library is "
              "the nominal car's)", file=sys.stderr)
        return 2
    from mjdrift.primitives.pipeline import calibrate_library

    try:
        report = calibrate_library(args.out, workers=args.workers, resume=not args.no_resume,
                                   table=not args.no_table,
                                   friction_scale=args.friction_scale)
    except KeyboardInterrupt:
        print("\ninterrupted: finished primitives are saved; run again to resume",
              file=sys.stderr)
        return 130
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
