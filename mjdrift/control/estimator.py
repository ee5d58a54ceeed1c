"""The drift estimator: an extended Kalman filter on the design model, fusing what the sensing
profile provides.

State (world frame, CoM; m, rad, m/s, rad/s): (x, y, psi, xdot, ydot, psidot), psi kept
unwrapped (reported wrapped to (-pi, pi]), with its covariance (6x6), and three model-error
states: the bias of the model's acceleration (body x, y; m/s^2) and yaw acceleration (rad/s^2),
random walks of PSD ``model_bias_psd`` / ``model_yaw_bias_psd``. Without them a model that is
a few per cent off the car (its grip, its drag) pulls the velocity towards where the model
would be consistent: measured, a 0.03 m/s speed bias and a 0.02-0.03 rad sideslip bias that
cost the landings more than the smaller noise gained.

Process model: the design model (:func:`mjdrift.design.bicycle.full_dynamics`, the library's
bicycle) driven by the commands already sent, passed through the actuators' transport delay and
first-order lags (the :class:`~mjdrift.control.delay.DelayPredictor`'s actuator estimate), one
midpoint step per control period (or part of one) with its Jacobian; white acceleration of PSD
``[estimation] model_accel_psd`` per world axis and yaw acceleration of PSD
``model_yaw_accel_psd`` cover what the model gets wrong from step to step (vibration), the
bias states what it gets wrong for longer (grip, roll, drag). A pose-only
car knows its commands: this model predicts the centripetal acceleration and the sideslip's flip
in a transition that a constant-velocity model must take as noise.

Measurements:

- the pose frame (x, y, psi), noise the profile's; ``age`` s old when it arrives. With
  ``latency_compensation`` the filter goes back to the checkpoint before the capture time,
  predicts to it, corrects there and re-propagates to now with the stored inputs and IMU
  readings (a short history of filter states); without, it is taken as current;
- with an IMU: the gyro's z as a measurement of psidot (std ``gyro_std``: a body-fixed gyro
  on the rolling chassis differs from the world yaw rate by that much) and, with
  ``fuse_accel``, the accelerometer's body x, y as a measurement of the model's acceleration
  at the IMU (std ``accel_std``: the chassis' contact vibration in a single sample).

No wheel encoder: the wheels are locked together, so it would give the wheel speed, the model's
input omega, which the actuator estimate already gives to the model's accuracy (docs/sensing.md).

Cost: the model step and its Jacobian are CasADi's generated C of the one symbolic definition
(:mod:`mjdrift.design.codegen`: compiled once per machine, the virtual machine without a
compiler, the same results), the filter algebra numba kernels (:mod:`mjdrift.control.ekf_kernels`)
that agree bit for bit with their numpy reference (:mod:`mjdrift.control.ekf_reference`).
"""

from __future__ import annotations

import functools
import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mjdrift.control.delay import DelayPredictor
from mjdrift.control.ekf_reference import sym
from mjdrift.geometry import wrap_angle
from mjdrift.params import EstimationParams, Params
from mjdrift.sensing import SensingProfile
from mjdrift.sim.estimation import (
    DEFAULT_VELOCITY_STD,
    POS_STD_FLOOR,
    YAW_STD_FLOOR,
    checked_vector,
)

_EPS_T = 1e-9  # s, times closer than this are the same instant
N = 9  # filter states: the full state (6) and the model-error states (3)


@dataclass(frozen=True)
class Platform:
    """What the estimator knows of the car: the actuators' transport delay (steering, drive; s)
    and lag time constants (s), and the IMU's position relative to the CoM in the chassis
    frame (m, x forward, y left)."""

    delay: tuple[float, float]
    time_constants: tuple[float, float]
    imu_offset: tuple[float, float] = (0.0, 0.0)


