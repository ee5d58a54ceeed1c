"""Run the consecutive-drift target and robustness runs of the planner and tabulate them.

    mjdrift robustness [--out DIR] [--only NAME ...] [--quiet]

(``python scripts/robustness.py ...`` is the same.) Every run goes through the run command
(``python -m mjdrift.cli.run`` in a subprocess, in the current directory; its own folder under
``--out``, default ``runs/robustness`` in the current directory) and is summarised in
``DIR/robustness.json`` and ``DIR/robustness.md`` (one row per run: bounded, laps,
transitions, settled error maxima, last/first-lap growth, confined space, entry time). Runs
that already have a summary are reused; delete a folder to redo it. Exit status 0 when every
run was bounded, 1 otherwise, 2 for bad input.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from mjdrift.resources import shipped_library_dir

PROG = "robustness.py"  # the name in messages when not run as `mjdrift robustness`
SHIPPED = "primitives/"  # a --library in RUNS starting so is a folder of the shipped library

# name: run arguments (the issue's target runs, then the perturbations)
RUNS = {
    "figure8_20": ["figure8", "--laps", "20"],
    "three_circle_10": ["three_circle", "--laps", "10"],
    "olympic_5": ["olympic_rings", "--laps", "5"],
    "table": ["figure8", "--laps", "5", "--reference", "table"],
    "f08_own_lib": ["figure8", "--laps", "5", "--friction-scale", "0.8",
                    "--library", "primitives/friction_0.8"],
    "f08_nominal_lib": ["figure8", "--laps", "5", "--friction-scale", "0.8"],
    "f12_own_lib": ["figure8", "--laps", "5", "--friction-scale", "1.2",
                    "--library", "primitives/friction_1.2"],
    "f12_nominal_lib": ["figure8", "--laps", "5", "--friction-scale", "1.2"],
    "delay40": ["figure8", "--laps", "5", "--delay-ms", "40"],
    "noise_s0": ["figure8", "--laps", "5", "--noise", "--seed", "0"],
    "noise_s1": ["figure8", "--laps", "5", "--noise", "--seed", "1"],
    "noise_s2": ["figure8", "--laps", "5", "--noise", "--seed", "2"],
}


def run_arguments(name: str) -> list[str]:
    """The run command's arguments of RUNS[name], a shipped library's folder resolved through
    :func:`mjdrift.resources.shipped_library_dir` (so it works from any directory and from an
    installed copy)."""
    args = list(RUNS[name])
    for i in range(len(args) - 1):
        if args[i] == "--library" and args[i + 1].startswith(SHIPPED):
            args[i + 1] = str(shipped_library_dir() / args[i + 1][len(SHIPPED):])
    return args


def row(name: str, summary: dict) -> dict:
    """The table row of one run's summary.json."""
    settled, growth, confined = summary["settled"], summary.get("growth") or {}, \
        summary["confined"]

    def ratio(key):
        g = growth.get(key)
        return g.get("ratio") if isinstance(g, dict) else None

    return {
        "run": name, "bounded": summary["bounded"],
        "laps": f"{summary['laps_completed']}/{summary['laps_requested']}",
        "transitions": f"{summary['transitions_succeeded']}/{summary['transitions_attempted']}",
        "max_e_pos_m": settled["max_abs_e_pos"], "max_e_slip_rad": settled["max_abs_e_slip"],
        "max_e_dir_rad": settled["max_abs_e_dir"],
        "growth": {k: ratio(k) for k in ("e_pos", "e_slip", "e_dir")},
        # last <= limit * first + slack for every error (metrics.toml [growth])
        "growth_within": growth.get("within"),
        "within_box": confined["within_box"],
        "max_distance_to_circles_m": confined["max_distance_to_circles_m"],
        "entry_s": summary["entry_time_s"], "failure": summary["failure"],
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
    return "\n".join(lines) + "\n"


def build_parser(prog: str = PROG) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("runs/robustness"), metavar="DIR",
                        help="output folder (default runs/robustness)")
    parser.add_argument("--only", nargs="+", metavar="NAME", choices=sorted(RUNS),
                        help="run only these (default: all)")
    parser.add_argument("--quiet", action="store_true", help="no per-run report")
    return parser


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    args = build_parser(prog).parse_args(argv)
    names = args.only or list(RUNS)
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for i, name in enumerate(names, 1):
        folder = args.out / name
        summary_file = folder / "summary.json"
        if not summary_file.is_file():
            print(f"[{i}/{len(names)}] {name}: run {' '.join(RUNS[name])}", flush=True)
            proc = subprocess.run(
                [sys.executable, "-m", "mjdrift.cli.run", *run_arguments(name),
                 "--out", str(folder), "--quiet"], capture_output=True, text=True)
            if proc.returncode == 2 or not summary_file.is_file():
                print(f"{prog}: {name}: the run failed: {proc.stderr.strip()}",
                      file=sys.stderr)
                return 2
            if not args.quiet:
                print(proc.stdout.rstrip(), flush=True)
        else:
            print(f"[{i}/{len(names)}] {name}: reusing {summary_file}", flush=True)
        rows.append(row(name, json.loads(summary_file.read_text())))
    (args.out / "robustness.json").write_text(json.dumps(rows, indent=2) + "\n")
    table = markdown(rows)
    (args.out / "robustness.md").write_text(table)
    print(table, end="")
    return 0 if all(r["bounded"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main(prog="python -m mjdrift.cli.robustness"))
