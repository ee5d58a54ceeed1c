"""Run a drift task in MuJoCo and write its summary, log, figures and (optionally) video.

Usage::

    mjdrift run TASK [--laps N] [--friction-scale F] [--delay-ms D] [--noise]
                     [--sensing ideal|degraded|mocap|...] [--seed S] [--start rest|drift]
                     [--library DIR] [--adapt [--overlay DIR]] [--out DIR] [--video]
                     [--camera track|top] [--max-time S] [--quiet] [--overwrite]
                     [--controller planner|sustained|no_planner|model_inversion]
                     [--set SECTION.KEY=VALUE ...] [--params FILE]

(``python scripts/run_task.py ...`` and ``python -m mjdrift.cli.run ...`` are the same.)

TASK is a built-in task name (circle, figure8, three_circle, olympic_rings) or a task file
(TOML). Outputs go to ``--out`` (default: a new folder ``runs/<timestamp>-<task>``):
summary.json, log.csv / log.npz / log.columns.json, path.png, errors.png (inertia.png for the
planner) and, with ``--video``, video.mp4, rendered offscreen with ``MUJOCO_GL=egl`` or
``osmesa`` (unless set, the first that works; docs/rendering.md): summary.json's ``video``
says whether it was written, with which backend, and if not why. ``--controller`` picks what
drives the circles: the primitive planner (default), the sustained-drift controller on the
first circle, or one of the baselines of mjdrift.control.baselines (no_planner,
model_inversion; settings in config/baselines.toml). ``--set`` and ``--params`` override
``params.toml`` values for this run (validated like the file, recorded in summary.json).

``--adapt`` adapts the planner's library to the car while it drives (mjdrift.control.adaptation,
config/adaptation.toml, docs/adaptation.md): the car's grip from its sustained drift, its own
flips admitted into an overlay of the library, misses correcting the next flip's wheel speed.
The overlay is written to ``--overlay DIR`` (started from it when it exists; a corrupt or
foreign one is refused, exit 2) or ``<out>/overlay``, and ``<out>/adaptation.json`` lists every
flip with its verdict.

An output folder that holds an earlier run's outputs is refused unless ``--overwrite``
(which deletes them first); a folder another mjdrift process is writing is refused.

Exit status: 0 when the run stayed bounded, 1 when it diverged or failed (the outputs are
still written; a video that cannot be rendered changes neither), 2 for bad input (task file,
parameters, option values, output folder, with --video a MUJOCO_GL value MuJoCo rejects) with
a one-line message, 130 / 143 when SIGINT / SIGTERM stopped it (summary.json then says
``interrupted``, with the log so far; a video being rendered is deleted).
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import sys
from pathlib import Path

from mjdrift import interrupts
from mjdrift.cli import (
    OneLineParser,
    UsageError,
    check_friction_scale,
    check_input_dir,
    check_run_options,
    check_seed,
    guard,
    main_guarded,
)
from mjdrift.control.planner_variants import PLANNERS
from mjdrift.datadriven import REFERENCE_METHODS

# The names of the controllers and the starts (kept here: importing mjdrift.control.controllers or
# mjdrift.sim.env would load MuJoCo before the GL backend is chosen); test_run_task checks them.
CONTROLLERS = ("planner", "sustained", "no_planner", "model_inversion", "rl")
START_MODES = ("rest", "drift")

EXIT_BOUNDED, EXIT_DIVERGED, EXIT_BAD_INPUT = 0, 1, 2
PROG = "run_task.py"  # the name in messages when not run as `mjdrift run`
# What a run writes into its folder (an earlier run's are refused or, --overwrite, deleted).
OUTPUTS = guard.OUTPUTS["run"]


def build_parser(prog: str = PROG) -> argparse.ArgumentParser:
    p = OneLineParser(prog=prog, description=__doc__.split("\n\n")[0])
    p.add_argument("task", metavar="TASK", help="built-in task name or task file (TOML)")
    p.add_argument("--laps", type=int, default=3, help="laps to drive (default 3)")
    p.add_argument("--friction-scale", type=float, default=1.0, metavar="F",
                   help="multiply the tyre friction by F, in [0.2, 5] (default 1)")
    p.add_argument("--delay-ms", type=float, default=None, metavar="D",
                   help="transport delay of both actuators in ms (default: params.toml)")
    p.add_argument("--noise", action="store_true",
                   help="noisy pose + Kalman filter for the controller: --sensing degraded")
    p.add_argument("--sensing", default=None, metavar="PROFILE",
                   help="what the controller is told, a profile of config/sensing.toml: ideal "
                        "(the true state, default), mocap (motion capture: 1 mm, 5 ms late, "
                        "1 %% dropped frames), degraded (5 mm / 0.01 rad, the stress test), "
                        "mocap_imu (mocap plus a fused chassis gyro), degraded_imu (degraded "
                        "plus that gyro); docs/sensing.md")
    p.add_argument("--seed", type=int, default=0, help="random seed of the noise (default 0)")
    p.add_argument("--reference", choices=REFERENCE_METHODS,
                   default="table",
                   help="how the planner averages primitives: the pre-computed lookup table of "
                        "soft-DTW averages (default, table: under 1 ms, real time; shipped "
                        "for the packaged library, built once into a user cache for another), "
                        "the soft-DTW barycenter for the exact state (online: about 1 s per "
                        "switch, the simulation waits), a linear time warp, or the nearest "
                        "single primitive")
    p.add_argument("--controller", choices=tuple(CONTROLLERS), default="planner",
                   help="what drives the circles: the primitive planner (default), "
                        "sustained drift on the first circle only (sustained), the "
                        "sustained-drift controller with the target switched at the crossing "
                        "points (no_planner), bicycle-model inversion (model_inversion), or the "
                        "deep-RL baseline (rl: a PPO policy, --policy; use it with --start "
                        "drift, it was trained from a settled drift)")
    p.add_argument("--planner", choices=PLANNERS, default="tuned",
                   help="the planner's state machine: tuned (default: the paper's with the "
                        "project's additions, config/planner_variants.toml) or paper (every "
                        "addition off); --set still overrides single values")
    p.add_argument("--policy", type=guard.path_arg, default=None, metavar="FILE",
                   help="the rl controller's policy (.npz; default: the shipped policy "
                        "trained for the task, mjdrift/policies/rl_<task>.npz, else "
                        "rl_figure8.npz for several circles, else rl_circle.npz)")
    p.add_argument("--start", choices=START_MODES, default="rest",
                   help="rest: at the task's start pose at rest, with the entry manoeuvre "
                        "(default); drift: already in a settled sustained drift on the first "
                        "circle")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   dest="assignments",
                   help="override one params.toml value for this run (repeatable), e.g. "
                        "--set planner.dwell=1.0")
    p.add_argument("--params", type=guard.path_arg, default=None, metavar="FILE",
                   help="a TOML overlay on params.toml ([section] tables of keys to change)")
    p.add_argument("--library", type=guard.path_arg, default=None, metavar="DIR",
                   help="primitive library folder (used by the inertia-drift planner)")
    p.add_argument("--rebuild-table", action="store_true",
                   help="when the library's lookup table is damaged, build a replacement "
                        "into the user cache (minutes) instead of refusing")
    p.add_argument("--adapt", action="store_true",
                   help="adapt the library to this car while driving: admit the car's own "
                        "flips into an overlay and correct the next flips "
                        "(mjdrift.control.adaptation, config/adaptation.toml)")
    p.add_argument("--overlay", type=guard.path_arg, default=None, metavar="DIR",
                   help="with --adapt: start from the overlay in DIR and write it back there "
                        "(default: a new one in <out>/overlay)")
    p.add_argument("--out", type=guard.path_arg, default=None, metavar="DIR",
                   help="output folder (default: runs/<timestamp>-<task>)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an earlier run's outputs in --out (deleted first)")
    p.add_argument("--video", action="store_true", help="also render video.mp4")
    p.add_argument("--camera", choices=("track", "top"), default="track",
                   help="scene camera of the video (default track)")
    p.add_argument("--max-time", type=float, default=None, metavar="S",
                   help="simulated time limit in s (default from config/metrics.toml)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def check_options(args: argparse.Namespace) -> None:
    """Reject option values the run cannot use (UsageError naming the option)."""
    check_run_options(args.laps, args.max_time, args.out)
    check_friction_scale(args.friction_scale)
    if args.delay_ms is not None and not (math.isfinite(args.delay_ms)
                                          and 0 <= args.delay_ms <= 500):
        raise UsageError(f"--delay-ms must be between 0 and 500 ms, got {args.delay_ms}")
    check_seed(args.seed)
    if args.sensing is not None:
        from mjdrift.sensing import SensingError, profile

        try:
            chosen = profile(args.sensing)
        except SensingError as exc:
            raise UsageError(f"--sensing: {exc}") from None
        if args.noise and chosen.name != "degraded":
            raise UsageError(f"--noise is --sensing degraded: it contradicts --sensing "
                             f"{args.sensing}")
    if args.library is not None:
        check_input_dir(args.library, "--library")
    from mjdrift.cli.adapt import check_adapt_options

    check_adapt_options(args)


def default_out(task_name: str) -> Path:
    """A new folder runs/<YYYYmmdd-HHMMSS>-<task> (suffixed if it exists); the task's name,
    which a task file chooses, made one harmless path component."""
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    base = Path("runs") / f"{stamp}-{guard.safe_name(task_name)}"
    out, n = base, 1
    while out.exists():
        out, n = base.with_name(f"{base.name}-{n}"), n + 1
    return out


def _fmt(value: float | None, unit: str, digits: int = 3) -> str:
    return "n/a" if value is None else f"{value:.{digits}f} {unit}"


def report(summary: dict, out: Path) -> str:
    """The short result printed at the end."""
    s = summary["settled"]
    lines = [
        f"{summary['task']}: {summary['laps_completed']}/{summary['laps_requested']} laps, "
        f"entry settled at {_fmt(summary['entry_time_s'], 's', 1)}, "
        f"sim {summary['sim_time_s']:.1f} s in {summary['wall_time_s']:.1f} s wall",
        f"settled max |e_pos| {_fmt(s['max_abs_e_pos'], 'm')}, |e_slip| "
        f"{_fmt(s['max_abs_e_slip'], 'rad')}, |e_dir| {_fmt(s['max_abs_e_dir'], 'rad')} "
        f"(rms e_pos {_fmt(s['rms_e_pos'], 'm')})",
    ]
    g = summary["growth"]
    if g is not None:
        ratios = ", ".join(f"{n} {g[n]['ratio']:.2f}" if g[n]["ratio"] is not None
                           else f"{n} n/a" for n in ("e_pos", "e_slip", "e_dir"))
        within = g.get("within")
        judged = "" if within is None else (
            "; within the growth limit" if within else "; GROWS beyond the growth limit")
        lines.append(f"lap-to-lap trend of the per-lap {g.get('statistic', 'errors')} "
                     f"(end/start): {ratios}{judged}")
    land = summary["landing"]
    if land["count"]:
        lines.append(
            f"landing ({land['count']}): |e_pos| mean {_fmt(land['mean_e_pos'], 'm')} "
            f"max {_fmt(land['worst_e_pos'], 'm')}, |e_slip| mean "
            f"{_fmt(land['mean_e_slip'], 'rad')}, |e_dir| mean {_fmt(land['mean_e_dir'], 'rad')}; "
            f"worst within {land['window_s']:g} s after: {_fmt(land['worst_max_e_pos'], 'm')}, "
            f"{_fmt(land['worst_max_e_slip'], 'rad')}, {_fmt(land['worst_max_e_dir'], 'rad')}")
    oc = summary["off_circle"]
    by_mode = oc.get("by_mode", {})
    stages = "".join(
        f"; {label} p99 {_fmt(part['p99_m'], 'm')}, max {_fmt(part['max_m'], 'm')}"
        for label, part in (("sustained drift", by_mode.get("sustained")),
                            ("inertia drifts", by_mode.get("inertia")))
        if part and part["samples"])
    lines.append(f"path after the entry, distance to the nearest circle: p99 "
                 f"{_fmt(oc['p99_m'], 'm')}, max {_fmt(oc['max_m'], 'm')}{stages}")
    if summary.get("transitions") is not None:
        lines.append(f"{summary['config'].get('controller', 'planner')}: "
                     f"{summary['transitions_succeeded']}/{summary['transitions_attempted']} "
                     f"transitions settled")
    verdict = "bounded" if summary["bounded"] else "NOT bounded"
    if summary["failure"]:
        verdict += f" ({summary['failure']})"
    lines.append(f"{verdict}; outputs in {out}")
    return "\n".join(lines)


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    argv = sys.argv[1:] if argv is None else argv
    return main_guarded(_main, argv, prog, ' before the run started; nothing written')


def _main(argv: list[str], prog: str) -> int:
    try:
        args = build_parser(prog).parse_args(argv)
        check_options(args)
    except UsageError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT

    # The GL backend must be chosen before anything imports mujoco (all mjdrift imports below).
    from mjdrift.sim.render import choose_gl_backend, gl_setting_problem

    video_backend = video_error = None  # video_error: why the video cannot be rendered here
    if args.video:
        problem = gl_setting_problem()  # would fail the import of mujoco with a traceback
        if problem is not None:
            print(f"{prog}: error: {problem}", file=sys.stderr)
            return EXIT_BAD_INPUT
        video_backend, video_error = choose_gl_backend()
    elif "mujoco" not in sys.modules:  # a command's own process (not main() called in one
        # that has mujoco already): nothing renders, and a GL backend set but broken here must
        # not fail the import of mujoco / dm_control
        os.environ["MUJOCO_GL"] = "disable"

    from mjdrift.cli.overrides import build_overlay, merge_overlays
    from mjdrift.control import controllers
    from mjdrift.control.environment import make_environment
    from mjdrift.control.planner_variants import planner_overlay
    from mjdrift.params import ParameterError, load_params
    from mjdrift.run_settings import load_metrics_config
    from mjdrift.sim.physics import Perturbation
    from mjdrift.tasks import TaskError, load_task

    try:
        task = load_task(args.task)
        out = args.out if args.out is not None else default_out(task.name)
        folder = guard.OutputFolder("run", out, overwrite=args.overwrite)
        folder.check()  # before any work
        # fails now, not after the entry, on a bad baselines.toml or an unusable library
        if args.policy is not None and args.controller != "rl":
            raise UsageError("--policy is for --controller rl")
        adapt = None
        if args.adapt:
            from mjdrift.cli.adapt import prepare

            adapt = prepare(args, argv, prog)
        if args.controller == "rl":
            controller = controllers.make("rl", policy=args.policy)
        else:
            controller = controllers.make(args.controller, library=args.library,
                                          reference=args.reference,
                                          preload=len(task.circles) > 1,
                                          rebuild_table=args.rebuild_table,
                                          on_driver=None if adapt is None else adapt.attach)
        # The variant first, so that --params and --set override its values.
        params = load_params(overlay=merge_overlays(
            planner_overlay(args.planner), build_overlay(args.params, args.assignments)))
        _check_library_period(args, task, params)
        settings = load_metrics_config()
        delay = None if args.delay_ms is None else args.delay_ms / 1000.0
        perturbation = Perturbation(friction_scale=args.friction_scale, delay=delay)
        env = make_environment(task, perturbation, noise=args.noise, seed=args.seed,
                               start=args.start, params=params, settings=settings,
                               sensing=args.sensing)
    except (TaskError, ParameterError, ValueError, UsageError) as exc:
        # LibraryError is a ValueError
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        with folder:  # created, locked against a second process, earlier outputs cleared
            return _drive(args, argv, prog, task, env, controller, settings, out,
                          video_backend, video_error, adapt)
    except UsageError as exc:  # the folder is in use by another process
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT


def _check_library_period(args: argparse.Namespace, task, params) -> None:
    """With --set sim.control_dt (or --params) the planner's primitives must still have the
    control period as their sample period (LibraryError naming the file otherwise)."""
    from mjdrift.params import load_params
    from mjdrift.primitives.library import DEFAULT_DIR, load_library

    if args.controller != "planner" or len(task.circles) < 2:
        return
    if params.sim.control_dt == load_params().sim.control_dt:
        return  # the library was validated against it on load
    load_library(args.library if args.library is not None else DEFAULT_DIR, "real",
                 control_dt=params.sim.control_dt)


def _drive(args, argv, prog, task, env, controller, settings, out: Path,
           video_backend, video_error, adapt=None) -> int:
    """The run and its outputs, in the locked folder ``out``."""
    import dataclasses

    from mjdrift.analysis.runner import RunInterrupted, run
    from mjdrift.sim.render import RenderError

    progress = not args.quiet and sys.stderr.isatty()
    try:
        result = run(env, controller, laps=args.laps, max_time=args.max_time,
                     progress=progress, record_frames=args.video,
                     command_line=[*prog.split(), *argv])
    except RunInterrupted as exc:
        if args.video:
            exc.episode.summary = dataclasses.replace(exc.episode.summary, video=_video_entry(
                video_backend, "not rendered: the run was interrupted"))
        with interrupts.stopping():
            exc.episode.write_summary(out / "summary.json")
            exc.episode.write_log(out)
        print(f"{prog}: interrupted by {interrupts.signal_name(exc.signum)} at "
              f"{exc.episode.summary.sim_time_s:.1f} s simulated: summary.json (interrupted) "
              f"and the log so far in {out}", file=sys.stderr)
        return interrupts.exit_status(exc)
    except Exception as exc:  # the run machinery itself failed: still a summary, exit 1
        _write_failure_summary(out, task, args, argv, prog, exc, video_backend)
        print(f"{prog}: the run failed: {type(exc).__name__}: {exc}; summary.json in {out}",
              file=sys.stderr)
        return EXIT_DIVERGED
    if args.video:  # what summary.json says until the video is done (e.g. interrupted)
        video = _video_entry(video_backend,
                             "not rendered: the command stopped before the video was written")
        result.summary = dataclasses.replace(result.summary, video=video)
    step = "the outputs"
    try:
        result.save(out)
        if args.video:
            step = "the video"
            try:
                if video_error is not None:
                    raise video_error
                frames = result.save_video(out / "video.mp4", camera=args.camera,
                                           progress=progress, settings=settings.video)
                video = dict(video, written=True, frames=frames, reason=None)
                print(f"video: {frames} frames (MUJOCO_GL={video_backend}) -> "
                      f"{out / 'video.mp4'}")
            except RenderError as exc:
                video = dict(video, reason=str(exc))
                print(f"video skipped: {exc} (recorded in summary.json's \"video\"; not counted "
                      f"in the exit status)", file=sys.stderr)
            # The summary was written before the video: again, atomically, with the outcome.
            result.summary = dataclasses.replace(result.summary, video=video)
            result.write_summary(out / "summary.json")
    except KeyboardInterrupt as exc:
        with interrupts.stopping():
            _mark_interrupted(result, out, exc, step)
        print(f"{prog}: interrupted by {interrupts.signal_name(getattr(exc, 'signum', None))} "
              f"while writing {step}: the run finished, summary.json (interrupted) in {out}"
              + ("; no video.mp4" if args.video else ""), file=sys.stderr)
        return interrupts.exit_status(exc)
    print(report(result.summary, out))
    if adapt is not None:
        from mjdrift.cli.adapt import finish

        print(finish(adapt, out))
    return EXIT_BOUNDED if result.summary["bounded"] else EXIT_DIVERGED


def _video_entry(backend: str | None, reason: str) -> dict:
    """summary.json's ``video`` of a video asked for and not (yet) written."""
    return {"requested": True, "written": False, "backend": backend, "frames": 0,
            "reason": reason}


