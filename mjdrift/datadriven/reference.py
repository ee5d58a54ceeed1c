"""Near-feasible inertia-drift references for the state the car is actually in.

:class:`PrimitiveSet` holds, per direction, the library's primitives, a weight solver over
their initial reduced states, the columns averaged linearly and the soft-DTW channel scaler,
and hands the planner's two calls to one :class:`ReferenceMethod`:

- ``predict(direction, state)`` is cheap (what the planner evaluates every control step): the
  weights and what the tracked reference would do (T, body-frame displacement, terminal state);
- ``reference(direction, state, prediction)`` is the averaged primitive the tracker follows
  (Definition 2), once per switch.

Methods (:data:`~mjdrift.datadriven.REFERENCE_METHODS`):

- ``"table"`` (:class:`TableReference`): the pre-computed soft-DTW averages of the lookup
  table (:mod:`mjdrift.datadriven.table`) around the state, blended, predicted by the weights
  of the exact state: a fraction of a millisecond, the real-time path;
- ``"online"`` (:class:`OnlineReference`): the weighted soft-DTW barycenter for the exact
  state; 1-2 s per switch at the packaged full resolution, ~0.17 s with ``time_step = 3`` in
  datadriven.toml: it pauses the simulation at the switch and is not a real-time path;
- ``"linear"`` (:class:`LinearReference`): the same weights, linear time warp;
- ``"nearest"`` (:class:`NearestReference`): the single primitive whose initial state is
  nearest in the scaled metric.
"""

from __future__ import annotations

import functools
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from mjdrift.datadriven import REFERENCE_METHODS, DataDrivenConfig, load_datadriven_config
from mjdrift.datadriven.weights import WeightSolver
from mjdrift.primitives.primitive import DIRECTIONS, Primitive
from mjdrift.primitives.target import library_target

if TYPE_CHECKING:
    from mjdrift.datadriven.barycenter import ChannelScaler

# The averaging methods import mjdrift.datadriven.barycenter when they are built: its tslearn
# import takes seconds, which the table and nearest methods need not pay.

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
    query: tuple[float, float, float] | None = None  # the state a table blend was made for
    grip: float = 1.0  # the car's grip ratio it was made for (mjdrift.datadriven.similarity)


class ReferenceMethod(ABC):
    """How the planner turns reduced states (r rad/s, beta rad, V m/s) into a prediction and
    the primitive to track, on the per-direction data of a :class:`PrimitiveSet`."""

    name: ClassVar[str]

    def __init__(self, data: PrimitiveSet):
        self.data = data

    @abstractmethod
    def predict(self, direction: str, state) -> Prediction:
        """The weights for ``state`` and the outcome of the reference it would give."""

    @abstractmethod
    def reference(self, direction: str, state, prediction: Prediction | None = None
                  ) -> Primitive:
        """The primitive to track from ``state``; with ``prediction`` (what the planner
        switched on), the one that prediction describes, so plan and manoeuvre agree even
        when ``state`` has moved since."""


def _linear_prediction(data: PrimitiveSet, direction: str, state,
                       record_query: bool = False) -> Prediction:
    """The min-norm weights of ``state`` and the linear averages of T, displacement and
    terminal state they give (paper Definition 2; a fraction of a millisecond); with
    ``record_query`` the state is kept as the prediction's ``query`` (the table blends its
    reference for it)."""
    solver = data.solvers.get(direction)
    if solver is None:
        raise ValueError(f"direction must be one of {DIRECTIONS}, got {direction!r}")
    p = np.asarray(state, dtype=float)
    result = solver.solve(p)  # checks the state
    T, dx_b, dy_b, dpsi, r, beta, v = (result.weights @ data.linear[direction]).tolist()
    return Prediction(result.weights, result.projected, result.distance, int(round(T)),
                      (dx_b, dy_b, dpsi), np.array((r, beta, v)),
                      query=tuple(p.tolist()) if record_query else None)


