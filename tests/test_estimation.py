"""Tests of mjdrift.sim.estimation: motion-capture noise and the pose Kalman filter."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

from mjdrift.geometry import wrap_angle
from mjdrift.params import EstimationParams, load_params
from mjdrift.sensing import profile
from mjdrift.sim.estimation import PoseKalmanFilter, PoseNoise, Sensor

DT = 0.01  # s, control period
SETTLE = 2.0  # s, discarded before error statistics
DURATION = 10.0  # s

# Steady drift on a circle: radius 1 m, speed 1.9 m/s, so yaw rate V/R = 1.9 rad/s, with the
# heading 1 rad ahead of the velocity direction (sideslip beta = -1 rad).
RADIUS, SPEED, BETA = 1.0, 1.9, -1.0
YAW_RATE = SPEED / RADIUS

# PSDs that meet the speed/yaw-rate targets on the circle at the configured capture noise;
# the configured params.toml values are about 40x larger (see the configured-params test).
TUNED_ACCEL_PSD = 1.0  # (m/s^2)^2 s
TUNED_YAW_ACCEL_PSD = 10.0  # (rad/s^2)^2 s
# The capture the filter's tests measure with: the degraded profile (5 mm / 0.01 rad per step).
CAPTURE = profile("degraded")


@pytest.fixture(scope="module")
def est() -> EstimationParams:
    return load_params().estimation


def circle_pose(t: float) -> tuple[np.ndarray, np.ndarray]:
    """True pose (x, y, psi) and velocity (xdot, ydot, psidot) on the drift circle at t (s)."""
    phi = YAW_RATE * t
    pose = np.array([RADIUS * math.cos(phi), RADIUS * math.sin(phi), phi + math.pi / 2 - BETA])
    vel = np.array([-SPEED * math.sin(phi), SPEED * math.cos(phi), YAW_RATE])
    return pose, vel


def circle_errors(params: EstimationParams, seed: int) -> dict[str, float]:
    """RMS estimate errors after settling, and those of raw finite differencing."""
    kf = PoseKalmanFilter(params, DT, CAPTURE)
    noise = PoseNoise(CAPTURE, np.random.default_rng(seed))
    speed_err, rate_err, vec_err, fd_speed_err, fd_rate_err = [], [], [], [], []
    prev = None
    for k in range(int(round(DURATION / DT)) + 1):
        t = k * DT
        pose, vel = circle_pose(t)
        z = noise.measure(pose)
        s = kf.update(z)
        if t >= SETTLE:
            speed_err.append(math.hypot(s[3], s[4]) - SPEED)
            rate_err.append(s[5] - vel[2])
            vec_err.append(math.hypot(s[3] - vel[0], s[4] - vel[1]))
            d = (z - prev) / DT
            fd_speed_err.append(math.hypot(d[0], d[1]) - SPEED)
            fd_rate_err.append(wrap_angle(z[2] - prev[2]) / DT - vel[2])
        prev = z

    def rms(values: list[float]) -> float:
        return float(np.sqrt(np.mean(np.square(values))))

    return {
        "speed": rms(speed_err),
        "yaw_rate": rms(rate_err),
        "velocity": rms(vec_err),
        "fd_speed": rms(fd_speed_err),
        "fd_yaw_rate": rms(fd_rate_err),
    }


def test_circle_with_configured_params_beats_differencing(est: EstimationParams) -> None:
    # Configured PSDs (40, 400) make a fast filter (~80 1/s poles): measured speed RMS
    # 0.32 m/s and yaw-rate RMS 0.92 rad/s (seed 1), against 0.69 and 1.44 for finite
    # differences of the same measurements.
    err = circle_errors(est, seed=1)
    assert err["speed"] < 0.4
    assert err["yaw_rate"] < 1.05
    assert err["speed"] < 0.6 * err["fd_speed"]
    assert err["yaw_rate"] < 0.75 * err["fd_yaw_rate"]


def test_circle_with_tuned_psds_meets_targets(est: EstimationParams) -> None:
    # Measured (seed 1): speed RMS 0.086 m/s, velocity-vector RMS 0.16 m/s, yaw-rate RMS
    # 0.25 rad/s.
    tuned = dataclasses.replace(est, accel_psd=TUNED_ACCEL_PSD, yaw_accel_psd=TUNED_YAW_ACCEL_PSD)
    err = circle_errors(tuned, seed=1)
    assert err["speed"] < 0.1
    assert err["yaw_rate"] < 0.3
    assert err["velocity"] < 0.2


def test_yaw_wrapping_gives_no_jump(est: EstimationParams) -> None:
    # Spin at constant yaw rate through many +-pi crossings: the wrapped measurement jumps by
    # 2 pi every half turn, the estimate must not.
    kf = PoseKalmanFilter(est, DT, CAPTURE)
    noise = PoseNoise(CAPTURE, np.random.default_rng(3))
    rate = 4.0  # rad/s: 20 rad in 5 s, crossing +-pi once per turn (4 times)
    psi0 = math.pi - 0.05
    kf.reset((0.0, 0.0, psi0), (0.0, 0.0, rate))
    prev_unwrapped, prev_psi = kf.yaw_unwrapped, kf.state[2]
    crossings = 0
    for k in range(1, 501):
        true_psi = psi0 + rate * k * DT
        s = kf.update(noise.measure((0.0, 0.0, true_psi)))
        assert -math.pi < s[2] <= math.pi
        step = kf.yaw_unwrapped - prev_unwrapped
        assert abs(step - rate * DT) < 0.05  # no 2 pi jump in the continuous estimate
        assert abs(wrap_angle(s[2] - true_psi)) < 0.05
        assert abs(s[5] - rate) < 4.0  # the rate is never kicked by a crossing
        crossings += abs(s[2] - prev_psi) > math.pi  # the wrapped output did cross
        prev_unwrapped, prev_psi = kf.yaw_unwrapped, s[2]
    assert crossings >= 3
    assert abs(kf.yaw_unwrapped - (psi0 + rate * 5.0)) < 0.05


def test_yaw_estimate_is_invariant_to_a_heading_offset(est: EstimationParams) -> None:
    # Same noise, heading around 0 versus around pi (where measurements straddle the cut):
    # the yaw-rate estimates must coincide, the yaw estimates differ by exactly pi.
    states = []
    for offset in (0.0, math.pi):
        kf = PoseKalmanFilter(est, DT, CAPTURE)
        noise = PoseNoise(CAPTURE, np.random.default_rng(5))
        run = [kf.update(noise.measure((0.0, 0.0, offset))) for _ in range(300)]
        states.append(np.array(run))
    near_zero, near_pi = states
    np.testing.assert_allclose(near_pi[:, 5], near_zero[:, 5], atol=1e-9)
    yaw_diff = np.array(
        [wrap_angle(a - b) for a, b in zip(near_pi[:, 2], near_zero[:, 2], strict=True)]
    )
    np.testing.assert_allclose(np.abs(yaw_diff), math.pi, atol=1e-9)
    assert np.any(near_pi[:, 2] > 3.0) and np.any(near_pi[:, 2] < -3.0)  # did straddle


def test_deterministic_for_a_seed(est: EstimationParams) -> None:
    def run(seed: int) -> np.ndarray:
        kf = PoseKalmanFilter(est, DT, CAPTURE)
        noise = PoseNoise(CAPTURE, np.random.default_rng(seed))
        return np.array([kf.update(noise.measure(circle_pose(k * DT)[0])) for k in range(200)])

    assert np.array_equal(run(7), run(7))
    assert not np.array_equal(run(7), run(8))


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("index", [0, 1, 2])
def test_non_finite_measurement_raises_and_keeps_state(
    est: EstimationParams, bad: float, index: int
) -> None:
    kf = PoseKalmanFilter(est, DT, CAPTURE)
    kf.reset((0.1, 0.2, 0.3), (1.0, 0.0, 0.5))
    kf.update((0.11, 0.2, 0.305))
    before = kf.state
    pose = [0.12, 0.2, 0.31]
    pose[index] = bad
    with pytest.raises(ValueError, match="not finite"):
        kf.update(pose)
    assert np.array_equal(kf.state, before)
    assert np.all(np.isfinite(kf.update((0.12, 0.2, 0.31))))


def test_non_finite_or_malformed_inputs_raise(est: EstimationParams) -> None:
    kf = PoseKalmanFilter(est, DT, CAPTURE)
    with pytest.raises(ValueError, match="not finite"):
        kf.update((math.nan, 0.0, 0.0))  # also before any reset
    assert not kf.initialised
    with pytest.raises(ValueError, match="not finite"):
        kf.reset((0.0, 0.0, 0.0), velocity=(0.0, math.nan, 0.0))
    with pytest.raises(ValueError, match="three finite numbers"):
        kf.update((0.0, 0.0))
    with pytest.raises(ValueError, match="dt"):
        PoseKalmanFilter(est, 0.0, CAPTURE)


@pytest.mark.parametrize("zero_std", [True, False])
def test_noise_free_constant_velocity_converges_exactly(
    est: EstimationParams, zero_std: bool
) -> None:
    # With a zero std the filter uses the floor R; with the configured R it is simply slower.
    # Either way exact constant-velocity data fits the model, so the error decays to zero.
    exact = dataclasses.replace(CAPTURE, pos_noise_std=0.0, yaw_noise_std=0.0)
    assumed = exact if zero_std else CAPTURE  # the measurement noise the filter assumes
    vel = np.array([0.7, -0.3, 2.5])  # m/s, m/s, rad/s; yaw crosses +pi at ~0.06 s
    start = np.array([0.3, -0.2, 3.0])
    capture = PoseNoise(exact, np.random.default_rng(0))  # zero noise, wraps the yaw
    kf = PoseKalmanFilter(est, DT, assumed)
    for k in range(300):
        s = kf.update(capture.measure(start + vel * (k * DT)))
    truth = start + vel * (299 * DT)
    np.testing.assert_allclose(s[3:], vel, atol=1e-6)
    np.testing.assert_allclose(s[:2], truth[:2], atol=1e-8)
    assert abs(wrap_angle(s[2] - truth[2])) < 1e-8
    assert abs(kf.yaw_unwrapped - truth[2]) < 1e-8


def test_first_update_initialises_at_measurement(est: EstimationParams) -> None:
    kf = PoseKalmanFilter(est, DT, CAPTURE)
    s = kf.update((1.0, 2.0, -3.0))
    assert kf.initialised
    np.testing.assert_array_equal(s, [1.0, 2.0, -3.0, 0.0, 0.0, 0.0])


def test_covariance_converges_to_riccati_solution(est: EstimationParams) -> None:
    # The explicit 2x2 algebra must reproduce the textbook filter: its posterior covariance
    # converges to the one from the discrete algebraic Riccati equation.
    kf = PoseKalmanFilter(est, DT, CAPTURE)
    kf.reset((0.0, 0.0, 0.0))
    for _ in range(500):
        kf.update((0.0, 0.0, 0.0))
    f = np.array([[1.0, DT], [0.0, 1.0]])
    h = np.array([[1.0, 0.0]])
    expected = []
    for psd, std in ((est.accel_psd, CAPTURE.pos_noise_std),
                     (est.yaw_accel_psd, CAPTURE.yaw_noise_std)):
        q = psd * np.array([[DT**3 / 3, DT**2 / 2], [DT**2 / 2, DT]])
        prior = solve_discrete_are(f.T, h.T, q, np.array([[std**2]]))
        gain = prior @ h.T / (prior[0, 0] + std**2)
        post = (np.eye(2) - gain @ h) @ prior
        expected.append(np.sqrt(np.diag(post)))
    (sp, sv), (syaw, srate) = expected
    np.testing.assert_allclose(kf.std, [sp, sp, syaw, sv, sv, srate], rtol=1e-6)


def test_pose_noise_statistics(est: EstimationParams) -> None:
    noise = PoseNoise(CAPTURE, np.random.default_rng(11))
    samples = np.array([noise.measure((0.5, -0.5, 0.2)) for _ in range(20000)])
    err = samples - np.array([0.5, -0.5, 0.2])
    np.testing.assert_allclose(err.std(axis=0), noise.std, rtol=0.05)
    np.testing.assert_allclose(err.mean(axis=0), 0.0, atol=3 * noise.std.max() / math.sqrt(2e4))
    wrapped = noise.measure((0.0, 0.0, 7.0))[2]
    assert -math.pi < wrapped <= math.pi and abs(wrapped - (7.0 - 2 * math.pi)) < 0.1


def test_wrap_angle_range() -> None:
    assert wrap_angle(math.pi) == math.pi
    assert wrap_angle(-math.pi) == math.pi
    assert wrap_angle(0.0) == 0.0
    assert abs(wrap_angle(3 * math.pi / 2) + math.pi / 2) < 1e-12
    for a in (math.pi + 4e-16, math.pi + 1e-15, -math.pi - 1e-15, 1e6, -1e6):
        assert -math.pi < wrap_angle(a) <= math.pi


def test_coordinated_turn_follows_the_turning_velocity(est: EstimationParams) -> None:
    # On the drift circle the velocity turns at the yaw rate: the coordinated-turn model
    # (turn_coupling 1) need not explain the centripetal acceleration as noise, so its
    # velocity-vector error is smaller than the constant-velocity model's at the same PSD,
    # the more so the smaller the PSD (which the constant-velocity model cannot afford).
    # Measured (seed 1): velocity RMS 0.180 -> 0.161 m/s at the configured accel_psd 2,
    # 0.154 -> 0.097 m/s at 0.5; speed RMS unchanged (0.111, 0.067).
    for psd, ratio in ((est.accel_psd, 0.95), (0.5, 0.7)):
        errors = {c: circle_errors(dataclasses.replace(est, accel_psd=psd, turn_coupling=c),
                                   seed=1) for c in (0.0, 1.0)}
        assert errors[1.0]["velocity"] < ratio * errors[0.0]["velocity"]
        assert errors[1.0]["speed"] < 1.05 * errors[0.0]["speed"]


def test_turn_coupling_is_validated(est: EstimationParams) -> None:
    from mjdrift.params import ParameterError

    with pytest.raises(ParameterError, match="turn_coupling"):
        dataclasses.replace(est, turn_coupling=1.5).validate("[estimation]")


def test_the_sensor_sees_the_truth_or_a_reproducible_estimate():
    params = load_params()
    start = (0.5, -0.2, 1.0, 1.0, 0.5, 2.0)
    exact = Sensor(params.estimation, params.sim.control_dt)
    exact.reset(start)
    assert exact.estimate is None and exact.measured.tolist() == list(start)

    def run(sensor: Sensor) -> list[list[float]]:
        sensor.reset(start)
        out = [sensor.measured.tolist()]
        for k in range(1, 5):
            sensor.update((0.5 + 0.01 * k, -0.2, 1.0, 1.0, 0.5, 2.0))
            out.append(sensor.measured.tolist())
        return out

    noisy = Sensor(params.estimation, params.sim.control_dt, noise=True, seed=4)
    first = run(noisy)
    assert first[0] == list(start)  # the known start, then estimates from noisy poses
    assert first[-1] != [0.54, -0.2, 1.0, 1.0, 0.5, 2.0]
    noisy.reseed(4)
    assert run(noisy) == first
    assert noisy.true.tolist() == [0.54, -0.2, 1.0, 1.0, 0.5, 2.0]  # the truth is kept


# --- the design-model estimator (mjdrift.control.estimator) ---------------------------------

from mjdrift.control.estimator import ModelEstimator, Platform  # noqa: E402
from mjdrift.design.bicycle import drift_equilibrium, load_bicycle  # noqa: E402
from mjdrift.sim.estimation import PoseFilterEstimator  # noqa: E402

# The test car's actuators: params.toml's delays and lags, an IMU at the CoM.
PLATFORM = Platform(delay=(0.01, 0.01), time_constants=(0.03, 0.05))


@pytest.fixture(scope="module")
def bicycle():
    return load_bicycle()


@pytest.fixture(scope="module")
def steady(bicycle):
    """A steady counter-clockwise drift of the design model: sideslip -1 rad at 1.9 m/s."""
    return drift_equilibrium(bicycle, -1.0, V=1.9)


def drift_truth(eq, t: float) -> np.ndarray:
    """The full state on the steady drift's circle (centre at the origin) at t (s)."""
    phi = eq.r * t
    course = phi + math.pi / 2  # counter-clockwise: the velocity leads the radius by pi/2
    return np.array([eq.radius * math.cos(phi), eq.radius * math.sin(phi), course - eq.beta,
                     eq.V * math.cos(course), eq.V * math.sin(course), eq.r])


