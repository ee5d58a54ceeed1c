"""State estimation from motion-capture poses: measurement noise and a Kalman filter.

The real car only knows its planar pose (x, y, psi) from motion capture; velocities are
estimated. :class:`PoseNoise` models the capture noise and :class:`PoseKalmanFilter`
recovers (x, y, psi, xdot, ydot, psidot) from noisy poses with a constant-velocity
(white-acceleration) model per axis.

Frames and units: everything is in the world frame; x, y in m, psi (yaw, heading of the
body x axis measured from world x, counter-clockwise) in rad, velocities in m/s and rad/s.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Callable, Sequence
from typing import Protocol

import numpy as np

from mjdrift.geometry import wrap_angle
from mjdrift.params import EstimationParams

# Floors for the measurement std when the configured noise is 0 (noise-free simulation):
# R = 0 would make the innovation covariance singular whenever the predicted position
# variance is tiny. Far below any real capture noise, so the filter just differences.
POS_STD_FLOOR = 1e-6  # m
YAW_STD_FLOOR = 1e-6  # rad

# Initial velocity uncertainty used by reset() when none is given: large compared with the
# car's speeds (a few m/s, a few rad/s) so the first measurements dominate.
DEFAULT_VELOCITY_STD = (5.0, 5.0, 10.0)  # m/s, m/s, rad/s


class PoseNoise:
    """Motion-capture measurement noise for a world-frame pose (x, y, psi) in (m, m, rad).

    Independent zero-mean Gaussian noise with std ``pos_noise_std`` on x and y and
    ``yaw_noise_std`` on psi of ``capture`` (a pose profile of ``sensing.toml``,
    :class:`mjdrift.sensing.SensingProfile`), drawn from the generator passed in, so a seeded
    generator gives a reproducible sequence.
    """

    def __init__(self, capture, rng: np.random.Generator) -> None:
        self._std = np.array(
            [capture.pos_noise_std, capture.pos_noise_std, capture.yaw_noise_std], dtype=float
        )
        self._std_floats = tuple(self._std.tolist())
        self._rng = rng

    @property
    def std(self) -> np.ndarray:
        """Noise std (m, m, rad) as a copy."""
        return self._std.copy()

    def measure(self, true_pose: Sequence[float] | np.ndarray) -> np.ndarray:
        """Noisy pose (x, y, psi) from the true pose; psi is wrapped to (-pi, pi].

        The yaw is wrapped because a capture system reports an orientation, not a turn count.
        """
        if type(true_pose) is tuple and len(true_pose) == 3:
            # The Sensor's poses: in floats, the array path's operations on each element
            # (the same bits) at half its cost.
            x, y, psi = (float(v) for v in true_pose)
            n0, n1, n2 = self._rng.standard_normal(3).tolist()
            s0, s1, s2 = self._std_floats
            return np.array((x + s0 * n0, y + s1 * n1, wrap_angle(psi + s2 * n2)))
        pose = np.asarray(true_pose, dtype=float)
        if pose.shape != (3,):
            raise ValueError(f"true_pose must be (x, y, psi), got shape {pose.shape}")
        # Always draw three normals, even for a zero std, so the generator's stream does not
        # depend on the configuration.
        noisy = pose + self._std * self._rng.standard_normal(3)
        noisy[2] = wrap_angle(float(noisy[2]))
        return noisy


class _Axis:
    """One constant-velocity Kalman filter: state (position, rate), position measured.

    Plain-float 2x2 algebra: at 100 Hz in Python, numpy call overhead on 2x2 matrices would
    cost far more than the arithmetic.
    """

    __slots__ = ("p", "v", "p11", "p12", "p22", "dt", "q11", "q12", "q22", "r")

    def __init__(self, dt: float, psd: float, meas_var: float) -> None:
        self.dt = dt
        # Standard discretisation of continuous white acceleration with PSD q over dt:
        # Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]].
        self.q11 = psd * dt**3 / 3.0
        self.q12 = psd * dt**2 / 2.0
        self.q22 = psd * dt
        self.r = meas_var
        self.p = self.v = 0.0
        self.p11 = self.p12 = self.p22 = 0.0

    def reset(self, pos: float, vel: float, vel_var: float) -> None:
        self.p = pos
        self.v = vel
        # The first pose is a measurement, so its variance is the measurement variance.
        self.p11 = self.r
        self.p12 = 0.0
        self.p22 = vel_var

    def predict(self) -> float:
        """Propagate one period; returns the predicted position."""
        dt = self.dt
        self.p += dt * self.v
        p12 = self.p12 + dt * self.p22
        self.p11 += dt * (self.p12 + p12) + self.q11  # = P11 + 2dt P12 + dt^2 P22 + Q11
        self.p12 = p12 + self.q12
        self.p22 += self.q22
        return self.p

    def correct(self, innovation: float) -> None:
        """Correct with the innovation (measured minus predicted position)."""
        p11, p12, p22, r = self.p11, self.p12, self.p22, self.r
        s = p11 + r
        k1 = p11 / s
        k2 = p12 / s
        self.p += k1 * innovation
        self.v += k2 * innovation
        # Joseph form, written out: keeps P symmetric positive definite even with the tiny
        # floor R, where the short form (I - K H) P loses precision.
        a = 1.0 - k1
        self.p11 = a * a * p11 + k1 * k1 * r
        self.p12 = a * (p12 - k2 * p11) + k1 * k2 * r
        self.p22 = p22 - 2.0 * k2 * p12 + k2 * k2 * (p11 + r)

    def correct_rate(self, innovation: float, var: float) -> None:
        """Correct with a measured rate (measured minus estimated rate) of variance ``var``."""
        p11, p12, p22 = self.p11, self.p12, self.p22
        s = p22 + var
        k1 = p12 / s
        k2 = p22 / s
        self.p += k1 * innovation
        self.v += k2 * innovation
        # Joseph form with H = [0, 1], written out.
        b = 1.0 - k2
        self.p11 = p11 - 2.0 * k1 * p12 + k1 * k1 * (p22 + var)
        self.p12 = b * (p12 - k1 * p22) + k1 * k2 * var
        self.p22 = b * b * p22 + k2 * k2 * var


class _Planar:
    """Kalman filter of the planar position: state (x, y, xdot, ydot), position measured.

    The velocity is modelled as turning at ``coupling`` times the yaw rate handed to
    :meth:`predict` (a coordinated turn) plus white acceleration of PSD ``psd`` per axis. A
    drifting car's velocity turns at the yaw rate plus the sideslip rate, and the sideslip
    rate is zero in a sustained drift: there the constant-velocity model (``coupling`` 0)
    must explain the whole centripetal acceleration (~3.6 m/s^2) as noise, which both lags
    the velocity direction and forces a large PSD. With ``coupling`` 0 this is exactly two
    independent constant-velocity filters.
    """

    def __init__(self, dt: float, psd: float, meas_var: float, coupling: float) -> None:
        self.dt = dt
        self.coupling = coupling
        q11, q12, q22 = psd * dt**3 / 3.0, psd * dt**2 / 2.0, psd * dt
        self.Q = np.array([[q11, 0.0, q12, 0.0], [0.0, q11, 0.0, q12],
                           [q12, 0.0, q22, 0.0], [0.0, q12, 0.0, q22]])
        self.r = meas_var
        self.x = np.zeros(4)
        self.P = np.zeros((4, 4))

    def reset(self, pos: tuple[float, float], vel: tuple[float, float],
              vel_var: tuple[float, float]) -> None:
        self.x = np.array([pos[0], pos[1], vel[0], vel[1]], dtype=float)
        # The first pose is a measurement, so its variance is the measurement variance.
        self.P = np.diag([self.r, self.r, vel_var[0], vel_var[1]])

    def predict(self, yaw_rate: float) -> None:
        """Propagate one period, the velocity turning at ``coupling * yaw_rate`` (rad/s)."""
        dt = self.dt
        turn = self.coupling * yaw_rate * dt
        c, s = math.cos(turn), math.sin(turn)
        # Position integrates the velocity at mid-period (half the turn), exact for a turn
        # at constant rate to second order.
        ch, sh = math.cos(0.5 * turn), math.sin(0.5 * turn)
        F = np.array([[1.0, 0.0, dt * ch, -dt * sh], [0.0, 1.0, dt * sh, dt * ch],
                      [0.0, 0.0, c, -s], [0.0, 0.0, s, c]])
        self.x = F @ self.x
        self.P = F @ self.P @ F.T + self.Q

    def correct(self, zx: float, zy: float) -> None:
        """Correct with a measured position (m)."""
        P = self.P
        S = P[:2, :2] + self.r * np.eye(2)
        K = np.linalg.solve(S, P[:2, :]).T  # P H^T S^-1 (S symmetric)
        innovation = np.array([zx - self.x[0], zy - self.x[1]])
        self.x = self.x + K @ innovation
        # Joseph form: keeps P symmetric positive definite with the tiny floor R.
        A = np.eye(4)
        A[:, :2] -= K
        self.P = A @ P @ A.T + self.r * (K @ K.T)

    def estimate(self) -> list[float]:
        """(x, y, xdot, ydot) in m, m/s."""
        return self.x.tolist()

    def variances(self) -> list[float]:
        """Posterior variances of (x, y, xdot, ydot)."""
        return np.diag(self.P).tolist()


class _AxisPair:
    """x and y as two independent constant-velocity filters: :class:`_Planar` with coupling
    0, in plain floats (the default filter runs every control step with --noise, and the
    4x4 numpy algebra costs about six times as much)."""

    def __init__(self, dt: float, psd: float, meas_var: float) -> None:
        self._x = _Axis(dt, psd, meas_var)
        self._y = _Axis(dt, psd, meas_var)

    def reset(self, pos: tuple[float, float], vel: tuple[float, float],
              vel_var: tuple[float, float]) -> None:
        self._x.reset(pos[0], vel[0], vel_var[0])
        self._y.reset(pos[1], vel[1], vel_var[1])

    def predict(self, yaw_rate: float) -> None:  # no coupling: the yaw rate plays no part
        self._x.predict()
        self._y.predict()

    def correct(self, zx: float, zy: float) -> None:
        self._x.correct(zx - self._x.p)
        self._y.correct(zy - self._y.p)

    def estimate(self) -> list[float]:
        return [self._x.p, self._y.p, self._x.v, self._y.v]

    def variances(self) -> list[float]:
        return [self._x.p11, self._y.p11, self._x.p22, self._y.p22]


class PoseKalmanFilter:
    """Kalman filter estimating (x, y, psi, xdot, ydot, psidot) from motion-capture poses.

    A constant-yaw-rate filter of psi, driven by continuous white yaw acceleration of PSD
    ``yaw_accel_psd`` ((rad/s^2)^2 s), and a filter of the planar position whose velocity
    turns at ``turn_coupling`` times the estimated yaw rate (a coordinated turn; 0 gives
    two independent constant-velocity filters), driven by white acceleration of PSD
    ``accel_psd`` ((m/s^2)^2 s) per axis; both discretised over the control period ``dt``
    (s). Measurement variances are the squares of ``capture``'s ``pos_noise_std`` and
    ``yaw_noise_std`` (the pose profile the poses come from; floored when 0).

    Yaw is tracked unwrapped internally and every yaw innovation is wrapped to (-pi, pi], so
    a measurement that jumps from +pi to -pi is seen as the small step it is. :attr:`state`
    reports psi wrapped to (-pi, pi]; :attr:`yaw_unwrapped` gives the continuous value.

    :meth:`update` does one predict + correct per call and must be called once per ``dt``.
    If it is called before :meth:`reset`, the first measurement initialises the filter at
    rest with the default (large) velocity uncertainty.
    """

    def __init__(self, params: EstimationParams, dt: float, capture) -> None:
        if not (math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"dt must be a positive finite period in s, got {dt!r}")
        for name in ("accel_psd", "yaw_accel_psd"):
            value = getattr(params, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"EstimationParams.{name} must be > 0 and finite, got {value}")
        pos_std = max(capture.pos_noise_std, POS_STD_FLOOR)
        yaw_std = max(capture.yaw_noise_std, YAW_STD_FLOOR)
        self.params = params
        self.dt = float(dt)
        self._xy = (_Planar(self.dt, params.accel_psd, pos_std**2, params.turn_coupling)
                    if params.turn_coupling else _AxisPair(self.dt, params.accel_psd,
                                                           pos_std**2))
        self._psi = _Axis(self.dt, params.yaw_accel_psd, yaw_std**2)
        self._initialised = False

    @property
    def initialised(self) -> bool:
        """True once :meth:`reset` or a first :meth:`update` has set the state."""
        return self._initialised

    def reset(
        self,
        pose: Sequence[float] | np.ndarray,
        velocity: Sequence[float] | np.ndarray = (0.0, 0.0, 0.0),
        velocity_std: Sequence[float] | np.ndarray = DEFAULT_VELOCITY_STD,
    ) -> np.ndarray:
        """Initialise at ``pose`` (x, y, psi) with ``velocity`` (xdot, ydot, psidot).

        Position variance starts at the measurement variance; velocity variance at
        ``velocity_std**2`` (m/s, m/s, rad/s). Returns the state.
        """
        x, y, psi = self._checked(pose, "pose")
        vx, vy, vpsi = self._checked(velocity, "velocity")
        sx, sy, spsi = self._checked(velocity_std, "velocity_std")
        self._xy.reset((x, y), (vx, vy), (sx * sx, sy * sy))
        self._psi.reset(psi, vpsi, spsi * spsi)
        self._initialised = True
        return self.state

    def update(self, measured_pose: Sequence[float] | np.ndarray) -> np.ndarray:
        """One predict + correct step with a measured pose (x, y, psi); returns the state.

        Raises ValueError, leaving the estimate untouched, if the measurement is not finite.
        """
        zx, zy, zpsi = self._checked(measured_pose, "measured_pose")
        if not self._initialised:
            return self.reset((zx, zy, zpsi))
        xy, apsi = self._xy, self._psi
        # The velocity turns at the yaw rate predicted for mid-period (constant-rate model:
        # the current estimate).
        xy.predict(apsi.v)
        xy.correct(zx, zy)
        apsi.correct(wrap_angle(zpsi - apsi.predict()))
        return self.state

    def predict(self) -> np.ndarray:
        """One period with no measurement (a dropped or not yet captured frame): propagate
        the estimate and grow its covariance; returns the state. Needs an initialised filter."""
        if not self._initialised:
            raise RuntimeError("predict() before the filter was initialised (reset or update)")
        self._xy.predict(self._psi.v)
        self._psi.predict()
        return self.state

    def correct_yaw_rate(self, rate: float, std: float) -> np.ndarray:
        """Correct the yaw and yaw rate with a measured yaw rate (rad/s; a gyro) of noise
        ``std`` (rad/s), after this step's :meth:`update` or :meth:`predict`."""
        if not (math.isfinite(rate) and std > 0.0):
            raise ValueError(f"a yaw rate needs a finite value and std > 0, got {rate}, {std}")
        self._psi.correct_rate(rate - self._psi.v, std * std)
        return self.state

    @property
    def state(self) -> np.ndarray:
        """Current estimate (x, y, psi_wrapped, xdot, ydot, psidot) in m, rad, m/s, rad/s."""
        x, y, vx, vy = self._xy.estimate()
        return np.array((x, y, wrap_angle(self._psi.p), vx, vy, self._psi.v))

    @property
    def yaw_unwrapped(self) -> float:
        """Estimated yaw (rad), continuous across +-pi (turns accumulate)."""
        return self._psi.p

    @property
    def std(self) -> np.ndarray:
        """Posterior std of (x, y, psi, xdot, ydot, psidot) in m, rad, m/s, rad/s."""
        d = self._xy.variances()
        return np.sqrt([d[0], d[1], self._psi.p11, d[2], d[3], self._psi.p22])

    @staticmethod
    def _checked(values: Sequence[float] | np.ndarray, name: str) -> tuple[float, float, float]:
        try:
            a, b, c = (float(v) for v in values)
        except (TypeError, ValueError):
            raise ValueError(f"{name} must be three finite numbers, got {values!r}") from None
        # isfinite on each float: cheaper than building an array, and NaN must never enter
        # the state because it would poison every later estimate.
        if not (math.isfinite(a) and math.isfinite(b) and math.isfinite(c)):
            raise ValueError(f"{name} is not finite: {(a, b, c)!r}")
        return a, b, c


