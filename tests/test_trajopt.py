"""Inertia-drift trajectory optimisation (eq. opt): dynamics, bounds, terminal set, resampling,
body-frame displacement, mirror symmetry, failure reporting."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mjdrift.design import bicycle as bk
from mjdrift.params import ParameterError
from mjdrift.primitives import trajopt as to
from mjdrift.primitives.primitive import displacement_from_poses

CENTRE = (1.9, -1.0, 1.9)
NEIGHBOUR = (1.9, -1.0, 2.3)
MIRROR = np.array([-1.0, -1.0, 1.0])  # (r, beta, V) -> mirror image


@pytest.fixture(scope="module")
def setup():
    # Fresh from disk: bicycle.toml may be rewritten by an identification run.
    bike = bk.load_bicycle()
    config = to.load_trajopt_config()
    return bike, config, to.InertiaDriftOcp(bike, config)


@pytest.fixture(scope="module")
def solutions(setup):
    _bike, _config, ocp = setup
    centre = ocp.solve(CENTRE)
    neighbour = ocp.solve(NEIGHBOUR, neighbour=centre)
    return {"centre": centre, "neighbour": neighbour}


def _scaled(config, err):
    return float(np.linalg.norm(np.asarray(err) / np.asarray(config.scale)))


@pytest.mark.parametrize("name", ["centre", "neighbour"])
def test_solution_is_dynamically_feasible_within_bounds(setup, solutions, name):
    bike, config, ocp = setup
    sol = solutions[name]
    o = config.ocp
    assert sol.success, sol.status
    assert sol.warm == (name == "neighbour")
    # Re-integrate the optimiser's inputs with the numpy model (fine RK4, independent of the
    # CasADi transcription): the knots and the arrival must agree.
    X = to.simulate_inputs(bike, sol.x0, sol.U, sol.T, steps_per_interval=20)
    assert np.abs(X - sol.X).max() < 1e-3
    assert _scaled(config, X[-1] - sol.x_des) <= 2 * o.eps
    assert sol.terminal_error <= 1.01 * o.eps
    assert np.allclose(sol.X[0], sol.x0, atol=1e-8)
    # The final time is free: the optimum lies strictly inside its bounds.
    assert o.T_min + 0.1 < sol.T < o.T_max - 0.1
    assert np.all(np.abs(sol.U[:, 0]) <= ocp.delta_max + 1e-8)
    assert np.all(sol.U[:, 1] >= -1e-6) and np.all(sol.U[:, 1] <= ocp.omega_max + 1e-6)
    assert np.all(sol.X[:, 2] >= o.V_floor - 1e-6)
    # The reported cost is the running cost of eq. opt on the normalised inputs plus the
    # input-change penalty and the time weight.
    h = sol.T / sol.U.shape[0]
    un = sol.U / np.array([ocp.delta_max, ocp.omega_max])
    cost = h * np.sum(o.r_delta * un[:, 0] ** 2 + o.r_omega * un[:, 1] ** 2)
    cost += o.r_rate * np.sum(np.diff(un, axis=0) ** 2) + o.r_time * sol.T
    assert sol.cost == pytest.approx(cost, rel=1e-9)


def test_primitive_samples_the_solution_at_the_control_period(setup, solutions):
    bike, config, ocp = setup
    sol = solutions["centre"]
    prim = to.to_primitive(ocp, sol, CENTRE)
    assert prim.direction == "ccw_to_cw" and prim.kind == "ideal"
    assert prim.dt == config.control_dt
    assert prim.T == round(sol.T / prim.dt) + 1
    assert prim.tau[0, :3] == pytest.approx(CENTRE)
    assert _scaled(config, prim.terminal_state - sol.x_des) <= 2 * config.ocp.eps
    assert np.all(np.abs(prim.tau[:, 4]) <= ocp.delta_max + 1e-8)
    assert np.all((prim.tau[:, 3] >= -1e-6) & (prim.tau[:, 3] <= ocp.omega_max + 1e-6))
    # Samples lie on the transcribed trajectory: compare with the knots by interpolation.
    t = np.arange(prim.T) * prim.dt
    for c in range(3):
        knots = np.interp(t, sol.times, sol.X[:, c])
        assert np.abs(knots - prim.tau[:, c]).max() < 0.1
    # Played back zero-order-hold at the control rate, the stored inputs still arrive.
    u = prim.tau[:-1][:, [4, 3]]
    X = to.simulate_inputs(bike, prim.initial_state, u, prim.duration, steps_per_interval=5)
    assert _scaled(config, X[-1] - sol.x_des) <= 3 * config.ocp.eps


def test_displacement_matches_the_full_planar_dynamics(setup, solutions):
    bike, _config, ocp = setup
    sol = solutions["centre"]
    prim = to.to_primitive(ocp, sol, CENTRE)
    # Independent check: integrate the world-frame model (eq. xypsi with the same tyres) under
    # the optimiser's inputs from a rotated, translated start; read the end in its body frame.
    pose0 = np.array([0.3, -1.2, 0.7])
    X = bk.full_from_reduced(pose0, sol.x0)
    steps = 20
    dt = sol.T / sol.U.shape[0] / steps
    poses = [X[:3].copy()]
    for u in sol.U:
        for _ in range(steps):
            k1 = bk.full_dynamics(X, u, bike)
            k2 = bk.full_dynamics(X + 0.5 * dt * k1, u, bike)
            k3 = bk.full_dynamics(X + 0.5 * dt * k2, u, bike)
            k4 = bk.full_dynamics(X + dt * k3, u, bike)
            X = X + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        poses.append(X[:3].copy())
    dx, dy, dpsi = displacement_from_poses(np.array(poses))
    # Different quadrature and end time (round(T/dt) samples): agree to about a centimetre.
    assert (prim.dx_b, prim.dy_b, prim.dpsi) == pytest.approx((dx, dy, dpsi), abs=0.03)


def test_mirrored_primitive_equals_the_directly_solved_mirror_problem(setup, solutions):
    _bike, config, ocp = setup
    sol = solutions["centre"]
    prim = to.to_primitive(ocp, sol, CENTRE)
    mirrored = prim.mirrored()
    assert mirrored.direction == "cw_to_ccw"
    assert mirrored.initial_state == pytest.approx(MIRROR * CENTRE)
    # Started from the mirror image of the optimum (the cost is flat enough that two cold
    # starts, mirror images to the last bit, may end on neighbouring local optima), IPOPT
    # stays there: the mirrored optimum is a solution of the mirrored problem.
    direct = ocp.solve(MIRROR * CENTRE, x_des=MIRROR * np.array(config.target),
                       guess=(sol.X * MIRROR, sol.U * [-1.0, 1.0], sol.T))
    assert direct.success, direct.status
    dprim = to.to_primitive(ocp, direct, MIRROR * CENTRE)
    assert dprim.direction == "cw_to_ccw"
    assert direct.T == pytest.approx(sol.T, rel=1e-6)
    assert direct.cost == pytest.approx(sol.cost, rel=1e-6)
    assert dprim.T == mirrored.T
    assert np.abs(dprim.tau - mirrored.tau).max() < 1e-5 * np.abs(prim.tau).max()
    assert dprim.displacement == pytest.approx(mirrored.displacement, abs=1e-6)
    assert mirrored.terminal_state == pytest.approx(MIRROR * prim.terminal_state)


def test_failures_are_reported_with_ipopt_status(setup):
    bike, config, _ocp = setup
    # A coarse transcription keeps the extra solver build cheap; 3 iterations cannot converge.
    tiny = dataclasses.replace(
        config,
        grid=((1.9,), (-1.0,), (1.9,)),
        ocp=dataclasses.replace(config.ocp, N=10, arrival_intervals=5),
        ipopt={**config.ipopt, "max_iter": 3},
    )
    (result,) = to.solve_grid(bike, tiny)
    assert not result.success and result.primitive is None
    assert "Maximum_Iterations_Exceeded" in result.reason
    assert to.ideal_primitives([result]) == []


def test_continuation_starts_at_the_centre():
    order = to._continuation_order((3, 3, 3))
    assert order[0] == (1, 1, 1)
    assert len(set(order)) == 27
    # Every later point has an already-visited neighbour (one index step) to warm-start from.
    for n, q in enumerate(order[1:], start=1):
        assert any(sum(abs(a - b) for a, b in zip(q, s, strict=True)) == 1 for s in order[:n])


def test_bad_config_is_refused(tmp_path):
    text = to.TRAJOPT_FILE.read_text().replace("N = 60", "N = 0")
    bad = tmp_path / "trajopt.toml"
    bad.write_text(text)
    with pytest.raises(ParameterError, match="N"):
        to.load_trajopt_config(bad)
    bad.write_text(to.TRAJOPT_FILE.read_text().replace("beta0 = [", "beta0 = [0.5, "))
    with pytest.raises(ParameterError, match="beta0 < 0"):
        to.load_trajopt_config(bad)


def test_a_fast_start_sheds_its_speed_before_mid_manoeuvre(setup, solutions):
    _bike, config, _ocp = setup
    sol = solutions["neighbour"]  # V0 = 2.3 m/s, above V_max
    o, n = config.ocp, sol.X.shape[0] - 1
    assert sol.X[0, 2] > o.V_max
    # The ceiling falls linearly from V0 to V_max at the middle knot and stays there.
    ceiling = o.V_max + (sol.X[0, 2] - o.V_max) * np.clip(1 - np.arange(n + 1) / (n / 2), 0, 1)
    assert np.all(sol.X[:, 2] <= ceiling + 1e-6)
    assert np.all(sol.X[n // 2:, 2] <= o.V_max + 1e-6)


def test_a_slow_start_is_not_excluded_by_the_speed_floor(setup, solutions):
    _bike, config, ocp = setup
    slow = np.array([1.9, -1.0, config.ocp.V_floor - 0.1])
    sol = ocp.solve(slow, neighbour=solutions["centre"])
    assert sol.success and sol.X[0, 2] == pytest.approx(slow[2], abs=1e-6)


def test_config_for_design_moves_target_and_grid_with_the_model(setup):
    bike, config, _ocp = setup
    assert to.config_for_design(config, bike, reference=bike) is config
    slippery = dataclasses.replace(bike, D=bike.D * 0.8)
    moved = to.config_for_design(config, slippery, reference=bike)
    s = moved.target[2] / config.target[2]
    # A Pacejka D of 0.8 x: the same circle and sideslip at about sqrt(0.8) x the speed.
    assert s == pytest.approx(np.sqrt(0.8), rel=0.02)
    assert moved.target[1] == config.target[1] and moved.grid[1] == config.grid[1]
    assert moved.target[2] / moved.target[0] == pytest.approx(config.target[2] / config.target[0])
    assert moved.grid[2] == pytest.approx(tuple(v * s for v in config.grid[2]))
    assert moved.ocp.V_floor == pytest.approx(config.ocp.V_floor * s)
