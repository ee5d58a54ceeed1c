"""The MuJoCo platform: load the car scene, perturb it, step it at the control rate, read state.

Frames and conventions (the paper's):
- world frame: x, y on the floor, z up; yaw psi counter-clockwise from +x (rad);
- the car's reference point is its centre of mass (constant offset in the chassis frame);
- full state X = (x, y, psi, xdot, ydot, psidot): CoM position (m), yaw (rad, wrapped to
  (-pi, pi]), CoM velocity in the world frame (m/s) and yaw rate (rad/s);
- reduced state (r, beta, V): yaw rate, sideslip beta = atan2(ydot, xdot) - psi wrapped to
  (-pi, pi] (beta < 0 in a counter-clockwise drift), speed V (m/s);
- command (delta, omega): front wheel angle (rad, + turns left) and wheel rotational speed
  (rad/s, locked differential: one speed for all four wheels).

Perturbations (tyre friction scale, actuator transport delay) are applied through
``mujoco.MjSpec`` before compiling, never by editing XML text.
"""

from __future__ import annotations

import copy
import functools
import math
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from mjdrift.params import Params, load_params
from mjdrift.resources import models_dir

MODELS_DIR = models_dir()
SCENE_FILE = MODELS_DIR / "scene.xml"
CAR_FILE = MODELS_DIR / "rc_car.xml"

CHASSIS = "chassis"
STEERING = "steering"
DRIVE = "drive"
TYRE_PREFIX = "tyre_"
WHEEL_JOINTS = ("wheel_front_left", "wheel_front_right", "wheel_rear_left", "wheel_rear_right")
STEER_JOINTS = ("steer_left", "steer_right")
# Rounding margin of the per-step pre-tests of the motion checks (squared speed, tilt cosine):
# they may fire a little early, never late; the exact test decides.
_PRETEST_MARGIN = 1e-12


class SimulationError(RuntimeError):
    """The simulation became invalid (NaN, MuJoCo warning, blow-up or roll-over)."""

    def __init__(self, message: str, time: float, kind: str):
        super().__init__(f"{message} at t = {time:.3f} s")
        self.time = time
        self.kind = kind


def wrap(angle: float) -> float:
    """Wrap an angle to (-pi, pi]."""
    wrapped = math.remainder(angle, 2.0 * math.pi)
    return math.pi if wrapped == -math.pi else wrapped


def reduced_from_full(state: np.ndarray) -> np.ndarray:
    """(x, y, psi, xdot, ydot, psidot) -> (r, beta, V)."""
    _, _, psi, xdot, ydot, psidot = state
    return np.array([psidot, wrap(math.atan2(ydot, xdot) - psi), math.hypot(xdot, ydot)])


@dataclass(frozen=True)
class Perturbation:
    """What a user may change about the nominal platform.

    friction_scale multiplies the tyre friction of ``params.toml``; delay, when given,
    replaces both actuators' transport delay (s).
    """

    friction_scale: float = 1.0
    delay: float | None = None

    def __post_init__(self):
        if not (math.isfinite(self.friction_scale) and self.friction_scale > 0):
            raise ValueError(f"friction scale must be a positive number, got {self.friction_scale}")
        if self.delay is not None and not (math.isfinite(self.delay) and 0 <= self.delay <= 0.5):
            raise ValueError(f"actuator delay must be between 0 and 0.5 s, got {self.delay}")


