"""Identify the bicycle design model (Pacejka tyre) from MuJoCo and write bicycle.toml.

    mjdrift identify                          # full run, writes mjdrift/config/bicycle.toml
    mjdrift identify --dry-run --out /tmp/id  # everything except bicycle.toml
    mjdrift identify --friction-scale 0.8 --bicycle-out runs/id_0.8/bicycle.toml


(``python scripts/identify.py ...`` is the same.) Writes identification.json and
identification.png into --out (default runs/identify/). An installed copy (a wheel) does not
write into its own package: its default ``--bicycle-out`` is ``~/.local/share/mjdrift/
bicycle.toml`` (:func:`mjdrift.resources.user_data_dir`).

Both are checked before any work: --out as every command's output folder (an earlier run's
outputs are refused unless ``--overwrite``; locked while written), --bicycle-out a writable
file name. The report and figure appear whole or not at all (written in a hidden staging
folder, then moved into place), and with the bicycle file as one set: the model is written
under a hidden name beside ``--bicycle-out`` and moved into place with the report and figure
(the report last) where no signal cuts in, so an interrupted run leaves the earlier model and
report or the new ones, never a new model without its report. SIGINT / SIGTERM stop it
(exit 130 / 143, one line).

``--friction-scale F`` identifies a car whose tyre friction is F times params.toml's (only the
MuJoCo car changes; the fit is not told F); F is recorded in the report (``plan``) and in the
bicycle file's ``[provenance]``. Such a model is not the nominal car's, so it needs its own
``--bicycle-out`` (or ``--dry-run``); ``mjdrift calibrate --friction-scale F --bicycle FILE``
designs a library with it.
"""

import argparse
import math
import os
import secrets
import shutil
import sys
import time
from pathlib import Path

from mjdrift import interrupts
from mjdrift.cli import (
    EXIT_BAD_INPUT,
    OneLineParser,
    UsageError,
    check_friction_scale,
    check_seed,
    check_workers,
    guard,
    main_guarded,
)
from mjdrift.design.identification import (
    DEFAULT_BETAS,
    DEFAULT_RADII,
    DOUBLE_TRACK,
    STRUCTURES,
    default_plan,
    default_starts,
    tiny_plan,
)
from mjdrift.params import BICYCLE_FILE
from mjdrift.primitives.experiments import identify_car
from mjdrift.resources import is_installed_copy, user_data_dir

PROG = "identify.py"  # the name in messages when not run as `mjdrift identify`


def _floats(text: str) -> tuple[float, ...]:
    values = tuple(float(v) for v in text.split(",") if v.strip())
    if not values:
        raise ValueError("empty list")
    return values


_floats.__name__ = "comma list of numbers"  # argparse: "invalid comma list ... value"


def default_bicycle_out() -> Path:
    """The package's bicycle.toml in a checkout, the user's data directory for a wheel."""
    return user_data_dir() / BICYCLE_FILE.name if is_installed_copy() else BICYCLE_FILE


def build_parser(prog: str = PROG) -> argparse.ArgumentParser:
    bicycle_out = default_bicycle_out()
    parser = OneLineParser(prog=prog, description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=guard.path_arg, default=Path("runs/identify"),
                        help="directory for identification.json/.png (default: runs/identify)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an earlier run's report and figure in --out")
    parser.add_argument("--workers", type=int, default=2,
                        help="processes for the MuJoCo runs and the fit starts (default: 2)")
    parser.add_argument("--dry-run", action="store_true",
                        help="do not write the bicycle model file")
    parser.add_argument("--bicycle-out", type=guard.path_arg, default=bicycle_out,
                        help=f"bicycle model file to write (default: {bicycle_out})")
    parser.add_argument("--params", type=guard.path_arg, default=None,
                        help="platform parameter file (default: the packaged params.toml)")
    parser.add_argument("--friction-scale", type=float, default=1.0, metavar="F",
                        help="identify a car with F times the tyre friction of the parameter "
                             "file, in [0.2, 5] (default 1; needs its own --bicycle-out)")
    parser.add_argument("--betas", type=_floats, default=DEFAULT_BETAS,
                        help="sideslip magnitudes of the equilibrium grid, rad (comma list)")
    parser.add_argument("--radii", type=_floats, default=DEFAULT_RADII,
                        help="circle radii of the equilibrium grid, m (comma list)")
    parser.add_argument("--eq-duration", type=float, default=20.0,
                        help="length of each equilibrium run, s (default: 20)")
    parser.add_argument("--eq-window", type=float, default=8.0,
                        help="averaging window at the end of each equilibrium run, s")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random transients")
    parser.add_argument("--structure", choices=STRUCTURES, default=DOUBLE_TRACK,
                        help="design model: double_track (a wheel per corner, load transfer, "
                             "a tyre per axle; default) or bicycle (the paper's single track)")
    parser.add_argument("--fit-inertia", action="store_true",
                        help="also fit a scale on the model's composite yaw inertia")
    parser.add_argument("--steady-weight", type=float, default=1.0,
                        help="weight of the steady-state residuals relative to the transients")
    parser.add_argument("--tiny", action="store_true",
                        help="a smoke test: 2 equilibria, 1 step, the fit from one start")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser


