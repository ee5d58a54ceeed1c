"""The planner's additions measured: each switched off from "tuned", each switched on from "paper".

    mjdrift ablation [--out DIR] [--overwrite] [--variants NAME ...] [--cases NAME ...]
                     [--scheduler ADDRESS | --workers N] [--quiet]

(``python scripts/ablation.py ...`` is the same.) Every ``[[case]]`` of
``mjdrift/config/sweeps/ablation.toml`` (the 8-shape 10 laps, three circles 5, Olympic rings 3,
the 8-shape 5 laps with friction x0.8 / x1.2 on their own libraries, 40 ms delay, pose noise
seeds 0-4) is run once per planner variant (:mod:`mjdrift.control.planner_variants`): "tuned",
"paper", "tuned-NAME" and "paper+NAME" for every addition. The runs go through the sweep
machinery (:mod:`mjdrift.analysis.sweep`, Dask): rows in ``DIR/results.jsonl`` (default
``runs/ablation``), finished rows reused. Per variant, ``DIR/ablation.md`` and
``DIR/ablation.json`` give the bounded runs, the mean and worst landing |e_pos| (m, at the
hand-over after each transition), the mean and worst off-circle p99 (m, the path after the
entry) and the transitions that settled. ``DIR`` follows ``mjdrift sweep``'s rules
(:class:`mjdrift.cli.sweep.SweepFolder`: checked first, locked while written, ``--overwrite``
to start afresh); SIGINT / SIGTERM stop it with exit 130 / 143 and one line (the finished rows
are kept). Exit status 0, or 2 for bad input (one line).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
from pathlib import Path

from mjdrift import interrupts
from mjdrift.analysis.sweep_config import (
    SWEEPS_DIR,
    SweepConfig,
    SweepConfigError,
    load_sweep_config,
)
from mjdrift.cli import (
    OneLineParser,
    UsageError,
    add_cluster_options,
    check_cluster_options,
    guard,
    main_guarded,
)
from mjdrift.files import atomic_write

PROG = "ablation.py"  # the name in messages when not run as `mjdrift ablation`
CONFIG = SWEEPS_DIR / "ablation.toml"


def load_config() -> SweepConfig:
    return load_sweep_config(CONFIG)


def variants() -> list[str]:
    """Every variant measured: tuned, paper, each addition off from tuned, on from paper."""
    from mjdrift.control.planner_variants import load_additions

    names = [a.name for a in load_additions()]
    return ["tuned", "paper", *(f"tuned-{n}" for n in names), *(f"paper+{n}" for n in names)]


def samples(config: SweepConfig, chosen: list[str], cases: list[str]) -> list:
    """The sweep samples: each chosen case under each chosen variant; the index is fixed by
    the full variant and case lists, so a subset reuses (and extends) the same results (a
    variant outside :func:`variants`, such as "tuned-approach-dwell", comes after them in
    the order given)."""
    every_variant = variants()
    every_variant += [v for v in chosen if v not in every_variant]
    every_case = [c.name for c in config.cases]
    out = []
    for variant in chosen:
        for case in config.cases:
            if case.name in cases:
                index = every_variant.index(variant) * len(every_case) + every_case.index(
                    case.name)
                out.append(dataclasses.replace(case, index=index, planner=variant,
                                               name=f"{variant}/{case.name}"))
    return out


def summarise(rows) -> list[dict]:
    """One record per variant (in run order) from the sweep rows."""
    by_variant: dict[str, list] = {}
    for r in rows:
        by_variant.setdefault(r.params.planner, []).append(r)

    def values(rs, key):
        return [getattr(r.metrics, key) for r in rs
                if r.metrics is not None and getattr(r.metrics, key) is not None]

    out = []
    for variant, rs in by_variant.items():
        mean_land = values(rs, "landing_e_pos_mean_m")
        worst_land = values(rs, "landing_e_pos_max_m")
        p99 = values(rs, "off_circle_p99_m")
        p99_sustained = values(rs, "off_circle_sustained_p99_m")
        attempted = sum(r.metrics.transitions_attempted for r in rs if r.metrics is not None)
        settled = sum(r.metrics.transitions_settled for r in rs if r.metrics is not None)
        out.append({
            "variant": variant, "runs": len(rs),
            "bounded": sum(bool(r.metrics and r.metrics.bounded) for r in rs),
            # the sweep's rule: bounded, no growth, every transition settled, inside the box
            "passed": sum(bool(r.success) for r in rs),
            "transitions": f"{settled}/{attempted}",
            "landing_e_pos_mean_m": statistics.fmean(mean_land) if mean_land else None,
            "landing_e_pos_worst_m": max(worst_land) if worst_land else None,
            "off_circle_p99_mean_m": statistics.fmean(p99) if p99 else None,
            "off_circle_p99_worst_m": max(p99) if p99 else None,
            "off_circle_sustained_p99_mean_m":
                statistics.fmean(p99_sustained) if p99_sustained else None,
            "not_passed": [r.name.split("/", 1)[1] for r in rs if not r.success],
        })
    return out


def markdown(records: list[dict]) -> str:
    def num(v):
        return "-" if v is None else f"{v:.3f}"

    lines = ["| variant | bounded | passed | transitions settled | landing e_pos mean (m) | "
             "landing e_pos worst (m) | off-circle p99 mean (m) | off-circle p99 worst (m) | "
             "off-circle p99 in sustained drift, mean (m) | not passed |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in records:
        lines.append(
            f"| {r['variant']} | {r['bounded']}/{r['runs']} | {r['passed']}/{r['runs']} | "
            f"{r['transitions']} | "
            f"{num(r['landing_e_pos_mean_m'])} | {num(r['landing_e_pos_worst_m'])} | "
            f"{num(r['off_circle_p99_mean_m'])} | {num(r['off_circle_p99_worst_m'])} | "
            f"{num(r.get('off_circle_sustained_p99_mean_m'))} | "
            f"{', '.join(r['not_passed']) or '-'} |")
    return "\n".join(lines) + "\n"


def build_parser(prog: str = PROG) -> argparse.ArgumentParser:
    parser = OneLineParser(prog=prog, description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=guard.path_arg, default=Path("runs/ablation"),
                        metavar="DIR", help="output folder (default runs/ablation); its finished "
                                            "runs are reused")
    parser.add_argument("--overwrite", action="store_true",
                        help="delete the outputs in --out first and run everything afresh")
    parser.add_argument("--variants", nargs="+", metavar="NAME", default=None,
                        help="only these planner variants (default: tuned, paper and each "
                             "addition off from tuned and on from paper; "
                             "any 'tuned-A-B' or 'paper+A+B' is accepted, e.g. tuned paper "
                             "tuned-approach paper+dwell+approach)")
    parser.add_argument("--cases", nargs="+", metavar="NAME", default=None,
                        help="only these cases of ablation.toml (default: all)")
    add_cluster_options(parser)
    return parser


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    return main_guarded(_main, argv, prog, "; nothing written")


def _main(argv: list[str] | None, prog: str) -> int:
    from mjdrift.cli.sweep import SweepFolder, interrupted
    from mjdrift.control.planner_variants import variant_overlay

    try:
        # A case's library that is not there (a user's own primitives/ without the shipped
        # x0.8 / x1.2 folders) is named in one line, not a traceback.
        config = load_config()
    except SweepConfigError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    all_variants, all_cases = variants(), [c.name for c in config.cases]
    try:
        args = build_parser(prog).parse_args(argv)
        unknown = sorted(set(args.cases or ()) - set(all_cases))
        if unknown:
            raise UsageError(f"--cases: unknown {', '.join(unknown)} (known: "
                             f"{', '.join(all_cases)})")
        for spec in args.variants or ():
            try:
                variant_overlay(spec)
            except ValueError as exc:
                raise UsageError(f"--variants: {exc}") from None
        check_cluster_options(args)
        folder = SweepFolder(args.out, config, overwrite=args.overwrite)
        folder.check()
    except UsageError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    from mjdrift.analysis.sweep import SweepError, run_sweep

    chosen = list(dict.fromkeys(args.variants)) if args.variants else all_variants
    todo = samples(config, chosen, args.cases or all_cases)

    def announce(result) -> None:
        if not args.quiet:
            m = result.metrics
            land = "-" if m is None or m.landing_e_pos_mean_m is None \
                else f"{m.landing_e_pos_mean_m:.3f} m"
            print(f"{result.name}: {'bounded' if m and m.bounded else 'NOT bounded'}, "
                  f"landing {land}, {result.wall_time_s:.0f} s", flush=True)

    try:
        with folder:  # created, locked; with --overwrite the earlier outputs deleted
            outcome = run_sweep(config, args.out, samples=todo, scheduler=args.scheduler,
                                workers=args.workers, progress=not args.quiet,
                                on_row=announce)
            records = summarise(outcome.rows)
            table = markdown(records)
            with interrupts.deferred():  # the table's two files together
                atomic_write(args.out / "ablation.json", (json.dumps(
                    {"variants": records, "runs": [r.to_dict() for r in outcome.rows]},
                    indent=2) + "\n").encode())
                atomic_write(args.out / "ablation.md", table.encode())
    except (UsageError, SweepError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        return interrupted(prog, args.out, exc)
    print(table, end="")
    return 0

if __name__ == "__main__":
    sys.exit(main(prog="python -m mjdrift.cli.ablation"))
