"""Run settings (``config/metrics.toml``): how an episode is judged (bounds, settled window,
lap-to-lap growth), how long it may run, the environment's own target schedule and reward,
and how its video is rendered. Validated like ``params.toml``; SI units (m, s, rad).

Read by the environment (:mod:`mjdrift.sim.env`: reward, video rate; the target schedule of
:mod:`mjdrift.control.schedule`), the judgement
(:mod:`mjdrift.analysis.metrics`) and the renderer (:mod:`mjdrift.sim.render`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mjdrift.params import CONFIG_DIR, ParameterError, load_sections

METRICS_FILE = CONFIG_DIR / "metrics.toml"
ERRORS = ("e_pos", "e_slip", "e_dir")  # reporting order; units m, rad, rad


@dataclass(frozen=True)
class BoundsConfig:
    """Divergence bounds on settled |errors|: e_pos (m), e_slip (rad), e_dir (rad)."""

    e_pos: float
    e_slip: float
    e_dir: float

    def validate(self, where: str) -> None:
        _check(self, where, lambda v: v > 0, "must be > 0", *ERRORS)
        _at_most(self, where, {"e_pos": 10.0, "e_slip": math.pi, "e_dir": math.pi})


@dataclass(frozen=True)
class WindowConfig:
    """Settled window: seconds excluded after each hand-over from inertia drift; time
    constant (s) of the error filter used to detect that the entry settled."""

    handover_exclusion: float
    settle_filter: float

    def validate(self, where: str) -> None:
        _check(self, where, lambda v: v >= 0, "must be >= 0", "handover_exclusion",
               "settle_filter")
        _at_most(self, where, {"handover_exclusion": 60.0, "settle_filter": 10.0})


@dataclass(frozen=True)
class EpisodeConfig:
    """Default time limit (s): ``max_time_base + max_time_per_segment * laps * circles``."""

    max_time_base: float
    max_time_per_segment: float

    def validate(self, where: str) -> None:
        _check(self, where, lambda v: v > 0, "must be > 0", "max_time_base",
               "max_time_per_segment")
        _at_most(self, where, {"max_time_base": 3600.0, "max_time_per_segment": 3600.0})

    def max_time(self, laps: int, circles: int) -> float:
        """Time limit (s) of an episode of ``laps`` laps over ``circles`` circles."""
        return self.max_time_base + self.max_time_per_segment * laps * circles


@dataclass(frozen=True)
class VideoConfig:
    """Video: frame rate (1/s), size (px), trail length (s), anti-aliasing samples."""

    fps: float
    width: float
    height: float
    trail: float
    samples: float

    def validate(self, where: str) -> None:
        _check(self, where, lambda v: v > 0, "must be > 0", "fps", "width", "height")
        _check(self, where, lambda v: v >= 0, "must be >= 0", "trail")
        _check(self, where, lambda v: v == int(v) and 0 <= v <= 16,
               "must be a whole number from 0 to 16", "samples")
        _check(self, where, lambda v: v == int(v) and v <= 4096,
               "must be a whole number of pixels <= 4096", "width", "height")
        _at_most(self, where, {"fps": 240.0, "trail": 60.0})


@dataclass(frozen=True)
class GrowthConfig:
    """No lap-to-lap growth, judged on a trend (:func:`mjdrift.analysis.metrics.growth`): the
    Theil-Sen line through each comparable lap's ``percentile`` of |e| (settled samples) may
    rise from its first to its last lap by at most ``(limit - 1) x`` its start level plus the
    slack; slacks in m, rad, rad; ``percentile`` in % (50-100)."""

    limit: float
    slack_e_pos: float
    slack_e_slip: float
    slack_e_dir: float
    percentile: float = 90.0

    def validate(self, where: str) -> None:
        _check(self, where, lambda v: v >= 1, "must be >= 1", "limit")
        _check(self, where, lambda v: v >= 0, "must be >= 0", "slack_e_pos", "slack_e_slip",
               "slack_e_dir")
        _check(self, where, lambda v: 50 <= v <= 100, "must be in [50, 100] (%)", "percentile")
        _at_most(self, where, {"limit": 100.0, "slack_e_pos": 10.0, "slack_e_slip": math.pi,
                               "slack_e_dir": math.pi})

    def slack(self, name: str) -> float:
        """The slack of error ``name`` (one of :data:`ERRORS`)."""
        return getattr(self, f"slack_{name}")


@dataclass(frozen=True)
class TargetsConfig:
    """The environment's own target schedule, for controllers that do not name their target:
    after ``dwell`` revolutions on a circle, the target passes to the next circle when the car
    goes through the tangency point within ``gate`` m
    (:class:`mjdrift.control.schedule.TargetSchedule`)."""

    dwell: float  # revolutions
    gate: float  # m

    def validate(self, where: str) -> None:
        _check(self, where, lambda v: v >= 0, "must be >= 0", "dwell")
        _check(self, where, lambda v: v > 0, "must be > 0", "gate")
        _at_most(self, where, {"dwell": 100.0, "gate": 10.0})


@dataclass(frozen=True)
class RewardConfig:
    """The environment's reward per control step: ``-(e_pos |e_pos| + e_slip |e_slip| +
    e_dir |e_dir|) * control_dt`` against the current target (weights per m, rad, rad)."""

    e_pos: float
    e_slip: float
    e_dir: float

    def validate(self, where: str) -> None:
        _check(self, where, lambda v: v >= 0, "must be >= 0", "e_pos", "e_slip", "e_dir")
        _at_most(self, where, {"e_pos": 1e3, "e_slip": 1e3, "e_dir": 1e3})


@dataclass(frozen=True)
class MetricsConfig:
    """All run settings (``metrics.toml``)."""

    bounds: BoundsConfig
    window: WindowConfig
    episode: EpisodeConfig
    video: VideoConfig
    # Default: no slack, the plain ratio test (code building a config without it keeps its
    # meaning); the packaged file sets it.
    growth: GrowthConfig = GrowthConfig(1.2, 0.0, 0.0, 0.0)
    targets: TargetsConfig = TargetsConfig(0.5, 0.5)
    reward: RewardConfig = RewardConfig(1.0, 1.0, 0.5)
    source: str = "<memory>"


_SECTIONS = {"bounds": BoundsConfig, "window": WindowConfig, "episode": EpisodeConfig,
             "video": VideoConfig, "growth": GrowthConfig, "targets": TargetsConfig,
             "reward": RewardConfig}


def load_metrics_config(path: str | Path | None = None) -> MetricsConfig:
    """Load and validate the run settings (default: the packaged ``metrics.toml``)."""
    path = Path(path) if path is not None else METRICS_FILE
    return MetricsConfig(**load_sections(path, _SECTIONS), source=str(path))


def _at_most(obj: Any, where: str, limits: dict[str, float]) -> None:
    """Plausible upper bounds (far beyond any use; below what would overflow a run)."""
    for name, limit in limits.items():
        value = getattr(obj, name)
        if value > limit:
            raise ParameterError(f"{where}.{name}: must be at most {limit:g} (a plausible "
                                 f"bound), got {value:g}")


def _check(obj: Any, where: str, ok, what: str, *names: str) -> None:
    for name in names:
        if not ok(getattr(obj, name)):
            raise ParameterError(f"{where}.{name}: {what}, got {getattr(obj, name)}")
