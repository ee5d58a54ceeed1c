"""Iterative calibration (calibration.toml [iteration]; mjdrift.primitives.calibration step 4):
the target shift, keep-the-best, failure handling, the config checks, one real iteration on
the MuJoCo car, and the pipeline's resume bookkeeping of the settings."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from types import SimpleNamespace

import numpy as np
import pytest

from mjdrift.design.bicycle import load_bicycle
from mjdrift.params import ParameterError
from mjdrift.primitives import calibration as cal
from mjdrift.primitives.build import REPORT_FILE, STATE_FILE, calibrate_library
from mjdrift.primitives.calibration import (
    Design,
    calibrate_primitive,
    load_calibration_config,
    target_state,
)
from mjdrift.primitives.trajopt import InertiaDriftOcp, load_trajopt_config, to_primitive

CENTRE = (1.9, -1.0, 1.9)


def _with_iteration(config, iterations, gain=None, good_enough=0.0):
    it = dataclasses.replace(config.iteration, iterations=float(iterations),
                             gain=config.iteration.gain if gain is None else gain,
                             good_enough=good_enough)
    return dataclasses.replace(config, iteration=it)


@pytest.fixture(scope="module")
def config():
    # Without step 4b (the feedforward learning, tested in test_learning.py) and its bound on
    # the landing gap: these tests are about the iteration before it (the flips tracked from
    # these optima land 0.5-0.7 m out, so the bound would send them to the rescue guides).
    base = load_calibration_config()
    return dataclasses.replace(
        base, learning=dataclasses.replace(base.learning, iterations=0.0),
        acceptance=dataclasses.replace(base.acceptance, landing_gap_max=10.0))


@pytest.fixture(scope="module")
def design(params):
    return Design(load_bicycle(), load_trajopt_config(params=params))


@pytest.fixture(scope="module")
def ideal(design):
    """The optimiser's primitive at the grid centre, as the pipeline stores it."""
    ocp = InertiaDriftOcp(design.bike, design.trajopt)
    sol = ocp.solve(CENTRE)
    assert sol.success, sol.status
    return to_primitive(ocp, sol, CENTRE)


# --- configuration ------------------------------------------------------------------------

@pytest.mark.parametrize("line, message", [
    ("iterations = 1.5", "iterations: must be a whole number"),
    ("iterations = -1", "iterations: must be a whole number"),
    ("iterations = 6", "iterations: must be a whole number in [0, 5]"),
    ("gain = 0.0", "gain: must be in (0, 2]"),
    ("gain = 2.5", "gain: must be in (0, 2]"),
])
def test_iteration_settings_are_validated(tmp_path, line, message):
    text = cal.CALIBRATION_FILE.read_text()
    key = line.split(" = ")[0]
    lines = [line if ln.startswith(f"{key} = ") else ln for ln in text.splitlines()]
    bad = tmp_path / "calibration.toml"
    bad.write_text("\n".join(lines) + "\n")
    with pytest.raises(ParameterError, match=r"\[iteration\]\." + key) as info:
        load_calibration_config(bad)
    assert message in str(info.value)


def test_missing_iteration_section_is_named(tmp_path):
    text = cal.CALIBRATION_FILE.read_text().split("[iteration]")[0]
    bad = tmp_path / "calibration.toml"
    bad.write_text(text)
    with pytest.raises(ParameterError, match=r"missing section \[iteration\]"):
        load_calibration_config(bad)


def test_packaged_settings_iterate(config):
    assert 1 <= config.iteration.count <= 5 and 0 < config.iteration.gain <= 1
    assert 0 < config.iteration.good_enough < config.acceptance.tolerance


# --- the iteration logic, with scripted rollouts (no MuJoCo, no optimiser) ------------------

_FAKE_GUIDE = SimpleNamespace(radius=1.0, switch_step=100, sim=SimpleNamespace(control_dt=0.01),
                              drift_state=None, drift_distance=None, approach=None,
                              drift_settled=True,
                              approach_history=[], beta=None, rescue=[], rescued=False)