def checked_vector(values: Sequence[float] | np.ndarray, n: int, name: str
                   ) -> tuple[float, ...]:
    """``values`` as ``n`` finite floats; ValueError naming ``name`` otherwise (a non-finite
    input must never enter a filter's state: it would poison every later estimate)."""
    try:
        out = tuple(float(v) for v in values)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be {n} finite numbers, got {values!r}") from None
    if len(out) != n:
        raise ValueError(f"{name} must be {n} finite numbers, got {values!r}")
    if not all(math.isfinite(v) for v in out):
        raise ValueError(f"{name} is not finite: {out!r}")
    return out


class Estimator(Protocol):
    """What the :class:`Sensor` asks of a state estimator (world frame, CoM; SI units): the
    full state (x, y, psi, xdot, ydot, psidot) and its covariance from the frames and IMU
    readings of one episode, one :meth:`step` per control period."""

    def reset(self, state: Sequence[float], command: Sequence[float]) -> None:
        """Start at the known true full ``state`` with ``command`` (delta, omega) held."""

    def send(self, command: Sequence[float]) -> None:
        """The command (delta, omega) sent at the present sample (after its :meth:`step`)."""

    def step(self, frame: Sequence[float] | None, age: float,
             imu: Sequence[float] | None) -> np.ndarray:
        """One period on with the pose ``frame`` (None: none arrived) captured ``age`` s ago
        and the IMU reading (gyro xyz, accelerometer xyz; None: no IMU); the state."""

    @property
    def covariance(self) -> np.ndarray:
        """The state's covariance (6x6)."""


