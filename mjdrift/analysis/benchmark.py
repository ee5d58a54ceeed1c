"""Throughput measurements of the platform, all in one process so the ratios are fair.

Numbers are wall-clock rates on whatever machine runs them; compare ratios measured in the
same run, not absolute figures across machines.

What :func:`run_benchmarks` measures (keys of the JSON written by ``scripts/benchmark.py``):

- ``mj_step_per_s``: raw ``mj_step`` of the scene in a steady drift (constant controls), the
  best rate seen in the run (measured at the start and after the closed loops, so that a
  machine loaded by other processes gives conservative ratios);
- ``control_steps_per_s`` / ``control_vs_raw``: :meth:`Simulator.step` (one control period
  with its health checks) against that; ``sustained_drift_*``: the sustained-drift
  controller in the loop (``sustained_controller_us`` per call);
- ``closed_loop_rtf``: simulated seconds per wall-clock second of a full figure-8 run through
  :func:`mjdrift.analysis.runner.run_episode` (entry, planner, controllers, physics, logging,
  summary) with the planner's reference method (default "table", the real-time one), and
  ``closed_loop_vs_raw``: its physics steps per second over the raw rate; ``closed_loop``
  has the details (per-mode control-step statistics, the time spent building references at
  the switches, a breakdown of the wall time, ``setup_s``: the simulator's construction
  inside the run, cold as in a fresh process and cached as in these runs),
  ``closed_loop_table`` the same run with the lookup table when the headline run used another
  reference;
- ``control_step_us``: median, p99, max, mean and count over 1 ms of the driver call
  (planner + controllers) of every step of that run; with a sensing profile (``sensing``),
  ``estimator_step_us`` the same of the state estimator's step (its prediction, latency
  replay and fusion: the rest of the 100 Hz budget the sensing takes);
- ``weights_us``, ``predict_us``: :meth:`WeightSolver.solve` and :meth:`PrimitiveSet.predict`
  (median) on the queries the planner made in that run; ``table_query_us``:
  :meth:`LookupTable.query` on the same states; ``online_barycenter_ms``: median and max of
  :meth:`PrimitiveSet.reference` by the "online" method at that run's switches (after a
  warm-up call: numba compiles on the first one, ``online_barycenter_first_call_ms``);
- ``profile`` (and ``profile_table``): where the time of one closed-loop run goes (cProfile;
  its fixed cost per Python call inflates Python-heavy code, so read the shares, and the
  unprofiled figures above for absolute times);
- ``calibration_s`` (only when asked: it takes many minutes): the offline pipeline;
- ``targets``: issue 7's targets against the measured figures; ``closed_loop_vs_raw`` has its
  ``ceiling``, ``control_vs_raw`` (the environment alone, stepped with constant controls).
"""

from __future__ import annotations

import cProfile
import math
import os
import platform
import pstats
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from mjdrift.control.sustained import SustainedDriftController
from mjdrift.geometry import Circle
from mjdrift.params import Params, load_params
from mjdrift.sim.simulator import Simulator

Say = Callable[[str], None]


def _quiet(_: str) -> None:
    pass


def _best_rate(fn, count: int, repeats: int) -> float:
    """Best-of-``repeats`` rate (calls of the unit per second) of ``fn()`` doing ``count``."""
    best = math.inf
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return count / best


def _stats_us(ns: np.ndarray | list[int], threshold_us: float = 1000.0) -> dict[str, Any]:
    """Median, p99, max, mean (us) and the count above ``threshold_us`` of durations in ns."""
    a = np.asarray(ns, dtype=float) / 1e3
    if a.size == 0:
        return {"count": 0, "median": None, "p99": None, "max": None, "mean": None,
                "over_1ms": 0}
    return {"count": int(a.size), "median": float(np.median(a)),
            "p99": float(np.percentile(a, 99)), "max": float(a.max()), "mean": float(a.mean()),
            "over_1ms": int(np.sum(a > threshold_us))}


# Every measurement starts from the same counter-clockwise drift on a 1 m circle, because the
# cost of a physics step depends on the contact state (sliding tyres cost more solver work).
DRIFT_POSE = (1.0, 0.0, math.pi / 2 + 1.0)  # m, m, rad: beta = -1 rad, velocity along +y
DRIFT_VELOCITY = (0.0, 1.9, 1.9)  # m/s, m/s, rad/s
DRIFT_COMMAND = (0.15, 83.0)  # rad, rad/s: about the steady inputs of that drift


def _start_drift(sim: Simulator) -> None:
    sim.reset(DRIFT_POSE, DRIFT_VELOCITY, wheel_speed=DRIFT_COMMAND[1], command=DRIFT_COMMAND)


def mj_step_rate(sim: Simulator, steps: int = 20000, repeats: int = 3) -> float:
    """Raw ``mj_step`` per second of the scene in a drift with constant controls."""
    model, data = sim.model, sim.data

    def run():
        _start_drift(sim)
        mujoco.mj_step(model, data, nstep=steps)

    return _best_rate(run, steps, repeats)


def control_step_rate(sim: Simulator, steps: int = 2000, repeats: int = 3) -> float:
    """``Simulator.step`` (one control period, with health checks) per second, same drift."""

    def run():
        _start_drift(sim)
        for _ in range(steps):
            sim.step(*DRIFT_COMMAND)

    return _best_rate(run, steps, repeats)


def sustained_drift_rate(sim: Simulator, params: Params, steps: int = 2000,
                         repeats: int = 3) -> tuple[float, float]:
    """Closed-loop sustained drift: control steps per second and the controller's share."""
    circle = Circle((0.0, 0.0), 1.0, "ccw")
    ctl = SustainedDriftController(params, circle, 1.0, sim.wheel_radius)
    best, ctl_time = math.inf, 0.0
    for _ in range(repeats):
        _start_drift(sim)
        ctl.reset()
        spent = 0.0
        start = time.perf_counter()
        for _ in range(steps):
            t0 = time.perf_counter()
            cmd = ctl(sim.measured)
            spent += time.perf_counter() - t0
            sim.step(*cmd)
        elapsed = time.perf_counter() - start
        if elapsed < best:
            best, ctl_time = elapsed, spent
    return steps / best, ctl_time / steps


# --- the closed loop -------------------------------------------------------------------------

