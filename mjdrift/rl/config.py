"""The RL baseline's settings, ``mjdrift/config/rl.toml`` (one reason per value there).

Every section is validated on load: a missing or unknown key, a non-number, an out-of-range
value raises :class:`~mjdrift.params.ParameterError` naming the file and the key. The action
map is checked against the actuator limits of ``params.toml`` (the policy always commands a raw
action inside them).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from mjdrift.files import file_sha256
from mjdrift.params import CONFIG_DIR, ParameterError, load_params, load_sections

RL_FILE = CONFIG_DIR / "rl.toml"


def _positive(obj, where: str, *names: str) -> None:
    for name in names:
        if not getattr(obj, name) > 0:
            raise ParameterError(f"{where}.{name}: must be > 0, got {getattr(obj, name)}")


def _non_negative(obj, where: str, *names: str) -> None:
    for name in names:
        if not getattr(obj, name) >= 0:
            raise ParameterError(f"{where}.{name}: must be >= 0, got {getattr(obj, name)}")


def _whole(obj, where: str, *names: str, minimum: int = 1) -> None:
    for name in names:
        value = getattr(obj, name)
        if value != math.floor(value) or value < minimum:
            raise ParameterError(f"{where}.{name}: must be a whole number >= {minimum}, "
                                 f"got {value:g}")


@dataclass(frozen=True)
class ActionMap:
    """a in [-1, 1]^2 -> (delta, omega) in the counter-clockwise frame (see rl.toml)."""

    delta_center: float
    delta_half_range: float
    omega_center: float
    omega_half_range: float

    def validate(self, where: str) -> None:
        _positive(self, where, "delta_half_range", "omega_half_range")

    @property
    def center(self) -> tuple[float, float]:
        return (self.delta_center, self.omega_center)

    @property
    def half_range(self) -> tuple[float, float]:
        return (self.delta_half_range, self.omega_half_range)

    def check_limits(self, max_angle: float, omega_max: float, where: str) -> None:
        """Raise ParameterError unless the mapped range lies inside |delta| <= max_angle
        (either mirror) and 0 <= omega <= omega_max."""
        lo_d = self.delta_center - self.delta_half_range
        hi_d = self.delta_center + self.delta_half_range
        lo_w = self.omega_center - self.omega_half_range
        hi_w = self.omega_center + self.omega_half_range
        tol = 1e-9
        if lo_d < -max_angle - tol or hi_d > max_angle + tol:
            raise ParameterError(f"{where}: delta spans [{lo_d:g}, {hi_d:g}] rad, outside the "
                                 f"steering limit +-{max_angle:g} rad")
        if lo_w < -tol or hi_w > omega_max + tol:
            raise ParameterError(f"{where}: omega spans [{lo_w:g}, {hi_w:g}] rad/s, outside "
                                 f"the wheel-speed limits [0, {omega_max:g}] rad/s")


@dataclass(frozen=True)
class RewardConfig:
    """Weights and scales of the handcrafted reward (:mod:`mjdrift.rl.reward`)."""

    w_pos: float
    pos_scale: float
    w_slip: float
    slip_scale: float
    w_dir: float
    dir_scale: float
    w_speed: float
    speed_ref: float
    w_du: float
    w_pos_broad: float
    pos_scale_broad: float
    w_slip_broad: float
    slip_scale_broad: float
    lost_e_pos: float
    lost_e_pos_switch: float
    lost_e_slip: float
    lost_grace: float
    lost_penalty: float

    def validate(self, where: str) -> None:
        _non_negative(self, where, "w_pos", "w_slip", "w_dir", "w_speed", "w_du",
                      "w_pos_broad", "w_slip_broad",
                      "lost_grace", "lost_penalty")
        _positive(self, where, "pos_scale", "slip_scale", "dir_scale", "speed_ref",
                  "pos_scale_broad", "slip_scale_broad",
                  "lost_e_pos", "lost_e_pos_switch", "lost_e_slip")


@dataclass(frozen=True)
class EpisodeConfig:
    time_limit: float
    start_hold_max: float
    start_noise: float

    def validate(self, where: str) -> None:
        _positive(self, where, "time_limit")
        _non_negative(self, where, "start_hold_max", "start_noise")


@dataclass(frozen=True)
class PPOConfig:
    hidden_layers: float
    hidden_units: float
    learning_rate: float
    n_steps: float
    batch_size: float
    n_epochs: float
    gamma: float
    gae_lambda: float
    clip_range: float
    ent_coef: float
    vf_coef: float
    max_grad_norm: float
    log_std_init: float
    clip_obs: float

    def validate(self, where: str) -> None:
        _whole(self, where, "hidden_layers", "hidden_units", "n_steps", "batch_size",
               "n_epochs")
        _positive(self, where, "learning_rate", "clip_range", "vf_coef", "max_grad_norm",
                  "clip_obs")
        _non_negative(self, where, "ent_coef")
        for name in ("gamma", "gae_lambda"):
            if not 0 < getattr(self, name) <= 1:
                raise ParameterError(f"{where}.{name}: must be in (0, 1], "
                                     f"got {getattr(self, name)}")

    @property
    def net_arch(self) -> list[int]:
        return [int(self.hidden_units)] * int(self.hidden_layers)


@dataclass(frozen=True)
class TrainingConfig:
    timesteps: float
    checkpoint_every: float
    eval_every: float
    eval_laps: float

    def validate(self, where: str) -> None:
        _whole(self, where, "timesteps", "checkpoint_every", "eval_every", "eval_laps")


@dataclass(frozen=True)
class RLConfig:
    action: ActionMap
    reward: RewardConfig
    episode: EpisodeConfig
    ppo: PPOConfig
    training: TrainingConfig
    source: str
    sha256: str | None


_SECTIONS = {"action": ActionMap, "reward": RewardConfig, "episode": EpisodeConfig,
             "ppo": PPOConfig, "training": TrainingConfig}


def load_rl_config(path: str | Path | None = None) -> RLConfig:
    """Load and validate ``rl.toml`` (default: the packaged one); the action map is checked
    against the actuator limits of the packaged ``params.toml``."""
    path = Path(path) if path is not None else RL_FILE
    built = load_sections(path, _SECTIONS)
    params = load_params()
    built["action"].check_limits(params.steering.max_angle, params.drive.omega_max,
                                 f"{path}[action]")
    return RLConfig(**built, source=str(path), sha256=file_sha256(path))
