"""Calibration of primitives on the MuJoCo car (mjdrift.primitives.calibration), end to end on
a synthetic "ideal" primitive: an open-loop manoeuvre recorded on the car itself from the very
state the guide reaches, so tracking it from there must reproduce it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mjdrift.params import ParameterError
from mjdrift.primitives import calibration as cal
from mjdrift.primitives.calibration import (
    CalibrationResult,
    Design,
    calibrate_many,
    calibrate_primitive,
    guide_radius,
    load_calibration_config,
    run_guide,
    target_state,
)
from mjdrift.primitives.primitive import Primitive, displacement_from_poses, integrate_poses
from mjdrift.primitives.target import scaled_distance, target_radius
from mjdrift.sim.simulator import SimulationError, reduced_from_full

GRID_POINT = (1.9, -1.0, 1.9)  # a sustained-drift-compatible grid point (R = 1 m)


@pytest.fixture(scope="module")
def config():
    # No feedforward advance: the synthetic reference holds the commands actually applied.
    # One rollout: these tests are about steps 1-3 and 5 (the iteration has its own tests in
    # test_calibration_iteration.py; the synthetic primitive has no optimiser to re-solve).
    # No settling tail: the recorded manoeuvre is replayed sample for sample.
    # No retries from rescue guides: a rejected flip stays the first guide's (the rescue has
    # its own tests below).
    # No feedforward learning and no landing-gap bound: the hand-made flick is not built to
    # land on a touching circle (step 4b has its own tests in test_learning.py).
    base = load_calibration_config()
    return dataclasses.replace(
        base, tracking=dataclasses.replace(base.tracking, feedforward_advance=0.0),
        guide=dataclasses.replace(base.guide, retry_guides=0.0),
        iteration=dataclasses.replace(base.iteration, iterations=0.0),
        learning=dataclasses.replace(base.learning, iterations=0.0),
        acceptance=dataclasses.replace(base.acceptance, settle_tail=0.0, landing_gap_max=10.0))


@pytest.fixture(scope="module")
def design(params):
    return Design.packaged(params)


def _flick_commands() -> list[tuple[float, float]]:
    """(delta, omega) of a hand-made flick: near-rolling wheels with right lock (the yaw rate
    reverses), a burst of wheel speed, then countersteer with spinning wheels (1.5 s)."""
    return [(-0.45, 40.0)] * 60 + [(-0.2, 100.0)] * 30 + [(0.2, 95.0)] * 60


@pytest.fixture(scope="module")
def synthetic(params, config, design):
    """The recorded manoeuvre as an ideal ccw_to_cw primitive at GRID_POINT."""
    guide = run_guide(GRID_POINT, "ccw_to_cw", params, config, design=design)
    sim = guide.sim
    rows, poses = [], [sim.measured[:3].copy()]
    for delta, omega in _flick_commands():
        state = sim.measured
        sim.step(delta, omega)
        rows.append([*reduced_from_full(state), sim.command[1], sim.command[0]])
        poses.append(sim.measured[:3].copy())
    rows.append([*reduced_from_full(sim.measured), sim.command[1], sim.command[0]])
    tau = np.array(rows)
    poses = np.array(poses)
    poses[:, 2] = np.unwrap(poses[:, 2])
    dx, dy, dpsi = displacement_from_poses(poses)
    return Primitive("ccw_to_cw", "ideal", params.sim.control_dt, tau, dx, dy, dpsi, GRID_POINT,
                     {"source": "recorded open-loop flick"})


def _accepting(config, design, prim, tolerance=0.3):
    """(config, design) whose target is the synthetic primitive's own terminal state."""
    acc = dataclasses.replace(config.acceptance, tolerance=tolerance)
    trajopt = dataclasses.replace(design.trajopt, target=tuple(prim.terminal_state))
    return dataclasses.replace(config, acceptance=acc), Design(design.bike, trajopt)


# --- configuration and helpers ------------------------------------------------------------