_clock_ns = time.perf_counter_ns


class TimedDriver:
    """Wraps a driver (:class:`mjdrift.control.controllers.Driver`) and records the wall time
    (ns) of every call and the mode it was made in; everything else is the wrapped driver's.

    A planner's primitive set (``driver.primitives``) is instrumented too: the queries of
    ``predict`` are recorded (``queries``: (direction, reduced state)) and the calls of
    ``reference`` timed (``reference_ns``)."""

    def __init__(self, driver):
        self._driver = driver
        self.durations: list[int] = []
        self.call_modes: list[str] = []
        self.queries: list[tuple[str, np.ndarray]] = []
        self.reference_ns: list[int] = []
        self.mode = driver.mode
        self.target_index = driver.target_index
        prims = getattr(driver, "primitives", None)
        if prims is not None and hasattr(prims, "predict") and hasattr(prims, "reference"):
            predict, reference = prims.predict, prims.reference
            queries, reference_ns = self.queries, self.reference_ns

            def recorded_predict(direction, state):
                queries.append((direction, np.array(state, dtype=float)))
                return predict(direction, state)

            def timed_reference(*args, **kwargs):
                t0 = time.perf_counter_ns()
                out = reference(*args, **kwargs)
                reference_ns.append(time.perf_counter_ns() - t0)
                return out

            # Instance attributes shadow the methods of this (per-run) primitive set only.
            prims.predict, prims.reference = recorded_predict, timed_reference

    def __call__(self, state, t):
        # Runs every control step inside the timed loop: as little as recording can be (the
        # mode before the call is the one mirrored after the previous call).
        driver = self._driver
        self.call_modes.append(self.mode)
        t0 = _clock_ns()
        command = driver(state, t)
        self.durations.append(_clock_ns() - t0)
        self.mode = driver.mode
        self.target_index = driver.target_index
        return command

    def __getattr__(self, name):  # events, busy, transitions, references, ...
        return getattr(self._driver, name)


def _make_driver(task, params: Params, reference: str, library: Path | None,
                 adapt: bool = False):
    from mjdrift.control.controllers import make_driver
    from mjdrift.run_settings import load_metrics_config

    settle_filter = load_metrics_config().window.settle_filter
    wheel_radius = Simulator(params).wheel_radius
    driver = make_driver(task, params, wheel_radius, library, settle_filter, reference)
    if adapt and len(task.circles) > 1:  # mjdrift run --adapt's adapter, a new overlay
        from mjdrift.control.adaptation import attach
        from mjdrift.primitives.library import DEFAULT_DIR

        attach(driver, library if library is not None else DEFAULT_DIR)
    return driver


class TimedEstimator:
    """Wraps a state estimator (:class:`mjdrift.sim.estimation.Estimator`) and records the
    wall time (ns) of every :meth:`step` into ``durations``."""

    def __init__(self, estimator, durations: list[int]):
        self._estimator, self.durations = estimator, durations

    def reset(self, state, command) -> None:
        self._estimator.reset(state, command)

    def send(self, command) -> None:
        self._estimator.send(command)

    def step(self, frame, age, imu):
        t0 = time.perf_counter_ns()
        out = self._estimator.step(frame, age, imu)
        self.durations.append(time.perf_counter_ns() - t0)
        return out

    @property
    def covariance(self):
        return self._estimator.covariance


def timed_estimator_factory(params: Params, durations: list[int]):
    """The project's estimator factory for ``params``, each estimator wrapped by
    :class:`TimedEstimator` recording into ``durations``."""
    from mjdrift.control.estimator import model_estimator_factory
    from mjdrift.sim.estimation import PoseFilterEstimator

    inner = model_estimator_factory(params) if params.estimation.model_based else \
        (lambda capture, dt, physics: PoseFilterEstimator(params.estimation, dt, capture))
    return lambda capture, dt, physics: TimedEstimator(inner(capture, dt, physics), durations)


def _timed_run(task, laps: int, params: Params, reference: str, library: Path | None,
               max_time: float | None, instrumented: bool = True, sensing: str | None = None,
               adapt: bool = False):
    """One run through :func:`run_episode`: (result, driver, wall s). ``instrumented`` wraps
    the driver in a :class:`TimedDriver` (and under ``sensing`` the estimator in a
    :class:`TimedEstimator`, its durations in ``driver.estimator_ns``); otherwise the run is
    exactly what a user runs."""
    from mjdrift.analysis.runner import run_episode

    driver = _make_driver(task, params, reference, library, adapt)
    estimator = None
    if instrumented:
        driver = TimedDriver(driver)
        if sensing is not None:
            driver.estimator_ns = []
            estimator = timed_estimator_factory(params, driver.estimator_ns)
    start = time.perf_counter()
    result = run_episode(task, laps, params=params, progress=False, driver=driver,
                         max_time=max_time, reference=reference, sensing=sensing,
                         estimator=estimator)
    return result, driver, time.perf_counter() - start