def _fake_rollout(terminals, monkeypatch, start=CENTRE):
    """A stand-in for cal._rollout whose k-th call ends at terminals[k] (and for the guide);
    records references."""
    calls = []

    def rollout(reference, guide, direction, params, config, design):
        k = len(calls)
        calls.append(reference)
        if isinstance(terminals[k], Exception):
            raise terminals[k]
        target = target_state(direction, design)
        tau = np.tile([*start, 80.0, 0.1], (5, 1))
        tau[-1, :3] = terminals[k]
        status = cal.TrackingStatus()
        err = cal.scaled_distance(terminals[k], target, design.trajopt.scale)
        return cal._Rollout(reference, guide, tau, (1.0, 2.0, 3.0), [status] * 4, err)

    monkeypatch.setattr(cal, "guides", lambda *args, **kwargs: iter([_FAKE_GUIDE]))
    monkeypatch.setattr(cal, "_rollout", rollout)
    return rollout, calls


def _fake_resolve(fail_at=()):
    targets = []

    def resolve(ideal, target, design, previous, start=None):
        targets.append(np.array(target))
        sol = SimpleNamespace(status="Solve_Succeeded", T=3.0, cost=1.0, iterations=30,
                              solve_time_s=0.1)
        if len(targets) in fail_at:
            return None, sol, "IPOPT: Infeasible_Problem_Detected"
        info = {"T_opt": 3.0, "cost": 1.0, "status": "ok", "N": 60, "knots_X": [[0.0]],
                "knots_U": [[0.0]], "input_hold": "zoh_period_mean",
                "tag": f"re-solve {len(targets)}"}
        return dataclasses.replace(ideal, info=info), sol, "ok"

    return resolve, targets


def test_target_moves_against_the_last_miss_and_the_best_rollout_is_kept(
        params, config, ideal, design, monkeypatch):
    target = target_state("ccw_to_cw", design)
    miss = np.array([0.1, -0.06, 0.12])
    terminals = [target + miss, target + 0.2 * miss, target - 0.5 * miss, target + 0.4 * miss]
    _rollout, calls = _fake_rollout(terminals, monkeypatch)
    resolve, targets = _fake_resolve()
    monkeypatch.setattr(cal, "_resolve", resolve)
    cfg = _with_iteration(config, 3, gain=0.5)
    res = calibrate_primitive(ideal, params, cfg, design=design)
    # target_k+1 = target_k - gain (terminal_k - target), accumulated over the iterations.
    expected, t = [], target.copy()
    for term in terminals[:3]:
        t = t - 0.5 * (term - target)
        expected.append(t.copy())
    np.testing.assert_allclose(targets, expected)
    assert calls[0] is ideal and calls[2].info["tag"] == "re-solve 2"
    it = res.real.info["calibration"]["iteration"]
    assert it["chosen"] == 1 and [h["iteration"] for h in it["history"]] == [0, 1, 2, 3]
    errors = [h["terminal_error"] for h in it["history"]]
    assert res.terminal_error == min(errors) == errors[1]
    assert it["first_terminal_error"] == errors[0]
    np.testing.assert_allclose(res.real.terminal_state, terminals[1])
    ref = res.real.info["calibration"]["reference"]
    assert ref["kind"] == "re-solved" and ref["iteration"] == 1
    assert ref["target"] == pytest.approx(expected[0].tolist())
    assert "rollout 1 of 3 re-solves" in res.reason


def test_a_rollout_near_enough_ends_the_iteration(params, config, ideal, design, monkeypatch):
    target = target_state("ccw_to_cw", design)
    near = target + np.array([0.02, 0.0, 0.0])  # 0.05 scaled
    _rollout, calls = _fake_rollout([target + 0.2, near, target, target], monkeypatch)
    resolve, targets = _fake_resolve()
    monkeypatch.setattr(cal, "_resolve", resolve)
    res = calibrate_primitive(ideal, params, _with_iteration(config, 3, good_enough=0.1),
                              design=design)
    assert len(calls) == 2 and len(targets) == 1
    assert res.real.info["calibration"]["iteration"]["chosen"] == 1