def specific_force(eq, state: np.ndarray) -> tuple[float, float]:
    """Body-frame (x, y) acceleration of the circle (the velocity turning at r), m/s^2."""
    ax, ay = -eq.r * state[4], eq.r * state[3]
    c, s = math.cos(state[2]), math.sin(state[2])
    return c * ax + s * ay, -s * ax + c * ay


def drive(estimator, eq, capture, *, latency: float = 0.0, seconds: float = 4.0,
          accel_std: float | None = None, seed: int = 0) -> np.ndarray:
    """Run ``estimator`` on the steady drift with ``capture``'s pose noise, frames
    ``latency`` s old, an IMU (gyro, accelerometer of std ``accel_std``) if given; rows
    (t, position error m, sideslip error rad, yaw-rate error rad/s)."""
    rng = np.random.default_rng(seed)
    std = np.array([capture.pos_noise_std] * 2 + [capture.yaw_noise_std])
    estimator.reset(drift_truth(eq, 0.0), (eq.delta, eq.omega))
    rows = []
    for k in range(1, int(round(seconds / DT)) + 1):
        t = k * DT
        truth = drift_truth(eq, t)
        estimator.send((eq.delta, eq.omega))
        imu = None
        if accel_std is not None:
            fx, fy = specific_force(eq, truth)
            imu = [0.0, 0.0, eq.r + 2e-3 * rng.standard_normal(),
                   fx + accel_std * rng.standard_normal(),
                   fy + accel_std * rng.standard_normal(), 9.81]
        frame = drift_truth(eq, t - latency)[:3] + std * rng.standard_normal(3)
        s = estimator.step(frame, latency, imu)
        beta_error = wrap_angle((math.atan2(s[4], s[3]) - s[2])
                                - (math.atan2(truth[4], truth[3]) - truth[2]))
        rows.append((t, math.hypot(s[0] - truth[0], s[1] - truth[1]), beta_error,
                     s[5] - truth[5]))
    return np.array(rows)


