"""Rescue guides and retried flips (calibration.toml [guide] gap_goal_*, rescue_*,
retry_guides; mjdrift.primitives.calibration): the order of the guides, the backed-off
approach targets and the retry of a rejected flip, with scripted drifts, approaches and
rollouts (no MuJoCo, no optimiser)."""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest

from mjdrift.params import ParameterError
from mjdrift.primitives import calibration as cal
from mjdrift.primitives.calibration import load_calibration_config, target_state

GRID = np.array([2.0, -0.7, 1.6])


@pytest.fixture(scope="module")
def config():
    # Without step 4b (the feedforward learning, tested in test_learning.py): these tests
    # are about the steps before it.
    base = load_calibration_config()
    return dataclasses.replace(base, learning=dataclasses.replace(base.learning, iterations=0.0))


@pytest.fixture(scope="module")
def design(params):
    return cal.Design.packaged(params)


def _pass(x, radius=1.0, beta=0.7):
    x = np.asarray(x, float)
    return cal._Pass(None, radius, None, beta, 10, x, 1.0, True, None, 10, 1.0, x)


# --- configuration and the goal ------------------------------------------------------------

@pytest.mark.parametrize("old, new, message", [
    ("retry_guides = 3", "retry_guides = 1.5", "retry_guides: must be a whole number"),
    ("rescue_radii = 3", "rescue_radii = 6", "rescue_radii: must be a whole number"),
    ("gap_goal_beta = 0.1", "gap_goal_beta = 0.0", "gap_goal_beta: must be > 0"),
])
def test_rescue_settings_are_validated(tmp_path, old, new, message):
    text = cal.CALIBRATION_FILE.read_text()
    assert old in text
    bad = tmp_path / "calibration.toml"
    bad.write_text(text.replace(old, new))
    with pytest.raises(ParameterError, match=message):
        load_calibration_config(bad)


def test_goal_excess_is_the_worst_coordinate_over_its_bound(config):
    goal = config.guide.gap_goal
    np.testing.assert_allclose(goal, [0.2, 0.1, 0.2])
    assert cal._goal_excess(GRID + [0.1, 0.05, -0.1], GRID, goal) == pytest.approx(0.5)
    assert cal._goal_excess(GRID + [0.0, 0.15, 0.0], GRID, goal) == pytest.approx(1.5)
    assert cal._goal_excess(GRID + [-0.3, 0.0, 0.1], GRID, goal) == pytest.approx(1.5)


# --- the order of the guides ---------------------------------------------------------------

def _scripted_guides(monkeypatch, first_x, rescue_xs):
    """guides() with the first guide passing at first_x and the rescue drifts at rescue_xs;
    returns the list of rescue drifts started so far (lazy) and the yielded passes."""
    started = []
    monkeypatch.setattr(cal, "_run_guide",
                        lambda *a, **k: (None, 10, 1.0, np.asarray(first_x, float), True))
    monkeypatch.setattr(cal, "_approach_passes", lambda drift, *a, **k: drift)

    def rescue(*args, **kwargs):
        for i, x in enumerate(rescue_xs):
            started.append(i)
            yield _pass(x, radius=0.6 + 0.1 * i), {"radius": 0.6 + 0.1 * i}

    monkeypatch.setattr(cal, "_rescue_passes", rescue)
    monkeypatch.setattr(cal, "_outcome", lambda p, record, rescued=False: (
        tuple(np.round(p.x, 6)), rescued, len(record)))
    return started


def test_a_first_guide_meeting_the_goal_comes_first_and_rescues_follow_lazily(
        params, config, design, monkeypatch):
    good = GRID + [0.05, 0.02, 0.05]
    rescue_xs = [GRID + [0.0, 0.3, 0.0], GRID + [0.1, 0.0, 0.1], GRID + [0.0, 0.0, 0.01]]
    started = _scripted_guides(monkeypatch, good, rescue_xs)
    gen = cal.guides(GRID, "ccw_to_cw", params, config, design=design)
    first = next(gen)
    assert first[:2] == (tuple(np.round(good, 6)), False) and started == []
    # Retries: only the rescue passes that meet the goal, in order.
    rest = list(gen)
    assert [r[0] for r in rest] == [tuple(np.round(x, 6)) for x in rescue_xs[1:]]
    assert all(r[1] for r in rest)


def test_a_first_guide_missing_the_goal_comes_after_the_rescues(params, config, design,
                                                               monkeypatch):
    far = GRID + [0.8, 0.3, 1.0]
    nearer = GRID + [0.3, 0.0, 0.0]  # misses the goal, nearer than the first guide
    ok = GRID + [0.0, 0.05, 0.0]
    _scripted_guides(monkeypatch, far, [nearer, ok])
    order = [r[:2] for r in cal.guides(GRID, "ccw_to_cw", params, config, design=design)]
    assert order == [(tuple(np.round(ok, 6)), True), (tuple(np.round(nearer, 6)), True),
                     (tuple(np.round(far, 6)), False)]
    # run_guide with rescue is the first of them; without, the first guide (as evaluation).
    assert cal.run_guide(GRID, "ccw_to_cw", params, config, design=design,
                         rescue=True)[0] == order[0][0]
    assert cal.run_guide(GRID, "ccw_to_cw", params, config, design=design)[0] == order[-1][0]


def test_without_rescue_the_first_guide_is_the_only_one(params, config, design, monkeypatch):
    _scripted_guides(monkeypatch, GRID + [0.8, 0.3, 1.0], [GRID])
    off = dataclasses.replace(config, guide=dataclasses.replace(config.guide, rescue_radii=0.0))
    assert len(list(cal.guides(GRID, "ccw_to_cw", params, off, design=design))) == 1


