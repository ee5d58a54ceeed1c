"""One run API: ``run(env, controller, laps=N) -> Episode``, for any controller.

The loop is the environment's: ``timestep = env.reset()``, then ``env.step(controller(
timestep))`` until the episode ends (laps done, failure, time limit), with a
:class:`~mjdrift.sim.recorder.Recorder` attached to the task. A controller that plans its own
switches has them passed to the task (:meth:`mjdrift.sim.env.DriftTask.report`). The
:class:`Episode` holds the log (the true state, errors against the circle targeted at each
sample), the controller's events, the summary (:class:`Summary`, the content of
``summary.json``) and what a video needs; :meth:`Episode.save` writes the outputs.

Every failure inside the loop ends the episode with its reason in the summary's ``failure``
(a controller or a simulation step that raises, a non-finite command, the simulation going
bad). An interrupt (Ctrl-C, or SIGINT/SIGTERM under a command's signal handling,
:mod:`mjdrift.interrupts`) ends it too, and :func:`run` raises :class:`RunInterrupted`
carrying the episode so far (its summary's ``interrupted`` says so).
"""

from __future__ import annotations

import dataclasses
import json
import math
import platform
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
from tqdm import tqdm

from mjdrift import interrupts
from mjdrift.analysis.metrics import off_circle, summarize
from mjdrift.control.controllers import ModeEvent
from mjdrift.control.entry import EntryError
from mjdrift.files import atomic_path, atomic_write, file_sha256, json_ready, package_version
from mjdrift.sim.env import DriftTask, recorder_for
from mjdrift.sim.recorder import LOG_COLUMNS
from mjdrift.tasks import Task

LOG_FORMAT_VERSION = 1


@dataclass(frozen=True)
class Summary:
    """The judgement of one run (the keys of ``summary.json``; README "Outputs")."""

    task: str
    laps_requested: int
    laps_completed: int
    transitions_attempted: int
    transitions_succeeded: int
    sim_time_s: float
    wall_time_s: float
    entry_time_s: float | None
    settled: dict  # maxima and rms of the errors in the settled window, and the window
    per_lap: list  # per lap: maxima and whether within the bounds
    growth: dict | None  # the trend over the comparable laps (analysis.metrics.growth)
    landing: dict  # per transition: errors at the landing and their maxima just after it
    bounds: dict  # the divergence bounds (metrics.toml [bounds])
    bounded: bool  # no failure, settled errors and every lap within the bounds
    failure: str | None  # why the run stopped early, or None
    config: dict  # everything needed to reproduce the run
    events: list  # the controller's switches (ModeEvent as dicts)
    confined: dict  # does the path stay in the task's space
    off_circle: dict  # distance of the path after the entry to the nearest circle: p99, max
    transitions: list | None = None  # the controller's transition records, if it has them
    # Only for an interrupted command: the signal, what it interrupted ("the run", "the
    # outputs") and what of the outputs is missing.
    interrupted: dict | None = None
    # Only when a video was asked for: whether it was written, the GL back-end, and why not.
    video: dict | None = None

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        for key in _OPTIONAL_KEYS:
            if out[key] is None:
                out.pop(key)
        return out

    def __getitem__(self, key: str) -> Any:
        """``summary["bounded"]`` reads as ``summary.bounded``: the view of the JSON, where a
        run without transition records has no ``transitions`` key (nor an ``interrupted``
        key unless it was interrupted)."""
        if key not in _SUMMARY_KEYS or (key in _OPTIONAL_KEYS and getattr(self, key) is None):
            raise KeyError(key)
        return getattr(self, key)

    def get(self, key: str, default: Any = None) -> Any:
        try:
            return self[key]
        except KeyError:
            return default

    def __contains__(self, key: str) -> bool:
        return self.get(key, _MISSING) is not _MISSING


_SUMMARY_KEYS = frozenset(f.name for f in dataclasses.fields(Summary))
_OPTIONAL_KEYS = ("transitions", "interrupted", "video")  # in summary.json only when set
_MISSING = object()


