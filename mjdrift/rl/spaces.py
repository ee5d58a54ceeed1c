"""What the RL policy sees and commands, shared by training (:mod:`mjdrift.rl.wrappers`) and
the controller (:mod:`mjdrift.rl.controller`) so both compute exactly the same numbers.

Observation (:data:`FEATURES`, 8 floats) from the environment's observation dict
(:class:`mjdrift.sim.env.DriftTask`) and the command held since the last step, written in the
counter-clockwise frame of the target circle: for a clockwise target (beta_ref > 0) every
signed angle and rate (r, beta, e_slip, e_dir, delta) changes sign, as the sustained-drift
controller mirrors its measurements. Position, speed and wheel speed are unchanged. The world
position, heading and time are left out (the drift on a circle looks the same everywhere on
it); the previous command makes the actuators' lag and delay observable. The policy's
normalisation (VecNormalize statistics) is applied on top, inside the policy.

Action: a in [-1, 1]^2 (clipped), ``delta = f (delta_center + delta_half_range a0)``,
``omega = omega_center + omega_half_range a1`` with f = +1 counter-clockwise, -1 clockwise
(``rl.toml [action]``, checked to stay inside the actuator limits).
"""

from __future__ import annotations

import math

import numpy as np

FEATURES = ("r", "beta", "V", "e_slip", "e_pos", "e_dir", "delta_prev", "omega_prev")


def mirror_sign(observation) -> float:
    """+1 for a counter-clockwise target (beta_ref < 0), -1 for a clockwise one."""
    beta_ref = float(np.asarray(observation["target"])[3])
    return 1.0 if beta_ref < 0 else -1.0


def features(observation, command: tuple[float, float]) -> np.ndarray:
    """The policy's observation (:data:`FEATURES`, float64) from the environment's
    observation dict and the command ``(delta, omega)`` held since the last step."""
    f = mirror_sign(observation)
    r, beta, speed = (float(v) for v in observation["reduced"])
    e_slip, e_pos, e_dir = (float(v) for v in observation["errors"])
    return np.array([f * r, f * beta, speed, f * e_slip, e_pos, f * e_dir,
                     f * float(command[0]), float(command[1])])


def to_command(action, f: float, center, half_range) -> tuple[float, float]:
    """The raw command (delta rad, omega rad/s) of the normalised action ``a`` (clipped to
    [-1, 1]) for mirror sign ``f``."""
    a0 = min(max(float(action[0]), -1.0), 1.0)
    a1 = min(max(float(action[1]), -1.0), 1.0)
    if math.isnan(a0) or math.isnan(a1):
        raise ValueError(f"policy action is not finite: {tuple(action)}")
    return (f * (center[0] + half_range[0] * a0), center[1] + half_range[1] * a1)


def to_action(command, f: float, center, half_range) -> np.ndarray:
    """The normalised action of a raw command (inverse of :func:`to_command`, clipped)."""
    a = np.array([(f * float(command[0]) - center[0]) / half_range[0],
                  (float(command[1]) - center[1]) / half_range[1]])
    return np.clip(a, -1.0, 1.0)
