"""The closed loop: a driver steers the simulated car through a task; the run is logged and
summarised.

A *driver* (:mod:`mjdrift.driver`) maps the state it sees to a command and says what it is
doing. :class:`SingleCircleDriver` covers one-circle
tasks (entry manoeuvre, then sustained drift); consecutive drift over several circles is driven
by the primitive planner (:class:`mjdrift.planner.PlannerDriver`), which needs a calibrated
primitive library, or by a baseline (:mod:`mjdrift.baselines`); :func:`make_driver` picks the
right one.

The log holds the *true* state (what the metrics judge), even when the driver sees a noisy
estimate. Errors are against the circle targeted at each sample.
"""

from __future__ import annotations

import csv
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

from mjdrift.control.entry import EntryError, EntryManoeuvre
from mjdrift.control.settle import SettleMonitor
from mjdrift.driver import Driver, ModeEvent
from mjdrift.files import file_sha256, json_ready, package_version
from mjdrift.geometry import drift_errors_many, wrap_angle
from mjdrift.metrics import MetricsConfig, load_metrics_config, summarize
from mjdrift.params import Params, load_params
from mjdrift.sim import Perturbation, SimulationError, Simulator
from mjdrift.tasks import Task

NOMINAL = Perturbation()  # frozen: safe to share as a default
# What drives several circles: the primitive planner or a baseline (mjdrift.baselines).
CONTROLLERS = ("planner", "no_planner", "model_inversion")

# Columns of log.csv, in order, with units (the README line of the file).
LOG_COLUMNS = {
    "t": "s", "x": "m", "y": "m", "psi": "rad", "r": "rad/s", "beta": "rad", "V": "m/s",
    "delta": "rad", "omega": "rad/s", "mode": "entry|sustained|inertia",
    "target": "index into task circles", "e_slip": "rad", "e_pos": "m", "e_dir": "rad",
    "lap": "lap in progress, 0 = not counted yet",
}


class SingleCircleDriver:
    """Entry manoeuvre, then sustained drift on the task's only circle.

    ``mode`` is "entry" until the entry has *settled* (:class:`SettleMonitor`: the errors the
    driver sees, low-pass filtered with time constant ``settle_filter`` s, inside the
    ``[settle]`` thresholds for ``hold`` s on end). The switch labels the run (it starts lap
    counting and the settled window); the command is the same.
    """

    def __init__(self, task: Task, params: Params, wheel_radius: float,
                 settle_filter: float = 0.0):
        if len(task.circles) != 1:
            raise ValueError(f"{task.name}: SingleCircleDriver drives one circle, the task "
                             f"has {len(task.circles)}")
        self.circle = task.circles[0]
        self.settle = params.settle
        self.monitor = SettleMonitor(self.circle, task.beta_ref_of(0), params.settle,
                                     params.sim.control_dt, settle_filter)
        self.entry = EntryManoeuvre.for_task(task, params, wheel_radius)
        self.sustained = self.entry.sustained
        self.mode = "entry"
        self.target_index = 0
        self.events = [ModeEvent(0.0, "entry", 0, "start: run-up from rest")]
        self._phase = self.entry.phase

    def __call__(self, state: np.ndarray, t: float) -> tuple[float, float]:
        if self.mode == "sustained":
            return self.sustained(state)
        command = self.entry(state, t)
        if self.entry.phase != self._phase:
            self._phase = self.entry.phase
            self.events.append(ModeEvent(t, "entry", 0, f"entry phase {self._phase}"))
        if self._phase == "drift" and self.monitor.update(state, t):
            self.mode = "sustained"
            self.events.append(ModeEvent(
                t, "sustained", 0, f"entry settled (inside [settle] for {self.settle.hold:g} s)"))
        return command


def load_primitive_set(library: Path | None = None, reference: str = "online"):
    """The calibrated (real) primitives of ``library`` (default: the shipped ``primitives/``)
    for the planner; raises :class:`~mjdrift.primitives.library.LibraryError` naming the fix."""
    from mjdrift.datadriven.reference import PrimitiveSet
    from mjdrift.primitives.library import DEFAULT_DIR, load_library

    library = Path(library) if library is not None else DEFAULT_DIR
    table = None
    if reference == "table":
        from mjdrift.datadriven.table import load_table

        table = load_table(library / "table", library)
    return PrimitiveSet.from_library(load_library(library, kind="real"), reference, table=table)


