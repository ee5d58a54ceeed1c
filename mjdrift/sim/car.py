"""The car at the control period: placed at a start, commanded within the actuator limits, its
state checked after every step (a failure raises :class:`~mjdrift.sim.physics.SimulationError`).

States are CoM full states (x, y, psi, xdot, ydot, psidot), world frame, as six floats;
commands are (delta, omega): front wheel angle (rad, + left) and wheel speed (rad/s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from mjdrift.params import Params
from mjdrift.sim.physics import CarPhysics, SimulationError

# Rounding margin of the per-step pre-tests of the motion checks (squared speed, tilt cosine):
# they may fire a little early, never late; the exact test decides.
_PRETEST_MARGIN = 1e-12
_FULL_STATE = mujoco.mjtState.mjSTATE_FULLPHYSICS


@dataclass(frozen=True)
class StartState:
    """An explicit start: CoM pose (x, y, psi) and world velocity (xdot, ydot, psidot);
    ``wheel_speed`` (rad/s) defaults to rolling without slip, ``command`` (delta, omega) to
    (0, wheel_speed), held long enough to fill the actuator filters and delays."""

    pose: tuple[float, float, float]
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    wheel_speed: float | None = None
    command: tuple[float, float] | None = None


@dataclass(frozen=True)
class Snapshot:
    """The full MuJoCo state of a car and the command it holds (see :meth:`Car.snapshot`)."""

    state: np.ndarray
    command: tuple[float, float]


class Car:
    """``physics`` driven at the control period of ``params``.

    :attr:`state` is the true state of the last sample (floats), :attr:`command` the command
    held after saturation. :meth:`place` and :meth:`restore` begin an episode (the warning
    counts and the state views are taken there), :meth:`hold` and :meth:`checked_state` run
    every control step.
    """

    def __init__(self, physics: CarPhysics, params: Params):
        self.physics = physics
        self._substeps = params.sim.substeps
        self.max_angle, self.omega_max = params.steering.max_angle, params.drive.omega_max
        self._max_speed, self._max_tilt = params.checks.max_speed, params.checks.max_tilt
        # The motion checks of every step as cheap pre-tests (squared speed, cosine of the
        # tilt); _check_motion decides and words the error when one fires.
        self._max_speed_squared = self._max_speed ** 2 * (1.0 - _PRETEST_MARGIN)
        self._min_tilt_cosine = math.cos(self._max_tilt) + _PRETEST_MARGIN
        self._steering, self._drive = physics.steering_id, physics.drive_id
        self.command: tuple[float, float] = (0.0, 0.0)
        self.state: tuple[float, ...] = ()

    def saturate(self, delta: float, omega: float) -> tuple[float, float]:
        """(delta, omega) clipped to the actuator limits, as floats; ValueError if not finite."""
        delta, omega = float(delta), float(omega)
        if not (math.isfinite(delta) and math.isfinite(omega)):
            raise ValueError(f"command must be finite, got delta={delta}, omega={omega}")
        max_angle = self.max_angle
        return (min(max(delta, -max_angle), max_angle), min(max(omega, 0.0), self.omega_max))

    def place(self, start: StartState) -> None:
        """Reset to ``start``, its command held in the actuators."""
        state = np.array([*start.pose, *start.velocity], dtype=float)
        if state.shape != (6,) or not np.all(np.isfinite(state)):
            raise ValueError(f"start state must be finite, got pose={start.pose} "
                             f"velocity={start.velocity}")
        physics = self.physics
        psi = state[2]
        v_forward = state[3] * math.cos(psi) + state[4] * math.sin(psi)
        wheel_speed = start.wheel_speed
        if wheel_speed is None:
            wheel_speed = max(0.0, v_forward / physics.wheel_radius)
        command = start.command if start.command is not None else (0.0, wheel_speed)
        delta, omega = self.saturate(*command)
        physics.set_state(state, wheel_speed, delta)
        physics.hold_command(delta, omega)
        self._began((delta, omega))

    def snapshot(self) -> Snapshot:
        """The car as it is now, for :meth:`restore`."""
        physics = self.physics
        state = np.empty(mujoco.mj_stateSize(physics.raw_model, _FULL_STATE))
        mujoco.mj_getState(physics.raw_model, physics.raw_data, state, _FULL_STATE)
        return Snapshot(state, self.command)

    def restore(self, snapshot: Snapshot) -> None:
        """Reset to ``snapshot`` (a start taken earlier)."""
        model, data = self.physics.raw_model, self.physics.raw_data
        mujoco.mj_resetData(model, data)
        mujoco.mj_setState(model, data, snapshot.state, _FULL_STATE)
        mujoco.mj_forward(model, data)
        self._began(snapshot.command)

    def _began(self, command: tuple[float, float]) -> None:
        data = self.physics.raw_data
        self._warnings = data.warning.number.copy()
        self._warning_counts = data.warning.number  # a view into mjData
        self._warnings_bytes = self._warnings.tobytes()
        # Views into mjData, like the warnings: one attribute read a step instead of a new view.
        self._qpos, self._qvel, self._ctrl = data.qpos, data.qvel, data.ctrl
        self.command = command
        self.state = self.physics.com_state(data.qpos.tolist(), data.qvel.tolist())

    def hold(self, delta: float, omega: float) -> None:
        """Hold the finite command (delta, omega), saturated, from now on."""
        # The clip of saturate(), with comparisons instead of min/max calls (the same
        # results for finite numbers; this runs every control step).
        max_angle, omega_max = self.max_angle, self.omega_max
        if delta > max_angle:
            delta = max_angle
        elif delta < -max_angle:
            delta = -max_angle
        if omega < 0.0:
            omega = 0.0
        elif omega > omega_max:
            omega = omega_max
        ctrl = self._ctrl
        ctrl[self._steering] = delta
        ctrl[self._drive] = omega
        self.command = (delta, omega)

    def step(self) -> tuple[float, ...]:
        """One control period of physics with the command held; the checked new state."""
        self.physics.step(self._substeps)
        self.state = self.checked_state()
        return self.state

    def checked_state(self) -> tuple[float, ...]:
        """The CoM full state after a step, as floats; :class:`SimulationError` on a MuJoCo
        warning, a non-finite state, a blow-up or a roll-over."""
        physics = self.physics
        data = physics.raw_data
        if self._warning_counts.tobytes() != self._warnings_bytes:
            self._check_warnings(data)
        qpos, qvel = self._qpos.tolist(), self._qvel.tolist()
        # A NaN or inf anywhere makes a sum non-finite.
        if not (math.isfinite(sum(qpos)) and math.isfinite(sum(qvel))):
            raise SimulationError("state became NaN/inf", float(data.time), "nan")
        i, j = physics.root_qpos, physics.root_qvel
        vx, vy, vz = qvel[j : j + 3]
        a, b = qpos[i + 4], qpos[i + 5]  # quaternion x, y
        if (vx * vx + vy * vy + vz * vz > self._max_speed_squared
                or 1.0 - 2.0 * (a * a + b * b) < self._min_tilt_cosine):
            self._check_motion(data, qpos, qvel, i, j)  # near a limit: the exact test
        return physics.com_state(qpos, qvel)

    def _check_warnings(self, data) -> None:
        """Raise on any MuJoCo warning counted since the episode began."""
        counts = self._warning_counts
        if np.any(counts > self._warnings):
            i = int(np.argmax(counts > self._warnings))
            name = mujoco.mjtWarning(i).name
            info = data.warning[i].lastinfo
            raise SimulationError(f"MuJoCo warning {name} (info {info})", float(data.time),
                                  "warning")

    def _check_motion(self, data, qpos: list[float], qvel: list[float], i: int,
                      j: int) -> None:
        """Blow-up and roll-over of the state read as lists of floats."""
        vx, vy, vz = qvel[j : j + 3]
        a, b = qpos[i + 4], qpos[i + 5]
        speed = math.sqrt(vx ** 2 + vy ** 2 + vz ** 2)
        if speed > self._max_speed:
            raise SimulationError(f"chassis speed {speed:.1f} m/s exceeds checks.max_speed",
                                  float(data.time), "blowup")
        tilt = math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * (a * a + b * b))))
        if tilt > self._max_tilt:
            raise SimulationError(f"car rolled over (tilt {tilt:.2f} rad)", float(data.time),
                                  "rollover")


def physics_command(physics: CarPhysics) -> tuple[float, float]:
    """The (delta, omega) held by the actuators now."""
    ctrl = physics.raw_data.ctrl
    return float(ctrl[physics.steering_id]), float(ctrl[physics.drive_id])
