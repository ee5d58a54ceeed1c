"""The baselines of issue 7: crossing-point geometry, the bicycle-model input solve, the
baselines.toml validation, and short closed loops of both baseline drivers through the same
runner as the planner (plus the --controller option of run_task.py and compare_baselines.py's
command line)."""

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mjdrift.analysis.runner import run_episode
from mjdrift.control.baselines import (
    BASELINES_FILE,
    ModelInversionDriver,
    NoPlannerDriver,
    load_baselines_config,
    make_baseline_driver,
)
from mjdrift.control.controllers import make_driver
from mjdrift.control.model_inversion import (
    ModelInversionController,
    _box_lsq2,
    model_function,
    solve_inputs,
)
from mjdrift.design.bicycle import drift_equilibrium, load_bicycle, reduced_dynamics
from mjdrift.geometry import Circle, mirror_pose
from mjdrift.params import ParameterError, load_params
from mjdrift.tasks import Crossing, load_task, task_crossings

SCRIPTS = Path(__file__).resolve().parent.parent / "scripts"


# --- crossing geometry ------------------------------------------------------------------------

def test_figure8_crossing_is_the_origin_heading_plus_x():
    task = load_task("figure8")
    crossings = task_crossings(task)
    assert len(crossings) == 2
    for c in crossings:  # ccw top circle at its bottom and cw bottom circle at its top: +x
        np.testing.assert_allclose(c.point, [0.0, 0.0], atol=1e-12)
        np.testing.assert_allclose(c.tangent, [1.0, 0.0], atol=1e-12)


@pytest.mark.parametrize("name", ["figure8", "three_circle", "olympic_rings"])
@pytest.mark.parametrize("moved", [False, True])
def test_crossings_touch_both_circles_along_the_travel_direction(name, moved):
    task = load_task(name)
    if moved:
        task = task.transform(math.radians(-65.0), (3.0, -2.0))
    for k, c in enumerate(task_crossings(task)):
        a, b = task.circles[k], task.circles[task.next_index(k)]
        for circle in (a, b):
            d = math.hypot(*(c.point - np.asarray(circle.center)))
            assert d == pytest.approx(task.radius, rel=0.02)
            # The travel direction there is the crossing's tangent on both circles.
            heading = circle.tangent_heading(*c.point)
            np.testing.assert_allclose(c.tangent, [math.cos(heading), math.sin(heading)],
                                       atol=1e-9)


def test_crossing_passed_only_forwards_and_near_the_point():
    c = Crossing.between(Circle((0.0, 1.0), 1.0, "ccw"), Circle((0.0, -1.0), 1.0, "cw"))
    assert c.passed((-0.02, 0.01), (0.0, 0.01), gate=0.5)  # reaching the line counts
    assert c.passed((-0.02, 0.01), (0.01, 0.0), gate=0.5)
    assert not c.passed((0.01, 0.0), (-0.02, 0.01), gate=0.5)  # backwards
    assert not c.passed((-0.03, 0.0), (-0.01, 0.0), gate=0.5)  # not there yet
    assert not c.passed((-0.02, 0.8), (0.01, 0.8), gate=0.5)  # crossing the line far away
    assert c.along((0.3, -0.2)) == pytest.approx(0.3)


def test_single_circle_has_no_crossing():
    assert task_crossings(load_task("circle")) == []


# --- the inversion's input solve ---------------------------------------------------------------

@pytest.fixture(scope="module")
def bike():
    return load_bicycle()


@pytest.mark.parametrize("state, inputs", [
    ((1.88, -1.0, 1.88), (0.14, 78.0)),   # near the ccw drift equilibrium
    ((1.5, -0.7, 2.1), (0.3, 60.0)),      # off it
    ((2.2, -1.25, 1.6), (-0.1, 140.0)),   # countersteering, fast wheels
])
@pytest.mark.parametrize("weights", [(1.0, 1.0, 1.0), (1.0, 0.0, 4.0)])
def test_solve_recovers_the_inputs_of_a_model_derivative(bike, state, inputs, weights):
    fn = model_function(bike)
    state = np.array(state)
    desired = np.asarray(reduced_dynamics(state, inputs, bike))
    lo, hi = np.array([-bike.max_steer, 0.0]), np.array([bike.max_steer, bike.omega_max])
    start = np.array(inputs) + np.array([0.08, -15.0])
    u, achieved = solve_inputs(fn, state, desired, np.array(weights), start,
                               np.array([1e4, 1e6]), lo, hi, iterations=12)
    assert u[0] == pytest.approx(inputs[0], abs=1e-4)  # rad
    assert u[1] == pytest.approx(inputs[1], abs=1e-2)  # rad/s
    np.testing.assert_allclose(achieved, desired, atol=1e-4)


