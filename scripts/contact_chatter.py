"""How much the tyres chatter on the floor in a held drift, physics step by physics step.

    python scripts/contact_chatter.py [--beta 1.0] [--radius 1.0] [--direction cw]

Holds one of ``mjdrift identify``'s equilibrium drifts (20 s under the sustained-drift
controller, the identification's own run) and records every tyre's normal load at each
physics step (1 kHz) over the second half. Prints, per tyre (FL, FR, RL, RR): the mean load
(N), the share of physics steps carrying under 20 % of it (a wheel off or nearly off the
floor), the load's std / mean at 1 kHz and over the 10 ms control period (what the design
model's identification sees), and the drift held (r rad/s, beta rad, V m/s, wheel speed rad/s).
Run it on two checkouts to compare two cars (docs/tuning.md, the tyre contact's time constant).
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from mjdrift.design import identification as ident
from mjdrift.primitives import experiments

LOW_LOAD = 0.2  # fraction of a tyre's mean load under which a step counts as (nearly) airborne
TYRES = ("FL", "FR", "RL", "RR")


def held_drift_loads(beta: float, radius: float, direction: str
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """(per-step normal loads (n, 4) N, reduced states (m, 3), inputs (m, 2)) of the second
    half of an equilibrium run of ``mjdrift identify``'s plan."""
    loads: list[np.ndarray] = []
    spec = ident.EquilibriumSpec(beta=beta, radius=radius, direction=direction, duration=20.0,
                                 window=8.0)
    # Every step's loads: the control-period means the chassis log keeps hide the chatter.
    result = experiments.run_experiment(
        spec, None, 1.0, ident.default_plan().prior_grip, True,
        on_physics_step=lambda physics: loads.append(physics.tyre_contact_forces()[:, 2].copy()))
    steps = np.array(loads)
    half = len(result["state"]) // 2
    return steps[len(steps) // 2:], result["state"][half:], result["inputs"][half:]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--beta", type=float, default=1.0, help="sideslip magnitude, rad")
    ap.add_argument("--radius", type=float, default=1.0, help="circle radius, m")
    ap.add_argument("--direction", choices=("cw", "ccw"), default="cw")
    args = ap.parse_args(argv)
    if not (0.3 <= args.beta <= 1.5 and 0.5 <= args.radius <= 2.0):
        print("contact_chatter: --beta must be in [0.3, 1.5] rad and --radius in [0.5, 2] m "
              "(the identification's drift map)", file=sys.stderr)
        return 2
    fz, state, inputs = held_drift_loads(args.beta, args.radius, args.direction)
    period = fz[: len(fz) // 10 * 10].reshape(-1, 10, 4).mean(axis=1)
    mean = fz.mean(axis=0)
    print("tyre  mean load (N)  steps under 20 %  std/mean 1 kHz  std/mean 10 ms")
    for i, name in enumerate(TYRES):
        print(f"{name:4s}  {mean[i]:13.2f}  {np.mean(fz[:, i] < LOW_LOAD * mean[i]):16.3f}  "
              f"{fz[:, i].std() / mean[i]:14.2f}  {period[:, i].std() / period[:, i].mean():14.2f}")
    r, beta, v = state.mean(axis=0)
    print(f"all   {mean.mean():13.2f}  {np.mean(fz < LOW_LOAD * mean):16.3f}  "
          f"{np.mean(fz.std(axis=0) / mean):14.2f}  "
          f"{np.mean(period.std(axis=0) / period.mean(axis=0)):14.2f}")
    print(f"held drift: r {r:+.3f} rad/s, beta {beta:+.3f} rad, V {v:.3f} m/s, "
          f"wheel speed {inputs[:, 1].mean():.1f} rad/s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
