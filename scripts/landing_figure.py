"""Each flip's landing against its prediction, per direction, for runs with and without the
planner's landing bias (the figure of docs/results.md "The landing's miss learned on the car").

    python scripts/landing_figure.py --out docs/img/landing_bias.png \\
        "bias off=/tmp/f8_off" "bias on=/tmp/f8_on"

Each argument is ``LABEL=RUN_DIR`` (a ``mjdrift run`` output folder with summary.json). For
every transition of the planner: the e_pos it was predicted to end at (m, > 0 outside the next
circle; with the bias on, the corrected prediction the switch was made on), the e_pos it
landed at (at the hand-over) and the learned bias. One panel row per run, one column per
direction of flip. Prints per run and direction the mean predicted and landed e_pos and the
mean |landed|.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

DIRECTIONS = ("ccw_to_cw", "cw_to_ccw")


def transitions(run: Path) -> list[dict]:
    """The planner's transitions of a run folder that handed over."""
    path = run / "summary.json"
    if not path.is_file():
        raise SystemExit(f"landing_figure.py: {path} not found: give a mjdrift run output folder")
    summary = json.loads(path.read_text())
    out = [t for t in summary.get("transitions") or [] if "actual" in t and "predicted" in t]
    if not out:
        raise SystemExit(f"landing_figure.py: {path} has no planner transitions with a hand-over")
    return out


def _parse(spec: str) -> tuple[str, Path]:
    label, sep, folder = spec.partition("=")
    if not sep or not label or not folder:
        raise SystemExit(f"landing_figure.py: expected LABEL=RUN_DIR, got {spec!r}")
    return label, Path(folder)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", metavar="LABEL=RUN_DIR")
    parser.add_argument("--out", type=Path, required=True, help="figure file to write (.png)")
    args = parser.parse_args(argv)
    runs = [(label, transitions(folder)) for label, folder in map(_parse, args.runs)]

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(runs), 2, figsize=(10, 2.6 * len(runs)), sharex=True,
                             sharey=True, squeeze=False)
    for row, (label, trs) in enumerate(runs):
        for col, direction in enumerate(DIRECTIONS):
            ax = axes[row][col]
            mine = [t for t in trs if t["direction"] == direction]
            n = range(1, len(mine) + 1)
            predicted = [t["predicted"]["e_pos"] for t in mine]
            landed = [t["actual"]["e_pos"] for t in mine]
            ax.axhline(0.0, color="0.6", lw=0.8)
            ax.plot(n, predicted, "o-", ms=3, lw=0.8, label="predicted")
            ax.plot(n, landed, "s-", ms=3, lw=0.8, label="landed (hand-over)")
            if any("landing_bias" in t for t in mine):
                ax.plot(n, [t.get("landing_bias", 0.0) for t in mine], "--", lw=1.0,
                        label="learned bias")
            ax.set_title(f"{label}: {direction}", fontsize=9)
            ax.grid(alpha=0.3)
            if col == 0:
                ax.set_ylabel("e_pos (m, > 0 outside)")
            if row == len(runs) - 1:
                ax.set_xlabel("flip of that direction")
            mean_abs = sum(map(abs, landed)) / len(landed)
            print(f"{label} {direction}: predicted mean {sum(predicted) / len(predicted):+.3f} m,"
                  f" landed mean {sum(landed) / len(landed):+.3f} m, |landed| mean "
                  f"{mean_abs:.3f} m over {len(landed)} flips")
    axes[-1][1].legend(fontsize=8, loc="lower right")  # the last run's: it has every line
    axes[-1][0].xaxis.get_major_locator().set_params(integer=True)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