class RunInterrupted(KeyboardInterrupt):
    """The run was interrupted; ``episode`` is what it did until then (its summary's
    ``failure`` and ``interrupted`` say so), ``signum`` the signal (None: a plain
    KeyboardInterrupt)."""

    def __init__(self, episode: Episode, signum: int | None):
        self.episode = episode
        self.signum = signum
        super().__init__(f"run interrupted by {interrupts.signal_name(signum)}")


@dataclass
class Episode:
    """One run: log columns (:data:`mjdrift.sim.recorder.LOG_COLUMNS`), the controller's events, the
    summary, and the MuJoCo qpos at the video rate (``frames`` rows at ``frame_times`` s) for
    rendering without a second simulation."""

    task: Task
    log: dict[str, np.ndarray]
    events: list[ModeEvent]
    summary: Summary
    model: mujoco.MjModel
    frame_times: np.ndarray = field(default_factory=lambda: np.zeros(0))
    frames: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    references: list = field(default_factory=list)  # the planner's tracked primitives
    handover_exclusion: float = 1.5  # s, for the errors figure's settled window

    def write_summary(self, path: str | Path) -> None:
        """summary.json (null for missing or non-finite numbers), written atomically."""
        text = json.dumps(json_ready(self.summary.to_dict()), indent=2, allow_nan=False)
        atomic_write(path, (text + "\n").encode())

    def write_log(self, directory: str | Path) -> None:
        """log.csv (a header line, one row per control step), log.npz (the same columns as
        arrays) and log.columns.json (units and meaning of every column)."""
        directory = Path(directory)
        lines = [",".join(LOG_COLUMNS)]
        cols = [self.log[k] for k in LOG_COLUMNS]
        for row in zip(*cols, strict=True):
            lines.append(",".join(str(v) if isinstance(v, str | np.str_ | int | np.integer)
                                  else f"{float(v):.6g}" for v in row))
        atomic_write(directory / "log.csv", ("\n".join(lines) + "\n").encode())
        import io

        buffer = io.BytesIO()
        np.savez_compressed(buffer, **{k: np.asarray(self.log[k]) for k in LOG_COLUMNS})
        atomic_write(directory / "log.npz", buffer.getvalue())
        meta = {"format_version": LOG_FORMAT_VERSION,
                "frame": "world frame, centre of mass, true state (not the estimate)",
                "columns": dict(LOG_COLUMNS)}
        atomic_write(directory / "log.columns.json",
                     (json.dumps(meta, indent=2) + "\n").encode())

    def save_video(self, path: str | Path, *, camera: str = "track", progress: bool = False,
                   settings=None) -> int:
        """Render the recorded frames to ``path`` (mp4) with the car's trail; returns the
        number of frames. Raises :class:`mjdrift.sim.render.RenderError` when rendering is
        impossible here (no frames recorded, no OpenGL backend)."""
        from mjdrift.run_settings import load_metrics_config
        from mjdrift.sim.render import RenderError, render_video

        if not len(self.frames):
            raise RenderError("no frames recorded: run with record_frames=True")
        settings = settings if settings is not None else load_metrics_config().video
        # Rendered under a temporary name: an interrupted or failed render leaves no
        # truncated video.mp4 (a process killed outright leaves .video.mp4.*.partial.mp4).
        with atomic_path(path) as tmp:
            return render_video(self.frames, self.frame_times, self.task, self.log, tmp,
                                settings, camera=camera, progress=progress)

    def save(self, directory: str | Path, *, video: bool = False, camera: str = "track",
             progress: bool = False, video_settings=None) -> list[Path]:
        """Write summary.json, log.csv / log.npz / log.columns.json, path.png, errors.png,
        inertia.png (when the controller tracked primitives) and with ``video`` video.mp4
        (needs ``record_frames``; raises :class:`mjdrift.sim.render.RenderError` if rendering is
        impossible here). Returns the files written. Every file is written atomically (a
        temporary sibling moved into place): an interruption leaves whole files only."""
        from mjdrift.analysis.plots import plot_errors, plot_inertia, plot_path

        out = Path(directory)
        out.mkdir(parents=True, exist_ok=True)
        self.write_summary(out / "summary.json")
        self.write_log(out)
        written = [out / n for n in ("summary.json", "log.csv", "log.npz", "log.columns.json")]
        with atomic_path(out / "path.png") as tmp:
            plot_path(self.task, self.log, tmp)
        with atomic_path(out / "errors.png") as tmp:
            plot_errors(self.log, tmp, self.handover_exclusion)
        written += [out / "path.png", out / "errors.png"]
        if self.references and self.summary.transitions:
            with atomic_path(out / "inertia.png") as tmp:
                plot_inertia(self.log, self.summary.transitions, self.references, tmp)
            written.append(out / "inertia.png")
        if video:
            self.save_video(out / "video.mp4", camera=camera, progress=progress,
                            settings=video_settings)
            written.append(out / "video.mp4")
        return written