def platform_of(physics, params: Params) -> Platform:
    """The :class:`Platform` of ``physics`` (None: ``params``' nominal car): the delay as the
    delay predictor takes it (the perturbation's, else the platform's) and the IMU site's
    offset from the CoM."""
    platform = getattr(physics, "params", None) or params
    perturbation = getattr(physics, "perturbation", None)
    override = None if perturbation is None else perturbation.delay
    delay = ((platform.steering.delay, platform.drive.delay) if override is None
             else (override, override))
    offset = (0.0, 0.0)
    if physics is not None:
        from mjdrift.sim.physics import IMU_SITE

        try:
            site = physics.raw_model.site(IMU_SITE).pos
            com = physics.com_offset
            offset = (float(site[0] - com[0]), float(site[1] - com[1]))
        except KeyError:
            pass  # no IMU on this car: the offset is never used
    return Platform(delay, (platform.steering.time_constant, platform.drive.time_constant),
                    offset)


class _Checkpoint:
    """The filter at control sample ``t`` (s since the episode's start): posterior ``X``,
    ``P``, the IMU reading fused there and ``u``, the model input (delta, omega) over the
    period that follows (None until the command is sent)."""

    __slots__ = ("t", "X", "P", "imu", "u")

    def __init__(self, t: float, X: np.ndarray, P: np.ndarray, imu: np.ndarray | None):
        self.t, self.X, self.P, self.imu, self.u = t, X, P, imu, None


