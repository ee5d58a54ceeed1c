"""Sensing profiles (mjdrift.sensing, config/sensing.toml) and the Sensor that applies them:
validation, degraded == the former --noise, the mocap profile's latency and dropped frames, the
filter through a missing pose, --sensing in summary.json, a sweep's [sensing]."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from mjdrift.analysis.sweep_config import SweepConfigError, sweep_config_from_dict
from mjdrift.params import load_params
from mjdrift.sensing import SensingError, SensingProfile, load_sensing, profile, resolve
from mjdrift.sim.estimation import PoseKalmanFilter, PoseNoise, Sensor

DT = 0.01


@pytest.fixture(scope="module")
def est():
    return load_params().estimation


def test_the_packaged_profiles_load():
    profiles = load_sensing()
    assert {"ideal", "degraded", "mocap"} <= set(profiles)
    assert not profiles["ideal"].estimated
    mocap = profiles["mocap"]
    assert mocap.estimated and mocap.latency_ms > 0 and 0 < mocap.drop_probability < 0.1
    assert mocap.pos_noise_std < profiles["degraded"].pos_noise_std


def test_degraded_is_the_former_noise():
    d = profile("degraded")
    # the former --noise: 5 mm / 0.01 rad at every control step, nothing else
    assert (d.pos_noise_std, d.yaw_noise_std) == (0.005, 0.01)
    assert (d.rate_hz * DT, d.latency_ms, d.drop_probability) == (1.0, 0.0, 0.0)
    assert resolve(None, True) == d and resolve(None, False).name == "ideal"


@pytest.mark.parametrize("table, fragment", [
    ({"kind": "pose"}, "[profile.x] pos_noise_std: missing"),
    ({"kind": "laser"}, "[profile.x] kind: must be one of"),
    ({"kind": "true_state", "rate_hz": 100}, "[profile.x] rate_hz: unknown key"),
    ({"kind": "pose", "pos_noise_std": 0.001, "yaw_noise_std": 0.01, "rate_hz": 100,
      "latency_ms": -1, "drop_probability": 0}, "[profile.x] latency_ms: must be a number"),
    ({"kind": "pose", "pos_noise_std": 0.001, "yaw_noise_std": 0.01, "rate_hz": 100,
      "latency_ms": 1, "drop_probability": 0, "jitter": 1}, "[profile.x] jitter: unknown"),
])
def test_a_bad_profile_is_one_line_naming_the_key(tmp_path, table, fragment):
    lines = ["schema_version = 1", "[profile.ideal]", 'kind = "true_state"',
             "[profile.degraded]", 'kind = "true_state"', "[profile.x]"]
    lines += [f"{k} = {json.dumps(v)}" for k, v in table.items()]
    path = tmp_path / "sensing.toml"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(SensingError) as err:
        load_sensing(path)
    assert fragment in str(err.value) and "\n" not in str(err.value)
    assert str(path) in str(err.value)


def test_unknown_profile_name():
    with pytest.raises(SensingError, match="unknown sensing profile 'vicon'.*mocap"):
        profile("vicon")


def _drive(sensor: Sensor, steps: int = 300):
    """A car on a 1 m circle at 2 m/s: (true states, estimates)."""
    truth, estimates = [], []
    for n in range(steps + 1):
        t = n * DT
        phi = 2.0 * t
        state = (math.cos(phi), math.sin(phi), phi + math.pi / 2,
                 -2 * math.sin(phi), 2 * math.cos(phi), 2.0)
        (sensor.reset if n == 0 else sensor.update)(state)
        truth.append(state)
        estimates.append(sensor.measured.copy())
    return np.array(truth), np.array(estimates)


def test_degraded_gives_the_former_noise_stream(est):
    """The Sensor under degraded is the old loop: PoseNoise(seed) then PoseKalmanFilter.update
    every step, bit for bit."""
    sensor = Sensor(est, DT, seed=7, profile="degraded")
    truth, estimates = _drive(sensor)
    degraded = profile("degraded")
    noise = PoseNoise(degraded, np.random.default_rng(7))
    kf = PoseKalmanFilter(est, DT, degraded)
    kf.reset(truth[0][:3], truth[0][3:])
    for n in range(1, len(truth)):
        assert np.array_equal(kf.update(noise.measure(truth[n][:3])), estimates[n])
    assert Sensor(est, DT, noise=True, seed=7).profile.name == "degraded"


def test_ideal_is_the_true_state(est):
    sensor = Sensor(est, DT, profile="ideal")
    truth, estimates = _drive(sensor, 20)
    assert np.array_equal(truth, estimates) and sensor.estimate is None


def _quiet(**changes) -> SensingProfile:
    values = dict(name="t", kind="pose", pos_noise_std=0.0, yaw_noise_std=0.0, rate_hz=100.0,
                  latency_ms=0.0, drop_probability=0.0)
    values.update(changes)
    return SensingProfile(**values)


def test_latency_feeds_the_pose_measured_latency_ago(est, monkeypatch):
    seen = []
    original = PoseKalmanFilter.update
    monkeypatch.setattr(PoseKalmanFilter, "update",
                        lambda self, z: seen.append(np.array(z)) or original(self, z))
    sensor = Sensor(est, DT, profile=_quiet(latency_ms=25.0))
    truth, _ = _drive(sensor, 50)
    t = np.arange(len(truth)) * DT
    # the frame reaching step n was captured at t_n - 25 ms: between two samples, linear
    for n in range(10, 50):
        x_then = np.interp(t[n] - 0.025, t, truth[:, 0])
        assert seen[n - 1][0] == pytest.approx(x_then, abs=1e-12)


def test_dropped_frames_are_predicted_through(est):
    mocap = profile("mocap")
    sensor = Sensor(est, DT, seed=3, profile=mocap)
    truth, estimates = _drive(sensor, 3000)
    assert sensor.frames == 3000
    assert 0.5 * mocap.drop_probability < sensor.dropped / sensor.frames \
        < 2.0 * mocap.drop_probability
    # the estimate stays on the car (within the lag of 5 ms at 2 m/s and the noise)
    err = np.hypot(*(estimates[100:, :2] - truth[100:, :2]).T)
    assert err.max() < 0.03
    # all frames dropped but the start: the filter only predicts, from the start's velocity
    blind = Sensor(est, DT, profile=_quiet(drop_probability=0.99))
    _drive(blind, 10)
    assert blind.dropped >= 1


def test_predict_only_moves_the_estimate_and_grows_its_uncertainty(est):
    kf = PoseKalmanFilter(est, DT, profile("degraded"))
    kf.reset((0.0, 0.0, 0.0), (1.0, 0.0, 0.5))
    before = kf.std.copy()
    state = kf.predict()
    assert state[0] == pytest.approx(0.01) and state[2] == pytest.approx(0.005)
    assert np.all(kf.std[:3] > before[:3])
    with pytest.raises(RuntimeError):
        PoseKalmanFilter(est, DT, profile("degraded")).predict()


def test_the_same_seed_gives_the_same_mocap_stream(est):
    a = _drive(Sensor(est, DT, seed=11, profile="mocap"), 200)[1]
    b = _drive(Sensor(est, DT, seed=11, profile="mocap"), 200)[1]
    c = _drive(Sensor(est, DT, seed=12, profile="mocap"), 200)[1]
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def _sweep(**sections):
    data = {"schema_version": 1,
            "sweep": {"name": "s", "runs": 40, "seed": 3, "tasks": ["figure8"], "laps": 1,
                      "start": ["drift"]}}
    if "case" in sections:
        del data["sweep"]["runs"]
    data.update(sections)
    return data


def test_a_sweep_with_a_sensing_section():
    config = sweep_config_from_dict(_sweep(sensing={"profiles": {"ideal": 1, "mocap": 3}}))
    samples = config.samples()
    names = {s.sensing for s in samples}
    assert names == {"ideal", "mocap"}
    assert all(s.noise == (s.sensing != "ideal") for s in samples)
    assert all(s.seed == 0 for s in samples if s.sensing == "ideal")
    one = sweep_config_from_dict(_sweep(sensing={"profile": "mocap", "seed": 5}))
    assert {(s.sensing, s.seed) for s in one.samples()} == {("mocap", 5)}
    # without [sensing] the samples are as before, [noise] meaning degraded
    legacy = sweep_config_from_dict(_sweep(noise={"probability": 0.5})).samples()
    assert {s.sensing for s in legacy if s.noise} == {"degraded"}
    assert {s.sensing for s in legacy if not s.noise} == {"ideal"}


@pytest.mark.parametrize("sensing, fragment", [
    ({"profile": "vicon"}, "[sensing] profile: must be one of"),
    ({"profiles": {"vicon": 1}}, "[sensing] profiles.vicon: unknown key"),
    ({"profiles": {"mocap": 0}}, "[sensing] profiles.mocap: must be > 0"),
    ({}, "[sensing]: give one of profile"),
])
def test_bad_sensing_sections(sensing, fragment):
    with pytest.raises(SweepConfigError) as err:
        sweep_config_from_dict(_sweep(sensing=sensing))
    assert fragment in str(err.value) and "\n" not in str(err.value)


def test_a_case_with_a_sensing_profile():
    config = sweep_config_from_dict(_sweep(case=[
        {"name": "a", "sensing": "mocap", "seed": 2}, {"name": "b", "noise": True},
        {"name": "c"}]))
    assert [(c.sensing, c.noise) for c in config.cases] == [
        ("mocap", True), ("degraded", True), ("ideal", False)]
    with pytest.raises(SweepConfigError, match="contradicts"):
        sweep_config_from_dict(_sweep(case=[{"name": "a", "sensing": "mocap", "noise": True}]))


def _run_cli(*args):
    return subprocess.run([sys.executable, "-m", "mjdrift.cli.run", *map(str, args)],
                          capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("args, fragment", [
    (("--sensing", "vicon"), "--sensing: unknown sensing profile 'vicon'"),
    (("--noise", "--sensing", "mocap"), "contradicts --sensing mocap"),
])
def test_bad_sensing_options_exit_2_with_one_line(args, fragment):
    proc = _run_cli("circle", *args)
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    assert proc.stderr.strip().count("\n") == 0 and fragment in proc.stderr


def test_sensing_is_recorded_in_the_summary(tmp_path):
    out = tmp_path / "run"
    proc = _run_cli("circle", "--laps", "1", "--sensing", "mocap", "--seed", "4", "--out", out,
                    "--quiet")
    assert proc.returncode == 0, (proc.stdout, proc.stderr)
    cfg = json.loads((out / "summary.json").read_text())["config"]
    assert cfg["noise"] is True and cfg["seed"] == 4
    assert cfg["sensing"] == profile("mocap").to_dict()
    assert cfg["sensing"]["name"] == "mocap" and cfg["sensing"]["latency_ms"] == 5.0


def test_an_imu_profile_needs_every_imu_key(tmp_path):
    path = tmp_path / "sensing.toml"
    path.write_text("\n".join([
        "schema_version = 1", "[profile.ideal]", 'kind = "true_state"', "[profile.degraded]",
        'kind = "true_state"', "[profile.x]", 'kind = "pose"', "pos_noise_std = 0.001",
        "yaw_noise_std = 0.01", "rate_hz = 100", "latency_ms = 0", "drop_probability = 0",
        "gyro_noise_density = 2.4e-4"]) + "\n")
    with pytest.raises(SensingError, match=r"\[profile.x\] gyro_bias_walk: missing \(an IMU"):
        load_sensing(path)
    imu = profile("mocap_imu")
    assert imu.imu and imu.gyro_noise_density > 0 and "gyro_noise_density" in imu.to_dict()
    assert "gyro_noise_density" not in profile("mocap").to_dict()


def test_a_rate_measurement_pulls_the_yaw_rate(est):
    kf = PoseKalmanFilter(est, DT, profile("degraded"))
    kf.reset((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    kf.predict()
    state = kf.correct_yaw_rate(2.0, 1e-3)
    assert state[5] == pytest.approx(2.0, abs=1e-3)
    assert kf.std[5] < 2e-3 and np.all(np.isfinite(kf.std))


def test_the_imu_profile_fuses_the_chassis_gyro():
    """The physics gets MuJoCo gyro + accelerometer sensors (through MjSpec) only for an IMU
    profile; the estimate's yaw rate follows the gyro."""
    from mjdrift.control.environment import load

    env = load("circle", sensing="mocap_imu", seed=1)
    model = env.physics.raw_model
    assert model.sensor("imu_gyro").dim[0] == 3 and model.sensor("imu_accel").dim[0] == 3
    assert load("circle", sensing="mocap").physics.raw_model.nsensor == model.nsensor - 2
    env.reset()
    sensor = env.task.sensor
    for _ in range(150):
        env.step([0.3, 40.0])
    assert sensor.imu is not None and sensor.imu.shape == (6,)
    assert abs(sensor.imu[5] - 9.81) < 1.0  # the accelerometer feels gravity
    assert sensor.estimate[5] == pytest.approx(sensor.state[5], abs=0.1)
