"""The ``mjdrift`` command: ``mjdrift <command> [options]``, one sub-command per tool.

``mjdrift <command> --help`` shows a command's options. Each command is also a module with
``build_parser()`` and ``main(argv) -> int`` (``mjdrift.cli.<module>``), and the old
``python scripts/<name>.py`` front ends still run the same code. Bad input is one line on
stderr and exit status 2 (see :mod:`mjdrift.cli`).
"""

from __future__ import annotations

import difflib
import importlib
import sys

from mjdrift.files import package_version

PROG = "mjdrift"

# command: one line for --help (the code is the module mjdrift.cli.<command>; the old front
# end scripts/<name>.py runs the same: run_task, calibrate, identify, evaluate_inertia,
# compare_baselines, robustness, ablation, benchmark, sweep, train_rl)
COMMANDS: dict[str, str] = {
    "run": "run a drift task in MuJoCo: summary, log, figures, video",
    "calibrate": "rebuild the primitive library and its lookup table, or check one",
    "identify": "fit the bicycle design model's tyres to drifts of the MuJoCo car",
    "evaluate": "single inertia drifts from random states with each reference method",
    "compare": "the 8-shape with the planner, the baselines and the RL policy, side by side",
    "robustness": "the planner's target and robustness runs, tabulated",
    "ablation": "the planner's additions, each off from tuned and on from paper, tabulated",
    "benchmark": "throughput of physics, closed loop and planner, written to JSON",
    "sweep": "Monte-Carlo robustness sweep on Dask: success rate per parameter bin",
    "train_rl": "train the deep-RL (PPO) drift baseline (needs the rl extra)",
}


def version() -> str:
    return package_version("mjdrift") or "unknown (not installed)"


def help_text() -> str:
    width = max(map(len, COMMANDS))
    lines = [f"usage: {PROG} <command> [options]   ({PROG} <command> --help for its options)",
             "",
             "Consecutive inertia drift of a 1/10-scale RC car in MuJoCo: primitive-based",
             "planning and data-driven control.",
             "",
             "commands:"]
    lines += [f"  {name:<{width}}  {line}" for name, line in COMMANDS.items()]
    lines += ["",
              "options:",
              "  -h, --help     show this help and exit",
              "  -V, --version  show mjdrift's version and exit",
              "",
              "Outputs go under the current directory (runs/...) unless --out says",
              "otherwise. Exit status 2: bad input."]
    return "\n".join(lines)


def _usage_error(message: str) -> int:
    print(f"{PROG}: error: {message}", file=sys.stderr)
    return 2


def _unknown(name: str) -> str:
    close = difflib.get_close_matches(name, COMMANDS, n=1)
    hint = f"did you mean '{close[0]}'? " if close else ""
    return f"unknown command '{name}' ({hint}commands: {', '.join(COMMANDS)})"


def run_command(name: str, argv: list[str]) -> int:
    """Run sub-command ``name`` with its arguments; its messages name it ``mjdrift <name>``."""
    module = importlib.import_module(f"mjdrift.cli.{name}")
    return module.main(argv, prog=f"{PROG} {name}")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv:
        return _usage_error(f"no command given (one of {', '.join(COMMANDS)}; "
                            f"{PROG} --help lists them)")
    first, rest = argv[0], argv[1:]
    if first in ("-h", "--help"):
        print(help_text())
        return 0
    if first in ("-V", "--version"):
        print(f"{PROG} {version()}")
        return 0
    if first == "help":  # mjdrift help [command]
        if not rest:
            print(help_text())
            return 0
        if rest[0] not in COMMANDS:
            return _usage_error(_unknown(rest[0]))
        return run_command(rest[0], ["--help"])
    if first.startswith("-"):
        return _usage_error(f"unknown option {first} before the command (options: --help, "
                            f"--version)")
    if first not in COMMANDS:
        return _usage_error(_unknown(first))
    return run_command(first, rest)


if __name__ == "__main__":
    sys.exit(main())
