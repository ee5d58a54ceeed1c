"""Measure platform throughput and write it to a JSON file.

    mjdrift benchmark --out bench.json [--laps N] [--calibrate [--no-table]] [--overwrite]

(``python scripts/benchmark.py ...`` is the same.) An existing --out file is refused unless
``--overwrite``; it is written atomically at the end (its folder locked meanwhile). Exit 0,
2 for bad input (one line), 130 / 143 when SIGINT / SIGTERM stopped it (nothing written).

Everything runs in one process, so the ratios (closed loop vs raw physics) are fair; absolute
rates depend on the machine and on what else it runs. See mjdrift/analysis/benchmark.py for
what each key means.
"""

import argparse
import json
import sys
from pathlib import Path

from mjdrift.analysis.benchmark import run_benchmarks
from mjdrift.cli import (
    EXIT_BAD_INPUT,
    OneLineParser,
    UsageError,
    check_run_options,
    check_workers,
    guard,
    main_guarded,
)
from mjdrift.datadriven import REFERENCE_METHODS
from mjdrift.files import atomic_write, json_ready

PROG = "benchmark.py"  # the name in messages when not run as `mjdrift benchmark`


def build_parser(prog: str = PROG) -> argparse.ArgumentParser:
    parser = OneLineParser(prog=prog, description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=guard.path_arg, default=Path("benchmark.json"),
                        help="JSON file to write (default: benchmark.json)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an existing --out file")
    parser.add_argument("--laps", type=int, default=2,
                        help="laps of the figure-8 closed loop (default 2)")
    parser.add_argument("--reference", default="table",
                        choices=REFERENCE_METHODS,
                        help="reference method of the planner (default: table, the real-time "
                             "one)")
    parser.add_argument("--no-profile", action="store_true",
                        help="skip the cProfile run of the closed loop")
    parser.add_argument("--no-table-loop", action="store_true",
                        help="skip the second closed loop with the lookup table")
    parser.add_argument("--calibrate", action="store_true",
                        help="also time a full library calibration (many minutes)")
    parser.add_argument("--no-table", action="store_true",
                        help="with --calibrate: do not time the lookup-table build")
    parser.add_argument("--workers", type=int, default=2,
                        help="processes for calibration and table builds (default 2)")
    parser.add_argument("--rl-training", action="store_true",
                        help="also time PPO training on the 8-shape, batched environments "
                             "against one process per environment (needs the rl extra)")
    parser.add_argument("--sensing", default=None, metavar="PROFILE",
                        help="run the headline closed loop under this sensing profile and "
                             "time its estimator (estimator_step_us; default: the true state)")
    parser.add_argument("--adapt", action="store_true",
                        help="run the headline closed loop with the online adaptation of "
                             "mjdrift run --adapt (control_step_us then includes it)")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")
    return parser


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    return main_guarded(_main, argv, prog, '; nothing written')


def _main(argv: list[str] | None, prog: str) -> int:
    try:
        args = build_parser(prog).parse_args(argv)
        check_run_options(args.laps, None, None)
        check_workers(args.workers)
        if args.sensing is not None:
            from mjdrift.sensing import SensingError, profile

            try:
                profile(args.sensing)
            except SensingError as exc:
                raise UsageError(f"--sensing: {exc}") from None
        out = guard.OutputFile(args.out, overwrite=args.overwrite)
        out.check()
        if args.rl_training:
            from mjdrift.rl.training import TrainingError, require_rl_extra

            try:
                require_rl_extra()
            except TrainingError as exc:
                raise UsageError(f"--rl-training: {exc}") from None
    except UsageError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT

    def say(text: str) -> None:
        if not args.quiet:
            print(text, file=sys.stderr, flush=True)

    try:
        with out:
            results = run_benchmarks(laps=args.laps, reference=args.reference,
                                     profile=not args.no_profile, calibrate=args.calibrate,
                                     calibrate_table=not args.no_table, workers=args.workers,
                                     table_loop=not args.no_table_loop,
                                     rl_training=args.rl_training, sensing=args.sensing,
                                     adapt=args.adapt, say=say)
            atomic_write(args.out, (json.dumps(json_ready(results), indent=2,
                                               allow_nan=False) + "\n").encode())
    except UsageError as exc:  # the folder is in use by another process
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    report(results, args.out)
    return 0


def report(results: dict, out: Path) -> None:
    """The printed summary of ``results`` (written to ``out``)."""
    def show(value) -> str:
        if isinstance(value, dict):
            return ", ".join(f"{k} {show(v)}" for k, v in value.items()
                             if not isinstance(v, list | dict))
        return f"{value:,.3f}" if isinstance(value, float) else str(value)

    for key, value in results.items():
        if isinstance(value, float) or (isinstance(value, dict) and key in (
                "control_step_us", "online_barycenter_ms", "calibration_s", "rl_training")):
            print(f"{key:>32}: {show(value)}")
    setup = (results.get("closed_loop") or {}).get("setup_s")
    if setup:
        print(f"{'simulator set-up':>32}: {setup['cold'] * 1e3:.1f} ms in a fresh process, "
              f"{setup['cached'] * 1e3:.1f} ms in the closed loops (platform built once)")
    table = results.get("closed_loop_table") or {}
    if "rtf" in table:
        print(f"{'closed loop with the table':>32}: rtf {table['rtf']:.1f}, vs raw "
              f"{table['vs_raw']:.3f}, control step {show(table['control_step_us'])}")
    for run, checks in results.get("targets", {}).items():
        for name, check in checks.items():
            paired = check.get("paired_median")
            paired = f" (median of the paired repeats {paired:.3f})" if paired else ""
            if check.get("ceiling"):
                paired += (f"; ceiling {check['ceiling']:.3f}, the environment stepped with "
                           "constant controls and no controller")
            print(f"{'target (' + run + ')':>32}: {name} {show(check['value'])} "
                  f"{check['target']}: {'met' if check['met'] else 'NOT met'}{paired}")
    print(f"written to {out}")


if __name__ == "__main__":
    sys.exit(main(prog="python -m mjdrift.cli.benchmark"))