# (profile, control period s, physics or None) -> the episode's estimator; given by whoever
# builds the environment (the project's: mjdrift.control.estimator.model_estimator_factory).
EstimatorFactory = Callable[..., Estimator]


class PoseFilterEstimator:
    """:class:`PoseKalmanFilter` as an :class:`Estimator`: each frame taken as current, the
    gyro's yaw rate fused with the profile's white noise per sample (the estimator before the
    model-based one, ``[estimation] model_based = false``)."""

    def __init__(self, params: EstimationParams, dt: float, capture) -> None:
        self._filter = PoseKalmanFilter(params, dt, capture)
        self._gyro_std = capture.gyro_noise_density / math.sqrt(dt) if capture.imu else 0.0

    def reset(self, state: Sequence[float], command: Sequence[float] = (0.0, 0.0)) -> None:
        self._filter.reset(state[:3], state[3:])

    def send(self, command: Sequence[float]) -> None:
        pass  # a pose filter does not use the commands

    def step(self, frame, age: float = 0.0, imu=None) -> np.ndarray:
        f = self._filter
        state = f.update(frame) if frame is not None else f.predict()
        if imu is not None:
            state = f.correct_yaw_rate(float(imu[2]), self._gyro_std)
        return state

    @property
    def covariance(self) -> np.ndarray:
        """Diagonal: the per-axis filters' cross terms between axes are zero, their
        position-rate terms left out."""
        return np.diag(self._filter.std ** 2)