# --- backed-off approach targets -----------------------------------------------------------

def test_an_infeasible_approach_target_is_moved_back_towards_the_last_feasible(
        config, design, monkeypatch):
    drift_x = GRID + [0.4, 0.2, 0.4]
    targets = []

    def approach(start, target, design, guide, previous):
        targets.append(np.array(target))
        if len(targets) in (1, 2):  # the grid point and the first halving are infeasible
            return None, "failed: Infeasible_Problem_Detected"
        return SimpleNamespace(tag=len(targets)), "ok"

    reached = [GRID + [0.1, 0.0, 0.0], GRID + [0.01, 0.0, 0.0]]
    runs = []

    def run(approach=None, start=0, metric=None, stop_at=None):
        runs.append((approach.tag, metric))
        x = reached[len(runs) - 1]
        return None, 50 + len(runs), cal.scaled_distance(x, GRID, design.trajopt.scale), x, True

    monkeypatch.setattr(cal, "_approach", approach)
    drift = dataclasses.replace(_pass(drift_x), run=run)
    metric = lambda x: cal._goal_excess(x, GRID, config.guide.gap_goal)  # noqa: E731
    best = cal._approach_passes(drift, GRID, design, config.guide, 2, 2, metric)
    np.testing.assert_allclose(targets[0], GRID)
    np.testing.assert_allclose(targets[1], drift_x + 0.5 * (GRID - drift_x))
    np.testing.assert_allclose(targets[2], drift_x + 0.25 * (GRID - drift_x))
    # The next target moves against the pass's miss from the last feasible target.
    np.testing.assert_allclose(targets[3], targets[2] - config.guide.approach_gain
                               * (reached[0] - GRID))
    assert [r[1] is metric for r in runs] == [True, True]
    assert best.k == 52 and best.approach.tag == 4
    assert len(best.history) == 4 and "Infeasible" in best.history[0]["trajopt"]
    # Without backtracks (the first guide) the first infeasible target ends the solves.
    targets.clear()
    runs.clear()
    assert cal._approach_passes(drift, GRID, design, config.guide, 2, 0, None) is not drift
    assert len(targets) == 1 and runs == []


# --- a rejected flip is tried again from the next guide ------------------------------------

def _guide(tag, rescued):
    return SimpleNamespace(tag=tag, rescued=rescued, radius=1.0, switch_step=100,
                           sim=SimpleNamespace(control_dt=0.01), drift_state=None,
                           drift_distance=None, approach=None, drift_settled=True,
                           approach_history=[], beta=0.7, rescue=[{"radius": 1.0}])


def _scripted_flips(monkeypatch, design, guides, terminals):
    """calibrate_primitive's guides and one rollout per guide ending at terminals[tag]."""
    used = []

    def rollout(reference, guide, direction, params, config, design_):
        used.append(guide.tag)
        tau = np.tile([*GRID, 80.0, 0.1], (5, 1))
        tau[-1, :3] = terminals[guide.tag]
        err = cal.scaled_distance(terminals[guide.tag], target_state(direction, design),
                                  design.trajopt.scale)
        return cal._Rollout(reference, guide, tau, (1.0, 2.0, 3.0),
                            [cal.TrackingStatus()] * 4, err)

    monkeypatch.setattr(cal, "guides", lambda *a, **k: iter(guides))
    monkeypatch.setattr(cal, "_rollout", rollout)
    return used


def _ideal():
    tau = np.tile([*GRID, 80.0, 0.1], (5, 1))
    return cal.Primitive("ccw_to_cw", "ideal", 0.01, tau, 0.0, 0.0, 0.0, tuple(GRID), {})


def test_a_rejected_flip_is_retried_from_the_next_guide(params, config, design, monkeypatch):
    target = target_state("ccw_to_cw", design)
    terminals = {"first": target + [0.5, 0.0, 0.0], "r1": target + [0.02, 0.0, 0.0],
                 "r2": target}
    used = _scripted_flips(monkeypatch, design, [_guide("first", False), _guide("r1", True),
                                                 _guide("r2", True)], terminals)
    cfg = dataclasses.replace(config, iteration=dataclasses.replace(config.iteration,
                                                                    iterations=0.0))
    res = cal.calibrate_primitive(_ideal(), params, cfg, design=design)
    assert used == ["first", "r1"] and res.accepted
    attempts = res.real.info["calibration"]["guide_attempts"]
    assert [a["accepted"] for a in attempts] == [False, True]
    assert res.real.info["calibration"]["guide_rescue"] == [{"radius": 1.0}]


def test_retries_are_capped_but_the_first_guide_is_always_tried(params, config, design,
                                                                 monkeypatch):
    target = target_state("ccw_to_cw", design)
    terminals = {"r1": target + [0.5, 0.0, 0.0], "r2": target, "first": target + [0.3, 0, 0]}
    used = _scripted_flips(monkeypatch, design, [_guide("r1", True), _guide("r2", True),
                                                 _guide("first", False)], terminals)
    cfg = dataclasses.replace(
        config, iteration=dataclasses.replace(config.iteration, iterations=0.0),
        guide=dataclasses.replace(config.guide, retry_guides=1.0))
    res = cal.calibrate_primitive(_ideal(), params, cfg, design=design)
    assert used == ["r1", "first"] and not res.accepted
    # With none accepted, the attempt nearest acceptance is reported.
    assert res.terminal_error == pytest.approx(0.3 / design.trajopt.scale[0])
    assert len(res.info["guide_attempts"]) == 2