def closed_loop(params: Params | None = None, laps: int = 2, *, task_name: str = "figure8",
                reference: str = "table", library: Path | None = None,
                max_time: float | None = None, raw_rate: float | None = None,
                repeats: int = 1, replay: bool = True,
                paired_raw: Simulator | None = None,
                paired_raw_steps: int = 20000, sensing: str | None = None,
                adapt: bool = False) -> dict[str, Any]:
    """Timed closed-loop run of ``task_name`` through :func:`run_episode`: the fastest of
    ``repeats`` runs (all identical: the simulation is deterministic), with the wall times of
    all of them in ``all_wall_s``.

    The driver (with its primitive library, loaded beforehand: not part of the run) of the
    first run is wrapped by :class:`TimedDriver` (the per-step figures: ``control_step_us``,
    ``driver_s``, ``reference_s``, ...); the other repeats run the bare driver, as a user
    does, and the fastest of all gives the wall times (the recording adds under a microsecond
    per step). ``rtf`` is simulated
    seconds per wall second of the whole ``run_episode`` call (simulator set-up, loop, log and
    summary; the set-up reuses the platform the driver's construction built, as every run but
    the first of a process does: ``setup_s`` has both costs); ``loop_rtf`` of its control loop
    only; ``loop_rtf_without_reference`` of the loop
    minus the time spent building the references at the switches
    (``PrimitiveSet.reference``, ``reference_s``). With ``raw_rate`` (mj_step/s measured in the
    same process), ``vs_raw`` is the closed loop's physics steps per second over it, and
    ``breakdown_s`` splits the loop's wall time into driver, physics (steps / raw rate) and the
    rest (``Simulator.step`` overhead, logging, and physics slower than the raw drift's).
    With ``replay``, :func:`physics_replay` times the physics of the same trajectory alone,
    which splits the loop into physics and ``stack`` (everything else) exactly. ``sensing``
    runs it under that sensing profile (``estimator_step_us``; default: the true state).

    With ``paired_raw`` (a :class:`Simulator`), every repeat is bracketed by its own raw rate
    (``paired_raw_steps`` mj_steps just before it) and physics replay (just after it), so the
    ratios of each repeat are measured under the same load; ``paired`` lists them with their
    medians (other processes on a shared machine move single figures by tens of percent)."""
    from mjdrift.tasks import load_task

    params = params if params is not None else load_params()
    task = load_task(task_name)
    runs, pairs = _repeated_runs(task, laps, params, reference, library, max_time, repeats,
                                 paired_raw, paired_raw_steps, sensing, adapt)
    driver = runs[0][1]
    result, _, wall = min(runs, key=lambda r: r[2])
    out = _loop_figures(result, driver, wall, params, task_name, laps, reference)
    if sensing is not None:
        out["sensing"] = sensing
        out["estimator_step_us"] = _stats_us(np.array(driver.estimator_ns, dtype=float))
    out["all_wall_s"] = [float(r[2]) for r in runs]
    if adapt:
        out["adapt"] = True
    out["setup_s"] = setup_timing(params)
    rest = out["loop_wall_s"] - out["reference_s"]
    out["loop_rtf_without_reference"] = out["sim_s"] / rest if rest > 0 else None
    if replay:
        out["physics_replay"] = physics_replay(result, params)
    if pairs:
        out["paired"] = _paired_ratios(pairs, params)
    if raw_rate:
        add_raw_ratios(out, raw_rate)
    out["_result"] = result  # for the data-driven measurements; dropped from the JSON
    out["_driver"] = driver
    return out


def _repeated_runs(task, laps: int, params: Params, reference: str, library: Path | None,
                   max_time: float | None, repeats: int, paired_raw: Simulator | None,
                   paired_raw_steps: int, sensing: str | None = None,
                   adapt: bool = False) -> tuple[list, list]:
    """(the runs of :func:`_timed_run`, and with ``paired_raw`` each run bracketed as
    (raw mj_step/s just before, the run, its physics replay just after))."""
    runs, pairs = [], []
    for _ in range(max(1, repeats)):
        raw_i = mj_step_rate(paired_raw, paired_raw_steps, 1) if paired_raw is not None \
            else None
        # The first run times every driver call; the others run the bare driver, so the
        # fastest wall time is of the run as a user runs it, without the recording.
        run = _timed_run(task, laps, params, reference, library, max_time,
                         instrumented=not runs, sensing=sensing, adapt=adapt)
        runs.append(run)
        if paired_raw is not None:
            pairs.append((raw_i, run, physics_replay(run[0], params, 1)))
    return runs, pairs


def _loop_figures(result, driver, wall: float, params: Params, task_name: str, laps: int,
                  reference: str) -> dict[str, Any]:
    """The figures of the fastest run (``wall``: its s) and of the instrumented ``driver``
    (control step us by mode, reference and predict calls), up to ``predict_calls``."""
    summary = result.summary
    sim_s = float(summary["sim_time_s"])
    loop_wall = float(summary["wall_time_s"])
    physics_steps = int(round(sim_s / params.sim.physics_dt))
    durations = np.array(driver.durations, dtype=float)
    modes = np.array(driver.call_modes)
    return {
        "task": task_name, "laps": laps, "reference": reference,
        "laps_completed": summary["laps_completed"], "failure": summary["failure"],
        "bounded": summary["bounded"],
        "transitions": len(summary.get("transitions", [])),
        "sim_s": sim_s, "wall_s": wall, "loop_wall_s": loop_wall,
        "control_steps": int(durations.size), "physics_steps": physics_steps,
        "rtf": sim_s / wall, "loop_rtf": sim_s / loop_wall,
        "physics_steps_per_s": physics_steps / wall,
        "control_step_us": _stats_us(durations),
        "control_step_us_by_mode": {m: _stats_us(durations[modes == m])
                                    for m in ("entry", "sustained", "inertia")},
        "driver_s": float(durations.sum() / 1e9),
        "reference_calls": len(driver.reference_ns),
        "reference_s": float(sum(driver.reference_ns) / 1e9),
        "predict_calls": len(driver.queries),
    }


def _paired_ratios(pairs: list, params: Params) -> dict[str, Any]:
    """Each repeat's ratios against its own raw rate (closed loop and physics replay over
    raw, the stack's time over the physics'), with their medians."""
    vs, shares, phys = [], [], []
    for raw_i, (res_i, _, wall_i), rep_i in pairs:
        steps_i = int(round(float(res_i.summary["sim_time_s"]) / params.sim.physics_dt))
        loop_i = float(res_i.summary["wall_time_s"])
        vs.append(steps_i / wall_i / raw_i)
        phys.append(rep_i["steps_per_s"] / raw_i)
        shares.append((loop_i - rep_i["s"]) / rep_i["s"])
    return {
        "raw_per_s": [p[0] for p in pairs], "vs_raw": vs, "physics_vs_raw": phys,
        "stack_share_of_physics": shares, "vs_raw_median": float(np.median(vs)),
        "physics_vs_raw_median": float(np.median(phys)),
        "stack_share_of_physics_median": float(np.median(shares)),
    }


def setup_timing(params: Params, repeats: int = 3) -> dict[str, float]:
    """Wall time (s) of building a :class:`Simulator` (compiled and settled model): ``cold``
    as the first run of a process pays it, ``cached`` as every later run on the same platform
    does (the platform is built once per process, :func:`mjdrift.sim.physics.settled_platform`); the
    best of ``repeats`` each. The closed-loop runs above are of the cached kind (the driver's
    construction builds the platform first)."""
    from mjdrift.sim import physics as physics_module

    def best(fn) -> float:
        out = math.inf
        for _ in range(max(1, repeats)):
            start = time.perf_counter()
            fn()
            out = min(out, time.perf_counter() - start)
        return out

    def cold() -> None:
        physics_module.clear_platform_cache()
        Simulator(params)

    return {"cold": best(cold), "cached": best(lambda: Simulator(params))}


