"""Does the car's flip do what the planner predicted? Per flip of a finished run.

    python scripts/flip_prediction.py RUN_DIR [--flips 40] [--figure FILE]

RUN_DIR is a ``mjdrift run`` output (summary.json, log.npz) of the planner with the ``table``
reference (the default). For each flip it compares, at the end of the reference (sample T - 1
after the switch; the hand-over may come earlier, but the prediction is for T):

- the displacement the planner predicted (linear averages of the library, start body frame:
  forward dx_b m, left dy_b m, yaw dpsi rad) with the car's own over the same samples, and
  with that of the reference the car tracked (the table blend, integrated by eq. xypsi);
- the landing gap (m) of each (:meth:`~mjdrift.primitives.primitive.Primitive.landing_gap`:
  0 for a flip that fits the task's touching circles, > 0 ending outside the next one);
- the car's mean speed excess over the reference during the flip (m/s).

Prints the means per direction and draws the first flip's channels (reference against car).
Written to find why a library's flips landed 0.2-0.3 m outside their prediction
(docs/results.md, the double-track library and the planner's speed loop).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from mjdrift.datadriven.table import load_table
from mjdrift.geometry import world_to_body
from mjdrift.primitives.library import DEFAULT_DIR
from mjdrift.primitives.primitive import Primitive, integrate_poses

CHANNELS = ("r", "beta", "V", "omega", "delta")


def _fail(text: str) -> None:
    print(f"flip_prediction: {text}", file=sys.stderr)
    sys.exit(2)


def _gap(direction: str, beta0: float, beta1: float, disp, radius: float) -> float:
    """Landing gap (m) of a flip with displacement ``disp`` and first/last sideslip."""
    tau = np.zeros((2, 5))
    tau[:, 1] = (beta0, beta1)
    prim = Primitive(direction=direction, kind="real", dt=0.01, tau=tau, dx_b=disp[0],
                     dy_b=disp[1], dpsi=disp[2], grid_point=(0.0, 0.0, 0.0), info={})
    return prim.landing_gap(radius)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path, help="a mjdrift run output folder")
    ap.add_argument("--flips", type=int, default=40, help="flips to compare (default 40)")
    ap.add_argument("--figure", type=Path, help="PNG of the first flip (default RUN/flip.png)")
    args = ap.parse_args(argv)
    try:
        summary = json.loads((args.run / "summary.json").read_text())
        log = np.load(args.run / "log.npz")
    except (OSError, ValueError) as exc:
        _fail(f"{args.run} is not a finished run folder ({exc})")
    config = summary["config"]
    if config.get("controller") != "planner" or config.get("reference") != "table":
        _fail("needs a run of the planner with the table reference (mjdrift run's default)")
    library = Path(config["library"]) if config.get("library") else DEFAULT_DIR
    try:
        table = load_table(library / "table", library)
    except (OSError, ValueError) as exc:  # TableError and LibraryError among them
        _fail(f"the run's library table does not load ({exc})")
    radius = float(config["task"]["radius"])
    t = log["t"]
    rows: dict[str, list[list[float]]] = {}
    first = None
    for tr in summary["transitions"][:args.flips]:
        ref = table.blend(tr["direction"], tr["state"])
        k = int(np.searchsorted(t, tr["t_switch"] - 1e-9))
        end = k + ref.T - 1
        if end >= len(t):
            break
        start_pose = (log["x"][k], log["y"][k], log["psi"][k])
        car_tau = np.stack([log[c][k:end + 1] for c in CHANNELS], axis=1)
        car = list(world_to_body(start_pose, (log["x"][end], log["y"][end], log["psi"][end])))
        car[2] = float(integrate_poses(car_tau, ref.dt)[-1, 2])  # unwrapped yaw
        tracked = integrate_poses(ref.tau, ref.dt)[-1]
        b0, b1 = float(log["beta"][k]), float(log["beta"][end])
        predicted = tr["predicted_displacement"]
        rows.setdefault(tr["direction"], []).append([
            *predicted, *car, *tracked,
            _gap(tr["direction"], b0, b1, predicted, radius),
            _gap(tr["direction"], b0, b1, car, radius),
            _gap(tr["direction"], b0, b1, tracked, radius),
            float(np.mean(car_tau[:, 2] - ref.tau[:, 2]))])
        if first is None:
            first = (tr, ref, car_tau)
    if not rows:
        _fail("the run has no finished flip")
    print(f"{args.run}: means per direction; displacement dx_b / dy_b m, dpsi rad, "
          f"at sample T - 1 after the switch")
    for direction, values in rows.items():
        m = np.mean(values, axis=0)
        print(f"  {direction} ({len(values)} flips)")
        print(f"    predicted  {m[0]:+.3f} {m[1]:+.3f} {m[2]:+.3f}   landing gap {m[9]:+.3f}")
        print(f"    car        {m[3]:+.3f} {m[4]:+.3f} {m[5]:+.3f}   landing gap {m[10]:+.3f}")
        print(f"    reference  {m[6]:+.3f} {m[7]:+.3f} {m[8]:+.3f}   landing gap {m[11]:+.3f}")
        print(f"    car speed - reference speed over the flip: {m[12]:+.3f} m/s")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tr, ref, car_tau = first
    fig, axes = plt.subplots(len(CHANNELS), 1, figsize=(7, 9), sharex=True)
    time = np.arange(ref.T) * ref.dt
    units = ("rad/s", "rad", "m/s", "rad/s", "rad")
    for i, (ax, name) in enumerate(zip(axes, CHANNELS, strict=True)):
        ax.plot(time, ref.tau[:, i], "k", label="reference (table blend)")
        ax.plot(time, car_tau[:, i], "r", lw=0.9, label="car")
        ax.set_ylabel(f"{name} ({units[i]})")
    actual = (tr.get("actual") or {}).get("e_pos", float("nan"))
    axes[0].set_title(f"first flip, {tr['direction']}: landing e_pos predicted "
                      f"{tr['predicted']['e_pos']:+.3f} m, actual {actual:+.3f} m")
    axes[0].legend(fontsize=8)
    axes[-1].set_xlabel("time since the switch (s)")
    fig.tight_layout()
    out = args.figure or args.run / "flip.png"
    fig.savefig(out, dpi=90)
    print(f"figure: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
