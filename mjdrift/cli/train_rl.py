"""Train the deep-RL drift baseline: PPO (stable-baselines3) on the gymnasium environment.

    python scripts/train_rl.py TASK [--timesteps N] [--seed S] [--envs K] [--processes P]
                                    [--eval-every N] [--out DIR] [--resume]

(also ``python -m mjdrift.cli.train_rl``). TASK is a built-in task name (circle, figure8,
three_circle, olympic_rings); every episode starts in the settled sustained drift on its first
circle (``start="drift"``). Reward, action map, episodes and PPO settings:
``mjdrift/config/rl.toml``; the code: :mod:`mjdrift.rl.training`. Needs the ``rl`` extra (torch,
stable-baselines3).

Writes DIR/checkpoints/ (resumable with --resume), episodes.csv (episode returns),
evals.csv (deterministic 10-lap evaluations), learning_curve.png, and the exported numpy
policies policy.npz (best evaluation) and final.npz with their provenance (.json). Copy
policy.npz to use it: ``mjdrift.controllers.make("rl", policy="DIR/policy.npz")``.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

from mjdrift.cli import OneLineParser, UsageError

PROG = "train_rl.py"  # the name in messages when run as scripts/train_rl.py
TASKS = ("circle", "figure8", "three_circle", "olympic_rings")


def build_parser(prog: str = PROG) -> OneLineParser:
    p = OneLineParser(prog=prog, description=__doc__.split("\n\n")[0])
    p.add_argument("task", metavar="TASK", help=f"built-in task: {', '.join(TASKS)}")
    p.add_argument("--timesteps", type=int, default=None, metavar="N",
                   help="total environment steps (default: rl.toml [training] timesteps); "
                        "with --resume, the total to reach")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="seed (default 0)")
    p.add_argument("--envs", type=int, default=2, metavar="K",
                   help="training environments (default 2)")
    p.add_argument("--processes", type=int, default=None, metavar="P",
                   help="worker processes the environments are shared between (default: "
                        "one per core, at most K)")
    p.add_argument("--eval-every", type=int, default=None, metavar="N",
                   help="steps between evaluations (default: rl.toml [training] eval_every)")
    p.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help="output folder (default runs/train_rl-TASK)")
    p.add_argument("--resume", action="store_true",
                   help="continue from the latest checkpoint in --out")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def _check(args) -> None:
    if args.task not in TASKS:
        raise UsageError(f"unknown task {args.task!r} (known: {', '.join(TASKS)})")
    if args.timesteps is not None and args.timesteps < 1:
        raise UsageError(f"--timesteps must be >= 1, got {args.timesteps}")
    if not 1 <= args.envs <= 64:
        raise UsageError(f"--envs must be between 1 and 64, got {args.envs}")
    if args.processes is not None and not 1 <= args.processes <= args.envs:
        raise UsageError(f"--processes must be between 1 and --envs ({args.envs}), "
                         f"got {args.processes}")
    if args.eval_every is not None and args.eval_every < 1:
        raise UsageError(f"--eval-every must be >= 1, got {args.eval_every}")
    if args.out is not None and args.out.exists() and not args.out.is_dir():
        raise UsageError(f"--out: {args.out} exists and is not a directory")


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        args = build_parser(prog).parse_args(argv)
        _check(args)
    except UsageError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    from mjdrift.analysis.policy_evaluation import evaluate_policy
    from mjdrift.params import ParameterError
    from mjdrift.rl.config import load_rl_config
    from mjdrift.rl.training import TrainingError, train

    out = args.out if args.out is not None else Path("runs") / f"train_rl-{args.task}"
    try:
        config = load_rl_config()
        if args.eval_every is not None:
            config = dataclasses.replace(config, training=dataclasses.replace(
                config.training, eval_every=args.eval_every))
        result = train(args.task, timesteps=args.timesteps, seed=args.seed, envs=args.envs,
                       processes=args.processes,
                       out=out, evaluate=evaluate_policy, resume=args.resume,
                       config=config, progress=not args.quiet,
                       command_line=[prog, *argv])
    except (TrainingError, ParameterError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted; continue from the last checkpoint with --resume",
              file=sys.stderr)
        return 130
    ev = result["final_evaluation"]
    print(f"trained {result['timesteps']} steps in {result['wall_time_s']:.0f} s; final policy: "
          f"bounded {ev['bounded']}, {ev['laps_completed']} laps, settled max |e_pos| "
          f"{ev['max_e_pos']}, |e_slip| {ev['max_e_slip']}; best at "
          f"{result.get('best_timesteps')} steps: {out / 'policy.npz'}")
    return 0


if __name__ == "__main__":
    sys.exit(main(prog="python -m mjdrift.cli.train_rl"))