def run_config(drift_task: DriftTask, physics, command_line: Sequence[str] | None,
               controller_config: dict) -> dict[str, Any]:
    """Everything needed to reproduce a run (JSON-ready)."""
    params, settings = drift_task.params, drift_task.settings
    delay = physics.perturbation.delay
    config = {
        "task": drift_task.task.to_dict(),
        "laps": drift_task.laps,
        "start": drift_task.start if isinstance(drift_task.start, str)
        else dataclasses.asdict(drift_task.start),
        "friction_scale": physics.perturbation.friction_scale,
        "delay_override_s": delay,
        "actuator_delay_s": {"steering": params.steering.delay if delay is None else delay,
                             "drive": params.drive.delay if delay is None else delay},
        "noise": drift_task.noise,
        "sensing": drift_task.sensor.profile.to_dict(),
        "seed": drift_task.sensor.seed,
        "max_time_s": drift_task.max_time,
        "library": None,
        "params_file": params.source,
        "params_sha256": file_sha256(params.source),
        "params_overrides": params.overrides_dict,
        # The values actually used: a Params changed in memory keeps its file's name.
        "params": dataclasses.asdict(params),
        "metrics_file": settings.source,
        "metrics_sha256": file_sha256(settings.source),
        "mjdrift_version": package_version("mjdrift"),
        "mujoco_version": mujoco.__version__,
        "python": platform.python_version(),
        "command_line": list(command_line) if command_line is not None else None,
    }
    config.update(controller_config)
    return config


def confinement(task: Task, log: dict[str, np.ndarray], box_margin: float = 0.5) -> dict:
    """Does the path stay in the task's space? The paper's "confined space": inside the
    circles' bounding box grown by ``box_margin`` (m), and, outside the entry, how far (m) the
    car ever is from the nearest target circle."""
    x, y = np.asarray(log["x"], float), np.asarray(log["y"], float)
    xmin, ymin, xmax, ymax = task.bounding_box(box_margin)
    in_box = (x >= xmin) & (x <= xmax) & (y >= ymin) & (y <= ymax)
    after = np.asarray(log["mode"]) != "entry"
    far = off_circle(log, np.array([c.center for c in task.circles]), task.radius)["max_m"]
    return {"box_margin_m": box_margin, "within_box": bool(np.all(in_box)),
            "within_box_after_entry": bool(np.all(in_box[after])),
            "max_distance_to_circles_m": far}


