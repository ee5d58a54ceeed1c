"""One inertia drift from N random sustained-drift states, for each reference method.

    mjdrift evaluate [--trials N] [--seed S] [--library DIR] [--out DIR]

(``python scripts/evaluate_inertia.py ...`` is the same.)

Writes DIR/inertia_report.json, DIR/average.png (two primitives and their average) and
DIR/tracking.png (reference vs actual during one inertia drift). See mjdrift/evaluation.py.
"""

import argparse
import json
import sys
from pathlib import Path

PROG = "evaluate_inertia.py"  # the name in messages when not run as `mjdrift evaluate`


def build_parser(prog: str = PROG) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=40, help="trials per method (default 40)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--library", type=Path, default=None,
                        help="primitive library (default: the shipped primitives/)")
    parser.add_argument("--out", type=Path, default=Path("runs/evaluate_inertia"),
                        help="output folder (default runs/evaluate_inertia)")
    return parser


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    args = build_parser(prog).parse_args(argv)
    if args.trials < 1:
        print(f"{prog}: --trials must be >= 1, got {args.trials}", file=sys.stderr)
        return 2
    from mjdrift.evaluation import evaluate, plot_average_example, plot_tracking_example
    from mjdrift.primitives.library import DEFAULT_DIR, LibraryError, load_library

    library = args.library if args.library is not None else DEFAULT_DIR
    try:
        real = load_library(library, kind="real")
        ideal = load_library(library, kind="ideal")
    except LibraryError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    table = None
    try:
        from mjdrift.datadriven.table import load_table

        table = load_table(library / "table", library)
    except LibraryError as exc:
        print(f"{prog}: lookup table unavailable ({exc}); lut_barycenter skipped",
              file=sys.stderr)
    report, results = evaluate(real, ideal, args.trials, args.seed, table,
                               progress=lambda s: print(s, file=sys.stderr))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "inertia_report.json").write_text(json.dumps(report, indent=1) + "\n")
    plot_average_example(real, args.out / "average.png")
    online = [r for r in results if r.method == "online_barycenter"]
    if online:
        plot_tracking_example(online[0], args.out / "tracking.png")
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