def build_model(
    params: Params, perturbation: Perturbation = Perturbation(), scene: Path = SCENE_FILE
) -> mujoco.MjModel:
    """Compile the scene with the parameter file's actuator and tyre values applied."""
    spec = mujoco.MjSpec.from_file(str(scene))
    spec.option.timestep = params.sim.physics_dt
    spec.option.gravity = [0.0, 0.0, -params.sim.gravity]
    dt = params.sim.physics_dt

    def configure(name: str, tau: float, delay: float, gain: float, damping: float,
                  ctrlrange: tuple[float, float], forcerange: tuple[float, float]) -> None:
        act = spec.actuator(name)
        if act is None:
            raise ValueError(f"{scene}: the model has no actuator named {name!r}")
        act.dyntype = mujoco.mjtDyn.mjDYN_FILTEREXACT if tau > 0 else mujoco.mjtDyn.mjDYN_NONE
        act.dynprm[0] = tau
        act.gainprm[0] = gain
        act.biasprm[:3] = [0.0, -gain if name == STEERING else 0.0, -damping]
        act.ctrlrange = list(ctrlrange)
        act.forcerange = list(forcerange)
        act.delay = delay
        # The ring buffer must span the delay; two spare samples for the read at t - delay.
        act.nsample = int(math.ceil(delay / dt - 1e-9)) + 2 if delay > 0 else 0

    st, dr = params.steering, params.drive
    st_delay = st.delay if perturbation.delay is None else perturbation.delay
    dr_delay = dr.delay if perturbation.delay is None else perturbation.delay
    configure(STEERING, st.time_constant, st_delay, st.kp, st.kv,
              (-st.max_angle, st.max_angle), (-3.0, 3.0))
    configure(DRIVE, dr.time_constant, dr_delay, dr.kv, dr.kv,
              (0.0, dr.omega_max), (-dr.max_torque, dr.max_torque))

    friction = params.tyre.friction * perturbation.friction_scale
    tyres = [g for g in spec.geoms if g.name.startswith(TYRE_PREFIX)]
    if len(tyres) != 4:
        raise ValueError(f"{scene}: expected 4 tyre geoms named {TYRE_PREFIX}*, found {len(tyres)}")
    for geom in tyres:
        geom.friction[0] = friction
    return spec.compile()


def _scene_signature(scene: Path) -> tuple:
    """Name, modification time and size of every file next to ``scene`` (the scene and the
    files it includes): a changed file makes :func:`settled_platform` compile again."""
    return tuple(sorted((f.name, st.st_mtime_ns, st.st_size) for f in scene.parent.iterdir()
                        if f.is_file() and (st := f.stat())))


@functools.lru_cache(maxsize=8)
def _compiled_platform(params: Params, perturbation: Perturbation, scene: Path,
                       signature: tuple) -> tuple[mujoco.MjModel, np.ndarray, tuple]:
    """The compiled, settled platform: (model, rest qpos, CoM offset). ``signature``
    (:func:`_scene_signature`) only keys the cache."""
    model = build_model(params, perturbation, scene)
    physics = CarPhysics(model)
    physics.settle()
    return model, physics.rest_qpos, physics.com_offset


def settled_platform(params: Params, perturbation: Perturbation,
                      scene: Path) -> tuple[mujoco.MjModel, np.ndarray, tuple]:
    """:func:`build_model` and :meth:`CarPhysics.settle` of a platform, once per process.

    Compiling the scene (~17 ms) and settling it (~12 ms) cost as much as ~250 control steps
    of a run; a process that runs several episodes on one platform (benchmark repeats,
    evaluations, tests) would pay them every time. Both are deterministic functions of the
    parameters, the perturbation and the scene files, so a copy of the cached model and
    rest configuration is exactly what a fresh compile and settle would give."""
    scene = Path(scene).resolve()
    key = (params, perturbation, scene, _scene_signature(scene))
    try:
        hash(key)
    except TypeError:  # parameters that cannot key a cache (a mutable field): no cache
        return _compiled_platform.__wrapped__(*key)
    model, rest_qpos, com_offset = _compiled_platform(*key)
    return copy.copy(model), rest_qpos.copy(), com_offset


def clear_platform_cache() -> None:
    """Forget the platforms built so far (:func:`settled_platform`): the next
    :class:`Simulator` compiles and settles again."""
    _compiled_platform.cache_clear()