def run(env, controller, *, laps: int | None = None, max_time: float | None = None,
        progress: bool = False, record_frames: bool = False,
        command_line: Sequence[str] | None = None) -> Episode:
    """Drive ``env`` (from :func:`mjdrift.load`) with ``controller`` for ``laps`` laps.

    Stops after ``laps`` laps (default: the environment's), on a failure of the simulation or
    the controller (recorded as the summary's ``failure``), or at ``max_time`` s (default:
    the environment's time limit, else ``metrics.toml [episode]`` for the laps).
    ``record_frames`` logs qpos at the video rate for :meth:`Episode.save`'s video.
    """
    task: DriftTask = env.task
    if laps is not None:
        if isinstance(laps, bool) or not isinstance(laps, int) or laps < 1:
            raise ValueError(f"laps must be a whole number >= 1, got {laps!r}")
        task.laps = laps
    if task.laps is None:
        raise ValueError("run needs a number of laps (laps=N, or load(..., laps=N))")
    if max_time is not None:
        if not (math.isfinite(max_time) and max_time > 0):
            raise ValueError(f"max_time must be a positive number of seconds, got {max_time!r}")
        task.max_time = max_time
    elif task.max_time is None:
        task.max_time = task.settings.episode.max_time(task.laps, len(task.task.circles))
    task.recorder = recorder_for(task.task, task.settings, record_frames)

    physics = env.physics
    clock = [time.perf_counter()]  # the wall time counts from the start of the first step
    signum: int | None = None
    try:
        # Signals under a command's handling are only recorded here and end the loop between
        # two steps: the controller and the simulation are never cut in half.
        with interrupts.deferred():
            signum = _loop(env, task, controller, progress, clock)
    except KeyboardInterrupt as exc:  # without a command's handling: a plain Ctrl-C
        if task.recorder.record is None:
            raise  # interrupted before the episode existed: nothing to summarise
        signum = getattr(exc, "signum", None) or interrupts.take()
        _interrupted(task, physics, signum)
        raise RunInterrupted(_episode(env, controller, time.perf_counter() - clock[0],
                                      command_line, signum), signum) from None
    wall = time.perf_counter() - clock[0]
    if signum is not None:
        _interrupted(task, physics, signum)
        raise RunInterrupted(_episode(env, controller, wall, command_line, signum), signum)
    return _episode(env, controller, wall, command_line)


def _loop(env, task: DriftTask, controller, progress: bool, clock: list[float]) -> int | None:
    """The episode's steps; returns the signal that stopped it (None: it ended)."""
    pending = interrupts.pending
    physics = env.physics
    try:
        timestep = env.reset()
        reset = getattr(controller, "reset", None)
        if callable(reset):
            reset(env)
    except Exception as exc:  # e.g. a drift start that never settles, a controller's reset
        if task.recorder.record is None:
            raise  # the episode never began: no summary to write
        task.fail(f"start failed: {type(exc).__name__}: {exc}")
        return interrupts.take()
    # After the reset: a controller may have its mode only once reset (DriverController).
    reports = hasattr(controller, "mode") and hasattr(controller, "target_index")
    clock[0] = time.perf_counter()
    bar = tqdm(total=round(task.max_time, 1), unit="s", desc=task.task.name, leave=False,
               disable=None if progress else True,
               bar_format="{desc}: {n:.1f}/{total:.0f} s sim [{elapsed}<{remaining}]{postfix}")
    data = physics.raw_data
    shown = data.time
    step, report = env.step, task.report  # bound once: the loop runs every control step
    try:
        while True:
            if pending() is not None:
                return interrupts.take()
            try:
                action = controller(timestep)
            except EntryError as exc:
                task.fail(f"entry failed: {exc}")
                break
            except Exception as exc:  # a controller's fault ends the run, with its reason
                if interrupts.is_interrupt(exc):  # a C extension's callback met the interrupt
                    raise KeyboardInterrupt(str(exc)) from exc
                task.fail(f"controller raised {type(exc).__name__}: {exc}")
                break
            try:
                if reports:
                    report(controller.mode, controller.target_index,
                           bool(getattr(controller, "busy", False)))
                timestep = step(action)
            except Exception as exc:  # a bad action, or the simulation itself raised
                if interrupts.is_interrupt(exc):
                    raise KeyboardInterrupt(str(exc)) from exc
                task.fail(f"simulation step raised {type(exc).__name__}: {exc}")
                break
            if timestep.last():
                break
            t = data.time
            if t - shown >= 0.5:
                bar.update(round(t - shown, 2))
                shown = t
                lap = task.recorder.record.laps[-1]
                bar.set_postfix_str(f"{task.mode}, lap {lap}/{task.laps}" if lap else task.mode)
    finally:
        bar.close()
    return interrupts.take()


