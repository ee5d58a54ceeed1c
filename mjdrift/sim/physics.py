"""The MuJoCo car as a ``dm_control.mujoco.Physics``: built from the scene with the
perturbations applied, with named accessors for the quantities the paper works with.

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
import warnings
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

with warnings.catch_warnings():
    # Without MUJOCO_GL, dm_control tries GLFW at import and warns on a machine without a
    # display; rendering here goes through mjdrift.sim.render, which picks a headless backend.
    warnings.simplefilter("ignore")
    from dm_control import mujoco as dm_mujoco
    from dm_control.mujoco import wrapper

from mjdrift.params import Params
from mjdrift.resources import models_dir

MODELS_DIR = models_dir()
SCENE_FILE = MODELS_DIR / "scene.xml"
CAR_FILE = MODELS_DIR / "rc_car.xml"

ROOT_JOINT = "root"
CHASSIS = "chassis"
IMU_SITE, IMU_GYRO, IMU_ACCEL = "imu", "imu_gyro", "imu_accel"  # added by add_imu
STEERING = "steering"
DRIVE = "drive"
TYRE_PREFIX = "tyre_"
WHEEL_JOINTS = ("wheel_front_left", "wheel_front_right", "wheel_rear_left", "wheel_rear_right")
STEER_JOINTS = ("steer_left", "steer_right")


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


def reduced_from_full(state) -> np.ndarray:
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
    params: Params, perturbation: Perturbation = Perturbation(), scene: Path = SCENE_FILE,
    imu: bool = False,
) -> mujoco.MjModel:
    """Compile the scene with the parameter file's actuator and tyre values applied; with
    ``imu`` a chassis IMU (:func:`add_imu`)."""
    spec = mujoco.MjSpec.from_file(str(scene))
    if imu:
        add_imu(spec)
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


def add_imu(spec: mujoco.MjSpec) -> None:
    """A chassis IMU: a ``gyro`` (``IMU_GYRO``: angular velocity, rad/s) and an
    ``accelerometer`` (``IMU_ACCEL``: specific force, m/s^2) at the car's ``IMU_SITE`` (the
    chassis' IMU mount, 2 cm above the chassis frame's origin; added there if the model has
    none), in the site's (the chassis) frame. Added to the spec, never to the model files
    (the primitive library records their hashes); sensors do not change the dynamics."""
    if spec.site(IMU_SITE) is None:
        chassis = spec.body(CHASSIS)
        if chassis is None:
            raise ValueError(f"the model has no body named {CHASSIS!r} for the IMU")
        chassis.add_site(name=IMU_SITE, pos=[0.0, 0.0, 0.0])
    for name, kind in ((IMU_GYRO, mujoco.mjtSensor.mjSENS_GYRO),
                       (IMU_ACCEL, mujoco.mjtSensor.mjSENS_ACCELEROMETER)):
        spec.add_sensor(name=name, type=kind, objtype=mujoco.mjtObj.mjOBJ_SITE,
                        objname=IMU_SITE)


def _scene_signature(scene: Path) -> tuple:
    """Name, modification time and size of every file next to ``scene`` (the scene and the
    files it includes): a changed file makes :func:`settled_platform` compile again."""
    return tuple(sorted((f.name, st.st_mtime_ns, st.st_size) for f in scene.parent.iterdir()
                        if f.is_file() and (st := f.stat())))


def _settle(model: mujoco.MjModel) -> tuple[np.ndarray, tuple[float, float, float]]:
    """Let the car come to rest on its suspension for 1 s: (rest qpos at the origin, facing
    +x; CoM offset in the chassis frame, m)."""
    data = mujoco.MjData(model)
    mujoco.mj_step(model, data, nstep=int(round(1.0 / model.opt.timestep)))
    mujoco.mj_forward(model, data)
    root = model.joint(ROOT_JOINT)
    i = int(root.qposadr[0])
    q = data.qpos.copy()
    q[i : i + 2] = 0.0
    q[i + 3 : i + 7] = [1.0, 0.0, 0.0, 0.0]
    chassis = model.body(CHASSIS).id
    com = data.subtree_com[chassis] - data.xpos[chassis]
    rot = data.xmat[chassis].reshape(3, 3)
    return q, tuple(float(c) for c in rot.T @ com)


@functools.lru_cache(maxsize=8)
def _compiled_platform(params: Params, perturbation: Perturbation, scene: Path,
                       signature: tuple, imu: bool = False
                       ) -> tuple[mujoco.MjModel, np.ndarray, tuple]:
    """The compiled, settled platform: (model, rest qpos, CoM offset). ``signature``
    (:func:`_scene_signature`) only keys the cache."""
    model = build_model(params, perturbation, scene, imu)
    return (model, *_settle(model))


def settled_platform(params: Params, perturbation: Perturbation, scene: Path,
                     imu: bool = False) -> tuple[mujoco.MjModel, np.ndarray, tuple]:
    """:func:`build_model` and the settle of a platform, once per process.

    Compiling the scene (~17 ms) and settling it (~12 ms) cost as much as ~250 control steps
    of a run; a process that runs several episodes on one platform (benchmark repeats,
    evaluations, tests) would pay them every time. Both are deterministic functions of the
    parameters, the perturbation and the scene files, so a copy of the cached model and
    rest configuration is exactly what a fresh compile and settle would give."""
    scene = Path(scene).resolve()
    key = (params, perturbation, scene, _scene_signature(scene))
    if imu:
        key += (True,)
    try:
        hash(key)
    except TypeError:  # parameters that cannot key a cache (a mutable field): no cache
        return _compiled_platform.__wrapped__(*key)
    model, rest_qpos, com_offset = _compiled_platform(*key)
    return copy.copy(model), rest_qpos.copy(), com_offset


def clear_platform_cache() -> None:
    """Forget the platforms built so far: the next :class:`CarPhysics` compiles and settles
    again."""
    _compiled_platform.cache_clear()


class CarPhysics(dm_mujoco.Physics):
    """The car's ``Physics``: named reads of pose, velocity, reduced state, wheel speed and
    steering angle; placement of the car in any planar state.

    Reads are of the current state; positions and velocities are of the CoM, world frame.
    ``step`` is a plain ``mj_step`` of the compiled model (no dm_control "legacy" step and no
    exception on MuJoCo warnings: :class:`mjdrift.sim.car.Car` checks the state after every
    control step and :class:`mjdrift.sim.env.DriftTask` ends the episode with the reason).
    """

    @classmethod
    def build(cls, params: Params, perturbation: Perturbation = Perturbation(),
              scene: Path = SCENE_FILE, imu: bool = False) -> CarPhysics:
        """The platform of ``params`` with ``perturbation`` applied, settled at rest; with
        ``imu`` the chassis IMU's sensors (:func:`add_imu`)."""
        model, rest_qpos, com_offset = settled_platform(params, perturbation, scene, imu)
        physics = cls.from_model(wrapper.MjModel(model))
        physics.params, physics.perturbation = params, perturbation
        physics.rest_qpos, physics.com_offset = rest_qpos, com_offset
        return physics

    def _reload_from_data(self, data):
        super()._reload_from_data(data)
        self.legacy_step = False
        named = self.named.model
        self.raw_model, self.raw_data = self.model.ptr, self.data.ptr
        if self.raw_model.jnt_type[int(named.jnt_qposadr.axes.row.convert_key_item(
                ROOT_JOINT))] != mujoco.mjtJoint.mjJNT_FREE:
            raise ValueError(f"the car's {ROOT_JOINT!r} joint must be a free joint")
        # Addresses of the hot-path reads, looked up by name once.
        self.root_qpos = int(named.jnt_qposadr[ROOT_JOINT])
        self.root_qvel = int(named.jnt_dofadr[ROOT_JOINT])
        self.wheel_dofs = np.array([int(named.jnt_dofadr[j]) for j in WHEEL_JOINTS])
        self.steer_qpos = np.array([int(named.jnt_qposadr[j]) for j in STEER_JOINTS])
        self.steering_id = int(self.raw_model.actuator(STEERING).id)
        self.drive_id = int(self.raw_model.actuator(DRIVE).id)
        if not hasattr(self, "com_offset"):
            self.com_offset = (0.0, 0.0, 0.0)
            self.rest_qpos = self.raw_model.qpos0.copy()

    def step(self, nstep: int = 1) -> None:
        mujoco.mj_step(self.raw_model, self.raw_data, nstep)

    # --- named reads ---------------------------------------------------------------------
    @property
    def time_s(self) -> float:
        return float(self.raw_data.time)

    @property
    def wheel_radius(self) -> float:
        """Tyre radius (m)."""
        return float(self.named.model.geom_size[TYRE_PREFIX + "front_left", 0])

    def pose(self) -> np.ndarray:
        """(x, y, psi) of the CoM: m, m, rad."""
        return self.full_state()[:3]

    def planar_velocity(self) -> np.ndarray:
        """(xdot, ydot, psidot) of the CoM, world frame: m/s, m/s, rad/s."""
        return self.full_state()[3:]

    def full_state(self) -> np.ndarray:
        """(x, y, psi, xdot, ydot, psidot) of the CoM, world frame."""
        d = self.raw_data
        return np.array(self.com_state(d.qpos.tolist(), d.qvel.tolist()))

    def reduced_state(self) -> np.ndarray:
        """(r, beta, V): rad/s, rad, m/s."""
        return reduced_from_full(self.full_state())

    def wheel_speeds(self) -> np.ndarray:
        """Rotational speed of the four wheels (rad/s): FL, FR, RL, RR."""
        return self.raw_data.qvel[self.wheel_dofs]  # fancy indexing: a copy

    def steer_angles(self) -> np.ndarray:
        """Knuckle angles (rad, + left): left, right."""
        return self.raw_data.qpos[self.steer_qpos]

    def steering_angle(self) -> float:
        """Front wheel angle (rad, + left): the mean of the two knuckles."""
        return float(np.mean(self.steer_angles()))

    def yaw(self) -> float:
        w, x, y, z = self.raw_data.qpos[self.root_qpos + 3 : self.root_qpos + 7]
        return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))

    def tilt(self) -> float:
        """Angle between the chassis z axis and world z (rad): roll/pitch magnitude."""
        _, x, y, _ = self.raw_data.qpos[self.root_qpos + 3 : self.root_qpos + 7]
        return math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * (x * x + y * y))))

    def chassis_attitude(self) -> np.ndarray:
        """(roll, pitch, roll rate, pitch rate) of the chassis: Z-Y-X Euler angles (rad; roll
        about the chassis x axis, + left side up; pitch about its y axis, + nose down) and the
        body-frame angular velocity about x and y (rad/s). A read for diagnostics only."""
        w, a, b, c = self.raw_data.qpos[self.root_qpos + 3 : self.root_qpos + 7]
        roll = math.atan2(2.0 * (b * c + w * a), 1.0 - 2.0 * (a * a + b * b))
        pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * b - a * c))))
        wx, wy = self.raw_data.qvel[self.root_qvel + 3 : self.root_qvel + 5]
        return np.array([roll, pitch, float(wx), float(wy)])

    def suspension_travel(self) -> np.ndarray:
        """Slide-joint position of each corner (m, + up): FL, FR, RL, RR. Diagnostics."""
        m = self.raw_model
        adr = [int(m.joint("susp_" + n.removeprefix("wheel_")).qposadr[0]) for n in WHEEL_JOINTS]
        return self.raw_data.qpos[adr]

    def tyre_normal_forces(self) -> np.ndarray:
        """Contact normal force on each tyre (N): FL, FR, RL, RR, summed over its contacts
        (0 when a wheel is in the air). Read after a step: MuJoCo's constraint forces of the
        last step's contacts. A read for diagnostics only."""
        return self.tyre_contact_forces()[:, 2]

    def tyre_contact_forces(self) -> np.ndarray:
        """Floor force on each tyre (4, 4): rows FL, FR, RL, RR; columns the force along the
        chassis x and y axes projected on the floor, the normal force (N) and the force's
        moment about the vertical through the car's CoM (N m). Read after a step (the last
        step's contacts). A read for diagnostics only."""
        m, d = self.raw_model, self.raw_data
        if not hasattr(self, "_tyre_geoms"):
            self._tyre_geoms = [int(m.geom(TYRE_PREFIX + n.removeprefix("wheel_")).id)
                                for n in WHEEL_JOINTS]
        chassis = int(m.body(CHASSIS).id)
        com = d.subtree_com[chassis]
        yaw = self.yaw()
        cy, sy = math.cos(yaw), math.sin(yaw)
        out = np.zeros((4, 4))
        f6 = np.zeros(6)
        for i in range(d.ncon):
            con = d.contact[i]
            for k, g in enumerate(self._tyre_geoms):
                if g not in (con.geom1, con.geom2):
                    continue
                mujoco.mj_contactForce(m, d, i, f6)
                # Contact frame rows: normal, two tangents; mj_contactForce gives the force
                # of geom1 on geom2, so flip it when the tyre is geom1.
                f = con.frame.reshape(3, 3).T @ f6[:3] * (-1.0 if con.geom1 == g else 1.0)
                dx, dy = con.pos[0] - com[0], con.pos[1] - com[1]
                out[k, 0] += cy * f[0] + sy * f[1]
                out[k, 1] += -sy * f[0] + cy * f[1]
                out[k, 2] += abs(f6[0])
                out[k, 3] += dx * f[1] - dy * f[0]
        return out

    def com_state(self, qpos: list[float],
                  qvel: list[float]) -> tuple[float, float, float, float, float, float]:
        """The CoM full state of :meth:`full_state` from ``qpos`` and ``qvel`` read as lists of
        Python floats (one read each: indexing a numpy array element by element costs
        ~0.1 us an element; the arithmetic is the same IEEE double arithmetic either way)."""
        i, j = self.root_qpos, self.root_qvel
        # The free joint: position, quaternion (w, a, b, c), linear velocity and body-frame
        # angular velocity.
        qx, qy, _, w, a, b, c = qpos[i : i + 7]
        vx, vy, _, wx, wy, wz = qvel[j : j + 6]
        # Rotation matrix of the chassis quaternion.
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

    # --- writes --------------------------------------------------------------------------
    def set_state(self, state, wheel_speed: float, steer: float) -> None:
        """Reset the data and place the CoM at (x, y, psi) with velocity (xdot, ydot, psidot),
        the knuckles at ``steer`` rad and the wheels spinning at ``wheel_speed`` rad/s."""
        x, y, psi, xdot, ydot, psidot = (float(s) for s in state)
        m, d = self.raw_model, self.raw_data
        mujoco.mj_resetData(m, d)
        d.qpos[:] = self.rest_qpos
        c, s = math.cos(psi), math.sin(psi)
        ox, oy, _ = self.com_offset
        offset = np.array([c * ox - s * oy, s * ox + c * oy])
        i, j = self.root_qpos, self.root_qvel
        d.qpos[i : i + 2] = [x - offset[0], y - offset[1]]
        d.qpos[i + 3 : i + 7] = [math.cos(psi / 2), 0.0, 0.0, math.sin(psi / 2)]
        d.qpos[self.steer_qpos] = steer
        # Origin velocity = CoM velocity - omega x offset (yaw only).
        d.qvel[j : j + 3] = [xdot + psidot * offset[1], ydot - psidot * offset[0], 0.0]
        d.qvel[j + 3 : j + 6] = [0.0, 0.0, psidot]
        d.qvel[self.wheel_dofs] = wheel_speed
        mujoco.mj_forward(m, d)

    def hold_command(self, delta: float, omega: float) -> None:
        """Write (delta, omega) to the actuators and pre-fill their lag filters and delay
        buffers with it: the car starts as if the command had been held for ever."""
        m, d = self.raw_model, self.raw_data
        for act_id, value in ((self.steering_id, delta), (self.drive_id, omega)):
            d.ctrl[act_id] = value
            adr = m.actuator_actadr[act_id]
            if adr >= 0:  # the lag filter starts settled on the command
                d.act[adr] = value
            n = m.actuator_history[act_id, 0]
            if n > 0:
                mujoco.mj_initCtrlHistory(m, d, act_id, None, np.full(n, value))
        mujoco.mj_forward(m, d)
