"""Monte-Carlo robustness sweep on Dask: hundreds to thousands of runs over a spread of grips,
delays, pose noise, start states and task placements.

Usage::

    mjdrift sweep [--config SWEEP.toml] [--runs N] [--seed S] [--out DIR]
                  [--scheduler ADDRESS | --workers N] [--quiet]

(``python scripts/sweep.py ...`` and ``python -m mjdrift.cli.sweep ...`` are the same.)

The sweep file (format in :mod:`mjdrift.analysis.sweep_config`; default
``mjdrift/config/sweeps/default.toml``: 200 runs of figure8, 5 laps, friction x U[0.95, 1.05],
delay U[10, 40] ms, pose noise on half of the runs) says what to run and what to sample;
sample i depends only on (seed, i). The runs go to a Dask cluster: by default a LocalCluster
with one worker process per core (``--workers N`` to choose), or the cluster of an existing
scheduler (``--scheduler tcp://HOST:PORT``). Every worker keeps its platform, library and
compiled kernels warm across runs. Each run is one line of ``DIR/results.jsonl`` as soon as
it is done (default ``DIR``: ``runs/sweep-<config name>``); run the same command again to
resume an interrupted sweep (finished samples are skipped). At the end ``DIR/report.md``
(success rate with its Wilson 95 % interval, overall and per parameter bin; the failures),
``success.png`` and ``landing.png``.

Exit status: 0 when the success rate meets the config's goal, 1 when it does not, 2 for bad
input (a one-line message naming the option or the config key), 130 when interrupted.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from mjdrift.cli import OneLineParser, UsageError, add_cluster_options, check_cluster_options

PROG = "sweep.py"  # the name in messages when not run as `mjdrift sweep`
EXIT_MET, EXIT_SHORT, EXIT_BAD_INPUT, EXIT_INTERRUPTED = 0, 1, 2, 130


def build_parser(prog: str = PROG) -> argparse.ArgumentParser:
    p = OneLineParser(prog=prog, description=__doc__.split("\n\n")[0])
    p.add_argument("--config", type=Path, default=None, metavar="SWEEP.toml",
                   help="sweep file (default: the shipped default.toml, the 200-run sweep)")
    p.add_argument("--runs", type=int, default=None, metavar="N",
                   help="number of samples (default: the config's)")
    p.add_argument("--seed", type=int, default=None, metavar="S",
                   help="sweep seed: sample i is drawn from (S, i) (default: the config's)")
    p.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help="output folder (default runs/sweep-<config name>); an existing one "
                        "resumes")
    add_cluster_options(p, quiet_help="no progress bar, no summary")
    return p


def check_options(args: argparse.Namespace) -> None:
    if args.runs is not None and args.runs < 1:
        raise UsageError(f"--runs must be >= 1, got {args.runs}")
    if args.seed is not None and args.seed < 0:
        raise UsageError(f"--seed must be >= 0, got {args.seed}")
    check_cluster_options(args)


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    from mjdrift.analysis.sweep_config import SweepConfigError, load_sweep_config

    argv = sys.argv[1:] if argv is None else argv
    try:
        args = build_parser(prog).parse_args(argv)
        check_options(args)
        config = load_sweep_config(args.config).with_overrides(args.runs, args.seed)
    except (UsageError, SweepConfigError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT

    from mjdrift.analysis.sweep import RESULTS, SweepError, run_sweep, wilson, write_report

    out = args.out if args.out is not None else Path("runs") / f"sweep-{config.name}"
    progress = not args.quiet  # one update per finished run: readable in a log too
    try:
        outcome = run_sweep(config, out, scheduler=args.scheduler, workers=args.workers,
                            progress=progress)
    except SweepError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print(f"{prog}: interrupted; the finished runs are in {out / RESULTS}: run the same "
              "command again to resume", file=sys.stderr)
        return EXIT_INTERRUPTED
    report = write_report(config, outcome.rows, out)
    rows = outcome.rows
    ok = sum(r.success for r in rows)
    low, high = wilson(ok, len(rows))
    rate = ok / len(rows)
    if not args.quiet:
        s = outcome.session
        speed = "" if s.runs_per_minute is None else f", {s.runs_per_minute:.1f} runs/min"
        print(f"{config.name}: {s.runs} runs in {s.wall_time_s:.0f} s on {s.workers} workers "
              f"({s.scheduler}){speed}; {s.skipped} already done")
        print(f"success {ok}/{len(rows)} = {100 * rate:.1f} % (Wilson 95 % "
              f"{100 * low:.1f}-{100 * high:.1f} %), goal {100 * config.goal:.0f} %; "
              f"report {report}")
    return EXIT_MET if rate >= config.goal else EXIT_SHORT


if __name__ == "__main__":
    sys.exit(main(prog="python -m mjdrift.cli.sweep"))