def physics_replay(result, params: Params, repeats: int = 3) -> dict[str, Any]:
    """The physics of a closed-loop run alone: the logged commands (clipped as
    :meth:`Simulator.step` clips them) replayed with raw ``mj_step`` from the same start, best
    of ``repeats``. MuJoCo is deterministic, so this is the same trajectory (``matches``: the
    final state equals the logged one) without planner, controllers, checks or logging: its
    cost is what the closed loop's physics costs, which differs from the raw drift's of
    ``mj_step_per_s`` (other contact states: the run-up from rest, the transitions)."""
    log = result.log
    sim = Simulator(params)
    model, data = sim.model, sim.data
    steer, drive = sim.physics.steering_id, sim.physics.drive_id
    substeps = params.sim.substeps
    commands = [sim._check_command(d, o) for d, o in
                zip(np.asarray(log["delta"])[:-1].tolist(),
                    np.asarray(log["omega"])[:-1].tolist(), strict=True)]
    best = math.inf
    for _ in range(max(1, repeats)):
        sim.reset(result.task.start)
        ctrl = data.ctrl
        start = time.perf_counter()
        for delta, omega in commands:
            ctrl[steer] = delta
            ctrl[drive] = omega
            mujoco.mj_step(model, data, substeps)  # as Simulator.advance calls it
        best = min(best, time.perf_counter() - start)
    end = sim.physics.full_state()
    logged = np.array([log[k][-1] for k in ("x", "y", "psi")])
    steps = len(commands) * substeps
    return {"s": best, "steps": steps, "steps_per_s": steps / best if best > 0 else None,
            "matches": bool(np.array_equal(end[:3], logged))}


def add_raw_ratios(out: dict[str, Any], raw_rate: float) -> dict[str, Any]:
    """(Re)compute the figures of a :func:`closed_loop` result that need the raw mj_step
    rate (per second, measured in the same process)."""
    physics = out["physics_steps"] / raw_rate
    loop_wall, driver = out["loop_wall_s"], out["driver_s"]
    out["raw_mj_step_per_s"] = raw_rate
    out["vs_raw"] = out["physics_steps_per_s"] / raw_rate
    out["loop_vs_raw"] = out["physics_steps"] / loop_wall / raw_rate
    out["breakdown_s"] = {
        "loop": loop_wall, "driver": driver, "of_which_reference": out["reference_s"],
        "physics_at_raw_rate": physics, "rest": loop_wall - driver - physics,
        "outside_loop": out["wall_s"] - loop_wall,
    }
    replay = out.get("physics_replay")
    if replay and replay.get("s"):
        # The same loop against the physics of its own trajectory.
        stack = loop_wall - replay["s"]
        out["physics_vs_raw"] = replay["steps_per_s"] / raw_rate
        out["breakdown_s"].update({"physics_replayed": replay["s"], "stack": stack,
                                   "stack_without_reference": stack - out["reference_s"]})
        out["stack_share_of_physics"] = stack / replay["s"]
        out["stack_without_reference_share_of_physics"] = \
            (stack - out["reference_s"]) / replay["s"]
    return out


def _label(key: tuple[str, int, str]) -> str:
    path, line, func = key
    if path == "~":  # built-ins
        return func
    for marker in ("site-packages/", "/mjdrift/", "/scripts/"):
        if marker in path:
            path = path.split(marker, 1)[1]
            if marker == "/mjdrift/":
                path = "mjdrift/" + path
            break
    return f"{path}:{line}({func})"


def _module(key: tuple[str, int, str]) -> str:
    path, _, func = key
    if path == "~":
        # Built-ins: name the C extension functions that matter.
        for name in ("mj_step", "mj_forward", "nnls", "cdist"):
            if name in func:
                return f"builtin {name}"
        return "builtin (other)"
    if "site-packages/" in path:
        return path.split("site-packages/", 1)[1].split("/", 1)[0]
    if "/mjdrift/" in path:
        return "mjdrift/" + path.split("/mjdrift/", 1)[1]
    return Path(path).name


def profile_closed_loop(params: Params | None = None, laps: int = 2, *,
                        task_name: str = "figure8", reference: str = "table",
                        library: Path | None = None, max_time: float | None = None,
                        top: int = 15) -> dict[str, Any]:
    """cProfile of one closed-loop run (driver construction excluded): the ``top`` functions
    by cumulative and by own time, and own time summed per module (file, or package for
    third-party code). ``share`` is of the profiled total."""
    from mjdrift.analysis.runner import run_episode
    from mjdrift.tasks import load_task

    params = params if params is not None else load_params()
    task = load_task(task_name)
    driver = _make_driver(task, params, reference, library)
    profiler = cProfile.Profile()
    start = time.perf_counter()
    profiler.enable()
    result = run_episode(task, laps, params=params, progress=False, driver=driver,
                         max_time=max_time, reference=reference)
    profiler.disable()
    wall = time.perf_counter() - start
    stats = pstats.Stats(profiler).stats  # key -> (primitive calls, calls, own, cum, callers)
    # Own times sum to the profiled total; the outermost cumulative time can exceed that sum
    # by the profiler's rounding, so the larger of the two is the denominator of the shares.
    total = max(sum(v[2] for v in stats.values()), max((v[3] for v in stats.values()),
                                                       default=0.0)) or 1.0

    def row(key, v, share_of):
        return {"function": _label(key), "calls": int(v[1]), "own_s": float(v[2]),
                "cum_s": float(v[3]), "share": float(v[share_of] / total)}

    by_own = sorted(stats.items(), key=lambda kv: kv[1][2], reverse=True)[:top]
    by_cum = sorted(stats.items(), key=lambda kv: kv[1][3], reverse=True)[:top]
    modules: dict[str, float] = {}
    for key, v in stats.items():
        modules[_module(key)] = modules.get(_module(key), 0.0) + v[2]
    by_module = sorted(modules.items(), key=lambda kv: kv[1], reverse=True)[:top]
    return {
        "task": task_name, "laps": laps, "reference": reference,
        "sim_s": float(result.summary["sim_time_s"]), "wall_s_profiled": wall,
        "total_own_s": float(total),
        "note": "cProfile adds a fixed cost per Python call, so Python-heavy code looks more "
                "expensive than it is; share = own_s (top_own, by_module) or cum_s (top_cum) "
                "over the profiled total",
        "top_own": [row(k, v, 2) for k, v in by_own],
        "top_cum": [row(k, v, 3) for k, v in by_cum],
        "by_module": [{"module": m, "own_s": float(s), "share": float(s / total)}
                      for m, s in by_module],
    }