class ModelEstimator:
    """The extended Kalman filter of the module docstring for one episode.

    ``params``: ``[estimation]``; ``dt`` the control period (s); ``capture`` the pose profile
    (measurement noise, latency: the history kept); ``bicycle`` the design model;
    ``platform`` delay, lags and IMU offset. :meth:`reset` at the episode's start,
    :meth:`send` with every command sent, :meth:`step` once per control period.
    """

    def __init__(self, params: EstimationParams, dt: float, capture: SensingProfile,
                 bicycle, platform: Platform) -> None:
        if not (math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"dt must be a positive finite period in s, got {dt!r}")
        self.params, self.dt, self.platform = params, float(dt), platform
        pos_var = max(capture.pos_noise_std, POS_STD_FLOOR) ** 2
        yaw_var = max(capture.yaw_noise_std, YAW_STD_FLOOR) ** 2
        self._R_pose = np.diag([pos_var, pos_var, yaw_var])
        self._r_pose = np.array([pos_var, pos_var, yaw_var])
        self._gyro_var = params.gyro_std ** 2
        self._R_accel = np.eye(2) * params.accel_std ** 2
        self._fuse_accel = params.fuse_accel
        self._compensate = params.latency_compensation
        q = (params.model_accel_psd, params.model_accel_psd, params.model_yaw_accel_psd)
        q_bias = (params.model_bias_psd, params.model_bias_psd, params.model_yaw_bias_psd)
        # The process noise's entries (row, column) and their h^3/3, h^2/2, h coefficients.
        rows = [k for k in range(3)] + [k for k in range(3)] + [k + 3 for k in range(3)] \
            + [k + 3 for k in range(3)] + [6 + k for k in range(3)]
        cols = [k for k in range(3)] + [k + 3 for k in range(3)] + [k for k in range(3)] \
            + [k + 3 for k in range(3)] + [6 + k for k in range(3)]
        zero = (0.0,) * 3
        self._q_cache: dict[float, np.ndarray] = {}
        self._q_index = (np.array(rows), np.array(cols), np.array(q + zero * 4),
                         np.array(zero + q + q + zero + zero), np.array(zero * 3 + q + q_bias))
        self._qi, self._qj = self._q_index[:2]
        # History: the oldest checkpoint needed is one before a frame latency + a capture
        # period old (a frame after a dropped one).
        period = 1.0 / capture.rate_hz if capture.rate_hz > 0 else dt
        self._keep = int(math.ceil((capture.latency_ms / 1000.0 + period) / dt)) + 2
        step_fn, accel_fn = _model_functions(bicycle)
        # CasADi through preallocated buffers: a plain call spends ~80 us converting its
        # arguments, the compiled evaluation itself ~1 us (the virtual machine's ~8 us).
        self._step_in, self._step_out = np.zeros(N + 3), np.zeros(N + N * N)
        self._step_eval = _bind(step_fn, self._step_in, self._step_out)
        self._acc_in, self._acc_out = np.zeros(N + 4), np.zeros(2 + 2 * N)
        self._acc_in[N + 2:N + 4] = platform.imu_offset
        self._acc_eval = _bind(accel_fn, self._acc_in, self._acc_out)
        # The filter algebra (numba; imported here: importing this module compiles nothing).
        from mjdrift.control import ekf_kernels

        ekf_kernels.warm_up()
        self._kernels = ekf_kernels
        self._actuators: DelayPredictor | None = None
        self._hist: deque[_Checkpoint] = deque(maxlen=self._keep)
        self._n = 0

    # --- episode -----------------------------------------------------------------------
    def reset(self, state: Sequence[float], command: Sequence[float] = (0.0, 0.0)) -> None:
        """Start at the known full ``state`` (x, y, psi, xdot, ydot, psidot) with ``command``
        (delta, omega) held in the actuators; position and yaw variance the measurement's,
        velocity std ``DEFAULT_VELOCITY_STD``."""
        X = np.array([*checked_vector(state, 6, "state"), 0.0, 0.0, 0.0])
        command = checked_vector(command, 2, "command")
        P = np.diag([self._R_pose[0, 0], self._R_pose[1, 1], self._R_pose[2, 2],
                     *(s * s for s in DEFAULT_VELOCITY_STD),
                     *(self.params.initial_bias_std ** 2 for _ in range(2)),
                     self.params.initial_yaw_bias_std ** 2])
        self._actuators = DelayPredictor(self.platform.delay, self.dt, 0.0, command,
                                         time_constants=self.platform.time_constants)
        self._hist.clear()
        self._hist.append(_Checkpoint(0.0, X, P, None))
        self._n = 0

    def send(self, command: Sequence[float]) -> None:
        """The command (delta, omega) sent at the present sample: the model input over the
        coming period is the actuators' estimate at its middle."""
        if self._actuators is None:
            raise RuntimeError("send() before reset()")
        act = self._actuators
        before = tuple(act.actuators)
        act.push(checked_vector(command, 2, "command"))
        self._hist[-1].u = (0.5 * (before[0] + act.actuators[0]),
                            0.5 * (before[1] + act.actuators[1]))

    def step(self, frame: Sequence[float] | None, age: float = 0.0,
             imu: Sequence[float] | None = None) -> np.ndarray:
        """One control period on: predict, fuse ``imu`` (gyro xyz rad/s, accelerometer xyz
        m/s^2, chassis frame; None without an IMU) and the pose ``frame`` (x, y, psi; None:
        none arrived) captured ``age`` s ago. Returns the state (psi wrapped).

        Raises ValueError, the estimate untouched, on a non-finite frame or IMU reading."""
        if self._actuators is None:
            raise RuntimeError("step() before reset()")
        z = None if frame is None else checked_vector(frame, 3, "frame")
        reading = None if imu is None else np.array(checked_vector(imu, 6, "imu"))
        if not (math.isfinite(age) and age >= 0.0):
            raise ValueError(f"frame age must be a finite number of s >= 0, got {age!r}")
        hist, dt = self._hist, self.dt
        if hist[-1].u is None:  # no command sent: the actuators hold their estimate
            hist[-1].u = tuple(self._actuators.actuators)
        self._n += 1
        now = self._n * dt
        j, tc = len(hist) - 1, now
        if z is not None and self._compensate and age > _EPS_T:
            tc = max(now - age, hist[0].t)  # older than the history: fused at its oldest
            while j > 0 and hist[j].t > tc + _EPS_T:
                j -= 1
        cp = hist[j]
        X, P = cp.X, cp.P
        for i in range(j, len(hist)):
            cp = hist[i]
            if z is not None and i == j:
                if tc - cp.t > _EPS_T:
                    X, P = self._predict(X, P, cp.u, tc - cp.t)
                X, P = self._correct_pose(X, P, z)
                rest = cp.t + dt - tc
                if rest > _EPS_T:
                    X, P = self._predict(X, P, cp.u, rest)
            else:
                X, P = self._predict(X, P, cp.u, dt)
            if i + 1 < len(hist):  # a sample already past: its IMU reading again
                nxt = hist[i + 1]
                X, P = self._fuse_imu(X, P, nxt.imu, cp.u)
                nxt.X, nxt.P = X, P
            else:
                X, P = self._fuse_imu(X, P, reading, cp.u)
                hist.append(_Checkpoint(now, X, P, reading))
                break
        return self.state

    # --- results -----------------------------------------------------------------------
    @property
    def state(self) -> np.ndarray:
        """(x, y, psi, xdot, ydot, psidot) now, psi wrapped to (-pi, pi] (m, rad, m/s, rad/s)."""
        X = self._hist[-1].X[:6].copy()
        X[2] = wrap_angle(float(X[2]))
        return X

    @property
    def covariance(self) -> np.ndarray:
        """The state's covariance now (6x6, symmetric positive definite), a copy."""
        return self._hist[-1].P[:6, :6].copy()

    @property
    def model_bias(self) -> np.ndarray:
        """The model-error states now: acceleration bias body x, y (m/s^2), yaw (rad/s^2)."""
        return self._hist[-1].X[6:].copy()

    @property
    def yaw_unwrapped(self) -> float:
        """Estimated yaw (rad), continuous across +-pi."""
        return float(self._hist[-1].X[2])

    @property
    def actuators(self) -> tuple[float, float]:
        """The estimated (delta, omega) at the actuators now (rad, rad/s)."""
        return tuple(self._actuators.actuators)

    # --- filter algebra ------------------------------------------------------------------
    def _predict(self, X: np.ndarray, P: np.ndarray, u, h: float):
        """X, P propagated ``h`` s by the design model with input ``u`` (delta, omega)."""
        buf = self._step_in
        buf[:N] = X
        buf[N], buf[N + 1] = u
        buf[N + 2] = h
        self._step_eval()
        return self._kernels.predict(self._step_out, X, P, h, self._qi, self._qj,
                                     self._q_values(h))

    def _q_values(self, h: float) -> np.ndarray:
        """The process noise's entries over h s (cached: h is the period or a latency's
        part of it)."""
        key = round(h * 1e9)  # ns: a latency's part of the period differs in its last bits
        q = self._q_cache.get(key)
        if q is None:
            _, _, c3, c2, c1 = self._q_index
            q = self._q_cache[key] = c3 * (h * h * h / 3.0) + c2 * (0.5 * h * h) + c1 * h
            if len(self._q_cache) > 64:  # ages that vary (a slow capture): keep it small
                self._q_cache.clear()
        return q

    def _correct_pose(self, X: np.ndarray, P: np.ndarray, z: tuple[float, float, float]):
        """X, P corrected by the pose z (x, y, psi), H = [I 0], R the profile's (diagonal)."""
        x, y, psi = X[:3].tolist()  # floats: numpy scalars cost ~0.1 us an operation
        innovation = np.array((z[0] - x, z[1] - y, wrap_angle(z[2] - psi)))
        return self._kernels.correct_pose(X, P, innovation, self._R_pose, self._r_pose)

    def _fuse_imu(self, X: np.ndarray, P: np.ndarray, imu: np.ndarray | None, u):
        if imu is None:
            return X, P
        X, P = self._kernels.scalar_update(X, P, 5, imu[2] - X[5], self._gyro_var)  # gyro z
        if not self._fuse_accel:
            return X, P
        buf = self._acc_in
        buf[:N] = X
        buf[N], buf[N + 1] = u
        self._acc_eval()
        out = self._acc_out
        if not math.isfinite(out.sum()):
            return X, P
        H = out[2:].reshape(2, N, order="F")
        S = H @ P @ H.T + self._R_accel
        K = np.linalg.solve(S, H @ P).T
        A = np.eye(N) - K @ H
        return (X + K @ (imu[3:5] - out[:2]),
                sym(A @ P @ A.T + K @ self._R_accel @ K.T))


