"""The residual diagnostics (mjdrift.design.residual_cause) on synthetic signals, and the
optional chassis log of the identification experiments on one short MuJoCo run."""

from __future__ import annotations

import numpy as np
import pytest

from mjdrift.design import bicycle as bk
from mjdrift.design import identification as ident
from mjdrift.design import residual_cause as rc
from mjdrift.primitives import experiments


def _data(n_runs: int = 3, n: int = 400, dt: float = 0.01) -> ident.TransientData:
    """TransientData of n_runs runs of n samples (a constant state at 1 m/s, zero inputs: the
    signals are separate), all samples valid but a filter half-window at each end."""
    runs = [{"name": f"r{k}", "kind": "ou", "state": np.tile([0.0, 0.0, 1.0], (n, 1)),
             "inputs": np.zeros((n, 2))} for k in range(n_runs)]
    return ident.transient_data(runs, dt)


def test_band_limited_keeps_only_its_band():
    data = _data()
    t = np.arange(len(data.state)) * data.dt
    low, high = np.sin(2 * np.pi * 1.0 * t), 0.5 * np.sin(2 * np.pi * 10.0 * t)
    out = rc.band_limited(low + high, data, 4.0, np.inf)
    keep = high[data.valid]
    # Runs are not whole periods long: leakage, but most energy ends up in the right band.
    assert np.corrcoef(out, keep)[0, 1] > 0.95
    assert out @ out == pytest.approx(keep @ keep, rel=0.1)


def test_explained_share_of_a_scaled_copy_is_one_and_of_noise_about_zero():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(500, 1))
    share, c = rc.explained_share(3.0 * x[:, 0], x, 3.0 * x[:, 0], x)
    assert share == pytest.approx(1.0) and c[0] == pytest.approx(3.0)
    y = rng.normal(size=500)
    share, _ = rc.explained_share(y, x, rng.normal(size=500), rng.normal(size=(500, 1)))
    assert share < 0.05


def test_coherence_of_a_filtered_copy_is_high_and_of_independent_noise_low():
    data = _data(4, 600)
    rng = np.random.default_rng(1)
    x = rng.normal(size=len(data.state))
    y = rc.second_order_lag(x, data, 2 * np.pi * 8.0, 0.7)  # linear: coherence 1
    f, coh = rc.coherence(y, x, data)
    assert np.all(coh[(f > 1) & (f < 10)] > 0.9)
    _, coh = rc.coherence(rng.normal(size=len(x)), x, data)
    assert np.mean(coh) < 0.2


def test_second_order_lag_settles_on_its_input_and_lags_a_fast_sine():
    data = _data(1, 400)
    step = np.ones(len(data.state))
    assert rc.second_order_lag(step, data, 40.0, 0.8)[-1] == pytest.approx(1.0, abs=1e-6)
    t = np.arange(400) * data.dt
    fast = np.sin(2 * np.pi * 12.0 * t)
    out = rc.second_order_lag(fast, data, 2 * np.pi * 4.0, 0.7)
    assert np.std(out[200:]) < 0.2 * np.std(fast[200:])  # three times the corner: attenuated


def test_rdot_with_the_models_own_loads_is_the_models_rdot():
    p = bk.BicycleParams(mass=3.0, yaw_inertia=0.045, lf=0.16, lr=0.14, wheel_radius=0.05,
                         B=8.0, C=1.2, D=0.38, E=0.3, gravity=9.81, slip_eps=0.05,
                         max_steer=0.45, omega_max=200.0, track=0.24, cg_height=0.07)
    rng = np.random.default_rng(2)
    state = np.column_stack([rng.uniform(-2.5, 2.5, 50), rng.uniform(-1.2, 1.2, 50),
                             rng.uniform(1.2, 2.5, 50)])
    inputs = np.column_stack([rng.uniform(-0.4, 0.4, 50), rng.uniform(30.0, 180.0, 50)])
    f = bk.reduced_dynamics(state, inputs, p)
    # The model's quasi-static loads are the transfer of its own acceleration.
    fxb = f[:, 2] * np.cos(state[:, 1]) - state[:, 2] * np.sin(state[:, 1]) * (
        f[:, 1] + state[:, 0])
    ax, ay = rc.body_acceleration(state, f)
    assert ax == pytest.approx(fxb)
    loads = rc.transfer_loads(ax, ay, p)
    assert loads.sum(axis=1) == pytest.approx(np.full(50, p.mass * p.gravity))
    assert rc.rdot_with_loads(state, inputs, loads, p) == pytest.approx(f[:, 0], rel=1e-9,
                                                                         abs=1e-9)
    with pytest.raises(ValueError, match="double-track"):
        rc.rdot_with_loads(state, inputs, loads,
                           bk.BicycleParams(**{**p.__dict__, "track": 0.0, "cg_height": 0.0}))