# --- the data-driven pieces ------------------------------------------------------------------

def realistic_queries(result, max_queries: int | None = None) -> dict[str, np.ndarray]:
    """Reduced states (r, beta, V) the car had in sustained drift during ``result`` (an
    :class:`~mjdrift.analysis.runner.Episode`), per inertia-drift direction (from the targeted
    circle's sense), in time order."""
    log = result.log
    mode = np.asarray(log["mode"])
    targets = np.asarray(log["target"])
    states = np.column_stack([log["r"], log["beta"], log["V"]]).astype(float)
    out = {}
    for d, sense in (("ccw_to_cw", "ccw"), ("cw_to_ccw", "cw")):
        on = np.array([result.task.circles[i].direction == sense for i in targets], dtype=bool)
        q = states[(mode == "sustained") & on] if on.size else np.zeros((0, 3))
        if max_queries is not None:
            q = q[:max_queries]
        out[d] = q
    return out


def _time_calls(fn, queries: dict[str, np.ndarray], repeats: int) -> list[int]:
    ns = []
    for _ in range(repeats):
        for direction, states in queries.items():
            for p in states:
                t0 = time.perf_counter_ns()
                fn(direction, p)
                ns.append(time.perf_counter_ns() - t0)
    return ns


def _fallback_queries() -> dict[str, np.ndarray]:
    """Jittered states around the nominal drift, when no closed-loop log is at hand."""
    rng = np.random.default_rng(0)
    base = np.array([1.9, -1.0, 1.9])
    q = base + rng.normal(scale=0.05, size=(200, 3))
    return {"ccw_to_cw": q, "cw_to_ccw": q * [-1.0, -1.0, 1.0]}


def weights_timing(primitive_set, queries: dict[str, np.ndarray] | None = None,
                   repeats: int = 3) -> dict[str, Any]:
    """:meth:`WeightSolver.solve` (``weights_us``) and :meth:`PrimitiveSet.predict`
    (``predict_us``, what the planner calls every sustained step) on ``queries``, in time
    order (as the planner asks them)."""
    queries = queries if queries is not None and sum(map(len, queries.values())) \
        else _fallback_queries()
    solvers = primitive_set.solvers
    w = _time_calls(lambda d, p: solvers[d].solve(p), queries, repeats)
    pr = _time_calls(primitive_set.predict, queries, repeats)
    projected = sum(int(solvers[d].solve(p).projected) for d, s in queries.items() for p in s)
    n = sum(map(len, queries.values()))
    return {"weights_us": _stats_us(w), "predict_us": _stats_us(pr),
            "queries": n, "projected_share": projected / n if n else None}


def _usable_table(library: Path, allow_stale: bool = False):
    """(the table of ``library``, None) or (None, why not). A stale table (settings changed
    since its build) is refused unless ``allow_stale``: its averages are out of date, but a
    query or a closed loop through it costs the same."""
    from mjdrift.datadriven.table import TableError, load_table

    try:
        table = load_table(library / "table", library)
    except TableError as exc:
        return None, f"{library / 'table'}: {exc}"
    if table.stale and not allow_stale:
        return None, f"{library / 'table'} is stale ({', '.join(table.stale)})"
    return table, None


def table_timing(library: Path | None = None, queries: dict[str, np.ndarray] | None = None,
                 repeats: int = 3, points: int = 2, workers: int = 2,
                 say: Say = _quiet) -> dict[str, Any]:
    """:meth:`LookupTable.query` on ``queries``. Uses ``<library>/table`` when it loads and is
    up to date, else builds a ``points``-per-axis table of the library in a temporary
    directory (the query is index arithmetic, its cost does not depend on the grid size)."""
    from mjdrift.datadriven.table import TableConfig, TableError, build_table, load_table
    from mjdrift.primitives.library import DEFAULT_DIR, LibraryError

    library = Path(library) if library is not None else DEFAULT_DIR
    queries = queries if queries is not None and sum(map(len, queries.values())) \
        else _fallback_queries()
    table, why = _usable_table(library)
    with tempfile.TemporaryDirectory(prefix="mjdrift-bench-table-") as tmp:
        source = str(library / "table")
        if table is None:
            say(f"  {why}; building a {points}-point-per-axis table in a temporary directory")
            config = TableConfig.make(points=points, workers=workers)
            try:
                start = time.perf_counter()
                build_table(library, out_dir=tmp, workers=workers, resume=False,
                            progress=False, config=config)
                built = time.perf_counter() - start
                table = load_table(tmp, library, config=config)
            except (LibraryError, TableError, OSError) as exc:
                return {"median": None, "reason": f"{why}; a temporary table failed: {exc}"}
            source = f"temporary {points}x{points}x{points} table (built in {built:.1f} s)"
        ns = _time_calls(table.query, queries, repeats)
    return {**_stats_us(ns), "source": source, "why_not_shipped": why}


def online_barycenter_timing(primitive_set, states: list[tuple[str, Any]],
                             method: str = "online") -> dict[str, Any]:
    """:meth:`PrimitiveSet.reference` by ``method`` (default the planner's "online") for each
    (direction, reduced state) of ``states``, in ms. Warm the method up first (numba compiles
    on the first call): see :func:`warm_up_reference`."""
    if primitive_set.method != method:
        from mjdrift.datadriven.reference import PrimitiveSet

        primitive_set = PrimitiveSet(primitive_set.primitives, method, primitive_set.config)
    ms = []
    for direction, state in states:
        t0 = time.perf_counter()
        primitive_set.reference(direction, state)
        ms.append((time.perf_counter() - t0) * 1e3)
    a = np.array(ms)
    return {"count": int(a.size), "median": float(np.median(a)) if a.size else None,
            "max": float(a.max()) if a.size else None, "all": [float(v) for v in a],
            "method": method}