def test_config_loads_and_is_validated(tmp_path):
    cfg = load_calibration_config()
    assert cfg.acceptance.tolerance > 0 and cfg.guide.timeout > cfg.guide.window
    text = cal.CALIBRATION_FILE.read_text().replace("min_speed = 0.8", "min_speed = -0.8")
    bad = tmp_path / "calibration.toml"
    bad.write_text(text)
    with pytest.raises(ParameterError, match="min_speed"):
        load_calibration_config(bad)


def test_target_is_mirrored_for_cw_to_ccw(design):
    a = target_state("ccw_to_cw", design)
    b = target_state("cw_to_ccw", design)
    np.testing.assert_allclose(a, [-1.9, 1.0, 1.9])
    np.testing.assert_allclose(b, [1.9, -1.0, 1.9])


def test_guide_radius_follows_the_drift_manifold(config, design):
    g, m = config.guide, design
    assert guide_radius((1.9, -1.0, 1.9), g, m) == pytest.approx(1.0, abs=0.03)
    assert guide_radius((1.5, -1.0, 2.3), g, m) == pytest.approx(g.radius_max)
    assert guide_radius((2.3, -1.0, 1.5), g, m) < 0.75
    # A small |beta| is not held on a tight circle: the radius floor rises.
    assert guide_radius((2.3, -0.7, 1.5), g, m) == pytest.approx(g.low_beta_radius_min)


def test_guide_reaches_a_sustained_compatible_grid_point(params, config, design):
    guide = run_guide(GRID_POINT, "ccw_to_cw", params, config, design=design)
    assert guide.distance < 0.2
    assert guide.approach is None  # the drift itself is near enough (approach_skip)
    assert guide.distance == pytest.approx(
        scaled_distance(guide.reached_state, GRID_POINT, design.trajopt.scale))
    mirrored = run_guide((-1.9, 1.0, 1.9), "cw_to_ccw", params, config, design=design)
    assert mirrored.circle.direction == "cw" and mirrored.distance < 0.2


def test_guide_approach_reaches_a_grid_point_that_is_no_steady_drift(params, config, design):
    """(2.3, -1.0, 2.3) has r V = 5.3 m/s^2, far above the car's grip: the sustained drift
    stops about 1 scaled unit short; the approach carries the car through the point."""
    point = np.array([2.3, -1.0, 2.3])
    guide = run_guide(point, "ccw_to_cw", params, config, design=design)
    assert guide.drift_distance > 0.5 and guide.approach is not None
    assert guide.distance < 0.25 * guide.drift_distance
    assert np.all(np.abs(guide.reached_state - point) <= [0.08, 0.05, 0.08])
    assert guide.approach_history and all("trajopt" in h for h in guide.approach_history)
    # Every rollout starts from the same switch state: the simulator is restored to its
    # snapshot there (the approach itself resumed from the drift's snapshot), the same bits
    # as the guide replayed from its reset in a new simulator.
    first = guide.fresh_sim()
    switch = first.measured.copy()
    np.testing.assert_allclose(first.measured_reduced_state(), guide.reached_state)
    commands = [(-0.3, 60.0)] * 80 + [(0.2, 90.0)] * 40
    ran = [first.step(*c).measured.copy() for c in commands]
    again = guide.fresh_sim()
    np.testing.assert_array_equal(again.measured, switch)
    replayed = guide.replay()
    assert replayed is not again
    for sim in (again, replayed):
        np.testing.assert_array_equal([sim.step(*c).measured.copy() for c in commands], ran)


def test_a_guide_under_noise_is_replayed_for_each_rollout(params, config, design):
    """Pose noise: the estimator is not snapshot, so every rollout gets the guide run again."""
    guide = run_guide(GRID_POINT, "ccw_to_cw", params, config, design=design, noise=True)
    first = guide.fresh_sim()
    switch = first.measured.copy()
    first.step(-0.3, 60.0)
    again = guide.fresh_sim()
    assert again is not first
    np.testing.assert_array_equal(again.measured, switch)


