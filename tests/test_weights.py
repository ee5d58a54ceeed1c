"""Minimum-norm convex weights: constraints inside, on and outside the hull, against a
brute-force QP; degenerate inputs; the datadriven.toml loader."""

import itertools
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import linprog, minimize

from mjdrift.datadriven import MetricScales, load_datadriven_config
from mjdrift.datadriven.weights import WeightSolver, min_norm_weights
from mjdrift.params import ParameterError

SCALES = (0.4, 0.3, 0.4)
GRID = np.array(list(itertools.product([1.5, 1.9, 2.3], [-0.7, -1.0, -1.3], [1.5, 1.9, 2.3])))


def _jittered_grid(seed=0):
    # Real initial states never sit exactly on the grid.
    return GRID + np.random.default_rng(seed).normal(scale=0.04, size=GRID.shape)


def _check_constraints(P, result, target):
    lam = result.weights
    assert lam.shape == (len(P),)
    assert lam.min() >= 0.0
    assert abs(lam.sum() - 1.0) <= 1e-9
    assert P.T @ lam == pytest.approx(target, abs=1e-8)


def _qp_nearest(P, p):
    """Brute force: nearest point of conv(P) to p in the scaled metric (SLSQP)."""
    S = np.asarray(SCALES)
    Ps, ps = P / S, p / S
    n = len(P)
    res = minimize(lambda lam: np.sum((Ps.T @ lam - ps) ** 2), np.full(n, 1 / n),
                   jac=lambda lam: 2 * Ps @ (Ps.T @ lam - ps), bounds=[(0, None)] * n,
                   constraints=[{"type": "eq", "fun": lambda lam: lam.sum() - 1}],
                   method="SLSQP", options={"ftol": 1e-15, "maxiter": 1000})
    return (Ps.T @ res.x) * S


def _qp_min_norm(P, p):
    """Brute force: min ||lambda||^2 s.t. P^T lambda = p, sum = 1, lambda >= 0 (SLSQP)."""
    S = np.asarray(SCALES)
    Ps, ps = P / S, p / S
    n = len(P)
    res = minimize(lambda lam: lam @ lam, np.full(n, 1 / n), jac=lambda lam: 2 * lam,
                   bounds=[(0, None)] * n,
                   constraints=[{"type": "eq", "fun": lambda lam: lam.sum() - 1},
                                {"type": "eq", "fun": lambda lam: Ps.T @ lam - ps}],
                   method="SLSQP", options={"ftol": 1e-15, "maxiter": 1000})
    assert res.success
    return res.x


def _assert_min_norm_kkt(P, lam):
    """Optimality certificate of min ||lambda||^2 s.t. A lambda = b, lambda >= 0 with
    A = [P^T; 1]: some y has (A^T y)_S = lambda_S on the support and A^T y <= 0 off it (an LP
    feasibility problem, independent of how lambda was found)."""
    A = np.vstack([(P / SCALES).T, np.ones(len(P))])
    S = lam > 0
    if S.all():
        off = {}
    else:
        off = {"A_ub": A[:, ~S].T, "b_ub": np.full((~S).sum(), 1e-9)}
    lp = linprog(np.zeros(4), A_eq=A[:, S].T, b_eq=lam[S], bounds=[(None, None)] * 4, **off)
    assert lp.status == 0, lp.message


def test_inside_queries_satisfy_the_constraints_exactly():
    P = _jittered_grid()
    solver = WeightSolver(P, SCALES)
    rng = np.random.default_rng(1)
    for p in rng.uniform([1.6, -1.2, 1.6], [2.2, -0.8, 2.2], size=(200, 3)):
        result = solver.solve(p)
        assert not result.projected and result.distance == 0.0
        assert np.array_equal(result.query_used, p)
        _check_constraints(P, result, p)


def test_min_norm_matches_brute_force_qp():
    rng = np.random.default_rng(2)
    P = rng.uniform([1.5, -1.3, 1.5], [2.3, -0.7, 2.3], size=(9, 3))
    solver = WeightSolver(P, SCALES)
    for mu in rng.dirichlet(np.ones(9), size=10):
        p = P.T @ mu  # inside by construction
        result = solver.solve(p)
        assert not result.projected
        assert result.weights == pytest.approx(_qp_min_norm(P, p), abs=1e-6)
        assert result.weights @ result.weights <= mu @ mu + 1e-12
        _assert_min_norm_kkt(P, result.weights)


def test_boundary_queries_faces_and_edges_of_the_grid():
    solver = WeightSolver(GRID, SCALES)
    for p in ([1.5, -0.85, 2.0], [1.5, -0.7, 2.0], [2.3, -1.3, 1.7], [1.9, -1.3, 2.3]):
        p = np.array(p)
        result = solver.solve(p)
        assert not result.projected
        _check_constraints(GRID, result, p)
        # Only primitives on the face carry weight.
        on_face = np.zeros(len(GRID), dtype=bool)
        for j in range(3):
            if p[j] in (GRID[:, j].min(), GRID[:, j].max()):
                on_face |= GRID[:, j] != p[j]
        assert result.weights[on_face].max(initial=0.0) == 0.0