def make_driver(task: Task, params: Params, wheel_radius: float,
                library: Path | None = None, settle_filter: float = 0.0,
                reference: str = "online", controller: str = "planner") -> Driver:
    """The driver for ``task``: entry + sustained drift for one circle, the primitive planner
    (with the real primitives of ``library``, averaged by ``reference``) for several.

    ``controller`` (one of :data:`CONTROLLERS`) other than "planner" picks a baseline of
    :mod:`mjdrift.baselines` instead, for any number of circles. ``settle_filter`` (s) is the
    time constant of the errors judged by the settle tests.
    """
    if controller not in CONTROLLERS:
        raise ValueError(f"unknown controller {controller!r} (known: {', '.join(CONTROLLERS)})")
    if controller != "planner":
        from mjdrift.baselines import make_baseline_driver

        return make_baseline_driver(controller, task, params, wheel_radius, settle_filter)
    if len(task.circles) == 1:
        return SingleCircleDriver(task, params, wheel_radius, settle_filter)
    from mjdrift.control.tracking import load_tracking_gains
    from mjdrift.planner import PlannerDriver

    return PlannerDriver(task, params, wheel_radius, load_primitive_set(library, reference),
                         load_tracking_gains(), settle_filter)


class LapCounter:
    """Counts laps once started (when the entry has settled).

    One circle: the car's bearing around the centre, accumulated in the circle's direction;
    one lap per 2 pi. Several circles: one lap per pass through the list, i.e. each time the
    target comes back from the last circle to the first.
    """

    def __init__(self, task: Task):
        self.task = task
        self._circles = len(task.circles)
        self.started = False
        self.completed = 0
        self.angle = 0.0  # rad travelled around the circle since the start (single circle)
        self._bearing = 0.0
        self._target = 0

    def update(self, x: float, y: float, target: int) -> bool:
        """Feed one sample (true position in m, current target); True when a lap was just
        completed."""
        if self._circles > 1:
            done = self.started and self._target == self._circles - 1 and target == 0
            self._target = target
            self.started = True
            self.completed += done
            return done
        c = self.task.circles[0]
        bearing = math.atan2(y - c.center[1], x - c.center[0])
        if not self.started:
            self.started, self._bearing = True, bearing
            return False
        self.angle += c.yaw_rate_sign * wrap_angle(bearing - self._bearing)
        self._bearing = bearing
        if self.angle >= 2.0 * math.pi * (self.completed + 1):
            self.completed += 1
            return True
        return False


@dataclass
class EpisodeResult:
    """One closed-loop run: log columns (see :data:`LOG_COLUMNS`), driver events, summary,
    and the MuJoCo qpos at the video rate (``frames`` rows at ``frame_times`` s) for
    rendering without a second simulation."""

    task: Task
    log: dict[str, np.ndarray]
    events: list[ModeEvent]
    summary: dict[str, Any]
    model: mujoco.MjModel
    frame_times: np.ndarray = field(default_factory=lambda: np.zeros(0))
    frames: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    references: list = field(default_factory=list)  # the planner's tracked primitives

    def write_summary(self, path: str | Path) -> None:
        """summary.json (null for missing or non-finite numbers)."""
        text = json.dumps(json_ready(self.summary), indent=2, allow_nan=False)
        Path(path).write_text(text + "\n")

    def write_log(self, path: str | Path) -> None:
        """log.csv: a '#' line with the units of every column, a header, one row per step."""
        units = "; ".join(f"{k} [{u}]" for k, u in LOG_COLUMNS.items())
        with Path(path).open("w", newline="") as fh:
            fh.write(f"# world frame, CoM, true state; {units}\n")
            writer = csv.writer(fh)
            writer.writerow(LOG_COLUMNS)
            cols = [self.log[k] for k in LOG_COLUMNS]
            for row in zip(*cols, strict=True):
                writer.writerow([v if isinstance(v, str | np.str_ | int | np.integer)
                                 else f"{float(v):.6g}" for v in row])