def warm_up_reference(primitive_set) -> float:
    """One :meth:`PrimitiveSet.reference` call of the set's method (numba compilation); its
    wall time in ms."""
    t0 = time.perf_counter()
    primitive_set.reference("ccw_to_cw", (1.9, -1.0, 1.9))
    return (time.perf_counter() - t0) * 1e3


def switch_states(summary: dict) -> list[tuple[str, tuple[float, float, float]]]:
    """(direction, reduced state) of every switch of a planner run's summary."""
    return [(tr["direction"], tuple(tr["state"])) for tr in summary.get("transitions", [])]


# --- the offline pipeline --------------------------------------------------------------------

def calibration_timing(workers: int = 2, table: bool = True, progress: bool = True,
                       say: Say = _quiet, **configs) -> dict[str, Any]:
    """Wall time of a full :func:`calibrate_library` into a temporary directory (no resume),
    without the table, then of :func:`build_table` on the result (when ``table``).
    ``configs``: ``trajopt_config``, ``calibration_config`` of calibrate_library (tests)."""
    from mjdrift.datadriven.table import build_table
    from mjdrift.primitives.build import calibrate_library

    with tempfile.TemporaryDirectory(prefix="mjdrift-bench-calib-") as tmp:
        start = time.perf_counter()
        report = calibrate_library(tmp, workers=workers, resume=False, progress=progress,
                                   log=lambda s: say("  " + s), table=False, **configs)
        library_s = time.perf_counter() - start
        out = {"library_s": library_s, "accepted": report["accepted"],
               "total": report["total"], "workers": workers}
        if table and report["accepted"]:
            start = time.perf_counter()
            build_table(tmp, kind="real", workers=workers, resume=False, progress=progress)
            out["table_s"] = time.perf_counter() - start
        else:
            out["table_s"] = None
    out["total_s"] = library_s + (out["table_s"] or 0.0)
    return out


# --- all of it -------------------------------------------------------------------------------

class _Stages:
    """The numbered stage lines of :func:`run_benchmarks` ("[k/n] text (t = s)")."""

    def __init__(self, total: int, say: Say) -> None:
        self.total, self.say, self.stage = total, say, 0
        self.started = time.perf_counter()  # s, perf_counter at the start of the run

    def step(self, text: str) -> None:
        self.stage += 1
        self.say(f"[{self.stage}/{self.total}] {text} "
                 f"(t = {time.perf_counter() - self.started:.0f} s)")

    def skip(self, count: int) -> None:
        self.stage += count


def run_benchmarks(params: Params | None = None, *, laps: int = 2, reference: str = "table",
                   profile: bool = True, calibrate: bool = False, calibrate_table: bool = True,
                   workers: int = 2, table_loop: bool = True, table_repeats: int = 3,
                   raw_steps: int = 20000, control_steps: int = 2000,
                   max_time: float | None = None, rl_training: bool = False,
                   sensing: str | None = None, adapt: bool = False,
                   say: Say = _quiet) -> dict:
    """All figures of one run, as a JSON-ready dict; ``say`` gets a line per stage.

    The closed loop is run with the planner's ``reference`` method (the headline keys), and,
    when ``table_loop`` and the lookup table is usable, again (best of ``table_repeats``) with
    the table, the real-time reference. ``mj_step_per_s`` is the best raw rate seen in the
    whole run (measured at the start and again after the closed loops), so the ratios are
    conservative when other processes load the machine. ``raw_steps``, ``control_steps`` and
    ``max_time`` (s, of every closed-loop run; default: the episode's own limit) shorten the
    measurements (tests). ``rl_training`` (needs the ``rl`` extra) adds ``rl_training``: PPO
    training steps per second on the 8-shape with 16 environments, batched into one worker
    per core against one process per environment, and their ratio. ``sensing`` runs the
    headline closed loop under that sensing profile (``estimator_step_us``); ``adapt`` runs
    the headline closed loop with ``mjdrift run --adapt``'s adapter (a new overlay, not
    written: :mod:`mjdrift.control.adaptation`)."""
    from mjdrift.control.controllers import load_primitive_set
    from mjdrift.primitives.library import LibraryError

    params = params if params is not None else load_params()
    stages = _Stages(6 + bool(profile) + bool(calibrate) + bool(rl_training), say)
    sim = Simulator(params)
    results, rates = _platform_figures(sim, params, raw_steps, control_steps, stages)
    try:
        prims = load_primitive_set(None, "linear")
    except LibraryError as exc:
        prims = _no_library(results, exc, say)
    if prims is not None:
        rates = _data_driven_figures(results, rates, prims, sim, params, stages, laps=laps,
                                     reference=reference, profile=profile, workers=workers,
                                     table_loop=table_loop, table_repeats=table_repeats,
                                     raw_steps=raw_steps, control_steps=control_steps,
                                     max_time=max_time, sensing=sensing, adapt=adapt,
                                     say=say)
    else:
        stages.skip(4 + bool(profile))
        rates = _best_platform(sim, params, raw_steps, control_steps, *rates)
    _record_platform(results, rates, params)
    if calibrate:
        stages.step("full calibration of the library into a temporary directory (minutes)")
        results["calibration_s"] = calibration_timing(workers, calibrate_table, say=say)
    if rl_training:
        stages.step("PPO training throughput, batched and one process per environment")
        results["rl_training"] = rl_training_figures()
    results["targets"] = targets(results)
    results["benchmark_wall_s"] = time.perf_counter() - stages.started
    results["machine"] = _machine()
    return results


def rl_training_figures(task: str = "figure8", envs: int = 16) -> dict:
    """PPO training throughput with the batched workers and with one process per environment
    (alternated twice, the best of each), and their ratio."""
    from mjdrift.rl.training import training_throughput

    runs = {"batched": [], "one_per_process": []}
    for _ in range(2):
        runs["batched"].append(training_throughput(task, envs, batched=True))
        runs["one_per_process"].append(training_throughput(task, envs, batched=False))
    best = {k: max(r["steps_per_s"] for r in v) for k, v in runs.items()}
    return {"task": task, "envs": envs, "batched_steps_per_s": best["batched"],
            "one_per_process_steps_per_s": best["one_per_process"],
            "batched_vs_one_per_process": best["batched"] / best["one_per_process"],
            "runs": runs}