# --- end to end -----------------------------------------------------------------------------

def test_end_to_end_reproduces_a_feasible_reference(params, config, design, synthetic):
    cfg, des = _accepting(config, design, synthetic)
    res = calibrate_primitive(synthetic, params, cfg, design=des)
    assert isinstance(res, CalibrationResult) and res.accepted, res.reason
    real = res.real
    assert real.kind == "real" and real.direction == "ccw_to_cw" and real.T == synthetic.T
    assert real.grid_point == GRID_POINT
    # Initial state = the state at the switch (the same guide run as the one recorded from).
    np.testing.assert_array_equal(real.initial_state, res.reached_state)
    np.testing.assert_allclose(real.initial_state, synthetic.initial_state, atol=1e-12)
    assert res.distance_from_grid == pytest.approx(
        scaled_distance(res.reached_state, GRID_POINT, design.trajopt.scale))
    # Tracking a feasible reference from its own start: the car does it again.
    np.testing.assert_allclose(real.tau, synthetic.tau, atol=1e-6)
    assert res.terminal_error < 1e-6
    assert res.wall_time_s > 0 and real.info["calibration"]["guide_radius"] > 0


def test_a_flip_landing_beyond_the_gap_bound_is_rejected_with_its_gap(params, config, design,
                                                                        synthetic):
    cfg, des = _accepting(config, design, synthetic)
    cfg = dataclasses.replace(cfg, acceptance=dataclasses.replace(cfg.acceptance,
                                                                  landing_gap_max=1e-4))
    res = calibrate_primitive(synthetic, params, cfg, design=des)
    assert not res.accepted and "landing gap" in res.reason, res.reason
    gap = res.info["landing_gap"]
    assert abs(gap) > 1e-4 and f"{gap:+.3f}" in res.reason
    # on the circles of the target drift (here the flick's own end: |V / r|)
    assert res.real.landing_gap(target_radius(des.trajopt.target)) == pytest.approx(gap)
    assert res.info["path_deviation"] >= 0 and res.info["learning"] == {"enabled": False}


def test_real_displacement_matches_the_recorded_poses(params, config, synthetic):
    res = calibrate_primitive(synthetic, params, config)
    real = res.real
    # Replay the recorded commands from the same switch state; collect the CoM poses.
    guide = run_guide(GRID_POINT, "ccw_to_cw", params, config)
    sim = guide.sim
    poses = [sim.measured[:3].copy()]
    for omega, delta in real.tau[:-1, 3:5]:
        sim.step(delta, omega)
        poses.append(sim.measured[:3].copy())
    poses = np.array(poses)
    np.testing.assert_allclose([reduced_from_full(s) for s in [sim.measured]],
                               [real.terminal_state], atol=1e-9)
    poses[:, 2] = np.unwrap(poses[:, 2])
    np.testing.assert_allclose(real.displacement, displacement_from_poses(poses), atol=1e-9)
    # And it agrees with integrating the reduced state (eq. xypsi) to a few centimetres.
    integrated = displacement_from_poses(integrate_poses(real.tau, real.dt))
    np.testing.assert_allclose(real.displacement, integrated, atol=0.05)


def test_impossible_tolerance_is_rejected_with_a_reason(params, config, design, synthetic):
    strict = dataclasses.replace(config, acceptance=dataclasses.replace(config.acceptance,
                                                                       tolerance=1e-6))
    res = calibrate_primitive(synthetic, params, strict)
    assert not res.accepted
    assert res.reason.startswith("terminal error") and "tolerance 1e-06" in res.reason
    assert res.real is not None and res.terminal_error > 1e-6
    expected = scaled_distance(res.real.terminal_state, target_state("ccw_to_cw", design),
                               design.trajopt.scale)
    assert res.terminal_error == pytest.approx(expected)