def run_config(task: Task, laps: int, params: Params, settings: MetricsConfig,
               perturbation: Perturbation, noise: bool, seed: int, max_time: float,
               library: Path | None, command_line: Sequence[str] | None) -> dict[str, Any]:
    """Everything needed to reproduce a run (JSON-ready)."""
    delay = perturbation.delay
    return {
        "task": task.to_dict(),
        "laps": laps,
        "friction_scale": perturbation.friction_scale,
        "delay_override_s": delay,
        "actuator_delay_s": {"steering": params.steering.delay if delay is None else delay,
                             "drive": params.drive.delay if delay is None else delay},
        "noise": noise,
        "seed": seed,
        "max_time_s": max_time,
        "library": str(library) if library is not None else None,
        "params_file": params.source,
        "params_sha256": file_sha256(params.source),
        # The values actually used: a Params changed in memory keeps its file's name.
        "params": dataclasses.asdict(params),
        "metrics_file": settings.source,
        "metrics_sha256": file_sha256(settings.source),
        "mjdrift_version": package_version("mjdrift"),
        "mujoco_version": mujoco.__version__,
        "python": platform.python_version(),
        "command_line": list(command_line) if command_line is not None else None,
    }


def run_episode(
    task: Task,
    laps: int,
    *,
    params: Params | None = None,
    perturbation: Perturbation = NOMINAL,
    noise: bool = False,
    seed: int = 0,
    progress: bool = True,
    max_time: float | None = None,
    settings: MetricsConfig | None = None,
    record_frames: bool = False,
    library: Path | None = None,
    command_line: Sequence[str] | None = None,
    driver: Driver | None = None,
    reference: str = "online",
    controller: str = "planner",
) -> EpisodeResult:
    """Drive ``task`` for ``laps`` laps from its start pose at rest.

    Stops after ``laps`` laps, on a :class:`SimulationError` or :class:`EntryError` (recorded
    as the summary's ``failure``), or at ``max_time`` s (default from ``metrics.toml``
    [episode]). ``record_frames`` logs qpos at the video rate. ``driver`` overrides
    :func:`make_driver` (the planner for several circles, with ``library`` and ``reference``,
    or the baseline ``controller``; the name is recorded in the summary's config).
    """
    if isinstance(laps, bool) or not isinstance(laps, int) or laps < 1:
        raise ValueError(f"laps must be a whole number >= 1, got {laps!r}")
    if controller not in CONTROLLERS:
        raise ValueError(f"unknown controller {controller!r} (known: {', '.join(CONTROLLERS)})")
    params = params if params is not None else load_params()
    settings = settings if settings is not None else load_metrics_config()
    if max_time is None:
        max_time = settings.episode.max_time(laps, len(task.circles))
    if not (math.isfinite(max_time) and max_time > 0):
        raise ValueError(f"max_time must be a positive number of seconds, got {max_time!r}")
    sim = Simulator(params, perturbation, noise=noise, seed=seed)
    if driver is None:
        driver = make_driver(task, params, sim.wheel_radius, library,
                             settings.window.settle_filter, reference, controller)
    config = run_config(task, laps, params, settings, perturbation, noise, seed, max_time,
                        library, command_line)
    config["controller"] = controller

    # Per-step records in lists, made arrays after the run (an append is a fraction of a
    # numpy item write; the loop runs between physics calls, so its every operation counts
    # against the real-time factor). Every state is a new array: the list keeps them.
    states: list[np.ndarray] = []
    times: list[float] = []
    deltas: list[float] = []
    omegas: list[float] = []
    modes: list[str] = []
    targets: list[int] = []
    lap_col: list[int] = []
    frame_dt = 1.0 / settings.video.fps
    frame_times: list[float] = []
    frames: list[np.ndarray] = []
    counter = LapCounter(task)
    failure: str | None = None
    data = sim.physics.data
    advance = sim.advance

    true = sim.reset(task.start)
    wall0 = time.perf_counter()
    bar = tqdm(total=round(max_time, 1), unit="s", desc=task.name, leave=False,
               disable=None if progress else True,
               bar_format="{desc}: {n:.1f}/{total:.0f} s sim [{elapsed}<{remaining}]{postfix}")
    shown = 0.0
    k = 0
    try:
        while True:
            t = data.time
            if record_frames and t >= len(frames) * frame_dt - 1e-9:
                frame_times.append(t)
                frames.append(data.qpos.copy())
            try:
                delta, omega = driver(sim.measured, t)
            except EntryError as exc:
                failure = f"entry failed: {exc}"
                break
            mode, target = driver.mode, driver.target_index
            times.append(t)
            states.append(true)
            deltas.append(delta)
            omegas.append(omega)
            modes.append(mode)
            targets.append(target)
            done = False
            if mode != "entry" or counter.started:
                done = counter.update(true[0], true[1], target)
            # The sample that closes a lap belongs to that lap, not to the next one.
            lap = counter.completed + (not done) if counter.started else 0
            lap_col.append(lap)
            k += 1
            # The last lap ends as the final inertia drift starts: run on until its hand-over
            # has been judged, so every transition of the run has an outcome.
            if counter.completed >= laps and not getattr(driver, "busy", False):
                break
            if t >= max_time - 1e-9:
                where = (f"after {counter.completed} of {laps} laps" if counter.started
                         else "before the entry settled")
                failure = f"time limit {max_time:g} s reached {where}"
                break
            try:
                true = advance(delta, omega)
            except SimulationError as exc:
                failure = f"simulation failed ({exc.kind}): {exc}"
                break
            if t - shown >= 0.5:
                bar.update(round(t - shown, 2))
                shown = t
                bar.set_postfix_str(f"{driver.mode}, lap {lap}/{laps}" if lap else driver.mode)
    finally:
        bar.close()
    wall = time.perf_counter() - wall0

    commands = np.column_stack([np.array(deltas, dtype=float), np.array(omegas, dtype=float)])
    log = _build_log(task, np.array(times, dtype=float),
                     np.array(states, dtype=float).reshape(k, 6), commands, modes,
                     np.array(targets, dtype=int), np.array(lap_col, dtype=int))
    summary = summarize(log, task=task.name, laps_requested=laps,
                        laps_completed=counter.completed, failure=failure, wall_time=wall,
                        config=config, settings=settings)
    summary["events"] = [dataclasses.asdict(e) for e in driver.events]
    summary["confined"] = confinement(task, log)
    transitions = getattr(driver, "transitions", None)
    if transitions is not None:
        # Succeeded = the drift on the next circle settled afterwards (planner's judgement),
        # not merely handed over.
        summary["transitions"] = transitions
        summary["transitions_succeeded"] = sum(1 for tr in transitions if tr.get("settled"))
        if controller == "planner":
            summary["config"]["reference"] = reference
    qpos = np.array(frames) if frames else np.zeros((0, sim.model.nq))
    return EpisodeResult(task, log, list(driver.events), summary, sim.model,
                         np.array(frame_times), qpos, list(getattr(driver, "references", [])))


