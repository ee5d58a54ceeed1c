"""Throughput measurements of the platform, all in one process so the ratios are fair.

Numbers are wall-clock rates on whatever machine runs them; compare ratios measured in the
same run, not absolute figures across machines.
"""

from __future__ import annotations

import math
import platform
import time

import mujoco
import numpy as np

from mjdrift.control.sustained import SustainedDriftController
from mjdrift.geometry import Circle
from mjdrift.params import Params, load_params
from mjdrift.sim import Simulator


def _best_rate(fn, count: int, repeats: int) -> float:
    """Best-of-``repeats`` rate (calls of the unit per second) of ``fn()`` doing ``count``."""
    best = math.inf
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return count / best


# Every measurement starts from the same counter-clockwise drift on a 1 m circle, because the
# cost of a physics step depends on the contact state (sliding tyres cost more solver work).
DRIFT_POSE = (1.0, 0.0, math.pi / 2 + 1.0)  # m, m, rad: beta = -1 rad, velocity along +y
DRIFT_VELOCITY = (0.0, 1.9, 1.9)  # m/s, m/s, rad/s
DRIFT_COMMAND = (0.15, 83.0)  # rad, rad/s: about the steady inputs of that drift


def _start_drift(sim: Simulator) -> None:
    sim.reset(DRIFT_POSE, DRIFT_VELOCITY, wheel_speed=DRIFT_COMMAND[1], command=DRIFT_COMMAND)


def mj_step_rate(sim: Simulator, steps: int = 20000, repeats: int = 3) -> float:
    """Raw ``mj_step`` per second of the scene in a drift with constant controls."""
    model, data = sim.model, sim.physics.data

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


def run_benchmarks(params: Params | None = None) -> dict:
    """All figures of one run, as a JSON-ready dict."""
    params = params if params is not None else load_params()
    sim = Simulator(params)
    raw = mj_step_rate(sim)
    ctrl = control_step_rate(sim)
    loop, ctl_cost = sustained_drift_rate(sim, params)
    substeps = params.sim.substeps
    return {
        "mj_step_per_s": raw,
        "control_steps_per_s": ctrl,
        "control_vs_raw": ctrl * substeps / raw,
        "sustained_drift_steps_per_s": loop,
        "sustained_drift_rtf": loop * params.sim.control_dt,
        "sustained_controller_us": ctl_cost * 1e6,
        "physics_dt": params.sim.physics_dt,
        "control_dt": params.sim.control_dt,
        "machine": {
            "python": platform.python_version(),
            "mujoco": mujoco.__version__,
            "numpy": np.__version__,
            "processor": platform.processor() or platform.machine(),
        },
    }
