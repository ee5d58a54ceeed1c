"""Run the consecutive-drift target and robustness runs of the planner and tabulate them.

    mjdrift robustness [--out DIR] [--overwrite] [--only NAME ...]
                       [--scheduler ADDRESS | --workers N] [--quiet]

(``python scripts/robustness.py ...`` is the same.) The runs are a fixed sweep,
``mjdrift/config/sweeps/robustness.toml`` (one ``[[case]]`` per run: the 8-shape 20 laps,
three circles 10, Olympic rings 5, the online barycenter, friction x0.8 / x1.2 with the nominal and
the matching library, 40 ms delay, noise with three seeds), run on the sweep machinery
(:mod:`mjdrift.analysis.sweep`: a Dask LocalCluster with one warm worker per core, or the cluster of
``--scheduler``). Each run's row goes to ``DIR/results.jsonl`` and its folder (summary.json,
log, figures) to ``DIR/<name>/`` (default ``DIR``: ``runs/robustness`` in the current
directory); runs that already have a row are reused (delete the row, or the file, to redo
them), a run that raised before it had a summary (e.g. no lookup table) is tried again. The
table, one row per run (bounded, laps, transitions, settled error maxima, last/first-lap
growth, confined space, entry time), goes to ``DIR/robustness.json`` and
``DIR/robustness.md``. ``DIR`` follows ``mjdrift sweep``'s rules
(:class:`mjdrift.cli.sweep.SweepFolder`): checked before any work, locked while written,
another sweep's or command's outputs refused, ``--overwrite`` to start afresh; SIGINT / SIGTERM
stop it with exit 130 / 143 and one line (the finished rows are kept). Exit status 0 when every
run was bounded, 1 otherwise, 2 for bad input (one line).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from mjdrift import interrupts
from mjdrift.analysis.sweep_config import SWEEPS_DIR, SweepConfig, load_sweep_config
from mjdrift.cli import (
    OneLineParser,
    UsageError,
    add_cluster_options,
    check_cluster_options,
    guard,
    main_guarded,
)
from mjdrift.files import atomic_write

PROG = "robustness.py"  # the name in messages when not run as `mjdrift robustness`
CONFIG = SWEEPS_DIR / "robustness.toml"


def load_config() -> SweepConfig:
    """The robustness runs (the fixed sweep of robustness.toml)."""
    return load_sweep_config(CONFIG)


def run_names() -> list[str]:
    return [case.name for case in load_config().cases]


def row(name: str, result) -> dict:
    """The table row of one run's sweep row (:class:`mjdrift.analysis.sweep.Row`)."""
    m = result.metrics
    if m is None:  # the run raised before it had a summary
        return {"run": name, "bounded": False, "laps": "-", "transitions": "-",
                "max_e_pos_m": None, "max_e_slip_rad": None, "max_e_dir_rad": None,
                "growth": {"e_pos": None, "e_slip": None, "e_dir": None},
                "growth_within": None, "within_box": None, "max_distance_to_circles_m": None,
                "entry_s": None, "failure": result.failure, "success": False,
                "reason": result.reason}
    return {
        "run": name, "bounded": m.bounded,
        "laps": f"{m.laps_completed}/{m.laps_requested}",
        "transitions": f"{m.transitions_settled}/{m.transitions_attempted}",
        "max_e_pos_m": m.max_e_pos_m, "max_e_slip_rad": m.max_e_slip_rad,
        "max_e_dir_rad": m.max_e_dir_rad,
        "growth": {"e_pos": m.growth_e_pos, "e_slip": m.growth_e_slip, "e_dir": m.growth_e_dir},
        # the trend of the laps' p90 within (limit - 1) x start + slack, every error ([growth])
        "growth_within": m.growth_within,
        "within_box": m.within_box,
        "max_distance_to_circles_m": m.max_distance_to_circles_m,
        "entry_s": m.entry_time_s, "failure": result.failure,
        # the sweep's judgement (mjdrift.analysis.sweep.SUCCESS_RULE) and why not
        "success": result.success, "reason": result.reason,
    }


