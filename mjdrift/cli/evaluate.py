"""One inertia drift from N random sustained-drift states, for each reference method.

    mjdrift evaluate [--trials N] [--seed S] [--library DIR] [--noise] [--out DIR] [--overwrite]

(``python scripts/evaluate_inertia.py ...`` is the same.)

Writes DIR/inertia_report.json, DIR/average.png (two primitives and their average) and
DIR/tracking.png (reference vs actual during one inertia drift), each atomically. See
mjdrift/analysis/evaluation.py. DIR is checked before any work (an earlier run's outputs are refused
unless ``--overwrite``) and locked while written. Exit 0, 2 for bad input (one line), 130 /
143 when SIGINT / SIGTERM stopped it (nothing written then).
"""

import argparse
import json
import sys
from pathlib import Path

from mjdrift import interrupts
from mjdrift.cli import (
    EXIT_BAD_INPUT,
    OneLineParser,
    UsageError,
    check_input_dir,
    check_seed,
    guard,
    main_guarded,
)

MAX_TRIALS = 10_000

PROG = "evaluate_inertia.py"  # the name in messages when not run as `mjdrift evaluate`


def build_parser(prog: str = PROG) -> argparse.ArgumentParser:
    parser = OneLineParser(prog=prog, description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=40, help="trials per method (default 40)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--library", type=guard.path_arg, default=None,
                        help="primitive library (default: the shipped primitives/)")
    parser.add_argument("--noise", action="store_true",
                        help="the guide and the tracker see a Kalman estimate from noisy poses "
                             "(seeded per trial), not the true state")
    parser.add_argument("--out", type=guard.path_arg, default=Path("runs/evaluate_inertia"),
                        help="output folder (default runs/evaluate_inertia)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an earlier run's outputs in --out")
    return parser


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    return main_guarded(_main, argv, prog, '; no report written')


def _error(prog: str, message: str) -> int:
    print(f"{prog}: error: {message}", file=sys.stderr)
    return EXIT_BAD_INPUT


def _main(argv: list[str] | None, prog: str) -> int:
    try:
        args = build_parser(prog).parse_args(argv)
        if not 1 <= args.trials <= MAX_TRIALS:
            raise UsageError(f"--trials must be between 1 and {MAX_TRIALS}, got {args.trials}")
        check_seed(args.seed)
        if args.library is not None:
            check_input_dir(args.library, "--library")
        folder = guard.OutputFolder("evaluate", args.out, overwrite=args.overwrite)
        folder.check()
    except UsageError as exc:
        return _error(prog, str(exc))
    from mjdrift.analysis.evaluation import evaluate, plot_average_example, plot_tracking_example
    from mjdrift.files import atomic_path, atomic_write
    from mjdrift.primitives.calibration import Design
    from mjdrift.primitives.library import DEFAULT_DIR, LibraryError, load_library

    library = args.library if args.library is not None else DEFAULT_DIR
    try:
        real = load_library(library, kind="real")
        ideal = load_library(library, kind="ideal")
    except LibraryError as exc:
        return _error(prog, str(exc))
    table = None
    try:
        from mjdrift.datadriven.table_cache import table_for

        # Beside the library, else the user cache (built there once, with a progress bar).
        table = table_for(library)
    except LibraryError as exc:
        print(f"{prog}: lookup table unavailable ({exc}); lut_barycenter skipped",
              file=sys.stderr)
    try:
        with folder:
            report, results = evaluate(real, ideal, args.trials, args.seed, table,
                                       progress=lambda s: print(s, file=sys.stderr),
                                       design=Design.of_library(real.provenance),
                                       noise=args.noise)
            with interrupts.deferred():
                with atomic_path(args.out / "average.png") as tmp:
                    plot_average_example(real, tmp)
                online = [r for r in results if r.method == "online_barycenter"]
                if online:
                    with atomic_path(args.out / "tracking.png") as tmp:
                        plot_tracking_example(online[0], tmp)
                text = json.dumps(report, indent=1) + "\n"
                atomic_write(args.out / "inertia_report.json", text.encode())
    except UsageError as exc:  # the folder is in use by another process
        return _error(prog, str(exc))
    for method, row in report["methods"].items():
        if "error" in row:
            print(f"{method:>18}: {row['error']}")
        else:
            print(f"{method:>18}: success {row['success_rate']:.0%}, terminal error "
                  f"{row['mean_terminal_error']:.2f}, "
                  f"tracking RMSE {row['mean_tracking_rmse']:.2f}")
    print(f"report: {args.out / 'inertia_report.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main(prog="python -m mjdrift.cli.evaluate"))
