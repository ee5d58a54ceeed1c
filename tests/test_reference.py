"""Reference methods behind one interface (mjdrift.datadriven.reference): each method's
prediction and reference are what its building blocks give (weights, linear or soft-DTW
average, table query, nearest primitive), and a prediction's reference is the predicted one.

The tiny synthetic library and 3 x 3 x 3 table of test_table (8 primitives per direction,
T 40-68) keep it at a few seconds, most of it numba compiling the soft-DTW once.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_table import CONFIG, _make_library

from mjdrift.datadriven import REFERENCE_METHODS, load_datadriven_config
from mjdrift.datadriven.barycenter import ChannelScaler, linear_average, softdtw_average
from mjdrift.datadriven.reference import (
    METHOD_CLASSES,
    LinearReference,
    NearestReference,
    OnlineReference,
    PrimitiveSet,
    ReferenceMethod,
    TableReference,
)
from mjdrift.datadriven.table import build_table, load_table
from mjdrift.datadriven.weights import WeightSolver
from mjdrift.primitives.library import load_library

# Inside the hull, on a face, and outside it (projected), per direction.
STATES = {"ccw_to_cw": [(1.9, -1.0, 1.9), (1.5, -1.0, 2.0), (2.6, -0.5, 2.4)],
          "cw_to_ccw": [(-1.9, 1.0, 1.9), (-2.2, 1.2, 1.6), (-1.2, 0.4, 1.2)]}
CASES = [(d, s) for d, states in STATES.items() for s in states]


@pytest.fixture(scope="module")
def lib(tmp_path_factory):
    """(library, lookup table) of the tiny ideal library."""
    lib_dir = _make_library(tmp_path_factory.mktemp("lib"))
    build_table(lib_dir, "ideal", workers=1, config=CONFIG, progress=False)
    return load_library(lib_dir, kind="ideal"), load_table(lib_dir / "table", config=CONFIG)


def _fresh(lib, method):
    """A new set: its weight solvers have no earlier query to warm-start from, like the
    solvers the expected values are computed with."""
    library, table = lib
    return PrimitiveSet.from_library(library, method, table=table)


def _solve(library, direction, state):
    prims = library.primitives(direction)
    solver = WeightSolver.from_config(np.array([p.initial_state for p in prims]),
                                      load_datadriven_config())
    return prims, solver.solve(np.asarray(state, dtype=float))


def _same_primitive(a, b):
    np.testing.assert_array_equal(a.tau, b.tau)
    assert (a.T, a.displacement, a.grid_point) == (b.T, b.displacement, b.grid_point)


def test_one_class_per_name_in_the_order_of_the_names(lib):
    assert tuple(METHOD_CLASSES) == REFERENCE_METHODS
    for name in REFERENCE_METHODS:
        primitives = _fresh(lib, name)
        assert primitives.method == name
        assert isinstance(primitives.reference_method, METHOD_CLASSES[name])
        assert isinstance(primitives.reference_method, ReferenceMethod)
        assert primitives.reference_method.data is primitives


def test_unknown_method_and_table_without_a_table_are_refused(lib):
    library, _ = lib
    with pytest.raises(ValueError, match="must be one of"):
        PrimitiveSet.from_library(library, "cubic")
    with pytest.raises(ValueError, match="'table' needs a lookup table"):
        PrimitiveSet.from_library(library, "table")


@pytest.mark.parametrize(("direction", "state"), CASES)
def test_averaged_methods_are_weights_then_average(lib, direction, state):
    library, _ = lib
    prims, result = _solve(library, direction, state)
    lam = result.weights
    grid_point = tuple(float(v) for v in state)
    for method in ("online", "linear"):
        primitives = _fresh(lib, method)
        assert type(primitives.reference_method) is (OnlineReference if method == "online"
                                                     else LinearReference)
        pred = primitives.predict(direction, state)
        _is_linear_prediction(pred, prims, result)
        assert pred.entry is None
        if method == "online":
            want = softdtw_average(prims, lam, ChannelScaler.fit(prims),
                                   primitives.config.barycenter, grid_point=grid_point)
        else:
            want = linear_average(prims, lam, grid_point=grid_point)
        _same_primitive(primitives.reference(direction, state, pred), want)
        _same_primitive(_fresh(lib, method).reference(direction, state), want)


def _is_linear_prediction(pred, prims, result):
    """``pred`` is the weights of ``result`` and the linear averages of T, displacement and
    terminal state of ``prims`` they give."""
    lam = result.weights
    np.testing.assert_array_equal(pred.weights, lam)
    assert (pred.projected, pred.distance) == (result.projected, result.distance)
    assert pred.T == int(round(lam @ [p.T for p in prims]))
    assert pred.displacement == pytest.approx(
        tuple(lam @ np.array([p.displacement for p in prims])), abs=1e-12)
    np.testing.assert_allclose(pred.terminal, lam @ np.array([p.terminal_state
                                                               for p in prims]), atol=1e-12)


@pytest.mark.parametrize(("direction", "state"), CASES)
def test_entry_methods_predict_and_track_their_entry(lib, direction, state):
    library, table = lib
    prims, result = _solve(library, direction, state)

    primitives = _fresh(lib, "table")
    assert type(primitives.reference_method) is TableReference
    pred = primitives.predict(direction, state)
    blend = table.blend(direction, state)
    # The prediction is the weights of the exact state and their linear averages, as online.
    _is_linear_prediction(pred, prims, result)
    # The tracked reference is the table's blend for that state, close to what was predicted.
    assert pred.query == tuple(float(v) for v in state)
    _same_primitive(primitives.reference(direction, state, pred), blend)
    assert abs(pred.T - blend.T) <= 0.05 * blend.T
    assert pred.displacement == pytest.approx(blend.displacement, abs=0.1)

    primitives = _fresh(lib, "nearest")
    assert type(primitives.reference_method) is NearestReference
    scales = np.array(primitives.config.metric.as_tuple())
    index = int(np.argmin(np.linalg.norm(
        (np.array([p.initial_state for p in prims]) - state) / scales, axis=1)))
    pred = primitives.predict(direction, state)
    assert pred.entry is prims[index] is primitives.nearest(direction, state)
    assert pred.weights[index] == 1.0 and pred.weights.sum() == 1.0
    assert (pred.projected, pred.distance) == (result.projected, result.distance)
    assert (pred.T, pred.displacement) == (prims[index].T, prims[index].displacement)
    assert primitives.reference(direction, state) is prims[index]


@pytest.mark.parametrize("method", REFERENCE_METHODS)
def test_the_reference_of_a_prediction_is_the_predicted_one(lib, method):
    """The planner predicts, then switches a step later from a moved state: the tracked
    reference is the predicted one (its entry, or the average with the predicted weights)."""
    primitives = _fresh(lib, method)
    planned, moved = (1.6, -1.2, 1.6), (2.2, -0.8, 2.2)
    pred = primitives.predict("ccw_to_cw", planned)
    tracked = primitives.reference("ccw_to_cw", moved, pred)
    alone = primitives.reference("ccw_to_cw", moved)
    if method == "nearest":
        assert tracked is pred.entry and alone is not pred.entry
    elif method == "table":  # the blend made for the planned state
        assert tracked.grid_point == planned and alone.grid_point == moved
        assert (tracked.T, tracked.displacement) == (pred.T, pytest.approx(pred.displacement))
    else:
        assert (tracked.T, tracked.displacement) == (pred.T, pytest.approx(pred.displacement))
        assert tracked.grid_point == moved  # labelled with the state it was asked for
        assert alone.T != tracked.T


def test_the_default_reference_is_the_table():
    """The real-time method is the default of the controllers, the benchmark, the comparison
    and the sweeps (the run command and the runner switch separately)."""
    import inspect

    from mjdrift.analysis import benchmark
    from mjdrift.analysis.sweep_config import sweep_config_from_dict
    from mjdrift.cli import benchmark as cli_benchmark
    from mjdrift.cli import compare as cli_compare
    from mjdrift.control import controllers

    for fn in (controllers.make, controllers.make_driver, controllers.load_primitive_set,
               benchmark.run_benchmarks, benchmark.closed_loop, benchmark.profile_closed_loop):
        assert inspect.signature(fn).parameters["reference"].default == "table", fn.__name__
    for parser in (cli_benchmark.build_parser(), cli_compare.build_parser()):
        assert parser.parse_args([]).reference == "table"
    config = sweep_config_from_dict({
        "schema_version": 1, "sweep": {"name": "s", "runs": 1, "tasks": ["figure8"]},
        "friction": [{"scale": [1.0, 1.0]}]})
    assert config.reference == "table"


def test_the_table_blend_is_the_entry_on_a_grid_point_and_between_entries_elsewhere(lib):
    _, table = lib
    direction = "ccw_to_cw"
    axes = table.grid(direction)
    on = tuple(float(ax[1]) if len(ax) > 1 else float(ax[0]) for ax in axes)
    entry, _ = table.query(direction, on)
    blend = table.blend(direction, on)
    assert blend.T == entry.T
    np.testing.assert_allclose(blend.tau, entry.tau, atol=1e-9)
    # Halfway along r between two grid points: the mean of their outcomes.
    if len(axes[0]) > 1:
        half = (0.5 * float(axes[0][1] + axes[0][2]), *on[1:])
        a, _ = table.query(direction, (float(axes[0][1]), *on[1:]))
        b, _ = table.query(direction, (float(axes[0][2]), *on[1:]))
        mid = table.blend(direction, half)
        assert mid.dx_b == pytest.approx(0.5 * (a.dx_b + b.dx_b))
        assert mid.T == round(0.5 * (a.T + b.T)) or abs(mid.T - 0.5 * (a.T + b.T)) <= 0.5
    with pytest.raises(ValueError, match="finite"):
        table.blend(direction, (float("nan"), 0.0, 1.0))
