"""Data-driven control (paper section IV-B): min-norm convex weights and weighted averages.

- :mod:`.weights`: lambda = argmin ||lambda||^2 s.t. sum lambda_i p_i = p, sum lambda = 1,
  lambda >= 0 (eqs. interp_obj-interp_norm), with projection onto the hull when p is outside.
- :mod:`.barycenter`: the weighted average of primitives (Definition 2): soft-DTW barycenter of
  the trajectories (eq. barycenter), T, dx_b, dy_b, dpsi averaged linearly. Its numba kernels
  compile on first use (seconds): call :func:`warm_up` at start-up to pay that up front.

Settings live in ``mjdrift/config/datadriven.toml`` (:func:`load_datadriven_config`).

The submodules are imported lazily (PEP 562) so that the online path, which needs only the
weights (numpy + scipy), does not pay the tslearn/numba import of the barycenter module.
"""

from __future__ import annotations

import importlib
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mjdrift.params import CONFIG_DIR, ParameterError, load_sections
from mjdrift.primitives.target import load_primitive_target

# How the planner turns the primitives into a reference (mjdrift.datadriven.reference); here,
# light to import, for the command lines' choices.
REFERENCE_METHODS = ("online", "table", "linear", "nearest")

DATADRIVEN_FILE = CONFIG_DIR / "datadriven.toml"


@dataclass(frozen=True)
class MetricScales:
    """Scales of the (r, beta, V) metric: rad/s, rad, m/s. Each coordinate is divided by its
    scale before any distance (hull projection, tolerances) is measured."""

    r: float
    beta: float
    V: float

    def validate(self, where: str) -> None:
        for name in ("r", "beta", "V"):
            if getattr(self, name) <= 0:
                raise ParameterError(f"{where}.{name}: must be > 0, got {getattr(self, name)}")

    def as_tuple(self) -> tuple[float, float, float]:
        return (self.r, self.beta, self.V)


@dataclass(frozen=True)
class WeightParams:
    """Weight solver settings (``[weights]``)."""

    hull_tol: float  # scaled units: distance to the hull below which p counts as inside
    locality: float = 0.0  # weight of d^2 in sum (1 + locality d^2) lambda^2; 0: the paper's

    def validate(self, where: str) -> None:
        if not 0 < self.hull_tol < 1e-3:
            raise ParameterError(f"{where}.hull_tol: must be in (0, 1e-3), got {self.hull_tol}")
        if not 0 <= self.locality <= 1e3:
            raise ParameterError(f"{where}.locality: must be in [0, 1000], got {self.locality}")


@dataclass(frozen=True)
class BarycenterParams:
    """Soft-DTW barycenter settings (``[barycenter]``); gamma is in standardised units.

    The last three have defaults that reproduce the original full-resolution solve (every
    100 Hz sample, no warm start, only ``min_weight`` dropping), so that code constructing
    the first four positionally keeps its meaning; the packaged file sets all seven.
    """

    gamma: float  # soft-min temperature, squared standardised units
    tol: float  # L-BFGS-B ftol and gtol
    max_iter: float  # L-BFGS-B iteration cap (a whole number)
    min_weight: float  # weights below this are dropped (and the rest renormalised)
    time_step: float = 1.0  # samples: solve on every time_step-th sample (a whole number)
    warm_start_step: float = 0.0  # samples: coarser solve for the initial guess; 0 = none
    drop_mass: float = 0.0  # leave out the smallest weights adding up to at most this

    def validate(self, where: str) -> None:
        if self.gamma <= 0:
            raise ParameterError(f"{where}.gamma: must be > 0, got {self.gamma}")
        if not 0 < self.tol < 1e-2:
            raise ParameterError(f"{where}.tol: must be in (0, 1e-2), got {self.tol}")
        if self.max_iter < 1 or self.max_iter != math.floor(self.max_iter):
            raise ParameterError(f"{where}.max_iter: must be a whole number >= 1, "
                                 f"got {self.max_iter}")
        if not 0 <= self.min_weight < 0.5:
            raise ParameterError(f"{where}.min_weight: must be in [0, 0.5), "
                                 f"got {self.min_weight}")
        # Beyond 10 samples (0.1 s at 100 Hz) the manoeuvre's events are no longer resolved
        # (and the result drifts as far from the full-resolution one as the linear average).
        if not 1 <= self.time_step <= 10 or self.time_step != math.floor(self.time_step):
            raise ParameterError(f"{where}.time_step: must be a whole number in [1, 10], "
                                 f"got {self.time_step}")
        # The warm start only pays if it is coarser than the solve it starts; 30 samples
        # (about 10 points over a primitive) is as coarse as still gives a usable start.
        ws = self.warm_start_step
        if ws != 0 and (not self.time_step < ws <= 30 or ws != math.floor(ws)):
            raise ParameterError(f"{where}.warm_start_step: must be 0 (off) or a whole number "
                                 f"in (time_step = {self.time_step:g}, 30], got {ws}")
        if not 0 <= self.drop_mass < 0.5:
            raise ParameterError(f"{where}.drop_mass: must be in [0, 0.5), "
                                 f"got {self.drop_mass}")

    @property
    def iterations(self) -> int:
        """max_iter as an int."""
        return int(self.max_iter)

    @property
    def step(self) -> int:
        """time_step as an int."""
        return int(self.time_step)

    @property
    def warm_step(self) -> int:
        """warm_start_step as an int (0: no warm start)."""
        return int(self.warm_start_step)


@dataclass(frozen=True)
class DataDrivenConfig:
    """Everything in ``datadriven.toml``."""

    metric: MetricScales
    weights: WeightParams
    barycenter: BarycenterParams
    source: str = "<memory>"


_SECTIONS = {"weights": WeightParams, "barycenter": BarycenterParams}


def load_datadriven_config(path: str | Path | None = None) -> DataDrivenConfig:
    """Load and validate ``datadriven.toml`` (default: the packaged file); the metric scales
    are the primitives' (``primitive.toml [scale]``)."""
    path = Path(path) if path is not None else DATADRIVEN_FILE
    metric = MetricScales(*load_primitive_target().scale)
    return DataDrivenConfig(metric=metric, **load_sections(path, _SECTIONS), source=str(path))


_LAZY = {
    "WeightSolver": "weights",
    "WeightsResult": "weights",
    "min_norm_weights": "weights",
    "ChannelScaler": "barycenter",
    "softdtw_average": "barycenter",
    "linear_average": "barycenter",
    "resample": "barycenter",
    "warm_up": "barycenter",
}

__all__ = [
    "DATADRIVEN_FILE", "BarycenterParams", "DataDrivenConfig", "MetricScales",
    "WeightParams",
    "load_datadriven_config", *_LAZY,
]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        module = importlib.import_module(f"{__name__}.{_LAZY[name]}")
        return getattr(module, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
