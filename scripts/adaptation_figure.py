"""Per-lap landing and settled errors of runs with and without ``--adapt`` (issue 30's figure).

    python scripts/adaptation_figure.py --out docs/img/adaptation.png \\
        "x0.8 nominal=/tmp/a08" "x0.8 --adapt=/tmp/ad08" "x0.8 own library=/tmp/o08" ...

Each argument is ``LABEL=RUN_DIR`` (a ``mjdrift run`` output folder: summary.json and
log.npz). Prints per run: mean landing |e_pos| over all laps and over the last 5, the last
10 laps within the planner's bounds, every transition after lap 5 settled, and the per-lap
series; draws landing |e_pos| (mean per lap) and the settled max |e_pos|, |e_slip|, |e_dir| per
lap, one colour per run (runs whose label starts alike share a panel row: the car).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def _num(v) -> float:
    return float("nan") if v is None else float(v)


def per_lap(run: Path) -> dict:
    """Per lap: mean landing |e_pos| (m) of the flips landing in it, settled maxima."""
    summary = json.loads((run / "summary.json").read_text())
    log = np.load(run / "log.npz")
    t, lap = log["t"], log["lap"]
    landing: dict[int, list[float]] = {}
    for tr in summary["landing"]["per_transition"]:
        i = min(int(np.searchsorted(t, tr["t_landing_s"])), len(t) - 1)
        landing.setdefault(int(lap[i]), []).append(abs(tr["e_pos"]))
    rows = [p for p in summary["per_lap"] if p.get("complete")]  # complete laps only
    laps = [p["lap"] for p in rows]
    settled_by_switch = []
    for tr in summary["transitions"]:
        i = min(int(np.searchsorted(t, tr["t_switch"])), len(t) - 1)
        settled_by_switch.append((int(lap[i]), bool(tr.get("settled"))))
    return {
        "laps": laps,
        "landing": [float(np.mean(landing[k])) if k in landing else float("nan") for k in laps],
        "max_e_pos": [_num(p["max_abs_e_pos"]) for p in rows],
        "max_e_slip": [_num(p["max_abs_e_slip"]) for p in rows],
        "max_e_dir": [_num(p["max_abs_e_dir"]) for p in rows],
        "bounded": [bool(p["bounded"]) for p in rows],
        "settled": settled_by_switch,
        "landing_all": [abs(tr["e_pos"]) for tr in summary["landing"]["per_transition"]],
        "landing_laps": landing,
        "completed": summary["laps_completed"], "requested": summary["laps_requested"],
    }


def figures(name: str, d: dict) -> str:
    laps = d["laps"]
    last5 = [v for k in laps[-5:] for v in d["landing_laps"].get(k, [])]
    after5 = [s for lap, s in d["settled"] if lap > 5]
    bounded10 = all(d["bounded"][-10:]) and len(d["bounded"]) >= 10
    return (f"{name}: {d['completed']}/{d['requested']} laps, landing |e_pos| mean "
            f"{np.mean(d['landing_all']):.3f} m, last 5 laps {np.mean(last5):.3f} m; "
            f"transitions after lap 5 settled {sum(after5)}/{len(after5)}; last 10 laps "
            f"bounded: {bounded10}; settled max |e_pos| last 10 laps "
            f"{np.nanmax(d['max_e_pos'][-10:]):.3f} m")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", metavar="LABEL=RUN_DIR")
    parser.add_argument("--out", type=Path, default=None, help="figure file (PNG)")
    args = parser.parse_args(argv)
    data = {}
    for item in args.runs:
        label, _, path = item.partition("=")
        if not path:
            print(f"adaptation_figure: error: {item!r} is not LABEL=RUN_DIR", file=sys.stderr)
            return 2
        try:
            data[label] = per_lap(Path(path))
        except (OSError, KeyError, ValueError) as exc:
            print(f"adaptation_figure: error: {path}: {exc}", file=sys.stderr)
            return 2
    for label, d in data.items():
        print(figures(label, d))
        print("  landing per lap: " + " ".join(f"{v:.3f}" for v in d["landing"]))
    if args.out is None:
        return 0
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cars = list(dict.fromkeys(label.split()[0] for label in data))  # in argument order
    fig, axes = plt.subplots(len(cars), 2, figsize=(11, 3.2 * len(cars)), squeeze=False)
    for row, car in enumerate(cars):
        ax_l, ax_s = axes[row]
        for label, d in data.items():
            if label.split()[0] != car:
                continue
            line, = ax_l.plot(d["laps"], d["landing"], marker="o", ms=3, label=label)
            ax_s.plot(d["laps"], d["max_e_pos"], color=line.get_color(), marker="o", ms=3,
                      label=f"{label} |e_pos| m")
            ax_s.plot(d["laps"], d["max_e_slip"], color=line.get_color(), ls="--", lw=1)
            ax_s.plot(d["laps"], d["max_e_dir"], color=line.get_color(), ls=":", lw=1)
        ax_l.set_yscale("log")
        ax_l.set_ylabel("landing |e_pos| (m), mean per lap")
        ax_l.set_title(f"{car}: landing error per lap")
        ax_l.legend(fontsize=7)
        ax_s.set_yscale("log")
        ax_s.set_ylabel("settled max per lap")
        ax_s.set_title(f"{car}: settled max |e_pos| m (solid), |e_slip| rad (--), "
                       f"|e_dir| rad (:)", fontsize=9)
        for ax in (ax_l, ax_s):
            ax.set_xlabel("lap")
            ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"figure -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
