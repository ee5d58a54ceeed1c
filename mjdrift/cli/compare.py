"""Compare the primitive planner with the baselines on the 8-shape (issue 7, paper Fig. 8) or
another built-in task.

Usage::

    mjdrift compare [--task TASK] [--laps N] [--out DIR] [--reference METHOD] [--max-time S]
                    [--quiet] [--overwrite]

(``python scripts/compare_baselines.py ...`` is the same.)

Runs the built-in ``figure8`` task with each controller - ``planner`` (the proposed method),
``no_planner`` (sustained-drift controller, target switched at the crossing point) and
``model_inversion`` (bicycle-model inversion, sideslip reference flipped at the crossing) and
``rl`` (the deep-RL baseline: the shipped PPO policy, mjdrift/rl/; it was trained from a
settled drift and has no entry manoeuvre, so it starts from the environment's ``start="drift"``
on the first circle, recorded in its summary) - through the same runner and metrics
(:func:`mjdrift.analysis.runner.run_episode`), and writes:

- ``DIR/comparison.json``: per method bounded, laps completed, settled error maxima,
  transitions attempted / succeeded, lap-to-lap growth, confinement, failure; provenance
  (command line, hashes of the library manifest and config files, versions);
- ``DIR/<method>/``: summary.json, log.csv, path.png, errors.png of each run;
- ``DIR/comparison.png``: the three trajectories side by side on the same axes, coloured by
  lap, target circles grey.

A method that fails (simulation blow-up, entry failure, time limit, car leaving the circles)
is recorded as such; the script goes on with the next. Every file is written atomically; DIR
is checked before any work (an earlier comparison is refused unless ``--overwrite``, which
deletes it first) and locked while written. Exit status: 0 when the comparison was written,
2 for bad input (one-line message), 130 / 143 when SIGINT / SIGTERM stopped it (the methods
finished are kept, the interrupted one's summary.json says ``interrupted``, no
comparison.json).
"""

from __future__ import annotations

import argparse
import datetime
import json
import platform
import sys
import time
import traceback
from pathlib import Path

from mjdrift import interrupts
from mjdrift.cli import OneLineParser, UsageError, check_run_options, guard, main_guarded
from mjdrift.datadriven import REFERENCE_METHODS
from mjdrift.files import atomic_path, atomic_write, file_sha256, package_version
from mjdrift.tasks import builtin_names

EXIT_OK, EXIT_BAD_INPUT = 0, 2
# The paper's comparison (proposed, model inversion, RL) first, then the project's own
# baseline without the planner.
METHODS = ("planner", "model_inversion", "rl", "no_planner")
STARTS = {"rl": "drift"}  # methods that cannot enter a drift from rest
TASK = "figure8"  # the default task
FRAME_MARGIN = 1.5  # m, the figure shows the task's bounding box grown by this much
PROG = "compare_baselines.py"  # the name in messages when not run as `mjdrift compare`