def test_outside_queries_are_projected_onto_the_nearest_hull_point():
    rng = np.random.default_rng(3)
    projected = 0
    for _ in range(4):
        P = rng.uniform([1.5, -1.3, 1.5], [2.3, -0.7, 2.3], size=(8, 3))
        solver = WeightSolver(P, SCALES)
        for p in rng.uniform([1.0, -1.8, 1.0], [2.8, -0.2, 2.8], size=(12, 3)):
            result = solver.solve(p)
            nearest = _qp_nearest(P, p)
            if np.linalg.norm((nearest - p) / SCALES) < 1e-6:
                continue  # inside (or on) the hull
            assert result.projected
            projected += 1
            assert result.query_used == pytest.approx(nearest, abs=1e-6)
            assert result.distance == pytest.approx(
                np.linalg.norm((nearest - p) / SCALES), abs=1e-6)
            assert result.distance > 0
            _check_constraints(P, result, result.query_used)
            # ... with the minimum-norm weights of that projection (SLSQP cannot take the
            # degenerate equality set of a boundary point: check optimality by KKT instead).
            _assert_min_norm_kkt(P, result.weights)
    assert projected >= 30  # most of the sampled box is outside these small hulls


def test_far_outside_query_lands_on_the_nearest_vertex():
    result = WeightSolver(GRID, SCALES).solve(np.array([3.0, -0.2, 1.0]))
    assert result.projected and result.distance > 1
    assert result.query_used == pytest.approx([2.3, -0.7, 1.5])
    assert result.weights[np.flatnonzero((GRID == [2.3, -0.7, 1.5]).all(axis=1))[0]] == 1.0


@pytest.mark.parametrize("P", [GRID, _jittered_grid(4)], ids=["grid", "jittered"])
def test_vertex_query_gets_all_the_weight(P):
    solver = WeightSolver(P, SCALES)
    for i in (0, 8, 26):  # corners of the grid: extreme points of the hull
        lam = solver.solve(P[i]).weights
        expected = np.zeros(len(P))
        expected[i] = 1.0
        assert np.array_equal(lam, expected)


def test_centroid_of_a_symmetric_set_gets_uniform_weights():
    for P in (GRID, GRID[[0, 2, 6, 8, 18, 20, 24, 26]]):  # 27-point grid, 8 cube corners
        lam = WeightSolver(P, SCALES).solve(P.mean(axis=0)).weights
        assert lam == pytest.approx(np.full(len(P), 1 / len(P)), abs=1e-9)


def test_single_candidate():
    solver = WeightSolver(GRID[:1], SCALES)
    same = solver.solve(GRID[0])
    assert not same.projected and np.array_equal(same.weights, [1.0])
    other = solver.solve(GRID[0] + [0.4, 0.0, 0.0])
    assert other.projected and other.distance == pytest.approx(1.0)  # one r scale away
    assert other.query_used == pytest.approx(GRID[0])
    assert np.array_equal(other.weights, [1.0])


def test_duplicate_points_share_the_weight():
    P = np.vstack([GRID, GRID[:1]])
    lam = WeightSolver(P, SCALES).solve(GRID[0]).weights
    assert lam[0] == pytest.approx(0.5) and lam[-1] == pytest.approx(0.5)
    assert lam[1:-1].max() == 0.0


def test_coplanar_points():
    P = GRID[GRID[:, 2] == 1.9]  # all at V = 1.9
    solver = WeightSolver(P, SCALES)
    assert solver.rank == 3
    inside = np.array([1.8, -0.9, 1.9])
    result = solver.solve(inside)
    assert not result.projected
    _check_constraints(P, result, inside)
    off = solver.solve(np.array([1.8, -0.9, 2.1]))
    assert off.projected and off.distance == pytest.approx(0.2 / 0.4)
    assert off.query_used == pytest.approx(inside)


def test_collinear_points():
    P = np.array([[1.5, -1.0, 1.9], [1.9, -1.0, 1.9], [2.3, -1.0, 1.9]])
    result = WeightSolver(P, SCALES).solve(np.array([1.6, -1.0, 1.9]))
    assert result.weights == pytest.approx([0.75, 0.25, 0.0])  # min norm with lambda >= 0


@pytest.mark.parametrize("query, match", [
    ([np.nan, -1.0, 1.9], "finite"), ([1.9, np.inf, 1.9], "finite"), ([1.9, -1.0], "shape"),
])
def test_bad_queries_raise(query, match):
    with pytest.raises(ValueError, match=match):
        WeightSolver(GRID, SCALES).solve(np.array(query))