def rms_after(rows: np.ndarray, column: int, t0: float = 1.0) -> float:
    keep = rows[:, 0] > t0
    return float(np.sqrt(np.mean(rows[keep, column] ** 2)))


def test_latency_compensation_recovers_the_delayed_pose(est, bicycle, steady):
    # Frames 25 ms old on the drift circle (1.9 m/s): taken as current they put the estimate
    # 48 mm behind; fused at their capture time and replayed to now, about 1 mm (measured
    # 1.2 mm against 47.6 mm, the pose filter 47.6 mm; sideslip 0.009, 0.008, 0.038 rad).
    capture = dataclasses.replace(profile("mocap"), latency_ms=25.0, drop_probability=0.0)
    compensated = drive(ModelEstimator(est, DT, capture, bicycle, PLATFORM), steady, capture,
                        latency=0.025)
    as_current = drive(ModelEstimator(dataclasses.replace(est, latency_compensation=False),
                                      DT, capture, bicycle, PLATFORM), steady, capture,
                       latency=0.025)
    pose_filter = drive(PoseFilterEstimator(est, DT, capture), steady, capture, latency=0.025)
    assert rms_after(compensated, 1) < 0.003
    assert rms_after(compensated, 1) < 0.1 * rms_after(as_current, 1)
    assert rms_after(compensated, 1) < 0.1 * rms_after(pose_filter, 1)
    # the velocity is no worse for it; the pose filter's sideslip lags the turning velocity
    assert rms_after(compensated, 2) < 1.3 * rms_after(as_current, 2)
    assert rms_after(compensated, 2) < 0.5 * rms_after(pose_filter, 2)