def _bind(fn, arg: np.ndarray, res: np.ndarray):
    """An evaluator of CasADi ``fn`` reading ``arg`` and writing ``res`` in place."""
    buf, evaluate = fn.buffer()
    buf.set_arg(0, memoryview(arg))
    buf.set_res(0, memoryview(res))
    # The buffer must live as long as the evaluator: keep it on the closure.
    return lambda: (evaluate(), buf)[0]


@functools.lru_cache(maxsize=8)
def _model_functions(p):
    """CasADi functions of the design model ``p`` on the filter state (the full state and the
    model-error states b: body x, y acceleration and yaw acceleration): the step
    ``[X, u, h] -> [X_next, vec(dX_next/dX)]`` (midpoint over h s, input held) and the
    accelerometer ``[X, u, dx, dy] -> [f (2), vec(df/dX)]``: the body-frame specific force
    (m/s^2) at an IMU (dx, dy) m from the CoM, gravity left out (the model's chassis is level)."""
    import casadi as ca

    from mjdrift.design.bicycle import full_dynamics
    from mjdrift.design.codegen import native

    def dynamics(X, u):
        d = full_dynamics(X[:6], u, p)
        c, s = ca.cos(X[2]), ca.sin(X[2])
        bx, by = X[6], X[7]  # body frame: a grip or drag error turns with the car
        return ca.vertcat(d[:3], d[3] + c * bx - s * by, d[4] + s * bx + c * by,
                          d[5] + X[8], 0.0, 0.0, 0.0)

    z = ca.SX.sym("z", N + 3)
    X, u, h = z[:N], z[N:N + 2], z[N + 2]
    # Midpoint (RK2): within 1e-6 of RK4 over a 10 ms step, at 40 % of its cost.
    Xn = X + h * dynamics(X + 0.5 * h * dynamics(X, u), u)
    # Dense outputs: the buffer evaluation writes the nonzeros only, and the Jacobian is sparse.
    step = ca.Function("estimator_step", [z], [ca.densify(
        ca.vertcat(Xn, ca.reshape(ca.jacobian(Xn, X), N * N, 1)))])

    w = ca.SX.sym("w", N + 4)
    Xa, ua, dx, dy = w[:N], w[N:N + 2], w[N + 2], w[N + 3]
    d = dynamics(Xa, ua)
    c, s = ca.cos(Xa[2]), ca.sin(Xa[2])
    ax, ay = c * d[3] + s * d[4], -s * d[3] + c * d[4]  # CoM acceleration, body frame
    r, rdot = Xa[5], d[5]
    # The IMU's point on the rigid body: centripetal -r^2 d and tangential rdot x d.
    f = ca.vertcat(ax - r * r * dx - rdot * dy, ay - r * r * dy + rdot * dx)
    accel = ca.Function("estimator_accel", [w], [ca.densify(
        ca.vertcat(f, ca.reshape(ca.jacobian(f, Xa), 2 * N, 1)))])
    # Compiled: ~1 us per step evaluation against ~8 us in the virtual machine, same bits.
    return native(step), native(accel)


def model_estimator_factory(params: Params):
    """The Sensor's estimator factory (``(profile, dt, physics) -> ModelEstimator``) with
    ``params``' [estimation] and the design model (``config/bicycle.toml``)."""
    from mjdrift.design.bicycle import load_bicycle

    bicycle = load_bicycle()

    def make(capture: SensingProfile, dt: float, physics) -> ModelEstimator:
        return ModelEstimator(params.estimation, dt, capture, bicycle,
                              platform_of(physics, params))

    return make