@pytest.mark.parametrize("P, scales", [
    (np.zeros((0, 3)), SCALES), (np.zeros((4, 2)), SCALES), (np.full((4, 3), np.nan), SCALES),
    (GRID, (0.4, 0.0, 0.4)), (GRID, (0.4, 0.3)),
])
def test_bad_candidates_or_scales_raise(P, scales):
    with pytest.raises(ValueError):
        WeightSolver(P, scales)


def test_scales_define_the_projection_metric():
    # The hull is the segment V in [1.5, 2.3] at r = 1.9, beta = -1: a query beyond its end
    # projects to the end whatever the scale, but the reported distance is in scaled units.
    P = np.array([[1.9, -1.0, 1.5], [1.9, -1.0, 2.3]])
    p = np.array([1.9, -1.0, 2.7])
    assert min_norm_weights(P, p, (1, 1, 0.4)).distance == pytest.approx(1.0)
    assert min_norm_weights(P, p, MetricScales(1, 1, 0.2)).distance == pytest.approx(2.0)


def test_packaged_config_loads_and_bad_values_are_refused(tmp_path):
    config = load_datadriven_config()
    assert config.metric.as_tuple() == SCALES
    solver = WeightSolver.from_config(GRID, config)
    assert tuple(solver.scale) == SCALES and solver.hull_tol == config.weights.hull_tol
    assert config.barycenter.iterations >= 200 and config.barycenter.tol <= 1e-5
    text = Path(config.source).read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace("max_iter = 300", "max_iter = 2.5"))
    with pytest.raises(ParameterError, match="max_iter"):
        load_datadriven_config(bad)
    # The scales are the primitives' (primitive.toml [scale]), checked where they are read.
    from mjdrift.primitives.target import PRIMITIVE_FILE, load_primitive_target

    bad.write_text(PRIMITIVE_FILE.read_text().replace("beta = 0.3 ", "beta = -0.3 "))
    with pytest.raises(ParameterError, match=r"\[scale\]: every scale must be > 0"):
        load_primitive_target(bad)


# ---------------------------------------------------------------------------- locality


def _weighted_qp(P, target, cost):
    """Brute force: argmin sum(cost * lam^2), P^T lam = target, sum = 1, lam >= 0 (SLSQP)."""
    n = len(P)
    A = np.vstack([P.T, np.ones(n)])
    b = np.append(target, 1.0)
    res = minimize(lambda lam: float(np.sum(cost * lam * lam)), np.full(n, 1 / n),
                   jac=lambda lam: 2 * cost * lam, bounds=[(0, None)] * n,
                   constraints=[{"type": "eq", "fun": lambda lam: A @ lam - b,
                                 "jac": lambda lam: A}],
                   method="SLSQP", options={"ftol": 1e-15, "maxiter": 1000})
    return res.x


@pytest.mark.parametrize("locality", [0.5, 5.0])
def test_local_weights_are_the_distance_weighted_optimum(locality):
    P = _jittered_grid(5)
    solver = WeightSolver(P, SCALES, locality=locality)
    paper = WeightSolver(P, SCALES)
    rng = np.random.default_rng(6)
    for mu in rng.dirichlet(np.ones(len(P)), size=6):
        p = P.T @ mu
        result = solver.solve(p)
        _check_constraints(P, result, p)
        d2 = np.sum(((P - p) / np.asarray(SCALES)) ** 2, axis=1)
        cost = 1.0 + locality * d2
        best = _weighted_qp(P, p, cost)
        assert cost @ result.weights ** 2 <= cost @ best ** 2 + 1e-9
        # More of the weight on the near primitives than the paper's weights put there.
        assert d2 @ result.weights < d2 @ paper.solve(p).weights


def test_local_weights_of_an_outside_query_are_those_of_its_projection():
    solver = WeightSolver(GRID, SCALES, locality=2.0)
    paper = WeightSolver(GRID, SCALES)
    p = np.array([2.6, -1.0, 1.9])  # beyond the grid's r
    result, reference = solver.solve(p), paper.solve(p)
    assert result.projected and result.distance == pytest.approx(reference.distance)
    assert result.query_used == pytest.approx(reference.query_used)
    _check_constraints(GRID, result, reference.query_used)


def test_locality_zero_is_the_papers_weights_and_bad_values_are_refused(tmp_path):
    config = load_datadriven_config()
    assert config.weights.locality == 0.0
    assert WeightSolver.from_config(GRID, config).locality == 0.0
    with pytest.raises(ValueError, match="locality"):
        WeightSolver(GRID, SCALES, locality=-1.0)
    bad = tmp_path / "bad.toml"
    bad.write_text(Path(config.source).read_text().replace("locality = 0.0", "locality = nan"))
    with pytest.raises(ParameterError, match="locality"):
        load_datadriven_config(bad)