class _AveragedReference(ReferenceMethod):
    """Averages of the library by the min-norm weights; the prediction averages T, the
    displacement and the terminal state linearly."""

    def predict(self, direction: str, state) -> Prediction:
        return _linear_prediction(self.data, direction, state)

    def reference(self, direction: str, state, prediction: Prediction | None = None
                  ) -> Primitive:
        if prediction is None:
            prediction = self.predict(direction, state)
        grid_point = tuple(float(v) for v in state)
        return self._average(direction, prediction.weights, grid_point)

    @abstractmethod
    def _average(self, direction: str, weights: np.ndarray,
                 grid_point: tuple[float, float, float]) -> Primitive: ...


class OnlineReference(_AveragedReference):
    """The weighted soft-DTW barycenter for the exact state (seconds per switch)."""

    name = "online"

    def __init__(self, data: PrimitiveSet):
        from mjdrift.datadriven.barycenter import softdtw_average

        super().__init__(data)
        self._softdtw_average = softdtw_average

    def _average(self, direction, weights, grid_point):
        d = self.data
        return self._softdtw_average(d.primitives[direction], weights, d.scalers[direction],
                                     d.config.barycenter, grid_point=grid_point)


class LinearReference(_AveragedReference):
    """The same weights, trajectories averaged after a linear time warp (milliseconds)."""

    name = "linear"

    def __init__(self, data: PrimitiveSet):
        from mjdrift.datadriven.barycenter import linear_average

        super().__init__(data)
        self._linear_average = linear_average

    def _average(self, direction, weights, grid_point):
        return self._linear_average(self.data.primitives[direction], weights,
                                    grid_point=grid_point)


class _EntryReference(ReferenceMethod):
    """One stored primitive per state; the prediction is that primitive's own T, displacement
    and terminal state, and the reference of a prediction is its entry."""

    def reference(self, direction: str, state, prediction: Prediction | None = None
                  ) -> Primitive:
        if prediction is not None and prediction.entry is not None:
            return prediction.entry
        return self._entry(direction, state)

    @abstractmethod
    def _entry(self, direction: str, state) -> Primitive: ...


class NearestReference(_EntryReference):
    """The library primitive whose initial state is nearest in the scaled metric."""

    name = "nearest"

    def predict(self, direction: str, state) -> Prediction:
        d = self.data
        index = d.nearest_index(direction, state)
        prim = d.primitives[direction][index]
        weights = np.zeros(len(d.primitives[direction]))
        weights[index] = 1.0
        # The hull distance still comes from the weights' solve (the planner reports it).
        result = d.solvers[direction].solve(np.asarray(state, dtype=float))
        return Prediction(weights, result.projected, result.distance, prim.T,
                          prim.displacement, prim.terminal_state, prim)

    def _entry(self, direction: str, state) -> Primitive:
        return self.data.nearest(direction, state)


class TableReference(ReferenceMethod):
    """The lookup table's soft-DTW averages around the state, blended trilinearly
    (:meth:`~mjdrift.datadriven.table.LookupTable.blend`: a fraction of a millisecond) as
    the reference; the prediction is the online method's (the weights of the exact state and
    their linear averages, about 0.1 ms).

    Measured (mean landing |e_pos| on the 8-shape 20 laps / three circles 10 / Olympic rings
    5): 0.034 / 0.040 / 0.037 m with this prediction, 0.039 / 0.045 / 0.037 m with the blend
    of the grid points' own outcomes, 0.033 / 0.039 / 0.035 m online. Blending the
    trajectories instead of taking the nearest entry makes the reference move smoothly with
    the state."""

    name = "table"

    def __init__(self, data: PrimitiveSet):
        if data.table is None:
            raise ValueError("reference method 'table' needs a lookup table")
        super().__init__(data)
        self.table = data.table

    def predict(self, direction: str, state) -> Prediction:
        # The reference is the table's blend for this state (query).
        return _linear_prediction(self.data, direction, state, record_query=True)

    def reference(self, direction: str, state, prediction: Prediction | None = None
                  ) -> Primitive:
        # The blend the prediction described, so that plan and tracked manoeuvre agree.
        if prediction is not None and prediction.query is not None:
            state = prediction.query
        return self.table.blend(direction, state)