class CarPhysics:
    """Named accessors on a compiled car model and its data (the dm_control ``Physics`` idea).

    Reads are of the current ``mjData`` state; positions are of the CoM.
    """

    def __init__(self, model: mujoco.MjModel):
        self.model = model
        self.data = mujoco.MjData(model)
        self._chassis = model.body(CHASSIS).id
        root = model.body_jntadr[self._chassis]
        if model.jnt_type[root] != mujoco.mjtJoint.mjJNT_FREE:
            raise ValueError("the chassis body must have a free joint")
        self._qpos = model.jnt_qposadr[root]
        self._qvel = model.jnt_dofadr[root]
        self._wheel_dofs = np.array([model.jnt_dofadr[model.joint(j).id] for j in WHEEL_JOINTS])
        self._wheel_qpos = np.array([model.jnt_qposadr[model.joint(j).id] for j in WHEEL_JOINTS])
        self._steer_dofs = np.array([model.jnt_dofadr[model.joint(j).id] for j in STEER_JOINTS])
        self._steer_qpos = np.array([model.jnt_qposadr[model.joint(j).id] for j in STEER_JOINTS])
        self.steering_id = model.actuator(STEERING).id
        self.drive_id = model.actuator(DRIVE).id
        self.com_offset = (0.0, 0.0, 0.0)  # m, chassis frame, set by settle()
        self.rest_qpos = model.qpos0.copy()

    # --- configuration -------------------------------------------------------------------
    def settle(self, seconds: float = 1.0) -> None:
        """Let the car come to rest on its suspension; remember that configuration."""
        mujoco.mj_resetData(self.model, self.data)
        steps = int(round(seconds / self.model.opt.timestep))
        mujoco.mj_step(self.model, self.data, nstep=steps)
        mujoco.mj_forward(self.model, self.data)
        q = self.data.qpos.copy()
        q[self._qpos : self._qpos + 2] = 0.0
        q[self._qpos + 3 : self._qpos + 7] = [1.0, 0.0, 0.0, 0.0]
        self.rest_qpos = q
        com = self.data.subtree_com[self._chassis] - self.data.xpos[self._chassis]
        rot = self.data.xmat[self._chassis].reshape(3, 3)
        self.com_offset = tuple(float(c) for c in rot.T @ com)

    # --- reads ---------------------------------------------------------------------------
    @property
    def time(self) -> float:
        return float(self.data.time)

    def yaw(self) -> float:
        w, x, y, z = self.data.qpos[self._qpos + 3 : self._qpos + 7]
        return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))

    def tilt(self) -> float:
        """Angle between the chassis z axis and world z (rad): roll/pitch magnitude."""
        w, x, y, z = self.data.qpos[self._qpos + 3 : self._qpos + 7]
        zz = 1.0 - 2.0 * (x * x + y * y)
        return math.acos(max(-1.0, min(1.0, zz)))

    def full_state(self) -> np.ndarray:
        """(x, y, psi, xdot, ydot, psidot) of the CoM, world frame."""
        return np.array(self.com_state(self.data.qpos.tolist(), self.data.qvel.tolist()))

    def com_state(self, qpos: list[float],
                  qvel: list[float]) -> tuple[float, float, float, float, float, float]:
        """The CoM full state of :meth:`full_state` from ``qpos`` and ``qvel`` read as lists of
        Python floats (one read each: indexing a numpy array element by element costs
        ~0.1 us an element; the arithmetic is the same IEEE double arithmetic either way)."""
        i, j = self._qpos, self._qvel
        # The free joint: position, quaternion (w, a, b, c), linear velocity and body-frame
        # angular velocity.
        qx, qy, _, w, a, b, c = qpos[i : i + 7]
        vx, vy, _, wx, wy, wz = qvel[j : j + 6]
        # Rotation matrix of the chassis quaternion (float literals: no int-to-float
        # conversion per operation, same values).
        r00 = 1.0 - 2.0 * (b * b + c * c)
        r01 = 2.0 * (a * b - w * c)
        r02 = 2.0 * (a * c + w * b)
        r10 = 2.0 * (a * b + w * c)
        r11 = 1.0 - 2.0 * (a * a + c * c)
        r12 = 2.0 * (b * c - w * a)
        r20 = 2.0 * (a * c - w * b)
        r21 = 2.0 * (b * c + w * a)
        r22 = 1.0 - 2.0 * (a * a + b * b)
        ox, oy, oz = self.com_offset
        # World-frame angular velocity and CoM offset.
        gx = r00 * wx + r01 * wy + r02 * wz
        gy = r10 * wx + r11 * wy + r12 * wz
        gz = r20 * wx + r21 * wy + r22 * wz
        px = r00 * ox + r01 * oy + r02 * oz
        py = r10 * ox + r11 * oy + r12 * oz
        pz = r20 * ox + r21 * oy + r22 * oz
        return (qx + px, qy + py, math.atan2(r10, r00), vx + gy * pz - gz * py,
                vy + gz * px - gx * pz, gz)

    def reduced_state(self) -> np.ndarray:
        """(r, beta, V)."""
        return reduced_from_full(self.full_state())

    def wheel_speeds(self) -> np.ndarray:
        """Rotational speed of the four wheels (rad/s): FL, FR, RL, RR."""
        return self.data.qvel[self._wheel_dofs].copy()

    def steer_angles(self) -> np.ndarray:
        """Knuckle angles (rad): left, right."""
        return self.data.qpos[self._steer_qpos].copy()

    # --- writes --------------------------------------------------------------------------
    def set_state(self, state: np.ndarray, wheel_speed: float, steer: float) -> None:
        """Place the CoM at (x, y, psi) with velocity (xdot, ydot, psidot), wheels spinning."""
        x, y, psi, xdot, ydot, psidot = (float(s) for s in state)
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        d.qpos[:] = self.rest_qpos
        c, s = math.cos(psi), math.sin(psi)
        ox, oy, _ = self.com_offset
        offset = np.array([c * ox - s * oy, s * ox + c * oy])
        d.qpos[self._qpos : self._qpos + 2] = [x - offset[0], y - offset[1]]
        d.qpos[self._qpos + 3 : self._qpos + 7] = [math.cos(psi / 2), 0.0, 0.0, math.sin(psi / 2)]
        d.qpos[self._steer_qpos] = steer
        # Origin velocity = CoM velocity - omega x offset (yaw only).
        d.qvel[self._qvel : self._qvel + 3] = [
            xdot + psidot * offset[1],
            ydot - psidot * offset[0],
            0.0,
        ]
        d.qvel[self._qvel + 3 : self._qvel + 6] = [0.0, 0.0, psidot]
        d.qvel[self._wheel_dofs] = wheel_speed
        mujoco.mj_forward(m, d)