def markdown(rows: list[dict]) -> str:
    def num(v, fmt):
        return "-" if v is None else format(v, fmt)

    lines = ["| run | bounded | laps | transitions | max e_pos (m) | max e_slip (rad) | "
             "max e_dir (rad) | growth pos/slip/dir (within?) | in box | far (m) | entry (s) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        g = "/".join(num(r["growth"][k], ".2f") for k in ("e_pos", "e_slip", "e_dir"))
        within = r.get("growth_within")
        g += "" if within is None else (" ok" if within else " NO")
        lines.append(
            f"| {r['run']} | {'yes' if r['bounded'] else 'NO'} | {r['laps']} | "
            f"{r['transitions']} | {num(r['max_e_pos_m'], '.3f')} | "
            f"{num(r['max_e_slip_rad'], '.3f')} | {num(r['max_e_dir_rad'], '.3f')} | {g} | "
            f"{r['within_box']} | {num(r['max_distance_to_circles_m'], '.2f')} | "
            f"{num(r['entry_s'], '.1f')} |")
    failed = [r for r in rows if r.get("failure")]
    lines += [f"\n{r['run']}: {r['failure']}" for r in failed]
    return "\n".join(lines) + "\n"


def build_parser(prog: str = PROG) -> argparse.ArgumentParser:
    parser = OneLineParser(prog=prog, description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=guard.path_arg, default=Path("runs/robustness"),
                        metavar="DIR", help="output folder (default runs/robustness); its finished "
                                            "runs are reused")
    parser.add_argument("--overwrite", action="store_true",
                        help="delete the outputs in --out first and run everything afresh")
    parser.add_argument("--only", nargs="+", metavar="NAME", choices=run_names(),
                        help="run only these (default: all)")
    add_cluster_options(parser)
    return parser


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    return main_guarded(_main, argv, prog, "; nothing written")


def _main(argv: list[str] | None, prog: str) -> int:
    from mjdrift.cli.sweep import SweepFolder, interrupted

    config = load_config()
    try:
        args = build_parser(prog).parse_args(argv)
        check_cluster_options(args)
        folder = SweepFolder(args.out, config, overwrite=args.overwrite)
        folder.check()
    except UsageError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    from mjdrift.analysis.sweep import SweepError, run_sweep

    names = args.only or [case.name for case in config.cases]
    samples = [case for name in names for case in config.cases if case.name == name]

    def announce(result) -> None:
        if not args.quiet:
            verdict = "bounded" if result.metrics and result.metrics.bounded else "NOT bounded"
            print(f"{result.name}: {verdict}"
                  + (f" ({result.failure})" if result.failure else "")
                  + f", {result.wall_time_s:.0f} s", flush=True)

    try:
        with folder:  # created, locked; with --overwrite the earlier outputs deleted
            outcome = run_sweep(config, args.out, samples=samples, scheduler=args.scheduler,
                                workers=args.workers, progress=not args.quiet,
                                on_row=announce)
            rows = [row(r.name, r) for r in outcome.rows]
            table = markdown(rows)
            with interrupts.deferred():  # the table's two files together
                atomic_write(args.out / "robustness.json",
                             (json.dumps(rows, indent=2) + "\n").encode())
                atomic_write(args.out / "robustness.md", table.encode())
    except (UsageError, SweepError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        return interrupted(prog, args.out, exc)
    if outcome.session.skipped:
        print(f"reused {outcome.session.skipped} finished runs from {args.out / 'results.jsonl'}",
              flush=True)
    print(table, end="")
    return 0 if all(r["bounded"] for r in rows) else 1

if __name__ == "__main__":
    sys.exit(main(prog="python -m mjdrift.cli.robustness"))
