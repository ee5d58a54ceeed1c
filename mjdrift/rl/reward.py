"""The handcrafted training reward (in the spirit of Domberg et al. 2022's drift reward):
tracking of the target circle's sideslip, position and direction, a speed term and a penalty
on input changes; weights and scales in ``rl.toml [reward]``.

Per 10 ms step::

    r = w_pos exp(-(e_pos/pos_scale)^2) + w_slip exp(-(e_slip/slip_scale)^2)
        + w_dir exp(-(e_dir/dir_scale)^2)
        + w_pos_broad exp(-(e_pos/pos_scale_broad)^2)
        + w_slip_broad exp(-(e_slip/slip_scale_broad)^2)
        + w_speed min(V/speed_ref, 1) - w_du |a - a_prev|^2

with ``a`` the normalised action in [-1, 1]^2. When the drift is lost (|e_pos| >
``lost_e_pos`` or |e_slip| > ``lost_e_slip``) or the simulation fails, the episode ends with
``-lost_penalty`` added (for ``lost_grace`` s after the target moves to the next circle,
whose sideslip has the other sign, the sideslip test waits and the position limit is
``lost_e_pos_switch``: the flip swings the car off the new circle). Only training uses it:
runs are judged by :mod:`mjdrift.analysis.metrics`.
"""

from __future__ import annotations

import math

from mjdrift.rl.config import RewardConfig

TERMS = ("pos", "slip", "dir", "pos_broad", "slip_broad", "speed", "du")


def reward_terms(errors, speed: float, action_change, w: RewardConfig) -> dict[str, float]:
    """The reward's terms (each already weighted and signed; their sum is the reward) for the
    errors (e_slip rad, e_pos m, e_dir rad), the speed V (m/s) and the change of the
    normalised action since the last step."""
    e_slip, e_pos, e_dir = (float(v) for v in errors)
    du2 = sum(float(d) ** 2 for d in action_change)
    return {
        "pos": w.w_pos * math.exp(-(e_pos / w.pos_scale) ** 2),
        "slip": w.w_slip * math.exp(-(e_slip / w.slip_scale) ** 2),
        "dir": w.w_dir * math.exp(-(e_dir / w.dir_scale) ** 2),
        "pos_broad": w.w_pos_broad * math.exp(-(e_pos / w.pos_scale_broad) ** 2),
        "slip_broad": w.w_slip_broad * math.exp(-(e_slip / w.slip_scale_broad) ** 2),
        "speed": w.w_speed * min(max(float(speed), 0.0) / w.speed_ref, 1.0),
        "du": -w.w_du * du2,
    }


def reward(errors, speed: float, action_change, w: RewardConfig) -> float:
    """The step's reward: the sum of :func:`reward_terms`."""
    return sum(reward_terms(errors, speed, action_change, w).values())


def lost(errors, w: RewardConfig, since_switch: float = math.inf) -> str | None:
    """Why the drift counts as lost (the training episode ends), or None; ``since_switch``
    (s) is the time since the target last moved on (for ``lost_grace`` s the e_slip test
    waits and e_pos is held to ``lost_e_pos_switch``)."""
    e_slip, e_pos, _ = (float(v) for v in errors)
    if not (math.isfinite(e_pos) and math.isfinite(e_slip)):
        return "non-finite errors"
    pos_limit = w.lost_e_pos_switch if since_switch < w.lost_grace else w.lost_e_pos
    if abs(e_pos) > pos_limit:
        return f"|e_pos| {abs(e_pos):.2f} m > {pos_limit:g} m"
    if abs(e_slip) > w.lost_e_slip and since_switch >= w.lost_grace:
        return f"|e_slip| {abs(e_slip):.2f} rad > {w.lost_e_slip:g} rad"
    return None