def confinement(task: Task, log: dict[str, np.ndarray], box_margin: float = 0.5) -> dict:
    """Does the path stay in the task's space? The paper's "confined space": inside the
    circles' bounding box grown by ``box_margin`` (m), and, outside the entry, how far (m) the
    car ever is from the nearest target circle."""
    x, y = np.asarray(log["x"], float), np.asarray(log["y"], float)
    xmin, ymin, xmax, ymax = task.bounding_box(box_margin)
    in_box = (x >= xmin) & (x <= xmax) & (y >= ymin) & (y <= ymax)
    after = np.asarray(log["mode"]) != "entry"
    centres = np.array([c.center for c in task.circles])
    if after.any():
        d = np.hypot(x[after, None] - centres[None, :, 0], y[after, None] - centres[None, :, 1])
        far = float(np.max(np.min(np.abs(d - task.radius), axis=1)))
    else:
        far = None
    return {"box_margin_m": box_margin, "within_box": bool(np.all(in_box)),
            "within_box_after_entry": bool(np.all(in_box[after])),
            "max_distance_to_circles_m": far}


def _build_log(task: Task, t: np.ndarray, states: np.ndarray, commands: np.ndarray,
               modes: list[str], targets: np.ndarray, laps: np.ndarray) -> dict[str, np.ndarray]:
    """Log columns from the raw per-step arrays (true full states, commands, driver output)."""
    x, y, psi, xdot, ydot, psidot = states.T
    beta = np.asarray(wrap_angle(np.arctan2(ydot, xdot) - psi)) if t.size else np.zeros(0)
    centres = np.array([c.center for c in task.circles]).reshape(-1, 2)[targets]
    beta_ref = np.array([task.beta_ref_of(i) for i in range(len(task.circles))])[targets]
    if t.size:
        e_slip, e_pos, e_dir = drift_errors_many(x, y, psi, beta, centres[:, 0], centres[:, 1],
                                                 task.radius, beta_ref)
    else:
        e_slip = e_pos = e_dir = np.zeros(0)
    return {
        "t": t, "x": x, "y": y, "psi": psi, "r": psidot, "beta": beta,
        "V": np.hypot(xdot, ydot), "delta": commands[:, 0], "omega": commands[:, 1],
        "mode": np.array(modes, dtype=str), "target": targets,
        "e_slip": np.atleast_1d(e_slip), "e_pos": np.atleast_1d(e_pos),
        "e_dir": np.atleast_1d(e_dir), "lap": laps,
    }