def test_raw_content_above_the_prefilter_band_mostly_vanishes():
    data = _data(2, 500)
    t = np.arange(len(data.state)) * data.dt
    slow = np.sin(2 * np.pi * 1.0 * t)  # a yaw rate with only slow content
    assert np.max(np.abs(rc.raw_content_above(slow, data, 8.0)[data.valid])) < 0.05
    fast = 0.01 * np.sin(2 * np.pi * 40.0 * t)  # the wheel hop's frequency
    leak = rc.raw_content_above(slow + fast, data, 8.0)
    truth = 0.01 * 2 * np.pi * 40.0  # its raw yaw-acceleration amplitude, rad/s^2
    assert 0.0 < np.max(np.abs(leak[data.valid])) < 0.2 * truth


def test_stack_extra_follows_transient_data():
    runs = [{"name": "eq", "kind": "equilibrium", "state": np.zeros((100, 3)),
             "inputs": np.zeros((100, 2)), "x": np.full((100, 1), 9.0)},
            {"name": "short", "kind": "ou", "state": np.zeros((20, 3)),
             "inputs": np.zeros((20, 2)), "x": np.full((20, 1), 8.0)},
            {"name": "a", "kind": "ou", "state": np.zeros((60, 3)),
             "inputs": np.zeros((60, 2)), "x": np.full((60, 1), 1.0)},
            {"name": "b", "kind": "step", "state": np.zeros((70, 3)),
             "inputs": np.zeros((70, 2)), "x": np.full((70, 1), 2.0)}]
    data = ident.transient_data(runs, 0.01)
    extra = rc.stack_extra(runs, "x", data.window)
    assert extra.shape == (len(data.state), 1) == (130, 1)
    assert set(extra[:60, 0]) == {1.0} and set(extra[60:, 0]) == {2.0}


def test_chassis_log_is_optional_and_leaves_the_run_unchanged():
    spec = ident.tiny_plan().transients[0]
    experiments._SIMS.clear()
    plain = experiments.run_experiment(spec)
    experiments._SIMS.clear()
    logged = experiments.run_experiment(spec, chassis=True)
    experiments._SIMS.clear()  # the chassis log's step wrapper stays on that simulator
    assert "chassis" not in plain
    for key in ("t", "state", "inputs", "command", "errors"):
        assert np.array_equal(plain[key], logged[key]), key
    ch = logged["chassis"]
    assert ch.shape == (len(logged["t"]), len(experiments.CHASSIS_CHANNELS))
    col = {n: ch[:, i] for i, n in enumerate(experiments.CHASSIS_CHANNELS)}
    weight = 3.04 * 9.81
    fz = col["fz_fl"] + col["fz_fr"] + col["fz_rl"] + col["fz_rr"]
    assert np.mean(fz) == pytest.approx(weight, rel=0.03)  # the floor carries the car
    assert np.all(np.abs(col["roll"]) < 0.2) and np.all(np.abs(col["pitch"]) < 0.2)
    # The floor's yaw moment accounts for the yaw rate's change, period by period.
    mz = col["mz_fl"] + col["mz_fr"] + col["mz_rl"] + col["mz_rr"]
    vc = ident.vehicle_constants()
    rdot = np.diff(logged["state"][:, 0]) / 0.01
    assert np.corrcoef(rdot, mz[1:] / vc.yaw_inertia)[0, 1] > 0.99