def _mark_interrupted(result, out: Path, exc: BaseException, step: str) -> None:
    """The finished run's summary and log, the summary saying that writing the outputs was
    interrupted and which of them are missing (figures, video); a video is never left
    half-written (it is rendered to a temporary)."""
    import dataclasses

    signum = getattr(exc, "signum", None) or interrupts.pending()
    if not (out / "log.csv").is_file():
        result.write_log(out)  # cheap, and the run it records did finish
    missing = [n for n in OUTPUTS if not (out / n).is_file()
               and not (n == "inertia.png" and not result.references)
               and not (n == "video.mp4" and not len(result.frames))]
    result.summary = dataclasses.replace(result.summary, interrupted={
        "signal": interrupts.signal_name(signum), "during": f"writing {step}", "missing": missing})
    result.write_summary(out / "summary.json")


def _write_failure_summary(out: Path, task, args, argv, prog, exc: Exception,
                           video_backend: str | None = None) -> None:
    """A minimal summary.json when the run could not produce its own (a bug)."""
    from mjdrift.files import atomic_write

    summary = {"task": task.name, "laps_requested": args.laps, "laps_completed": 0,
               "bounded": False, "failure": f"the run failed: {type(exc).__name__}: {exc}",
               "config": {"command_line": [*prog.split(), *argv]}}
    if args.video:
        summary["video"] = _video_entry(video_backend, "not rendered: the run failed")
    atomic_write(out / "summary.json", (json.dumps(summary, indent=2) + "\n").encode())


if __name__ == "__main__":
    sys.exit(main(prog="python -m mjdrift.cli.run"))