def test_model_estimator_beats_the_pose_filter_on_a_drift(est, bicycle, steady):
    # The degraded capture (5 mm, 10 mrad): the model knows the commands, so the centripetal
    # acceleration is no surprise. Measured sideslip rms 0.014 rad against 0.072 rad, yaw rate
    # 0.075 against 0.20 rad/s.
    capture = profile("degraded")
    model = drive(ModelEstimator(est, DT, capture, bicycle, PLATFORM), steady, capture)
    pose = drive(PoseFilterEstimator(est, DT, capture), steady, capture)
    assert rms_after(model, 2) < 0.5 * rms_after(pose, 2)
    assert rms_after(model, 3) < 0.7 * rms_after(pose, 3)


def test_accelerometer_fusion_sharpens_the_sideslip(est, bicycle, steady):
    # A clean accelerometer (0.05 m/s^2 per sample) on the drift with degraded poses and the
    # model 10 % low in grip: fused, it measures the model's error directly (the bias
    # states), and the sideslip error falls (measured rms 0.0146 -> 0.0123 rad). The
    # simulated chassis IMU's single samples carry 2.4-3.8 m/s^2 of contact vibration, which
    # is why params.toml leaves the fusion off.
    capture = profile("degraded")
    wrong = dataclasses.replace(bicycle, D=0.9 * bicycle.D)
    errors = {}
    for fuse in (False, True):
        params = dataclasses.replace(est, fuse_accel=fuse, accel_std=0.05)
        rows = drive(ModelEstimator(params, DT, capture, wrong, PLATFORM), steady, capture,
                     seconds=3.0, accel_std=0.05)
        errors[fuse] = rms_after(rows, 2, t0=0.2)
    assert errors[True] < 0.92 * errors[False]