def _interrupted(task: DriftTask, physics, signum: int | None) -> None:
    task.fail(f"interrupted by {interrupts.signal_name(signum)} at t = "
              f"{physics.raw_data.time - task.t0:.2f} s (simulated)")


def _episode(env, controller, wall: float, command_line,
             interrupted: int | None | bool = False) -> Episode:
    """The Episode of the task's records; ``interrupted``: False, or the signal (None for a
    plain KeyboardInterrupt) that stopped the run."""
    task: DriftTask = env.task
    rec = task.recorder.record
    rec.truncate()  # an exception mid-step may have left one list a sample longer
    log = task.recorder.log()
    config = run_config(task, env.physics, command_line,
                        dict(getattr(controller, "config", None)
                             or {"controller": type(controller).__name__}))
    summary = summarize(log, task=task.task.name, laps_requested=task.laps,
                        laps_completed=task.recorder.laps.completed, failure=task.failure,
                        wall_time=wall, config=config, settings=task.settings)
    events = list(getattr(controller, "events", []) or [])
    transitions = getattr(controller, "transitions", None)
    if transitions is not None:
        # Succeeded = the drift on the next circle settled afterwards (the controller's
        # judgement), not merely handed over.
        summary["transitions_succeeded"] = sum(1 for tr in transitions if tr.get("settled"))
    summary = Summary(**summary, events=[dataclasses.asdict(e) for e in events],
                      confined=confinement(task.task, log),
                      off_circle=off_circle(log, np.array([c.center for c in task.task.circles]),
                                            task.task.radius),
                      transitions=list(transitions) if transitions is not None else None,
                      interrupted=None if interrupted is False else {
                          "signal": interrupts.signal_name(interrupted), "during": "the run",
                          "sim_time_s": summary["sim_time_s"]})
    frames = np.array(rec.frames) if rec.frames else np.zeros((0, env.physics.raw_model.nq))
    return Episode(task.task, log, events, summary, env.physics.raw_model,
                   np.array(rec.frame_times), frames,
                   list(getattr(controller, "references", []) or []),
                   task.settings.window.handover_exclusion)


def run_episode(task: Task, laps: int, *, params=None, perturbation=None, noise: bool = False,
                seed: int = 0, progress: bool = False, max_time: float | None = None,
                settings=None, record_frames: bool = False, library: Path | None = None,
                command_line: Sequence[str] | None = None, driver=None,
                reference: str = "table", controller: str = "planner",
                start: str = "rest", sensing: str | None = None,
                estimator=None) -> Episode:
    """:func:`run` on a new environment of ``task`` with the project's controller
    ``controller`` (``library``, ``reference`` for the planner), or with ``driver`` (a
    :class:`~mjdrift.control.controllers.Driver`, recorded under the ``controller`` name);
    ``sensing`` a profile name, ``estimator`` the sensor's estimator factory (default: the
    project's)."""
    from mjdrift.control.controllers import DriverController, make
    from mjdrift.control.environment import make_environment
    from mjdrift.sim.physics import Perturbation

    perturbation = perturbation if perturbation is not None else Perturbation()
    env = make_environment(task, perturbation, noise=noise, seed=seed, params=params,
                           settings=settings, start=start, sensing=sensing,
                           estimator=estimator)
    if driver is not None:
        ctl = DriverController(controller, lambda *_: driver, {"controller": controller})
    else:
        ctl = make(controller, library=library, reference=reference)
    return run(env, ctl, laps=laps, max_time=max_time, progress=progress,
               record_frames=record_frames, command_line=command_line)