def test_a_start_too_far_from_the_grid_point_is_rejected(params, config, ideal, design,
                                                         monkeypatch):
    target = target_state("ccw_to_cw", design)
    far = np.array(CENTRE) + [1.5, 0.0, 0.0]  # 3.75 grid steps of r away
    _fake_rollout([target, target], monkeypatch, start=far)
    res = calibrate_primitive(ideal, params, _with_iteration(config, 0), design=design)
    assert not res.accepted and res.reason.startswith("the guide reached a state 3.75")
    assert res.real is not None  # kept for inspection, not saved by the build


def test_an_infeasible_shift_is_halved(params, config, ideal, design, monkeypatch):
    target = target_state("ccw_to_cw", design)
    _rollout, calls = _fake_rollout([target + 0.05, target], monkeypatch)
    resolve, targets = _fake_resolve(fail_at=(1,))
    monkeypatch.setattr(cal, "_resolve", resolve)
    res = calibrate_primitive(ideal, params, _with_iteration(config, 1, gain=0.5),
                              design=design)
    shift = 0.5 * 0.05
    np.testing.assert_allclose(targets, [target - shift, target - shift / 2])
    it = res.real.info["calibration"]["iteration"]
    assert len(calls) == 2 and it["history"][1]["reference_target"] == pytest.approx(
        (target - shift / 2).tolist())


def test_a_failed_re_solve_ends_the_iteration_and_keeps_the_first_rollout(
        params, config, ideal, design, monkeypatch):
    target = target_state("ccw_to_cw", design)
    _rollout, calls = _fake_rollout([target + 0.05, target], monkeypatch)
    attempts = cal.BACKTRACKS + 1
    resolve, targets = _fake_resolve(fail_at=range(1, attempts + 1))
    monkeypatch.setattr(cal, "_resolve", resolve)
    res = calibrate_primitive(ideal, params, _with_iteration(config, 3), design=design)
    assert len(calls) == 1 and len(targets) == attempts
    it = res.real.info["calibration"]["iteration"]
    assert it["chosen"] == 0 and "Infeasible" in it["history"][1]["failed"]
    assert res.real.info["calibration"]["reference"] == {"kind": "ideal"}


def test_a_failed_re_solved_rollout_is_recorded_not_fatal(params, config, ideal, design,
                                                          monkeypatch):
    target = target_state("ccw_to_cw", design)
    blow_up = cal._TrackingFailed("SimulationError while tracking at step 7 (blowup): x",
                                  np.array(CENTRE))
    _rollout, calls = _fake_rollout([target + 0.05, target + 0.01, blow_up], monkeypatch)
    resolve, _ = _fake_resolve()
    monkeypatch.setattr(cal, "_resolve", resolve)
    res = calibrate_primitive(ideal, params, _with_iteration(config, 3), design=design)
    it = res.real.info["calibration"]["iteration"]
    assert len(calls) == 3 and len(it["history"]) == 3
    assert it["chosen"] == 1 and "step 7" in it["history"][2]["failed"]
    assert res.accepted


# --- one real iteration on the MuJoCo car ------------------------------------------------------

def test_iteration_on_the_car_moves_the_terminal_state_to_the_target(params, config, ideal,
                                                                     design):
    before = ideal.tau.copy()
    one = calibrate_primitive(ideal, params, _with_iteration(config, 0), design=design)
    res = calibrate_primitive(ideal, params, _with_iteration(config, 2), design=design)
    np.testing.assert_array_equal(ideal.tau, before)  # the ideal primitive is not touched
    it = res.real.info["calibration"]["iteration"]
    history = it["history"]
    assert len(history) == 3 and all("failed" not in h for h in history)
    # The first rollout is exactly the single-rollout calibration ...
    assert it["first_terminal_error"] == one.terminal_error
    # (the shift against the first miss, halved if that was infeasible)
    shift = config.iteration.gain * (np.array(one.real.terminal_state)
                                     - one.real.info["calibration"]["target"])
    moved = np.array(history[0]["reference_target"]) - np.array(history[1]["reference_target"])
    assert any(np.allclose(moved, shift / 2 ** j) for j in range(cal.BACKTRACKS + 1))
    # ... every rollout starts from the same switch state (deterministic guide) ...
    np.testing.assert_array_equal(res.real.initial_state, one.real.initial_state)
    # ... and on this grid point the re-solved reference ends much nearer the target
    # (measured: 0.49 -> 0.13).
    assert res.terminal_error == min(h["terminal_error"] for h in history)
    assert res.terminal_error < 0.5 * one.terminal_error
    ref = res.real.info["calibration"]["reference"]
    assert ref["kind"] == "re-solved" and len(ref["knots_X"]) == ref["N"] + 1
    # The re-solve is recorded as provenance and reproduces the reference that was tracked.
    # It starts from the state the guide reached, not from the grid point.
    ocp = cal._ocp_for(design)
    assert ref["knots_X"][0] == pytest.approx(res.real.initial_state.tolist(), abs=1e-6)
    sol = ocp.solve(res.real.initial_state, ref["target"],
                    guess=(ref["knots_X"], ref["knots_U"], ref["T_opt"]))
    assert sol.success and sol.T == pytest.approx(ref["T_opt"], abs=1e-3)