def test_model_covariance_stays_symmetric_positive_definite(est, bicycle, steady):
    # Through frames late, dropped and current, the gyro and the accelerometer, and a
    # noise-free capture (the tiny floor R).
    for capture, accel in ((profile("mocap_imu"), 0.5),
                           (dataclasses.replace(profile("mocap"), pos_noise_std=0.0,
                                                yaw_noise_std=0.0), None)):
        params = dataclasses.replace(est, fuse_accel=accel is not None)
        kf = ModelEstimator(params, DT, capture, bicycle, PLATFORM)
        kf.reset(drift_truth(steady, 0.0), (steady.delta, steady.omega))
        rng = np.random.default_rng(2)
        for k in range(1, 300):
            truth = drift_truth(steady, k * DT)
            kf.send((steady.delta, steady.omega))
            imu = None if accel is None else [0.0, 0.0, steady.r, *specific_force(steady, truth),
                                              9.81]
            frame = None if k % 7 == 0 else truth[:3] + 1e-3 * rng.standard_normal(3)
            kf.step(frame, 0.005, imu)
            P = kf.covariance
            assert P.shape == (6, 6)
            np.testing.assert_allclose(P, P.T, atol=1e-15)
            assert np.all(np.linalg.eigvalsh(P) > 0.0)
        assert np.all(np.isfinite(kf.state))


