"""Near-feasible inertia-drift references for the state the car is actually in.

:class:`PrimitiveSet` holds, per direction, the library's primitives and a weight solver over
their initial reduced states. ``predict`` is cheap (weights plus linear averages of T, the
body-frame displacement and the terminal state: what the planner evaluates every control
step); ``reference`` builds the averaged primitive the tracker follows (Definition 2), by one
of the methods below.

Methods: ``"table"`` (the pre-computed soft-DTW average of the nearest grid point of the
lookup table: microseconds, the real-time path), ``"online"`` (weighted soft-DTW barycenter
for the exact state; 1-2 s per switch at the packaged full resolution, ~0.17 s with
``time_step = 3`` in datadriven.toml: it pauses the simulation at the switch and is not a
real-time path), ``"linear"`` (the
same weights, linear time warp), ``"nearest"`` (the single primitive whose initial state is
nearest in the scaled metric).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mjdrift.datadriven import REFERENCE_METHODS, DataDrivenConfig, load_datadriven_config
from mjdrift.datadriven.barycenter import ChannelScaler, linear_average, softdtw_average
from mjdrift.datadriven.weights import WeightSolver
from mjdrift.primitives.primitive import DIRECTIONS, Primitive

METHODS = REFERENCE_METHODS


@dataclass(frozen=True)
class Prediction:
    """What an averaged primitive would do from ``state``, from linear averages only."""

    weights: np.ndarray
    projected: bool  # the state was outside the hull of initial states (and projected)
    distance: float  # scaled distance of the state to that hull
    T: int  # samples
    displacement: tuple[float, float, float]  # dx_b (m), dy_b (m), dpsi (rad)
    terminal: np.ndarray  # (r, beta, V) at the end
    entry: Primitive | None = None  # the primitive predicted from (table and nearest methods)


class PrimitiveSet:
    """The primitives of both directions, ready for weights, predictions and references."""

    def __init__(self, primitives: dict[str, list[Primitive]], method: str = "online",
                 config: DataDrivenConfig | None = None, table=None):
        if method not in METHODS:
            raise ValueError(f"reference method must be one of {METHODS}, got {method!r}")
        if method == "table" and table is None:
            raise ValueError("reference method 'table' needs a lookup table")
        self.method = method
        self.table = table
        self.config = config if config is not None else load_datadriven_config()
        self.primitives = {}
        self._solvers = {}
        self._initial = {}
        self._linear = {}
        for direction in DIRECTIONS:
            given = list(primitives.get(direction, []))
            if not given:
                raise ValueError(f"no primitives for direction {direction!r}")
            prims = given
            self.primitives[direction] = prims
            P = np.array([p.initial_state for p in prims])
            self._initial[direction] = P
            self._solvers[direction] = WeightSolver.from_config(P, self.config)
            # Columns: T, dx_b, dy_b, dpsi, terminal r, beta, V (averaged linearly).
            self._linear[direction] = np.array(
                [[p.T, p.dx_b, p.dy_b, p.dpsi, *p.terminal_state] for p in prims])
        # Per direction: mirrored r, beta and delta would blur one shared standardisation.
        self.scalers = {d: ChannelScaler.fit(self.primitives[d]) for d in DIRECTIONS}
        self._scales = np.array(self.config.metric.as_tuple())

    @classmethod
    def from_library(cls, library, method: str = "online",
                     config: DataDrivenConfig | None = None, table=None) -> PrimitiveSet:
        return cls({d: library.primitives(d) for d in DIRECTIONS}, method, config, table)

    def predict(self, direction: str, state) -> Prediction:
        """Weights for reduced ``state`` (r, beta, V) and the averaged primitive's outcome.

        With the table or the nearest primitive, the prediction is the one of the primitive
        that would be tracked (its own T, displacement and terminal state), so plan and
        reference agree."""
        if self.method == "nearest":
            index = self._nearest_index(direction, state)
            prim = self.primitives[direction][index]
            weights = np.zeros(len(self.primitives[direction]))
            weights[index] = 1.0
            result = self._solvers[direction].solve(np.asarray(state, dtype=float))
            return Prediction(weights, result.projected, result.distance, prim.T,
                              prim.displacement, prim.terminal_state, prim)
        if self.method == "table":
            prim, info = self.table.query(direction, state)
            return Prediction(self.table.weights(direction, info["index"]), info["projected"],
                              info["hull_distance"], prim.T, prim.displacement,
                              prim.terminal_state, prim)
        result = self._solvers[direction].solve(np.asarray(state, dtype=float))
        T, dx_b, dy_b, dpsi, r, beta, v = (result.weights @ self._linear[direction]).tolist()
        return Prediction(result.weights, result.projected, result.distance, int(round(T)),
                          (dx_b, dy_b, dpsi), np.array((r, beta, v)))

    def _nearest_index(self, direction: str, state) -> int:
        d = np.linalg.norm((self._initial[direction] - np.asarray(state, dtype=float))
                           / self._scales, axis=1)
        return int(np.argmin(d))

    def nearest(self, direction: str, state) -> Primitive:
        """The primitive whose initial state is nearest to ``state`` (scaled metric)."""
        return self.primitives[direction][self._nearest_index(direction, state)]

    def reference(self, direction: str, state, prediction: Prediction | None = None) -> Primitive:
        """The averaged primitive to track from reduced ``state``, by :attr:`method`.

        With a ``prediction`` (what the planner switched on), the reference is the one that
        prediction describes: its table entry or nearest primitive, or the average with its
        weights, so the plan and the tracked manoeuvre agree even when ``state`` has moved
        since."""
        if self.method in ("nearest", "table") and prediction is not None \
                and prediction.entry is not None:
            return prediction.entry
        if self.method == "nearest":
            return self.nearest(direction, state)
        if self.method == "table":
            return self.table.query(direction, state)[0]
        if prediction is None:
            prediction = self.predict(direction, state)
        prims = self.primitives[direction]
        grid_point = tuple(float(v) for v in state)
        if self.method == "linear":
            return linear_average(prims, prediction.weights, grid_point=grid_point)
        return softdtw_average(prims, prediction.weights, self.scalers[direction],
                               self.config.barycenter, grid_point=grid_point)