# --- the pipeline: settings in the state file, ideal/ untouched ----------------------------

def _sha(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_pipeline_records_the_settings_and_resumes_only_with_the_same(tmp_path, config):
    trajopt = dataclasses.replace(load_trajopt_config(), grid=((1.9,), (-1.0,), (1.9,)))
    cfg = _with_iteration(dataclasses.replace(config, acceptance=dataclasses.replace(
        config.acceptance, tolerance=50.0)), 1)

    def run(c):
        return calibrate_library(tmp_path, workers=1, progress=False, log=lambda s: None,
                                 trajopt_config=trajopt, calibration_config=c, table=False)

    first = run(cfg)
    ideal_files = sorted((tmp_path / "ideal").glob("*.json"))
    ideal_sha = {p.name: _sha(p) for p in ideal_files}
    assert first["accepted"] == 2 and first["iteration"]["iterations"] == 1
    assert sum(first["iteration"]["chosen_counts"].values()) == 2
    state = json.loads((tmp_path / STATE_FILE).read_text())
    assert all(e["iteration"] == {"iterations": 1, "gain": cfg.iteration.gain}
               and len(e["iteration_errors"]) == 2 for e in state.values())
    # Same settings: everything is reused. Other iteration settings: everything is redone.
    assert run(cfg)["resumed"] == 2
    other = run(_with_iteration(cfg, 1, gain=0.5))
    assert other["resumed"] == 0 and other["iteration"]["gain"] == 0.5
    state = json.loads((tmp_path / STATE_FILE).read_text())
    assert all(e["iteration"]["gain"] == 0.5 for e in state.values())
    # ideal/ holds the original optimiser primitives (the re-solves are only provenance).
    assert {p.name: _sha(p) for p in (tmp_path / "ideal").glob("*.json")} == ideal_sha
    target = [float(v) for v in trajopt.target]
    doc = json.loads(next((tmp_path / "ideal").glob("ccw_to_cw*.json")).read_text())
    assert doc["info"]["target"] == target
    real = json.loads(next((tmp_path / "real").glob("ccw_to_cw*.json")).read_text())
    assert real["info"]["calibration"]["iteration"]["gain"] == 0.5
    saved = json.loads((tmp_path / REPORT_FILE).read_text())
    assert saved["iteration"]["first_terminal_error"]["median"] is not None


def test_trajopt_guess_is_checked(design, ideal):
    ocp = cal._ocp_for(design)
    knots = cal._knots(ideal, ocp)
    assert knots is not None
    with pytest.raises(ValueError, match="not both"):
        ocp.solve(CENTRE, guess=knots, neighbour=object())
    with pytest.raises(ValueError, match="guess needs X"):
        ocp.solve(CENTRE, guess=(knots[0][:-1], knots[1], knots[2]))
    # Started from its own optimum, the solve stays there (a few iterations, same T).
    sol = ocp.solve(CENTRE, guess=knots)
    assert sol.success and sol.T == pytest.approx(knots[2], abs=1e-4)
    assert cal._knots(dataclasses.replace(ideal, info={}), ocp) is None