def test_solve_respects_the_box_and_is_optimal_on_it(bike):
    fn = model_function(bike)
    state = np.array([1.88, -1.0, 1.88])
    desired = np.array([60.0, 0.0, 6.0])  # far beyond what the inputs can give
    weights = np.array([1.0, 0.0, 4.0])
    lo, hi = np.array([-0.45, 30.0]), np.array([0.45, 200.0])
    u, f = solve_inputs(fn, state, desired, weights, np.array([0.1, 80.0]),
                        np.array([1e4, 1e6]), lo, hi, iterations=10)
    assert np.all(u >= lo - 1e-12) and np.all(u <= hi + 1e-12)
    cost = np.sum((weights * (f - desired)) ** 2)
    grid = [(d, w) for d in np.linspace(-0.45, 0.45, 61) for w in np.linspace(30, 200, 69)]
    best = min(np.sum((weights * (np.asarray(reduced_dynamics(state, g, bike)) - desired))
                      ** 2) for g in grid)
    assert cost <= best * (1 + 1e-3) + 1e-9


def test_box_least_squares_against_brute_force():
    rng = np.random.default_rng(3)
    for _ in range(50):
        a, b = rng.normal(size=(4, 2)), rng.normal(size=4) * 3
        lo, hi = np.array([-0.5, -1.0]), np.array([0.4, 0.3])
        z = _box_lsq2(a, b, lo, hi)
        assert np.all(z >= lo - 1e-12) and np.all(z <= hi + 1e-12)
        g = np.stack(np.meshgrid(np.linspace(lo[0], hi[0], 181),
                                 np.linspace(lo[1], hi[1], 261)), -1).reshape(-1, 2)
        brute = np.min(np.sum((g @ a.T - b) ** 2, axis=1))
        assert np.sum((a @ z - b) ** 2) <= brute + 1e-9


def test_controller_is_mirror_symmetric_and_holds_the_equilibrium(bike):
    """On the model's own drift equilibrium the commands come back near its inputs, and a
    clockwise circle gives the mirrored commands."""
    params = load_params()
    gains = load_baselines_config().model_inversion
    eq = drift_equilibrium(bike, -1.0, R=1.0)
    ccw = Circle((0.0, 1.0), 1.0, "ccw")
    # On the circle at its bottom, heading so that the velocity (psi + beta) points along +x.
    psi = -eq.beta
    state = np.array([0.0, 0.0, psi, eq.V, 0.0, eq.r])
    ctrl = ModelInversionController(params, bike, gains, ccw, 1.0)
    ctrl.start(eq.delta, eq.omega)
    delta, omega = ctrl(state)
    assert delta == pytest.approx(eq.delta, abs=0.02)
    assert omega == pytest.approx(eq.omega, rel=0.05)
    cw = ccw.mirrored()
    x, y, mpsi = mirror_pose(state[:3])
    mirrored = np.array([x, y, mpsi, state[3], -state[4], -state[5]])
    ctrl_cw = ModelInversionController(params, bike, gains, cw, 1.0)
    ctrl_cw.start(-eq.delta, eq.omega)
    d2, w2 = ctrl_cw(mirrored)
    assert d2 == pytest.approx(-delta, abs=1e-9)
    assert w2 == pytest.approx(omega, abs=1e-7)


# --- baselines.toml ---------------------------------------------------------------------------

def _edited(tmp_path, old, new):
    text = BASELINES_FILE.read_text()
    assert old in text, old
    path = tmp_path / "baselines.toml"
    path.write_text(text.replace(old, new, 1))
    return path


def test_default_config_loads():
    cfg = load_baselines_config()
    assert cfg.crossing.gate > 0 and cfg.model_inversion.iterations >= 1
    assert cfg.source.endswith("baselines.toml")