# name -> class, in the order of REFERENCE_METHODS
METHOD_CLASSES: dict[str, type[ReferenceMethod]] = {
    cls.name: cls for cls in (OnlineReference, TableReference, LinearReference,
                              NearestReference)}


class PrimitiveSet:
    """The primitives of both directions, ready for weights, predictions and references by
    the reference method ``method`` (one of :data:`METHODS`; ``"table"`` needs ``table``, a
    :class:`~mjdrift.datadriven.table.LookupTable` of the same library)."""

    def __init__(self, primitives: dict[str, list[Primitive]], method: str = "online",
                 config: DataDrivenConfig | None = None, table=None,
                 target: tuple[float, float, float] | None = None):
        """``target``: the ccw_to_cw target drift (r, beta, V) the library was designed for
        (:func:`~mjdrift.primitives.target.library_target`), None if unknown."""
        if method not in METHODS:
            raise ValueError(f"reference method must be one of {METHODS}, got {method!r}")
        self.method = method
        self.table = table
        self.target = None if target is None else tuple(float(v) for v in target)
        self.config = config if config is not None else load_datadriven_config()
        self.primitives: dict[str, list[Primitive]] = {}
        self.solvers: dict[str, WeightSolver] = {}
        self.initial: dict[str, np.ndarray] = {}  # (n, 3) initial reduced states
        self.linear: dict[str, np.ndarray] = {}
        for direction in DIRECTIONS:
            prims = list(primitives.get(direction, []))
            if not prims:
                raise ValueError(f"no primitives for direction {direction!r}")
            self.primitives[direction] = prims
            P = np.array([p.initial_state for p in prims])
            self.initial[direction] = P
            self.solvers[direction] = WeightSolver.from_config(P, self.config)
            # Columns: T, dx_b, dy_b, dpsi, terminal r, beta, V (averaged linearly).
            self.linear[direction] = np.array(
                [[p.T, p.dx_b, p.dy_b, p.dpsi, *p.terminal_state] for p in prims])
        self.scales = np.array(self.config.metric.as_tuple())
        self.reference_method: ReferenceMethod = METHOD_CLASSES[method](self)

    @functools.cached_property
    def scalers(self) -> dict[str, ChannelScaler]:
        """Per direction, the channel standardisation of the soft-DTW average (computed at
        first use)."""
        from mjdrift.datadriven.barycenter import ChannelScaler

        # Per direction: mirrored r, beta and delta would blur one shared standardisation.
        return {d: ChannelScaler.fit(self.primitives[d]) for d in DIRECTIONS}

    @classmethod
    def from_library(cls, library, method: str = "online",
                     config: DataDrivenConfig | None = None, table=None) -> PrimitiveSet:
        return cls({d: library.primitives(d) for d in DIRECTIONS}, method, config, table,
                   library_target(library.provenance))

    def predict(self, direction: str, state) -> Prediction:
        """Weights for reduced ``state`` (r, beta, V) and the tracked reference's outcome.

        With the table or the nearest primitive, the prediction is the one of the primitive
        that would be tracked (its own T, displacement and terminal state), so plan and
        reference agree."""
        return self.reference_method.predict(direction, state)

    def reference(self, direction: str, state, prediction: Prediction | None = None) -> Primitive:
        """The averaged primitive to track from reduced ``state``, by :attr:`method`.

        With a ``prediction`` (what the planner switched on), the reference is the one that
        prediction describes: its table entry or nearest primitive, or the average with its
        weights, so the plan and the tracked manoeuvre agree even when ``state`` has moved
        since."""
        return self.reference_method.reference(direction, state, prediction)

    def nearest_index(self, direction: str, state) -> int:
        """Index of the primitive whose initial state is nearest to ``state`` (scaled)."""
        d = np.linalg.norm((self.initial[direction] - np.asarray(state, dtype=float))
                           / self.scales, axis=1)
        return int(np.argmin(d))

    def nearest(self, direction: str, state) -> Primitive:
        """The primitive whose initial state is nearest to ``state`` (scaled metric)."""
        return self.primitives[direction][self.nearest_index(direction, state)]