_Rates = tuple[float, float, float, float]  # mj_step/s, control steps/s, drift steps/s, s


def _platform_figures(sim: Simulator, params: Params, raw_steps: int, control_steps: int,
                      stages: _Stages) -> tuple[dict[str, Any], _Rates]:
    """Stages 1-2: the results so far (closed-loop keys None) and the rates (raw mj_step/s,
    Simulator.step/s, sustained-drift steps/s, the controller's cost in s per call)."""
    stages.step("raw mj_step")
    raw = mj_step_rate(sim, raw_steps)
    stages.step("Simulator.step and the sustained-drift controller")
    ctrl = control_step_rate(sim, control_steps)
    loop, ctl_cost = sustained_drift_rate(sim, params, control_steps)
    results: dict[str, Any] = {
        "mj_step_per_s": raw,
        "control_steps_per_s": ctrl,
        "control_vs_raw": None,  # set below, against the best raw rate
        "sustained_drift_steps_per_s": loop,
        "sustained_drift_rtf": loop * params.sim.control_dt,
        "sustained_controller_us": ctl_cost * 1e6,
        "physics_dt": params.sim.physics_dt,
        "control_dt": params.sim.control_dt,
    }
    for key in ("closed_loop_rtf", "closed_loop_vs_raw", "control_step_us", "weights_us",
                "table_query_us", "online_barycenter_ms"):
        results[key] = None
    return results, (raw, ctrl, loop, ctl_cost)


def _no_library(results: dict[str, Any], exc: Exception, say: Say) -> None:
    """Note in ``results`` that the closed-loop figures are skipped (no usable library)."""
    say(f"  no usable primitive library ({exc}): the closed-loop figures are skipped")
    results["skipped"] = f"no usable primitive library: {exc}"


def _data_driven_figures(results: dict[str, Any], rates: _Rates, prims, sim: Simulator,
                         params: Params, stages: _Stages, *, laps: int, reference: str,
                         profile: bool, workers: int, table_loop: bool, table_repeats: int,
                         raw_steps: int, control_steps: int, max_time: float | None,
                         say: Say, sensing: str | None = None, adapt: bool = False
                         ) -> _Rates:
    """Stages 3-6 (7 with ``profile``) into ``results``: the closed loops, the platform
    again, the weights and table queries, the online reference and the profiles. Returns
    the best rates (as :func:`_platform_figures`)."""
    from mjdrift.datadriven.reference import PrimitiveSet

    online = PrimitiveSet(prims.primitives, "online", prims.config)
    stages.step(f"closed loop: figure8, {laps} laps, reference {reference!r}")
    if reference in ("online", "table"):
        # numba compiles the soft-DTW on the first call: not part of any timing here
        say("  warm-up call of the online reference (numba compilation)")
        results["online_barycenter_first_call_ms"] = warm_up_reference(online)
    cl = closed_loop(params, laps, reference=reference, max_time=max_time, paired_raw=sim,
                     paired_raw_steps=raw_steps, sensing=sensing, adapt=adapt)
    result = cl.pop("_result")
    driver = cl.pop("_driver")
    results["closed_loop"] = cl
    loops: list[dict[str, Any]] = [cl]
    say(f"  {cl['sim_s']:.1f} s simulated in {cl['wall_s']:.2f} s (rtf {cl['rtf']:.1f}), "
        f"{cl['reference_s']:.2f} s of it in {cl['reference_calls']} reference builds; "
        f"control step median {cl['control_step_us']['median']:.0f} us, p99 "
        f"{cl['control_step_us']['p99']:.0f} us")
    if sensing is not None:
        est = cl["estimator_step_us"]
        say(f"  estimator ({sensing}) step median {est['median']:.0f} us, p99 "
            f"{est['p99']:.0f} us, max {est['max']:.0f} us")
    table, why = _usable_table(_library_dir(), allow_stale=True)
    if table_loop and reference != "table":
        _table_closed_loop(results, loops, table, why, params, sim, laps=laps,
                           table_repeats=table_repeats, max_time=max_time,
                           raw_steps=raw_steps, say=say)
    # The load of the machine may have changed: measure again and keep the best rates.
    stages.step("raw mj_step and Simulator.step again")
    rates = _best_platform(sim, params, raw_steps, control_steps, *rates)
    for entry in loops:
        add_raw_ratios(entry, rates[0])
    results["closed_loop_rtf"] = cl["rtf"]
    results["closed_loop_vs_raw"] = cl["vs_raw"]
    results["control_step_us"] = cl["control_step_us"]
    if sensing is not None:
        results["estimator_step_us"] = cl["estimator_step_us"]
    stages.step("weights, predictions and table queries on the planner's queries of that run")
    _query_figures(results, prims, driver, result, workers, say)
    stages.step("online reference at the switch states of that run")
    _online_figures(results, online, driver, result, reference)
    if profile:
        stages.step(f"profile of one closed-loop run ({laps} laps, cProfile)")
        results["profile"] = profile_closed_loop(params, laps, reference=reference,
                                                 max_time=max_time)
        if reference != "table" and table is not None:
            say("  and of one with the lookup table")
            results["profile_table"] = profile_closed_loop(params, laps, reference="table",
                                                           max_time=max_time)
    return rates


def _table_closed_loop(results: dict[str, Any], loops: list[dict[str, Any]], table, why: str,
                       params: Params, sim: Simulator, *, laps: int, table_repeats: int,
                       max_time: float | None, raw_steps: int, say: Say) -> None:
    """The closed loop again with the lookup table (best of ``table_repeats``), into
    ``results["closed_loop_table"]`` and ``loops``; or why the table is not usable."""
    if table is None:
        results["closed_loop_table"] = {"skipped": why}
        return
    say(f"  again with the lookup table (the real-time reference), best of "
        f"{table_repeats}" + (" (the table is stale: timing only)"
                              if table.stale else ""))
    tl = closed_loop(params, laps, reference="table", repeats=table_repeats,
                     max_time=max_time, paired_raw=sim,
                     paired_raw_steps=raw_steps)
    tl.pop("_result")
    tl.pop("_driver")
    tl["table_stale"] = list(table.stale)
    results["closed_loop_table"] = tl
    loops.append(tl)
    say(f"  {tl['sim_s']:.1f} s simulated in {tl['wall_s']:.2f} s (rtf "
        f"{tl['rtf']:.1f}); control step median "
        f"{tl['control_step_us']['median']:.0f} us, p99 "
        f"{tl['control_step_us']['p99']:.0f} us")