@pytest.mark.parametrize("old, new, fragments", [
    ("schema_version = 1", "schema_version = 7", ("schema_version",)),
    ("yaw_k = ", "yaw_kk = ", ("[model_inversion]", "missing key", "yaw_k")),
    ("gate = 0.5", "gate = -0.5", ("[crossing].gate", "> 0")),
    ("dwell = ", "dwell = 'x' #", ("[crossing].dwell", "expected a number")),
    ("course_model_weight = ", "course_model_weight = 2 #", ("course_model_weight", "[0, 1]")),
    ("iterations = 3", "iterations = 2.5", ("iterations", "whole number")),
    ("curvature_min = 0.3", "curvature_min = 3.0", ("curvature_min", "below")),
    ("[crossing]", "[bogus]\nx = 1\n[crossing]", ("unknown section", "bogus")),
    ("flip_timeout = 3.0", "flip_timeout = 3.0\nextra = 1", ("unknown key", "extra")),
])
def test_config_errors_name_the_file_and_key(tmp_path, old, new, fragments):
    path = _edited(tmp_path, old, new)
    with pytest.raises(ParameterError) as err:
        load_baselines_config(path)
    message = str(err.value)
    assert str(path) in message
    for fragment in fragments:
        assert fragment in message, message


def test_missing_config_file(tmp_path):
    with pytest.raises(ParameterError, match="not found"):
        load_baselines_config(tmp_path / "nope.toml")


def test_unknown_controller_is_rejected():
    task = load_task("figure8")
    with pytest.raises(ValueError, match="unknown controller 'pid'"):
        make_driver(task, load_params(), 0.05, controller="pid")
    with pytest.raises(ValueError, match="unknown controller"):
        run_episode(task, 1, controller="pid", progress=False)
    with pytest.raises(ValueError, match="unknown baseline"):
        make_baseline_driver("pid", task, load_params(), 0.05)


# --- closed loops ---------------------------------------------------------------------------

ENTRY_AND_FIRST_FLIP_S = 16.0  # s: entry settles ~10 s, first crossing ~2 s later, flip ~1 s


def _first_switch(result, driver):
    log, s = result.log, result.summary
    tr = driver.transitions[0]
    assert (tr["from"], tr["to"], tr["direction"]) == (0, 1, "ccw_to_cw")
    entry = s["entry_time_s"]
    assert entry is not None and tr["t_switch"] > entry
    # The switch happens on the step that passes the origin (the tangency point).
    x, y = tr["position"]
    assert 0.0 <= x <= 0.05 and abs(y) <= 0.1
    # The log agrees: target 0 up to the switch, 1 from it, and the flip labelled inertia.
    t = log["t"]
    k = int(np.flatnonzero(np.isclose(t, tr["t_switch"]))[0])
    assert log["target"][k - 1] == 0 and log["target"][k] == 1
    assert log["mode"][k - 1] == "sustained" and log["mode"][k] == "inertia"
    assert set(log["target"][t < tr["t_switch"] - 1e-9]) == {0}
    # Every switch into inertia in the log is a recorded transition, and vice versa.
    assert s["transitions_attempted"] == len(driver.transitions) == len(s["transitions"])
    assert s["config"]["controller"] == driver.name
    assert "reference" not in s["config"]
    return tr


def test_no_planner_switches_at_the_crossing_on_figure8():
    task = load_task("figure8")
    params = load_params()
    driver = make_baseline_driver("no_planner", task, params, 0.05, 0.2)
    assert isinstance(driver, NoPlannerDriver)
    result = run_episode(task, 1, params=params, driver=driver, controller="no_planner",
                         max_time=ENTRY_AND_FIRST_FLIP_S, progress=False)
    s = result.summary
    assert s["failure"].startswith("time limit")  # cut short on purpose
    tr = _first_switch(result, driver)
    # The sustained-drift controller now targets the clockwise circle with beta_ref > 0.
    assert driver.sustained.circle == task.circles[1] and driver.sustained.beta_ref > 0
    # The flip label ended (by sideslip or timeout) and its errors were recorded.
    assert "t_handover" in tr and set(tr["actual"]) == {"e_slip", "e_pos", "e_dir"}
    assert tr["t_handover"] - tr["t_switch"] <= driver.c.flip_timeout + 1e-6
    # Sideslip really changed sign after the switch.
    after = result.log["t"] >= tr["t_handover"]
    assert np.all(result.log["beta"][after][:20] > 0)