def build_parser(prog: str = PROG) -> argparse.ArgumentParser:
    p = OneLineParser(prog=prog, description=__doc__.split("\n\n")[0])
    p.add_argument("--task", choices=builtin_names(), default=TASK,
                   help=f"built-in task to compare on (default {TASK})")
    p.add_argument("--laps", type=int, default=10, help="laps of the task (default 10)")
    p.add_argument("--out", type=guard.path_arg, default=Path("runs/compare_baselines"),
                   metavar="DIR", help="output folder (default runs/compare_baselines)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an earlier comparison in --out (deleted first)")
    p.add_argument("--reference", choices=REFERENCE_METHODS,
                   default="table",
                   help="how the planner averages primitives (default table, the real-time "
                        "one; see the run command)")
    p.add_argument("--max-time", type=float, default=None, metavar="S",
                   help="simulated time limit per method in s (default from metrics.toml)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    return p


def check_options(args: argparse.Namespace) -> None:
    check_run_options(args.laps, args.max_time, args.out)


def provenance(argv: list[str], prog: str = PROG) -> dict:
    """What produced the comparison: command line, input hashes, versions, time."""
    import mujoco
    import numpy

    from mjdrift.control.baselines import BASELINES_FILE
    from mjdrift.params import BICYCLE_FILE, PARAMS_FILE
    from mjdrift.primitives.library import DEFAULT_DIR, MANIFEST

    return {
        "command_line": [*prog.split(), *argv],
        "created_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "library": str(DEFAULT_DIR),
        "library_manifest_sha256": file_sha256(DEFAULT_DIR / MANIFEST),
        "params_sha256": file_sha256(PARAMS_FILE),
        "bicycle_sha256": file_sha256(BICYCLE_FILE),
        "baselines_sha256": file_sha256(BASELINES_FILE),
        "versions": {"mjdrift": package_version("mjdrift"), "mujoco": mujoco.__version__,
                     "numpy": numpy.__version__, "python": platform.python_version()},
    }


def method_record(summary: dict, run_dir: Path) -> dict:
    """The comparison's entry for one run, from its summary."""
    settled = summary["settled"]
    growth = summary.get("growth")
    laps = [lap for lap in summary["per_lap"] if lap["complete"]]
    return {
        "bounded": summary["bounded"],
        "laps_completed": summary["laps_completed"],
        "laps_requested": summary["laps_requested"],
        "failure": summary["failure"],
        "settled_max": {name: settled[f"max_abs_{name}"] for name in ("e_pos", "e_slip", "e_dir")},
        "settled_rms_e_pos": settled["rms_e_pos"],
        "transitions_attempted": summary["transitions_attempted"],
        "transitions_succeeded": summary["transitions_succeeded"],
        "growth": None if growth is None else {
            name: growth[name]["ratio"] for name in ("e_pos", "e_slip", "e_dir")},
        # Per complete lap: the lap's settled maximum of |e_pos| (m) - divergence shows here.
        "per_lap_max_e_pos": [lap["max_abs_e_pos"] for lap in laps],
        "confined": summary.get("confined"),
        "entry_time_s": summary["entry_time_s"],
        "sim_time_s": summary["sim_time_s"],
        "wall_time_s": summary["wall_time_s"],
        "run_dir": str(run_dir),
    }


def run_method(method: str, laps: int, args: argparse.Namespace, argv: list[str],
               out: Path, say, prog: str = PROG) -> tuple[dict, object]:
    """Run one method; returns (its comparison record, the episode result or None)."""
    from mjdrift.analysis.plots import plot_errors, plot_path
    from mjdrift.analysis.runner import run_episode
    from mjdrift.tasks import load_task

    task = load_task(args.task)
    run_dir = out / method
    run_dir.mkdir(parents=True, exist_ok=True)
    progress = not args.quiet and sys.stderr.isatty()
    start = time.perf_counter()
    try:
        result = run_episode(task, laps, progress=progress, max_time=args.max_time,
                             controller=method, reference=args.reference,
                             start=STARTS.get(method, "rest"),
                             command_line=[*prog.split(), *argv])
    except Exception as exc:  # a controller crashing is a result of the comparison too
        if interrupts.is_interrupt(exc):
            raise interrupts.interrupt(f"interrupted ({type(exc).__name__})") from None
        atomic_write(run_dir / "error.txt", traceback.format_exc().encode())
        say(f"  {method}: crashed after {time.perf_counter() - start:.0f} s: {exc}")
        return {"bounded": False, "laps_completed": 0, "laps_requested": laps,
                "failure": f"crashed: {type(exc).__name__}: {exc}",
                "transitions_attempted": None, "transitions_succeeded": None,
                "run_dir": str(run_dir)}, None
    result.write_summary(run_dir / "summary.json")
    result.write_log(run_dir)  # log.csv, log.npz, log.columns.json
    from mjdrift.run_settings import load_metrics_config

    with atomic_path(run_dir / "path.png") as tmp:
        plot_path(task, result.log, tmp, title=f"{args.task}: {method}")
    with atomic_path(run_dir / "errors.png") as tmp:
        plot_errors(result.log, tmp, load_metrics_config().window.handover_exclusion)
    return method_record(result.summary, run_dir), result


def _fmt(value, digits=3) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def describe(method: str, rec: dict) -> str:
    """One line per method for the progress output and the final table."""
    m = rec.get("settled_max") or {}
    verdict = "bounded" if rec["bounded"] else "NOT bounded"
    line = (f"{method:>16}: {verdict:<11} laps {rec['laps_completed']}/{rec['laps_requested']}"
            f"  transitions {rec['transitions_succeeded']}/{rec['transitions_attempted']}"
            f"  max e_pos {_fmt(m.get('e_pos'))} m  e_slip {_fmt(m.get('e_slip'))} rad"
            f"  e_dir {_fmt(m.get('e_dir'))} rad")
    if rec.get("failure"):
        line += f"  ({rec['failure']})"
    return line


def plot_comparison(results: dict, records: dict, path: Path, task_name: str = TASK) -> None:
    """comparison.png: one panel per method, CoM path coloured by lap (entry and laps not
    counted yet dark grey), target circles grey, the same axes everywhere (the task's box
    grown by FRAME_MARGIN m); a path leaving the frame is noted in the panel."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from mjdrift.tasks import load_task

    task = load_task(task_name)
    xmin, ymin, xmax, ymax = task.bounding_box(FRAME_MARGIN)
    fig, axes = plt.subplots(1, len(METHODS), figsize=(5.0 * len(METHODS), 6.6))
    theta = np.linspace(0.0, 2.0 * np.pi, 361)
    cmap = plt.get_cmap("viridis")
    for ax, method in zip(axes, METHODS, strict=True):
        for c in {c.center: c for c in task.circles}.values():
            ax.plot(c.center[0] + task.radius * np.cos(theta),
                    c.center[1] + task.radius * np.sin(theta), color="0.75", lw=3, zorder=1)
        result, rec = results.get(method), records[method]
        if result is not None:
            log = result.log
            x, y, lap = (np.asarray(log[k]) for k in ("x", "y", "lap"))
            n_laps = max(int(lap.max(initial=0)), 1)
            before = lap == 0
            ax.plot(x[before], y[before], color="0.3", lw=0.7, zorder=2, label="entry")
            requested = rec["laps_requested"]
            for k in range(1, n_laps + 1):
                sel = np.flatnonzero(lap == k)
                if sel.size:
                    sel = np.r_[sel[0] - 1, sel] if sel[0] > 0 else sel  # join the segments
                    # The runner drives on after the last lap until its transition is judged.
                    label = (f"lap {k}" if k <= requested else "after the last lap") \
                        if k in (1, min(n_laps, requested), n_laps) else None
                    ax.plot(x[sel], y[sel], lw=0.9, zorder=3,
                            color=cmap((k - 1) / max(n_laps - 1, 1)), label=label)
            outside = (x < xmin) | (x > xmax) | (y < ymin) | (y > ymax)
            if outside.any():
                far = (rec.get("confined") or {}).get("max_distance_to_circles_m")
                ax.text(0.02, 0.02, f"leaves the frame (up to {_fmt(far, 1)} m off the "
                        "circles)", transform=ax.transAxes, fontsize=8, color="tab:red")
            ax.legend(loc="upper right", fontsize=7)
        verdict = "bounded" if rec["bounded"] else "not bounded"
        # A controller that names no modes (rl) reports no transitions to judge.
        transitions = (f"transitions {rec['transitions_succeeded']}/"
                       f"{rec['transitions_attempted']} settled"
                       if rec["transitions_attempted"] else "no transitions reported")
        ax.set_title(f"{method}: {verdict}\nlaps {rec['laps_completed']}/"
                     f"{rec['laps_requested']}, {transitions}", fontsize=10)
        ax.set_xlim(xmin, xmax)
        ax.set_ylim(ymin, ymax)
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("y [m]")
    fig.suptitle(f"{task_name}: proposed planner vs baselines (colour: lap; grey: target circles)",
                 fontsize=11)
    fig.tight_layout(rect=(0.0, 0.0, 1.0, 0.95))
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    argv = sys.argv[1:] if argv is None else argv
    return main_guarded(_main, argv, prog, '; no comparison written')


def _main(argv: list[str], prog: str) -> int:
    try:
        args = build_parser(prog).parse_args(argv)
        check_options(args)
        folder = guard.OutputFolder("compare", args.out, overwrite=args.overwrite)
        folder.check()
    except UsageError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT

    from mjdrift.control.baselines import load_baselines_config
    from mjdrift.control.controllers import load_primitive_set
    from mjdrift.params import ParameterError, load_params
    from mjdrift.run_settings import load_metrics_config

    try:  # fail now, not after a method has run, when an input is unusable
        load_params()
        load_metrics_config()
        load_baselines_config()
        load_primitive_set(None, args.reference)
    except (ParameterError, ValueError) as exc:  # LibraryError is a ValueError
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        with folder:  # created, locked, an earlier comparison deleted with --overwrite
            return _compare(args, argv, prog)
    except UsageError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT


def _compare(args: argparse.Namespace, argv: list[str], prog: str) -> int:
    from mjdrift.analysis.runner import RunInterrupted
    from mjdrift.files import json_ready

    def say(text: str) -> None:
        if not args.quiet:
            print(text, flush=True)

    records, results = {}, {}
    for i, method in enumerate(METHODS, 1):
        say(f"[{i}/{len(METHODS)}] {method}: {args.task}, {args.laps} laps ...")
        try:
            records[method], results[method] = run_method(method, args.laps, args, argv,
                                                          args.out, say, prog)
        except RunInterrupted as exc:
            with interrupts.stopping():
                exc.episode.write_summary(args.out / method / "summary.json")
                exc.episode.write_log(args.out / method)
            done = ", ".join(records) or "none"
            print(f"{prog}: interrupted by {interrupts.signal_name(exc.signum)} during {method}: "
                  f"its summary.json (interrupted) in {args.out / method}, finished: {done}; "
                  f"no comparison written", file=sys.stderr)
            return interrupts.exit_status(exc)
        rec = records[method]
        say(describe(method, rec) + (f"  [{rec['wall_time_s']:.0f} s wall]"
                                     if "wall_time_s" in rec else ""))
    comparison = {"task": args.task, "laps_requested": args.laps, "reference": args.reference,
                  "methods": records, "provenance": provenance(argv, prog)}
    path = args.out / "comparison.json"
    with interrupts.deferred():
        plot_comparison(results, records, args.out / "comparison.png", args.task)
        atomic_write(path, (json.dumps(json_ready(comparison), indent=2, allow_nan=False)
                            + "\n").encode())
    print("\n".join(describe(m, records[m]) for m in METHODS))
    print(f"written {path} and {args.out / 'comparison.png'}")
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main(prog="python -m mjdrift.cli.compare"))