def check_options(args: argparse.Namespace) -> None:
    """Reject values the identification cannot use (UsageError naming the option)."""
    check_workers(args.workers)
    check_seed(args.seed)
    check_friction_scale(args.friction_scale)
    if (args.friction_scale != 1.0 and not args.dry_run
            and args.bicycle_out.resolve() == default_bicycle_out().resolve()):
        raise UsageError(f"--friction-scale needs its own --bicycle-out FILE (the default "
                         f"{default_bicycle_out()} is the nominal car's design model)")
    if not (math.isfinite(args.eq_duration) and 0 < args.eq_duration <= 600):
        raise UsageError(f"--eq-duration must be in (0, 600] s, got {args.eq_duration}")
    if not (math.isfinite(args.eq_window) and 0 < args.eq_window <= args.eq_duration):
        raise UsageError(f"--eq-window must be in (0, --eq-duration] s, got {args.eq_window}")
    if not (math.isfinite(args.steady_weight) and 0 <= args.steady_weight <= 1e6):
        raise UsageError(f"--steady-weight must be in [0, 1e6], got {args.steady_weight}")
    if not all(math.isfinite(b) and 0 < b < math.pi / 2 for b in args.betas):
        raise UsageError(f"--betas must be sideslip magnitudes in (0, pi/2) rad, got "
                         f"{list(args.betas)}")
    if not all(math.isfinite(r) and 0.2 <= r <= 20 for r in args.radii):
        raise UsageError(f"--radii must be circle radii in [0.2, 20] m, got {list(args.radii)}")


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    return main_guarded(_main, argv, prog, "; nothing written (the bicycle model file "
                        "and its report are replaced together or not at all)")


def _main(argv: list[str] | None, prog: str) -> int:
    from mjdrift.params import ParameterError, load_params

    try:
        args = build_parser(prog).parse_args(argv)
        check_options(args)
        folder = guard.OutputFolder("identify", args.out, overwrite=args.overwrite)
        folder.check()
        if not args.dry_run:
            guard.OutputFile(args.bicycle_out, option="--bicycle-out",
                             refuse_existing=False).check()
        load_params(args.params)  # a bad parameter file fails now, not after the runs
    except (UsageError, ParameterError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT

    params_path = str(args.params) if args.params else None
    if args.tiny:
        plan = tiny_plan(params_path, friction_scale=args.friction_scale)
    else:
        plan = default_plan(args.betas, args.radii, eq_duration=args.eq_duration,
                            eq_window=args.eq_window, seed=args.seed, params_path=params_path,
                            friction_scale=args.friction_scale)
    t0 = time.perf_counter()
    try:
        with folder:
            _identify(args, plan, folder.path)
    except UsageError as exc:  # the folder is in use by another process
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.dry_run:
        print("dry run: bicycle model file not written")
    print(f"identify took {time.perf_counter() - t0:.1f} s")
    return 0


def _identify(args: argparse.Namespace, plan, out: Path) -> None:
    """identify() into hidden staging names (the report and figure in a staging folder of
    ``out``, the bicycle file beside ``--bicycle-out``), all of them then moved into place
    (each with os.replace) in one deferred block, the report last: an interruption leaves
    the earlier set of files or the new one, never a new model without its report."""
    token = secrets.token_hex(4)
    staging = out / f".identify.{token}.partial"
    staged = str(staging)
    bicycle = None if args.dry_run else Path(args.bicycle_out)
    staged_bicycle = None if bicycle is None else \
        bicycle.parent / f".{bicycle.name}.{token}.partial"

    def log(text: str) -> None:
        text = text.replace(staged, str(out))
        if staged_bicycle is not None:
            text = text.replace(str(staged_bicycle), str(bicycle))
        print(text, flush=True)

    try:
        if staged_bicycle is not None:
            staged_bicycle.parent.mkdir(parents=True, exist_ok=True)
        # --tiny checks the pipeline, not the fit: one start (the fits are most of its time).
        starts = default_starts(plan.prior_grip)[:1] if args.tiny else None
        identify_car(plan, staging, workers=args.workers, bicycle_path=staged_bicycle,
                     bicycle_record=bicycle, structure=args.structure,
                     fit_inertia=args.fit_inertia, starts=starts,
                     steady_weight=args.steady_weight,
                     progress=not args.no_progress and sys.stderr.isatty(), log=log)
        moves = [] if staged_bicycle is None else [(staged_bicycle, bicycle)]
        moves += [(staging / name, out / name)  # the report last
                  for name in ("identification.png", "identification.json")]
        with interrupts.deferred():
            for source, target in moves:
                if source.is_file():
                    os.replace(source, target)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
        if staged_bicycle is not None:
            staged_bicycle.unlink(missing_ok=True)

if __name__ == "__main__":
    sys.exit(main(prog="python -m mjdrift.cli.identify"))