@pytest.mark.parametrize("what", ["frame", "imu", "age"])
def test_model_estimator_refuses_a_non_finite_input(est, bicycle, steady, what):
    kf = ModelEstimator(est, DT, profile("mocap_imu"), bicycle, PLATFORM)
    kf.reset(drift_truth(steady, 0.0), (steady.delta, steady.omega))
    kf.send((steady.delta, steady.omega))
    kf.step(drift_truth(steady, DT)[:3], 0.005, [0.0, 0.0, steady.r, 0.0, 0.0, 9.81])
    before, cov = kf.state, kf.covariance
    frame, imu, age = list(drift_truth(steady, 2 * DT)[:3]), [0.0, 0.0, steady.r, 0, 0, 9.81], 0.005
    if what == "frame":
        frame[2] = math.nan
    elif what == "imu":
        imu[4] = math.inf
    else:
        age = math.nan
    with pytest.raises(ValueError, match="finite"):
        kf.step(frame, age, imu)
    assert np.array_equal(kf.state, before) and np.array_equal(kf.covariance, cov)
    with pytest.raises(ValueError, match="finite"):
        kf.send((math.nan, 50.0))


def test_the_environment_estimates_with_the_model_and_reproducibly():
    # mjdrift.load composes the model estimator for a pose profile; the same seed gives the
    # same estimates; the covariance comes with them; ideal sees the truth.
    import mjdrift

    def estimates(sensing: str, seed: int) -> tuple[np.ndarray, np.ndarray | None]:
        env = mjdrift.load("figure8", sensing=sensing, seed=seed)
        env.reset()
        for _ in range(30):
            env.step(np.array([0.0, 40.0]))
        sensor = env.task.sensor
        return sensor.measured.copy(), sensor.covariance

    first, cov = estimates("mocap", 3)
    again, _ = estimates("mocap", 3)
    assert np.array_equal(first, again)
    assert cov is not None and cov.shape == (6, 6)
    env = mjdrift.load("figure8", sensing="mocap", seed=3)
    assert env.task.sensor._factory is not None  # the model estimator, not the pose filter
    truth, none = estimates("ideal", 3)
    assert none is None and np.all(np.isfinite(truth))