@dataclass
class StepResult:
    """What one control step returns: the true state and what the controller may see."""

    state: np.ndarray  # true full state
    measured: np.ndarray  # full state the controller sees (estimate under noise)


class Simulator:
    """The car at the control rate: reset, step(delta, omega), read state; fails loudly.

    ``noise`` adds motion-capture pose noise and makes ``measured_state`` a Kalman-filter
    estimate (as on the paper's real car); otherwise the controller sees the true state.
    Deterministic for a given seed.
    """

    def __init__(
        self,
        params: Params | None = None,
        perturbation: Perturbation = Perturbation(),
        *,
        noise: bool = False,
        seed: int = 0,
        scene: Path = SCENE_FILE,
    ):
        self.params = params if params is not None else load_params()
        self.perturbation = perturbation
        self.model, rest_qpos, com_offset = settled_platform(self.params, perturbation, scene)
        self.physics = CarPhysics(self.model)
        self.physics.rest_qpos, self.physics.com_offset = rest_qpos, com_offset
        self.substeps = self.params.sim.substeps
        self.control_dt = self.params.sim.control_dt
        self.noise = noise
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self._estimator = None
        self._noise_model = None
        if noise:
            from mjdrift.estimation import PoseKalmanFilter, PoseNoise

            self._noise_model = PoseNoise(self.params.estimation, self.rng)
            self._estimator = PoseKalmanFilter(self.params.estimation, self.control_dt)
        self._warnings = self.physics.data.warning.number.copy()
        self._warning_counts = self.physics.data.warning.number  # a view into mjData
        self._warnings_bytes = self._warnings.tobytes()
        # Constants of every step, looked up once (Params is frozen).
        st, dr, checks = self.params.steering, self.params.drive, self.params.checks
        self._max_angle, self._omega_max = st.max_angle, dr.omega_max
        self._max_speed, self._max_tilt = checks.max_speed, checks.max_tilt
        self._steering_id, self._drive_id = self.physics.steering_id, self.physics.drive_id
        # The motion checks of every step as cheap pre-tests (squared speed, cosine of the
        # tilt); _check_motion decides and words the error when one fires.
        self._max_speed_squared = self._max_speed ** 2 * (1.0 - _PRETEST_MARGIN)
        self._min_tilt_cosine = math.cos(self._max_tilt) + _PRETEST_MARGIN
        # The buffers of mjData (views, stable for the lifetime of the data) and the free
        # joint's addresses, looked up once.
        data = self.physics.data
        self._data, self._ctrl = data, data.ctrl
        self._qpos_buffer, self._qvel_buffer = data.qpos, data.qvel
        self._free_qpos, self._free_qvel = self.physics._qpos, self.physics._qvel
        self._com_state = self.physics.com_state
        self._command = (0.0, 0.0)  # (delta, omega) as held, after saturation
        self.measured = np.zeros(6)
        self.reset()

    @property
    def time(self) -> float:
        return self.physics.time

    @property
    def command(self) -> np.ndarray:
        """The command held now, (delta, omega) after saturation (a new array: kept as floats,
        it costs the step nothing)."""
        return np.array(self._command)

    def reset(
        self,
        pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
        velocity: tuple[float, float, float] = (0.0, 0.0, 0.0),
        *,
        wheel_speed: float | None = None,
        command: tuple[float, float] | None = None,
    ) -> np.ndarray:
        """Start at CoM pose (x, y, psi) with world velocity (xdot, ydot, psidot).

        ``wheel_speed`` defaults to rolling without slip; ``command`` (delta, omega) defaults
        to (0, wheel_speed) and pre-fills the actuator filters and delay buffers with it, so a
        run can start in steady motion without a start-up transient. Returns the full state.
        """
        state = np.array([*pose, *velocity], dtype=float)
        if not np.all(np.isfinite(state)):
            raise ValueError(f"reset state must be finite, got pose={pose} velocity={velocity}")
        psi = state[2]
        v_forward = state[3] * math.cos(psi) + state[4] * math.sin(psi)
        rw = self.wheel_radius
        if wheel_speed is None:
            wheel_speed = max(0.0, v_forward / rw)
        if command is None:
            command = (0.0, wheel_speed)
        delta, omega = self._check_command(*command)
        self.physics.set_state(state, wheel_speed, delta)
        data, model = self.physics.data, self.model
        pairs = ((self.physics.steering_id, delta), (self.physics.drive_id, omega))
        for act_id, value in pairs:
            data.ctrl[act_id] = value
            adr = model.actuator_actadr[act_id]
            if adr >= 0:  # the lag filter starts settled on the command
                data.act[adr] = value
            n = model.actuator_history[act_id, 0]
            if n > 0:
                mujoco.mj_initCtrlHistory(model, data, act_id, None, np.full(n, value))
        mujoco.mj_forward(model, data)
        self._warnings = data.warning.number.copy()
        self._warning_counts = data.warning.number
        self._warnings_bytes = self._warnings.tobytes()
        self._command = (delta, omega)
        true = self.physics.full_state()
        if self._estimator is not None:
            self._estimator.reset(true[:3], true[3:])
            self.measured = true.copy()
        else:
            self.measured = true
        return true

    @property
    def wheel_radius(self) -> float:
        return float(self.model.geom(TYRE_PREFIX + "front_left").size[0])

    def _check_command(self, delta: float, omega: float) -> tuple[float, float]:
        delta, omega = float(delta), float(omega)
        if not (math.isfinite(delta) and math.isfinite(omega)):
            raise ValueError(f"command must be finite, got delta={delta}, omega={omega}")
        # Saturate like the real servo/ESC; the actuator ctrlrange would clamp anyway.
        max_angle = self._max_angle
        return (min(max(delta, -max_angle), max_angle), min(max(omega, 0.0), self._omega_max))

    def step(self, delta: float, omega: float) -> StepResult:
        """Hold (delta, omega) for one control period; return the new states."""
        return StepResult(self.advance(delta, omega), self.measured)

    def advance(self, delta: float, omega: float) -> np.ndarray:
        """:meth:`step` without the :class:`StepResult`: the new true full state (the
        controller's view is ``measured``). The closed loop's path."""
        # Everything here runs once per control period, between physics calls that evict
        # the interpreter's caches, so it is written flat, on Python floats and on buffers
        # looked up once (a method call or a numpy scalar costs more than the arithmetic).
        delta, omega = float(delta), float(omega)
        if not (math.isfinite(delta) and math.isfinite(omega)):
            raise ValueError(f"command must be finite, got delta={delta}, omega={omega}")
        # _check_command's clip, with comparisons instead of min/max calls (the same results
        # for finite numbers).
        max_angle, omega_max = self._max_angle, self._omega_max
        if delta > max_angle:
            delta = max_angle
        elif delta < -max_angle:
            delta = -max_angle
        if omega < 0.0:
            omega = 0.0
        elif omega > omega_max:
            omega = omega_max
        ctrl = self._ctrl
        ctrl[self._steering_id] = delta
        ctrl[self._drive_id] = omega
        self._command = (delta, omega)
        data = self._data
        mujoco.mj_step(self.model, data, self.substeps)  # nstep; positional: cheaper call
        # The health checks of _check_health and the full state, from one read of qpos and
        # qvel as Python floats (the step's cost is then mostly the physics).
        if self._warning_counts.tobytes() != self._warnings_bytes:
            self._check_warnings(data)
        qpos, qvel = self._qpos_buffer.tolist(), self._qvel_buffer.tolist()
        # A NaN or inf anywhere makes a sum non-finite.
        if not (math.isfinite(sum(qpos)) and math.isfinite(sum(qvel))):
            raise SimulationError("state became NaN/inf", float(data.time), "nan")
        i, j = self._free_qpos, self._free_qvel
        vx, vy, vz = qvel[j : j + 3]
        a, b = qpos[i + 4], qpos[i + 5]  # quaternion x, y
        if (vx * vx + vy * vy + vz * vz > self._max_speed_squared
                or 1.0 - 2.0 * (a * a + b * b) < self._min_tilt_cosine):
            self._check_motion(data, qpos, qvel)  # near a limit: the exact test, and the error
        true = np.array(self._com_state(qpos, qvel))
        if self._estimator is not None:
            noisy_pose = self._noise_model.measure(true[:3])
            self.measured = np.asarray(self._estimator.update(noisy_pose), dtype=float)
        else:
            self.measured = true
        return true

    def _check_health(self) -> None:
        data = self.physics.data
        self._check_warnings(data)
        self._check_motion(data, data.qpos.tolist(), data.qvel.tolist())

    def _check_warnings(self, data: mujoco.MjData) -> None:
        """Raise on any MuJoCo warning counted since the reset."""
        counts = self._warning_counts
        # Equal counters, byte for byte, cannot have grown (one cheap comparison per step);
        # otherwise the full test.
        if counts.tobytes() != self._warnings_bytes and np.any(counts > self._warnings):
            t = float(data.time)
            i = int(np.argmax(counts > self._warnings))
            name = mujoco.mjtWarning(i).name
            info = data.warning[i].lastinfo
            raise SimulationError(f"MuJoCo warning {name} (info {info})", t, "warning")

    def _check_motion(self, data: mujoco.MjData, qpos: list[float], qvel: list[float]) -> None:
        """NaN/inf anywhere in the state, blow-up and roll-over; ``qpos``, ``qvel``: the
        state as lists of floats."""
        # A NaN or inf anywhere makes the sum non-finite.
        if not (math.isfinite(sum(qpos)) and math.isfinite(sum(qvel))):
            raise SimulationError("state became NaN/inf", float(data.time), "nan")
        i, j = self.physics._qpos, self.physics._qvel
        vx, vy, vz = qvel[j : j + 3]
        a, b = qpos[i + 4], qpos[i + 5]  # quaternion x, y
        speed = math.sqrt(vx ** 2 + vy ** 2 + vz ** 2)
        if speed > self._max_speed:
            raise SimulationError(
                f"chassis speed {speed:.1f} m/s exceeds checks.max_speed", float(data.time),
                "blowup",
            )
        tilt = math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * (a * a + b * b))))  # = physics.tilt()
        if tilt > self._max_tilt:
            raise SimulationError(
                f"car rolled over (tilt {tilt:.2f} rad)", float(data.time), "rollover"
            )

    # --- convenience reads ---------------------------------------------------------------
    def full_state(self) -> np.ndarray:
        return self.physics.full_state()

    def reduced_state(self) -> np.ndarray:
        return self.physics.reduced_state()

    def measured_reduced_state(self) -> np.ndarray:
        return reduced_from_full(self.measured)
