"""A friction sweep with and without ``--adapt`` (issue 30's sweep, any number of runs).

    python scripts/adaptation_sweep.py --runs 100 --out /tmp/adapt_sweep [--laps 10]
        [--sensing mocap] [--low 0.8] [--high 1.2] [--seed 0]

Runs ``mjdrift run figure8`` one after the other (one process, one simulation at a time),
each with friction x U[low, high] (seeded) and its own noise seed, on the nominal library,
once without and once with ``--adapt`` (a new overlay per run). A run *succeeds over the
last 5 laps* when it completed every lap, every one of its last 5 laps is within the
planner's bounds and every transition switched in those laps settled. Prints the table and
writes ``<out>/sweep.json`` (one record per run).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
from pathlib import Path

import numpy as np


def _record(out: Path, laps: int) -> dict:
    summary = json.loads((out / "summary.json").read_text())
    log = np.load(out / "log.npz")
    t, lap = log["t"], log["lap"]
    first = laps - 4
    rows = {p["lap"]: p for p in summary["per_lap"] if p.get("complete")}
    last = [rows.get(k) for k in range(first, laps + 1)]
    transitions = []
    for tr in summary["transitions"]:
        i = min(int(np.searchsorted(t, tr["t_switch"])), len(t) - 1)
        if int(lap[i]) >= first:
            transitions.append(bool(tr.get("settled")))
    landing = []
    for tr in summary["landing"]["per_transition"]:
        i = min(int(np.searchsorted(t, tr["t_landing_s"])), len(t) - 1)
        if int(lap[i]) >= first:
            landing.append(abs(tr["e_pos"]))
    ok = (summary["laps_completed"] == laps and all(r is not None and r["bounded"]
                                                    for r in last)
          and bool(transitions) and all(transitions))
    return {"success": ok, "laps_completed": summary["laps_completed"],
            "landing_last5": float(np.mean(landing)) if landing else None,
            "bounded": summary["bounded"], "failure": summary["failure"]}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=100)
    parser.add_argument("--laps", type=int, default=10)
    parser.add_argument("--sensing", default="mocap")
    parser.add_argument("--low", type=float, default=0.8)
    parser.add_argument("--high", type=float, default=1.2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    from mjdrift.cli.run import main as run

    frictions = np.random.default_rng(args.seed).uniform(args.low, args.high, args.runs)
    records = []
    for i, f in enumerate(frictions):
        for adapt in (False, True):
            out = args.out / f"run{i:03d}_{'adapt' if adapt else 'plain'}"
            cmd = ["figure8", "--laps", str(args.laps), "--friction-scale", f"{f:.4f}",
                   "--sensing", args.sensing, "--seed", str(args.seed + i), "--out", str(out),
                   "--overwrite", "--quiet"] + (["--adapt"] if adapt else [])
            with contextlib.redirect_stdout(io.StringIO()), \
                    contextlib.redirect_stderr(io.StringIO()):
                code = run(cmd)
            if code in (130, 143):  # interrupted (Ctrl-C, SIGTERM): keep what is done, stop
                (args.out / "sweep.json").write_text(json.dumps(records, indent=1) + "\n")
                return code
            rec = {"run": i, "friction_scale": float(f), "adapt": adapt, "exit": code}
            try:
                rec.update(_record(out, args.laps))
            except (OSError, KeyError, ValueError) as exc:
                rec.update(success=False, error=str(exc))
            records.append(rec)
            print(json.dumps(rec), flush=True)
        (args.out / "sweep.json").write_text(json.dumps(records, indent=1) + "\n")
    for adapt in (False, True):
        rs = [r for r in records if r["adapt"] == adapt]
        land = [r["landing_last5"] for r in rs if r.get("landing_last5") is not None]
        print(f"{'--adapt' if adapt else 'without':>8}: {sum(r['success'] for r in rs)}/"
              f"{len(rs)} succeed over the last 5 laps; landing |e_pos| over the last 5 laps "
              f"median {np.median(land):.3f} m, p90 {np.percentile(land, 90):.3f} m")
    return 0


if __name__ == "__main__":
    sys.exit(main())
