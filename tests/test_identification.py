"""Identification pipeline: vehicle constants from the model, a tiny end-to-end run into a temp
directory, and recovery of known tyre parameters from data made by the bicycle model itself."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math

import numpy as np
import pytest

from mjdrift.design import bicycle as bk
from mjdrift.design import identification as ident
from mjdrift.params import BICYCLE_FILE
from mjdrift.primitives import experiments
from mjdrift.sim.simulator import Simulator


@pytest.fixture(scope="module")
def vc() -> ident.VehicleConstants:
    return ident.vehicle_constants(Simulator())


def _sha(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _script():
    from mjdrift.cli import identify

    return identify


# ---------------------------------------------------------------------- vehicle constants


def test_vehicle_constants_from_model(vc):
    assert vc.mass == pytest.approx(3.04, rel=0.01)
    assert vc.lf + vc.lr == pytest.approx(0.30, abs=1e-6)  # wheel centres at x = +-0.15 m
    assert vc.lf > vc.lr > 0  # the battery sits behind the axle midpoint
    assert 0.02 < vc.yaw_inertia < 0.08  # kg m^2: a 3 kg, 0.4 x 0.24 m car
    assert vc.wheel_radius == pytest.approx(0.05)
    assert vc.track == pytest.approx(0.24, abs=1e-6)
    assert 0.03 < vc.cg_height < 0.12
    assert (vc.max_steer, vc.omega_max, vc.gravity) == (0.45, 200.0, 9.81)


def test_composite_yaw_inertia_matches_point_masses(vc):
    # Independent estimate: every body as a point mass at its CoM plus its own inertia about
    # a vertical axis; the wheels' y-axis spin inertia does not enter.
    sim = Simulator()
    m, d = sim.model, sim.data
    sim.reset()
    chassis = m.body("chassis").id
    com = d.subtree_com[chassis]
    total = 0.0
    for b in range(1, m.nbody):
        dx, dy = d.xipos[b, :2] - com[:2]
        rot = d.ximat[b].reshape(3, 3)
        total += m.body_mass[b] * (dx * dx + dy * dy) + (rot @ np.diag(m.body_inertia[b])
                                                         @ rot.T)[2, 2]
    assert vc.yaw_inertia == pytest.approx(total, rel=1e-6)


# ---------------------------------------------------------------------- steady points


def _fake_equilibrium(beta: float, delta_cmd: float, n: int = 200) -> dict:
    spec = ident.EquilibriumSpec(0.7, 0.6, "ccw", duration=n * 0.01, window=1.0)
    state = np.tile([2.0, beta, 1.5], (n, 1))
    return {"name": spec.name, "kind": "equilibrium", "spec": spec.__dict__,
            "state": state, "inputs": np.tile([delta_cmd, 60.0], (n, 1)),
            "command": np.tile([delta_cmd, 60.0], (n, 1)), "errors": np.zeros((n, 3)),
            "t": np.arange(n) * 0.01, "stopped": None}


def test_steady_point_flags_a_lost_drift_as_not_reachable():
    held = ident.steady_point(_fake_equilibrium(-0.7, 0.3), 0.45)
    assert held.ok and held.reason is None
    assert held.R == pytest.approx(0.75)
    lost = ident.steady_point(_fake_equilibrium(0.04, 0.45), 0.45)
    assert not lost.ok
    assert "lost the drift" in lost.reason and "limit" in lost.reason
    rows = ident.evaluate_equilibria(bk.load_bicycle(), [lost])
    assert rows[0]["delta_pred"] is None and "not reachable" in rows[0]["error"]


def test_validation_runs_cover_every_kind():
    kinds = ["step"] * 16 + ["ou"] * 8 + ["flip"] * 2
    val = ident.validation_runs(kinds)
    assert [i for i in val if i < 16] == [3, 6, 9, 12]  # one of each step type and base
    assert [i for i in val if 16 <= i < 24] == [19, 22]
    assert not [i for i in val if i >= 24]  # too few flips to hold any out


# ---------------------------------------------------------------------- tiny end-to-end


REQUIRED = {"vehicle", "params", "fit", "data", "equilibria", "rms", "r2", "mirror", "gap",
            "provenance", "runtime_s"}


def test_tiny_identification_run(tmp_path):
    shipped = _sha(BICYCLE_FILE)
    out_file = tmp_path / "bicycle.toml"
    main = _script().main
    assert main(["--tiny", "--out", str(tmp_path / "run"), "--workers", "2", "--no-progress",
                 "--bicycle-out", str(out_file)]) == 0
    report = json.loads((tmp_path / "run" / "identification.json").read_text())
    assert REQUIRED <= set(report)
    assert (tmp_path / "run" / "identification.png").stat().st_size > 10_000
    for key in ("B", "C", "D", "E"):
        assert math.isfinite(report["params"][key])
    assert report["data"]["equilibria_used"] == 2
    assert report["data"]["transient_samples_fit"] > 50
    row = report["equilibria"][0]
    assert {"beta", "R", "V", "r", "delta_meas", "omega_meas", "delta_pred",
            "omega_pred"} <= set(row)
    assert set(report["r2"]["fit"]) == {"rdot", "betadot", "Vdot"}
    # The explicit output path is written and loads; the shipped file is untouched.
    params, prov = bk.load_bicycle_file(out_file)
    assert params.B == pytest.approx(report["params"]["B"])
    assert prov["source"] == "scripts/identify.py"
    for key in ("date", "model_rc_car_sha256", "model_scene_sha256", "params_toml_sha256",
                "version_mujoco", "version_numpy", "version_scipy", "grip_measured",
                "n_equilibria", "n_transient_samples", "rms_delta", "rms_omega"):
        assert key in prov
    # The default structure is the double track; the paper's bicycle is fitted beside it.
    assert params.track > 0 and params.cg_height > 0 and prov["structure"] == "double_track"
    assert report["paper_bicycle"]["structure"] == "bicycle"
    assert set(report["residual_bands"]["fit"]["rdot"]) == {"0-2 Hz", "2-4 Hz", ">4 Hz"}
    assert _sha(BICYCLE_FILE) == shipped


def test_tiny_identification_of_the_papers_bicycle_writes_a_single_track_file(tmp_path):
    out_file = tmp_path / "bicycle.toml"
    assert _script().main(["--tiny", "--structure", "bicycle", "--out", str(tmp_path / "run"),
                           "--workers", "2", "--no-progress", "--bicycle-out",
                           str(out_file)]) == 0
    params, prov = bk.load_bicycle_file(out_file)
    assert params.single_track and params.rear_tyre == params.front_tyre
    assert prov["structure"] == "bicycle"
    assert "track" not in out_file.read_text()  # read exactly as the files written before


def test_dry_run_writes_no_model_file(tmp_path):
    shipped = _sha(BICYCLE_FILE)
    target = tmp_path / "never.toml"
    plan = ident.tiny_plan()
    results = experiments.collect(plan, workers=1, progress=False)
    # One fit start: this test is about the files written, not the fit (a third of the time).
    main_args = dict(workers=1, bicycle_path=None, plot=False, results=results,
                     log=lambda _msg: None, starts=ident.default_starts(0.37)[:1])
    report = ident.identify(plan, tmp_path, **main_args)
    assert not target.exists() and "bicycle_file" not in report
    assert (tmp_path / "identification.json").exists()
    assert _sha(BICYCLE_FILE) == shipped


# ---------------------------------------------------------------------- synthetic recovery


def _synthetic_runs(p: bk.BicycleParams, n_runs: int, seed: int) -> list[dict]:
    """Short open-loop bicycle trajectories from drift-like states under smooth random inputs
    (an OU command through a 30 ms first-order lag, like the actuators), sampled at 100 Hz and
    integrated with RK4 at 1 ms."""
    rng = np.random.default_rng(seed)
    runs = []
    for k in range(n_runs):
        sign = 1.0 if k % 2 else -1.0
        eq = bk.drift_equilibrium(p, sign * rng.uniform(0.5, 1.3), V=rng.uniform(1.4, 2.4))
        x = eq.state + rng.normal(0.0, [0.2, 0.05, 0.1])
        u = eq.inputs.copy()
        du = np.zeros(2)
        states, inputs = [], []
        for _ in range(150):
            du = 0.967 * du + rng.normal(0.0, [0.02, 6.0])  # OU, 0.3 s time constant
            cmd = np.clip(eq.inputs + du, [-p.max_steer, 0.0], [p.max_steer, p.omega_max])
            states.append(x.copy())
            inputs.append(u.copy())
            for _ in range(10):
                k1 = bk.reduced_dynamics(x, u, p)
                k2 = bk.reduced_dynamics(x + 0.0005 * k1, u, p)
                k3 = bk.reduced_dynamics(x + 0.0005 * k2, u, p)
                k4 = bk.reduced_dynamics(x + 0.001 * k3, u, p)
                x = x + 0.001 / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
                u = u + (cmd - u) * (0.001 / 0.03)
            if x[2] < 0.5 or abs(x[1]) > 1.5:
                break
        runs.append({"name": f"syn{k}", "kind": "ou", "state": np.array(states),
                     "inputs": np.array(inputs)})
    return runs


def test_fit_recovers_known_parameters(vc):
    truth = ident.bicycle_params(vc, B=4.0, C=1.2, D=0.42, E=0.3)
    data = ident.transient_data(_synthetic_runs(truth, 24, seed=1), dt=0.01)
    assert data.n_valid > 1500
    eqs = [bk.drift_equilibrium(truth, b, V=v) for b in (-0.7, 1.0, -1.2) for v in (1.6, 2.2)]
    steady = (np.array([e.state for e in eqs]), np.array([e.inputs for e in eqs]))
    fit = ident.fit_tyre(vc, data, steady)
    for key, rel in (("B", 0.03), ("C", 0.03), ("D", 0.02)):
        assert fit.values[key] == pytest.approx(getattr(truth, key), rel=rel), key
    assert fit.values["E"] == pytest.approx(truth.E, abs=0.15)
    r2 = ident.r2_per_channel(fit.params, data)
    assert min(r2.values()) > 0.99


def test_fit_recovers_a_double_track_with_a_tyre_per_axle(vc):
    truth = ident.bicycle_params(vc, B=6.0, C=1.2, D=0.40, E=0.3,
                                 structure=ident.DOUBLE_TRACK, rear=(12.0, 1.15, 0.36, 0.5))
    assert truth.track == vc.track > 0 and truth.cg_height == vc.cg_height > 0
    data = ident.transient_data(_synthetic_runs(truth, 10, seed=2), dt=0.01)
    eqs = [bk.drift_equilibrium(truth, b, V=v) for b in (-0.7, 1.0, -1.2) for v in (1.6, 2.2)]
    steady = (np.array([e.state for e in eqs]), np.array([e.inputs for e in eqs]))
    starts = [{"B": 8.0, "C": 1.1, "D": 0.38, "E": -1.0}]  # one of default_starts' spread
    fit = ident.fit_tyre(vc, data, steady, structure=ident.DOUBLE_TRACK, starts=starts)
    for key, truth_value in (("D", 0.40), ("D_rear", 0.36), ("C", 1.2), ("C_rear", 1.15)):
        assert fit.values[key] == pytest.approx(truth_value, rel=0.03), key
    assert fit.params.track == vc.track
    assert min(ident.r2_per_channel(fit.params, data).values()) > 0.99
    # The paper's bicycle cannot follow the same data as well.
    paper = ident.fit_tyre(vc, data, steady, structure=ident.BICYCLE, starts=starts)
    assert ident.r2_per_channel(paper.params, data)["rdot"] < 0.99


def test_residual_bands_split_one_minus_r2(vc):
    truth = ident.bicycle_params(vc, B=4.0, C=1.2, D=0.42, E=0.3)
    data = ident.transient_data(_synthetic_runs(truth, 6, seed=3), dt=0.01)
    wrong = dataclasses.replace(truth, D=0.36)
    r2 = ident.r2_per_channel(wrong, data)
    bands = ident.residual_bands(wrong, data)
    for ch in ident.CHANNELS:
        assert sum(bands[ch].values()) == pytest.approx(1.0 - r2[ch], rel=1e-6, abs=1e-9)
    assert list(bands["rdot"]) == ["0-2 Hz", "2-4 Hz", ">4 Hz"]


def test_unknown_structure_is_refused(vc):
    with pytest.raises(ValueError, match="structure"):
        ident.bicycle_params(vc, 4.0, 1.2, 0.4, 0.3, structure="tricycle")