class Sensor:
    """What is known of the car: :attr:`state`, the true full state (x, y, psi, xdot, ydot,
    psidot) of the last sample (world frame, CoM, floats), and what a controller sees of it,
    :attr:`measured`: the true state, or under a pose ``profile``
    (:class:`mjdrift.sensing.SensingProfile`; ``noise`` without one: ``degraded``) the
    estimate (:attr:`estimate`, else None; :attr:`covariance` its 6x6 covariance) of the
    episode's :class:`Estimator`: made by ``estimator`` (an :data:`EstimatorFactory`; the
    project's composition gives the model-based one of :mod:`mjdrift.control.estimator`),
    else the :class:`PoseFilterEstimator`. The noise is drawn from a generator seeded with
    ``seed`` (:meth:`reseed` restarts it), three normals per captured frame, dropped or not;
    the dropped frames from a second generator seeded with ``[seed, 1]``, so the pose noise of
    a seed is the same with or without drops.

    A pose profile's frames arrive at ``rate_hz`` from the episode's start (the capture clock
    starts with the episode: at the control rate one frame arrives with each control step),
    each the pose the car had ``latency_ms`` before it arrived (interpolated linearly between
    the two control samples around that time; before the start, the start pose). At each
    control step the estimator gets the newest frame that arrived and its age (the latency,
    plus the time since its arrival when the capture is slower than the control), or None
    (dropped, or no new frame), and the IMU's reading. :meth:`send` passes the command sent
    on to the estimator.
    """

    def __init__(self, params: EstimationParams, dt: float, noise: bool = False,
                 seed: int = 0, profile=None, estimator: EstimatorFactory | None = None
                 ) -> None:
        from mjdrift.sensing import resolve

        self.profile = resolve(profile, noise)
        self.params, self.dt, self.noise = params, dt, self.profile.estimated
        self._factory = estimator
        self._physics = None
        if self.noise:
            # The measurement noise is the profile's, the filter's process noise params.toml's.
            rate, latency = self.profile.rate_hz, self.profile.latency_ms / 1000.0
            # Every step a fresh frame of the current pose: the original loop, bit for bit.
            self._direct = latency == 0.0 and self.profile.drop_probability == 0.0 \
                and abs(rate * dt - 1.0) < 1e-9 and not self.profile.imu
            self._latency, self._period = latency, 1.0 / rate
            # Samples kept for the latency: the oldest frame needed is latency + a capture
            # period old, two samples around it.
            self._keep = int(math.ceil((latency + self._period) / dt)) + 2
        self.state: Sequence[float] = ()
        self.estimate: np.ndarray | None = None
        self._true: np.ndarray | None = None
        self.frames = self.dropped = 0  # frames captured / lost in the episode
        self.imu: np.ndarray | None = None  # last IMU reading: gyro (rad/s), accel (m/s^2)
        self._imu_adr: tuple[int, int] | None = None
        self._estimator: Estimator | None = None
        self.reseed(seed)

    def reseed(self, seed: int) -> None:
        """A new noise generator seeded with ``seed`` (the estimator is new each episode)."""
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        if self.noise:
            self._noise = PoseNoise(self.profile, self.rng)
            self._drops = np.random.default_rng([seed, 1])
            self._imu_rng = np.random.default_rng([seed, 2])

    def attach(self, physics) -> None:
        """The episode's car: its platform for the estimator and, under an IMU profile, its
        IMU (``physics`` a :class:`~mjdrift.sim.physics.CarPhysics` built with ``imu=True``)."""
        self._physics = physics
        if not (self.noise and self.profile.imu):
            return
        from mjdrift.sim.physics import IMU_ACCEL, IMU_GYRO

        model = physics.raw_model
        try:
            adr = (int(model.sensor(IMU_GYRO).adr[0]), int(model.sensor(IMU_ACCEL).adr[0]))
        except KeyError:
            raise ValueError(f"sensing profile {self.profile.name!r} needs the chassis IMU: "
                             f"build the physics with imu=True") from None
        self._imu_data, self._imu_adr = physics.raw_data, adr

    def reset(self, state: Sequence[float], command: Sequence[float] = (0.0, 0.0)) -> None:
        """Start from the known true full state ``state`` (the episode's start) with
        ``command`` (delta, omega) held in the actuators."""
        self.state, self._true = state, None
        if self.noise:
            self._estimator = (self._factory(self.profile, self.dt, self._physics)
                               if self._factory is not None
                               else PoseFilterEstimator(self.params, self.dt, self.profile))
            self._estimator.reset(state, command)
            self.estimate = np.array(state)
            self._step, self._last_frame = 0, 0  # frame 0: the known start
            self._poses = collections.deque([(0.0, tuple(state[:3]))], maxlen=self._keep)
            self.frames = self.dropped = 0
            if self.profile.imu:
                # White noise per sample std density / sqrt(dt); the biases start at 0 (the
                # gyro and accelerometer calibrated at rest) and walk.
                p, dt = self.profile, self.dt
                self._imu_std = np.array([p.gyro_noise_density] * 3
                                         + [p.accel_noise_density] * 3) / math.sqrt(dt)
                self._imu_walk = np.array([p.gyro_bias_walk] * 3
                                          + [p.accel_bias_walk] * 3) * math.sqrt(dt)
                self._imu_bias = np.zeros(6)
                self.imu = None

    def send(self, command: Sequence[float]) -> None:
        """The command (delta, omega) sent after the last sample (saturated): the estimator's
        model input. Nothing without estimation."""
        if self._estimator is not None and self.noise:
            self._estimator.send(command)

    @property
    def covariance(self) -> np.ndarray | None:
        """The estimate's covariance (6x6, world frame; m, rad, m/s, rad/s), None without
        estimation."""
        return None if self.estimate is None else self._estimator.covariance

    def update(self, state: Sequence[float]) -> None:
        """Sense the true full state ``state`` of a new sample."""
        self.state, self._true = state, None
        if not self.noise:
            return
        if self._direct:
            self.frames += 1
            noisy_pose = self._noise.measure(state[:3])
            self.estimate = np.asarray(self._estimator.step(noisy_pose, 0.0, None), dtype=float)
            return
        self._step += 1
        t = self._step * self.dt
        self._poses.append((t, tuple(state[:3])))
        # The newest frame that has arrived: frame k arrives at k * period, captured
        # latency before.
        k = int(math.floor(t / self._period + 1e-9))
        pose, age = None, 0.0
        if k > self._last_frame:
            for _ in range(k - self._last_frame - 1):  # frames between control steps: unused
                self._capture(None)
            self._last_frame = k
            arrived = k * self._period
            pose = self._capture(self._pose_at(arrived - self._latency))
            age = t - arrived + self._latency
        imu = self._read_imu() if self.profile.imu else None
        self.estimate = np.asarray(self._estimator.step(pose, age, imu), dtype=float)

    def _read_imu(self) -> np.ndarray:
        """The IMU's noisy reading (gyro xyz rad/s, accelerometer xyz m/s^2, chassis frame):
        MuJoCo's sensors (computed at the start of the last physics step) plus white noise
        and the walking biases."""
        if self._imu_adr is None:
            raise RuntimeError("an IMU profile needs Sensor.attach(physics) before the run")
        g, a = self._imu_adr
        d = self._imu_data.sensordata
        rng = self._imu_rng
        self._imu_bias += self._imu_walk * rng.standard_normal(6)
        true = np.concatenate((d[g:g + 3], d[a:a + 3]))
        self.imu = true + self._imu_bias + self._imu_std * rng.standard_normal(6)
        return self.imu

    def _capture(self, true_pose: tuple[float, float, float] | None) -> np.ndarray | None:
        """One captured frame of ``true_pose`` (None: one the controller never reads): the
        noisy pose, or None if dropped. Draws the noise and the drop of every frame."""
        self.frames += 1
        noisy = self._noise.measure(true_pose if true_pose is not None else (0.0, 0.0, 0.0))
        if self._drops.random() < self.profile.drop_probability:
            self.dropped += 1
            return None
        return noisy if true_pose is not None else None

    def _pose_at(self, tc: float) -> tuple[float, float, float]:
        """The true pose at time ``tc`` (s since the episode's start), linear between the
        control samples around it (yaw unwrapped between them); the oldest kept before it."""
        poses = self._poses
        t1, p1 = poses[-1]
        if tc >= t1 - 1e-9:
            return p1
        for i in range(len(poses) - 2, -1, -1):
            t0, p0 = poses[i]
            if t0 <= tc + 1e-9:
                t1, p1 = poses[i + 1]
                a = (tc - t0) / (t1 - t0)
                dpsi = wrap_angle(p1[2] - p0[2])
                return (p0[0] + a * (p1[0] - p0[0]), p0[1] + a * (p1[1] - p0[1]),
                        wrap_angle(p0[2] + a * dpsi))
        return poses[0][1]

    @property
    def true(self) -> np.ndarray:
        """:attr:`state` as an array, made when first read (the step loop uses the floats)."""
        if self._true is None:
            self._true = np.array(self.state)
        return self._true

    @property
    def measured(self) -> np.ndarray:
        """The full state a controller sees: :attr:`true`, or :attr:`estimate` under noise."""
        return self.true if self.estimate is None else self.estimate