def test_a_rollout_that_loses_its_speed_is_rejected(params, config, design, synthetic):
    cfg, des = _accepting(config, design, synthetic)
    slowest = float(synthetic.tau[:, 2].min())
    cfg = dataclasses.replace(cfg, acceptance=dataclasses.replace(cfg.acceptance,
                                                                 min_speed=slowest + 0.5))
    res = calibrate_primitive(synthetic, params, cfg, design=des)
    assert not res.accepted and res.reason.startswith("speed fell to")
    assert res.real is not None and res.real.info["calibration"]["min_speed"] < slowest + 0.5


def test_the_settling_tail_extends_the_real_primitive(params, config, design, synthetic):
    cfg, des = _accepting(config, design, synthetic)
    cfg = dataclasses.replace(cfg, acceptance=dataclasses.replace(cfg.acceptance,
                                                                 settle_tail=0.3))
    res = calibrate_primitive(synthetic, params, cfg, design=des)
    assert res.real.T == synthetic.T + 30  # 0.3 s of the final sample held, recorded


def test_a_drift_that_never_settles_hands_its_nearest_late_state_to_the_approach(
        params, config, design):
    never = dataclasses.replace(config, guide=dataclasses.replace(config.guide,
                                                                 settle_e_slip=1e-9))
    guide = run_guide(GRID_POINT, "ccw_to_cw", params, never, design=design)
    assert not guide.drift_settled
    # The state nearest the grid point within the last window before the timeout.
    window = int(round(never.guide.window / params.sim.control_dt))
    timeout = int(round(never.guide.timeout / params.sim.control_dt))
    start = guide.switch_step if guide.approach is None else None
    if start is not None:
        assert timeout - window <= start <= timeout
    assert guide.distance < 0.3


def test_simulation_error_while_tracking_is_a_rejection(params, config, synthetic, monkeypatch):
    class Failing(cal.PrimitiveTracker):
        def __call__(self, state, k):
            if k == 5:
                raise SimulationError("test blow-up", 0.05, "blowup")
            return super().__call__(state, k)

    monkeypatch.setattr(cal, "PrimitiveTracker", Failing)
    res = calibrate_primitive(synthetic, params, config)
    assert not res.accepted and "SimulationError while tracking at step 5" in res.reason
    assert res.real is None and res.reached_state is not None


def test_deterministic_for_a_seed(params, config, synthetic):
    a = calibrate_primitive(synthetic, params, config, seed=3)
    b = calibrate_primitive(synthetic, params, config, seed=3)
    np.testing.assert_array_equal(a.real.tau, b.real.tau)
    assert a.real.displacement == b.real.displacement
    assert (a.accepted, a.reason, a.terminal_error) == (b.accepted, b.reason, b.terminal_error)


def test_calibrate_many_in_two_processes(params, config, synthetic):
    seen: list[CalibrationResult] = []
    ideals = [synthetic, synthetic.mirrored()]
    results = calibrate_many(ideals, workers=2, on_result=seen.append, params=params,
                             config=config, progress=False)
    assert len(seen) == 2 and [r.direction for r in results] == ["ccw_to_cw", "cw_to_ccw"]
    assert all(r.real is not None and r.real.direction == r.direction for r in results)
    single = calibrate_primitive(synthetic, params, config)
    np.testing.assert_array_equal(results[0].real.tau, single.real.tau)


def test_the_design_of_a_library_is_read_from_its_provenance(params, design):
    import json

    from mjdrift.primitives.library import DEFAULT_DIR

    manifest = json.loads((DEFAULT_DIR / "manifest.json").read_text())
    recorded = Design.of_library(manifest["provenance"])
    assert recorded is not None and recorded.bike == design.bike
    assert recorded.trajopt == dataclasses.replace(design.trajopt, source=recorded.trajopt.source)
    assert Design.of_library({}) is None and Design.of_library({"inputs": {"design": 1}}) is None
