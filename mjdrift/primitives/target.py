"""The target drift of every inertia-drift primitive and the scales of reduced-state distances
(``config/primitive.toml``): the one definition the optimiser, the calibration, the weights and
the lookup table read.

Reduced state x = (r, beta, V) in rad/s, rad, m/s. A ``ccw_to_cw`` primitive starts in a
counter-clockwise drift (r > 0 > beta) and ends in the clockwise target (r < 0 < beta);
``cw_to_ccw`` is its mirror image (r, beta) -> (-r, -beta).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mjdrift.params import CONFIG_DIR, ParameterError, load_sections

PRIMITIVE_FILE = CONFIG_DIR / "primitive.toml"
MIRROR = np.array([-1.0, -1.0, 1.0])  # (r, beta, V) of the mirror image


@dataclass(frozen=True)
class ReducedTriple:
    """One value per reduced-state coordinate: (r rad/s, beta rad, V m/s)."""

    r: float
    beta: float
    V: float

    def validate(self, where: str) -> None:
        pass  # a target and a scale have different rules: PrimitiveTarget checks both

    def as_tuple(self) -> tuple[float, float, float]:
        return (self.r, self.beta, self.V)


@dataclass(frozen=True)
class PrimitiveTarget:
    """The ccw_to_cw target drift and the distance scales (``primitive.toml``)."""

    target: tuple[float, float, float]
    scale: tuple[float, float, float]
    source: str = "<memory>"

    def __post_init__(self) -> None:
        r, beta, v = self.target
        if not (r < 0 < beta and v > 0):
            raise ParameterError(f"{self.source}[target]: a ccw_to_cw target is a clockwise "
                                 f"drift (r < 0 < beta, V > 0), got {self.target}")
        if min(self.scale) <= 0:
            raise ParameterError(f"{self.source}[scale]: every scale must be > 0, "
                                 f"got {self.scale}")


def load_primitive_target(path: str | Path | None = None) -> PrimitiveTarget:
    """Read and check ``primitive.toml`` (default: the packaged one)."""
    path = Path(path) if path is not None else PRIMITIVE_FILE
    sections = load_sections(path, {"target": ReducedTriple, "scale": ReducedTriple})
    return PrimitiveTarget(sections["target"].as_tuple(), sections["scale"].as_tuple(),
                           str(path))


def library_target(provenance: Any) -> tuple[float, float, float]:
    """The ccw_to_cw target drift (r, beta, V) a library was designed for: the optimiser's
    target its provenance records, else the packaged primitive.toml's."""
    try:
        r, beta, v = (float(x) for x in provenance["inputs"]["trajopt"]["target"])
    except (KeyError, TypeError, ValueError):
        return load_primitive_target().target
    return (r, beta, v)


def target_for(direction: str, target: Any) -> np.ndarray:
    """The terminal (r, beta, V) of a ``direction`` primitive whose ccw_to_cw target is
    ``target``."""
    x = np.asarray(target, float)
    if direction == "ccw_to_cw":
        return x.copy()
    if direction == "cw_to_ccw":
        return x * MIRROR
    raise ValueError(f"unknown direction {direction!r}")


def target_radius(target: Any) -> float:
    """m, the circle |V / r| of the target drift (r, beta, V): the tasks' circles a library
    with this target is built for, on which its landing gaps are measured."""
    r, _, v = (float(x) for x in target)
    return abs(v / r)


def scaled_distance(x: Any, x_ref: Any, scale: Any) -> float:
    """|(x - x_ref) / scale| over (r, beta, V) (dimensionless; extra columns ignored)."""
    d = (np.asarray(x, float)[:3] - np.asarray(x_ref, float)[:3]) / np.asarray(scale, float)
    return float(np.linalg.norm(d))
