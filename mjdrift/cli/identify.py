"""Identify the bicycle design model (Pacejka tyre) from MuJoCo and write bicycle.toml.

    mjdrift identify                          # full run, writes mjdrift/config/bicycle.toml
    mjdrift identify --dry-run --out /tmp/id  # everything except bicycle.toml

(``python scripts/identify.py ...`` is the same.) Writes identification.json and
identification.png into --out (default runs/identify/). An installed copy (a wheel) does not
write into its own package: its default ``--bicycle-out`` is ``~/.local/share/mjdrift/
bicycle.toml`` (:func:`mjdrift.resources.user_data_dir`).
"""

import argparse
import sys
import time
from pathlib import Path

from mjdrift.identification import DEFAULT_BETAS, DEFAULT_RADII, default_plan, identify, tiny_plan
from mjdrift.params import BICYCLE_FILE
from mjdrift.resources import is_installed_copy, user_data_dir

PROG = "identify.py"  # the name in messages when not run as `mjdrift identify`


def _floats(text: str) -> tuple[float, ...]:
    return tuple(float(v) for v in text.split(",") if v.strip())


def default_bicycle_out() -> Path:
    """The package's bicycle.toml in a checkout, the user's data directory for a wheel."""
    return user_data_dir() / BICYCLE_FILE.name if is_installed_copy() else BICYCLE_FILE


def build_parser(prog: str = PROG) -> argparse.ArgumentParser:
    bicycle_out = default_bicycle_out()
    parser = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("runs/identify"),
                        help="directory for identification.json/.png (default: runs/identify)")
    parser.add_argument("--workers", type=int, default=2,
                        help="processes for the MuJoCo runs and the fit starts (default: 2)")
    parser.add_argument("--dry-run", action="store_true",
                        help="do not write the bicycle model file")
    parser.add_argument("--bicycle-out", type=Path, default=bicycle_out,
                        help=f"bicycle model file to write (default: {bicycle_out})")
    parser.add_argument("--params", type=Path, default=None,
                        help="platform parameter file (default: the packaged params.toml)")
    parser.add_argument("--betas", type=_floats, default=DEFAULT_BETAS,
                        help="sideslip magnitudes of the equilibrium grid, rad (comma list)")
    parser.add_argument("--radii", type=_floats, default=DEFAULT_RADII,
                        help="circle radii of the equilibrium grid, m (comma list)")
    parser.add_argument("--eq-duration", type=float, default=20.0,
                        help="length of each equilibrium run, s (default: 20)")
    parser.add_argument("--eq-window", type=float, default=8.0,
                        help="averaging window at the end of each equilibrium run, s")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random transients")
    parser.add_argument("--fit-inertia", action="store_true",
                        help="also fit a scale on the model's composite yaw inertia")
    parser.add_argument("--steady-weight", type=float, default=1.0,
                        help="weight of the steady-state residuals relative to the transients")
    parser.add_argument("--tiny", action="store_true",
                        help="a few-second smoke-test plan (2 equilibria, 1 step)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    args = build_parser(prog).parse_args(argv)

    params_path = str(args.params) if args.params else None
    if args.tiny:
        plan = tiny_plan(params_path)
    else:
        plan = default_plan(args.betas, args.radii, eq_duration=args.eq_duration,
                            eq_window=args.eq_window, seed=args.seed, params_path=params_path)
    t0 = time.perf_counter()
    identify(plan, args.out, workers=args.workers,
             bicycle_path=None if args.dry_run else args.bicycle_out,
             fit_inertia=args.fit_inertia, steady_weight=args.steady_weight,
             progress=not args.no_progress)
    if args.dry_run:
        print("dry run: bicycle model file not written")
    print(f"identify took {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main(prog="python -m mjdrift.cli.identify"))