def _query_figures(results: dict[str, Any], prims, driver, result, workers: int,
                   say: Say) -> None:
    """Weights, predictions and table queries (us) on the planner's queries of the run (or
    sustained-drift states without any), into ``results``."""
    queries: dict[str, list] = {}
    for direction, state in driver.queries:
        queries.setdefault(direction, []).append(state)
    queries_np = {d: np.array(v) for d, v in queries.items()} if queries \
        else realistic_queries(result)
    wt = weights_timing(prims, queries_np)
    wt["source"] = "the planner's predict queries" if queries else "sustained-drift states"
    results["weights_us"] = wt["weights_us"]["median"]
    results["predict_us"] = wt["predict_us"]["median"]
    results["weights"] = wt
    tq = table_timing(None, queries_np, workers=workers, say=say)
    results["table_query_us"] = tq["median"]
    results["table_query"] = tq


def _online_figures(results: dict[str, Any], online, driver, result, reference: str) -> None:
    """The online reference's build time (ms): as timed inside the run (``reference``
    online), else timed after it at the run's switch states; into ``results``."""
    states = switch_states(result.summary) or [("ccw_to_cw", (1.9, -1.0, 1.9))]
    if reference == "online" and driver.reference_ns:
        ms = [v / 1e6 for v in driver.reference_ns]
        ob = {"count": len(ms), "median": float(np.median(ms)), "max": float(max(ms)),
              "all": ms, "method": "online",
              "source": "timed inside the closed loop (after a warm-up call)"}
    else:
        if "online_barycenter_first_call_ms" not in results:
            results["online_barycenter_first_call_ms"] = warm_up_reference(online)
        ob = online_barycenter_timing(online, states)
        ob["source"] = "timed after the run at its switch states (after a warm-up call)"
    results["online_barycenter_ms"] = {k: ob[k] for k in ("median", "max", "count")}
    results["online_barycenter"] = ob


def _record_platform(results: dict[str, Any], rates: _Rates, params: Params) -> None:
    """The best platform rates (as :func:`_platform_figures`) into ``results``."""
    raw, ctrl, loop, ctl_cost = rates
    results["mj_step_per_s"] = raw
    results["control_steps_per_s"] = ctrl
    results["control_vs_raw"] = ctrl * params.sim.substeps / raw
    results["sustained_drift_steps_per_s"] = loop
    results["sustained_drift_rtf"] = loop * params.sim.control_dt
    results["sustained_controller_us"] = ctl_cost * 1e6


def _machine() -> dict[str, Any]:
    """The versions, processor and load of the machine the figures are of."""
    return {
        "python": platform.python_version(),
        "mujoco": mujoco.__version__,
        "numpy": np.__version__,
        "processor": platform.processor() or platform.machine(),
        "platform": sys.platform,
        "cpus": os.cpu_count(),
        "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
    }


def _best_platform(sim: Simulator, params: Params, raw_steps: int, control_steps: int,
                   raw: float, ctrl: float, loop: float,
                   ctl_cost: float) -> tuple[float, float, float, float]:
    """The platform rates measured once more, each kept at its best of the two."""
    raw = max(raw, mj_step_rate(sim, raw_steps))
    ctrl = max(ctrl, control_step_rate(sim, control_steps))
    loop2, cost2 = sustained_drift_rate(sim, params, control_steps)
    return raw, ctrl, max(loop, loop2), min(ctl_cost, cost2)


# Targets of issue 7 (quoted in the note).
TARGETS = {"closed_loop_vs_raw": 0.8, "closed_loop_rtf": 30.0, "control_step_p99_us": 1000.0}


def targets(results: dict[str, Any]) -> dict[str, Any]:
    """Each target of issue 7 against the headline run and, when measured, the table run."""
    out = {}
    runs = {"reference": results.get("closed_loop"), "table": results.get("closed_loop_table")}
    for name, run in runs.items():
        if not run or "rtf" not in run:
            continue
        p99 = run["control_step_us"]["p99"]
        vs_raw = run.get("vs_raw")
        out[name] = {
            "closed_loop_vs_raw": {
                "value": vs_raw, "target": f">= {TARGETS['closed_loop_vs_raw']}",
                "met": vs_raw is not None and vs_raw >= TARGETS["closed_loop_vs_raw"],
                "paired_median": run.get("paired", {}).get("vs_raw_median"),
                # No closed loop beats the environment stepped with constant controls and no
                # controller at all: a target above this is out of reach of any controller.
                "ceiling": results.get("control_vs_raw")},
            "closed_loop_rtf": {
                "value": run["rtf"], "target": f">= {TARGETS['closed_loop_rtf']:g}",
                "met": run["rtf"] >= TARGETS["closed_loop_rtf"]},
            "control_step_p99_us": {
                "value": p99, "target": f"< {TARGETS['control_step_p99_us']:g}",
                "met": p99 is not None and p99 < TARGETS["control_step_p99_us"]},
        }
        share = run.get("stack_share_of_physics")
        if share is not None:
            # The same 0.8 against the run's own physics (replayed): the stack may cost a
            # quarter of it. Separates the stack's cost from the physics being dearer in the
            # closed loop than in the raw drift (physics_vs_raw).
            limit = 1.0 / TARGETS["closed_loop_vs_raw"] - 1.0
            out[name]["stack_share_of_physics"] = {
                "value": share, "target": f"<= {limit:.2f}", "met": share <= limit + 1e-12,
                "physics_vs_raw": run.get("physics_vs_raw"),
                "without_reference": run.get("stack_without_reference_share_of_physics"),
                "paired_median": run.get("paired", {}).get("stack_share_of_physics_median")}
    return out


def _library_dir() -> Path:
    from mjdrift.primitives.library import DEFAULT_DIR

    return DEFAULT_DIR