def test_model_inversion_holds_a_single_circle():
    task = load_task("circle")
    params = load_params()
    driver = make_baseline_driver("model_inversion", task, params, 0.05, 0.2)
    result = run_episode(task, 2, params=params, driver=driver, controller="model_inversion",
                         progress=False)
    s = result.summary
    assert s["failure"] is None and s["bounded"] and s["laps_completed"] == 2
    assert s["transitions_attempted"] == 0 and driver.transitions == []
    # The inversion drove after the entry: its diagnostics moved off their defaults and the
    # settled errors are small (the single-circle tuning target).
    assert driver.inversion.status.speed_ref > 1.0
    settled = s["settled"]
    assert settled["max_abs_e_pos"] <= 0.08
    assert settled["max_abs_e_slip"] <= 0.12
    assert settled["max_abs_e_dir"] <= 0.12


def test_model_inversion_flips_its_reference_at_the_crossing():
    task = load_task("figure8")
    params = load_params()
    driver = make_baseline_driver("model_inversion", task, params, 0.05, 0.2)
    assert isinstance(driver, ModelInversionDriver)
    result = run_episode(task, 1, params=params, driver=driver,
                         controller="model_inversion", max_time=ENTRY_AND_FIRST_FLIP_S,
                         progress=False)
    _first_switch(result, driver)
    inv = driver.inversion
    assert inv.circle == task.circles[1] and inv.beta_ref == pytest.approx(task.beta_ref)
    assert inv.mirror == 1.0  # clockwise: the controller works on the mirrored state


# --- command lines ---------------------------------------------------------------------------

def _run(script, *args, timeout=300):
    return subprocess.run([sys.executable, str(SCRIPTS / script), *map(str, args)],
                          capture_output=True, text=True, timeout=timeout)


def _one_line_error(proc, *fragments):
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    for fragment in fragments:
        assert fragment in lines[0], lines[0]


def test_run_task_rejects_an_unknown_controller():
    _one_line_error(_run("run_task.py", "figure8", "--controller", "pid"), "--controller",
                    "pid")


def test_run_task_with_a_baseline_controller(tmp_path):
    out = tmp_path / "np"
    proc = _run("run_task.py", "figure8", "--controller", "no_planner", "--max-time", "14",
                "--out", out, "--quiet")
    assert proc.returncode == 1, (proc.stdout, proc.stderr)  # the time limit cut it short
    summary = json.loads((out / "summary.json").read_text())
    assert summary["config"]["controller"] == "no_planner"
    assert summary["transitions_attempted"] == len(summary["transitions"]) >= 1
    assert (out / "path.png").is_file() and (out / "log.csv").is_file()
    assert "no_planner:" in proc.stdout and "transitions settled" in proc.stdout


@pytest.mark.parametrize("args, fragment", [
    (("--laps", "0"), "--laps must be >= 1"),
    (("--max-time", "-1"), "--max-time"),
    (("--bogus",), "unrecognized arguments"),
])
def test_compare_baselines_bad_input(args, fragment):
    _one_line_error(_run("compare_baselines.py", *args), fragment)


@pytest.mark.slow
def test_compare_baselines_one_lap(tmp_path):
    out = tmp_path / "cmp"
    proc = _run("compare_baselines.py", "--laps", "1", "--reference", "linear", "--out", out,
                "--quiet", timeout=900)
    assert proc.returncode == 0, (proc.stdout, proc.stderr)
    comparison = json.loads((out / "comparison.json").read_text())
    methods = comparison["methods"]
    assert set(methods) == {"planner", "no_planner", "model_inversion", "rl"}
    rl = json.loads((out / "rl" / "summary.json").read_text())
    assert rl["config"]["start"] == "drift"  # the RL policy has no entry manoeuvre
    for name, rec in methods.items():
        for key in ("bounded", "laps_completed", "settled_max", "transitions_attempted",
                    "transitions_succeeded"):
            assert key in rec, (name, key)
        summary = json.loads((out / name / "summary.json").read_text())
        assert summary["config"]["controller"] == name
        assert rec["transitions_succeeded"] == summary["transitions_succeeded"]
    prov = comparison["provenance"]
    assert len(prov["library_manifest_sha256"]) == 64
    assert prov["command_line"][0] == "compare_baselines.py"
    assert (out / "comparison.png").stat().st_size > 0
