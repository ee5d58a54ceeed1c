"""Minimum-norm convex weights (paper eqs. interp_obj-interp_norm).

Given the initial reduced states p_i = (r_i, beta_i, V_i) of n candidate primitives (rows of P)
and a query p, find

    lambda = argmin ||lambda||^2  s.t.  P^T lambda = p,  sum(lambda) = 1,  lambda >= 0.

With ``locality`` l > 0 the objective is sum_i (1 + l d_i^2) lambda_i^2 instead, d_i the scaled
distance of p_i from the query (from its projection when outside the hull): the same
constraints, weight moved towards the nearer primitives (l = 0 is the paper's objective). It
is solved as the minimum-norm problem of mu = sqrt(1 + l d^2) lambda (step 1 on the matrix
A diag(1 + l d^2)^(-1/2), factored per query), after the paper's weights have given the
target and the hull distance.

Coordinates are first centred and divided by the metric scales (rad/s, rad, m/s). The equality
constraints do not depend on that scaling, but the distance to the hull, and thus the projection
of an outside query, does.

Method (all steps certify their result; a failure raises, nothing is returned silently):

1. Least-distance programme. With A = [P^T; 1^T] and b = [p; 1], the equalities are
   eliminated once per P: lambda = lambda0 + N z, lambda0 = A^+ b (the minimum-norm solution),
   N an orthonormal basis of null(A), so ||lambda||^2 = ||lambda0||^2 + ||z||^2 and the problem
   is the LDP min ||z|| s.t. N z >= -lambda0. It is solved through the Lawson-Hanson duality
   with NNLS: u = argmin ||E u - f||, u >= 0, E = [N^T; -lambda0^T], f = (0, ..., 0, 1);
   r = E u - f, then z = -r[:-1] / r[-1] and -r[-1] = 1 / (1 + ||z||^2) (bounded away from 0),
   while r = 0 means the LDP is infeasible, i.e. p is outside the hull. The bound is relaxed by
   ``_SLACK`` so a query exactly on a face (common: the grid's faces) is not lost to round-off;
   negatives of that size are clipped and the weights renormalised. For a flat P (rank(A) < 4)
   b must also lie in the range of A, which is checked.
2. Projection (only when 1 is infeasible). The nearest hull point q = P^T mu, mu in the simplex,
   minimises ||D^T mu|| with D = P - p; substituting u = t mu (t >= 0) turns it into the NNLS
   min ||D^T u||^2 + (1^T u - 1)^2, u >= 0, whose solution gives mu = u / sum(u) exactly (no
   big-M weighting). q is unique even when mu is not; step 1 then returns the minimum-norm
   weights of q, and the result says ``projected=True`` with the scaled distance ||q - p||.

Fast path, tried before step 1 (it is what the planner's every-step predictions take): the
optimum is lambda = max(0, A^T y) for a dual y in R^4 with A lambda = b (the KKT conditions
of this strictly convex problem). For a support S, y solves (A_S A_S^T) y = b, a 4 x 4
Cholesky solve; S is consistent when {i: (A^T y)_i > 0} = S, and then lambda = max(0, A^T y)
satisfies every KKT condition: it *is* the optimum (unique), to round-off. Starting from the
previous query's support (consecutive control steps barely move the state) this is one solve
with a cached factor; a changed support is updated (a semismooth Newton step on the dual) up
to ``_FAST_ITER`` times. A result is used only when certified (consistent support of at least
4 points, Cholesky succeeded, ||A lambda - b|| <= ``_FAST_RESIDUAL_TOL``); anything else (a
query outside the hull or on a face of it, a flat P, a degenerate support) goes through steps
1-2 unchanged. Both give the optimum; they differ by round-off (the LDP's slack alone moves
its weights by ~1e-12).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import lapack
from scipy.optimize import nnls

from mjdrift.datadriven import DataDrivenConfig, MetricScales, load_datadriven_config

_SLACK = 1e-12  # lambda >= -_SLACK in the LDP: keeps boundary queries feasible under round-off
_RANK_RTOL = 1e-10  # singular values below this (relative) count as zero: coplanar/duplicates
_ZERO = 1e-10  # weights below this are set to 0 (then renormalised)
_AFFINE_TOL = 1e-9  # scaled: max distance of a query to the affine hull of a flat P
_RESIDUAL_TOL = 1e-8  # scaled: max |P^T lambda - target| accepted after cleanup
_SUM_TOL = 1e-9
_FAST_ITER = 4  # support updates of the fast path before it gives up (to the LDP)
_FAST_RESIDUAL_TOL = 1e-11  # scaled: max |A lambda - b| of a fast-path result (else the LDP)
_MIN_SUPPORT = 4  # A_S A_S^T is singular for fewer points (a face, edge or vertex query)
# Direct LAPACK calls (the scipy.linalg wrappers cost ~10x more on a 4 x 4 system), and the
# ufunc reduction behind ndarray.sum without its Python-level wrapper.
_dposv, _dpotrs = lapack.dposv, lapack.dpotrs
_add = np.add.reduce


@dataclass(frozen=True)
class WeightsResult:
    """Weights over the n candidates and how they were obtained.

    ``distance`` is the scaled distance from the query to the hull: 0 when inside, and a
    query closer than ``hull_tol`` still counts as inside (``projected=False``).
    ``query_used`` is the (r, beta, V) the weights reproduce: the query itself when inside,
    its projection onto the hull when ``projected``.
    """

    weights: np.ndarray  # (n,), >= 0, sums to 1
    projected: bool
    distance: float  # scaled units (see MetricScales)
    query_used: np.ndarray  # (3,) rad/s, rad, m/s


class WeightSolver:
    """Minimum-norm convex weights over fixed candidate initial states ``P`` (n x 3: r rad/s,
    beta rad, V m/s). Everything that depends only on P is computed here, once."""

    def __init__(self, P, scales: MetricScales | tuple[float, float, float],
                 hull_tol: float = 1e-9, locality: float = 0.0):
        P = np.asarray(P, dtype=float)
        if P.ndim != 2 or P.shape[1] != 3 or P.shape[0] < 1:
            raise ValueError(f"P must have shape (n >= 1, 3) of (r, beta, V), got {P.shape}")
        if not np.all(np.isfinite(P)):
            raise ValueError("P contains NaN or inf")
        scale = np.asarray(scales.as_tuple() if isinstance(scales, MetricScales) else scales,
                           dtype=float)
        if scale.shape != (3,) or not np.all(np.isfinite(scale)) or np.any(scale <= 0):
            raise ValueError(f"scales must be 3 positive finite numbers, got {scales!r}")
        if not (math.isfinite(hull_tol) and hull_tol > 0):
            raise ValueError(f"hull_tol must be positive, got {hull_tol!r}")
        if not (math.isfinite(locality) and locality >= 0):
            raise ValueError(f"locality must be a number >= 0, got {locality!r}")
        self.locality = float(locality)
        self.points = P.copy()
        self.scale = scale
        self.hull_tol = float(hull_tol)
        n = P.shape[0]
        self.n = n
        # Centring keeps A well conditioned when the states sit far from the origin.
        self._center = P.mean(axis=0)
        self._Ps = (P - self._center) / scale  # (n, 3) scaled
        A = np.vstack([self._Ps.T, np.ones(n)])  # (4, n)
        self._A = A
        U, s, Vt = np.linalg.svd(A, full_matrices=True)
        rank = int(np.sum(s > _RANK_RTOL * s[0]))
        self.rank = rank  # affine dimension of the hull + 1
        self._pinv = (Vt[:rank].T / s[:rank]) @ U[:, :rank].T  # (n, 4)
        self._null = np.ascontiguousarray(Vt[rank:].T)  # (n, n - rank), orthonormal columns
        k = n - rank
        self._ldp_E = np.empty((k + 1, n))
        self._ldp_E[:k] = self._null.T
        self._ldp_f = np.zeros(k + 1)
        self._ldp_f[k] = 1.0
        self._proj_E = np.empty((4, n))
        self._proj_E[3] = 1.0
        self._proj_f = np.array([0.0, 0.0, 0.0, 1.0])
        # [scaled p; 1] = affine @ p + offset
        self._affine = np.vstack([np.diag(1.0 / scale), np.zeros((1, 3))])
        self._offset = np.append(-self._center / scale, 1.0)
        self._affine_rows = tuple((float(self._affine[i, i]), float(self._offset[i]))
                                  for i in range(3))
        # Fast path (module docstring): only for a full-rank A with a non-trivial null space.
        self._fast = rank == 4 and k > 0
        self._At = np.ascontiguousarray(A.T)  # (n, 4)
        self._all = np.ones(n, dtype=bool)
        # Warm start: the support of the last inside-the-hull solution (all points when that
        # one had fewer than _MIN_SUPPORT) with its key, and the Cholesky factor of A_S A_S^T
        # for the support it was last computed for.
        self._set_support(self._all)
        self._factor_key: bytes | None = None
        self._factor: np.ndarray | None = None
        self._outside = False  # the last query was outside the hull (projected)

    @classmethod
    def from_config(cls, P, config: DataDrivenConfig | None = None) -> WeightSolver:
        """Solver with the metric scales, hull tolerance and locality of ``datadriven.toml``."""
        config = config if config is not None else load_datadriven_config()
        return cls(P, config.metric, config.weights.hull_tol, config.weights.locality)

    # -- public ------------------------------------------------------------------------------

    def scaled(self, p) -> np.ndarray:
        """(r, beta, V) -> the solver's centred, scaled coordinates (dimensionless)."""
        return (np.asarray(p, dtype=float) - self._center) / self.scale

    def solve(self, p) -> WeightsResult:
        """Minimum-norm convex weights of query ``p`` = (r rad/s, beta rad, V m/s); projects
        ``p`` onto the hull first when it is outside (``projected=True``); with ``locality``
        the distance-weighted ones of the same target (module docstring)."""
        result = self._solve_min_norm(p)
        if self.locality == 0.0:
            return result
        target = np.append(self.scaled(result.query_used), 1.0)
        lam = self._local(target)
        if lam is None:  # the target is in the hull by construction: a numerical failure
            raise RuntimeError(f"distance-weighted weights failed for {result.query_used}")
        return self._result(lam, target, result.distance, np.asarray(p, dtype=float))

    def _solve_min_norm(self, p) -> WeightsResult:
        """The paper's minimum-norm weights (``solve`` with locality 0)."""
        p = np.asarray(p, dtype=float)
        if p.shape != (3,):
            raise ValueError(f"query must be (r, beta, V) of shape (3,), got shape {p.shape}")
        # [scaled p; 1] = affine @ p + offset, written out on floats (the same two roundings
        # per entry as the matrix product, whose off-diagonal terms are exact zeros).
        p0, p1, p2 = p.tolist()
        isfinite = math.isfinite
        if not (isfinite(p0) and isfinite(p1) and isfinite(p2)):
            raise ValueError(f"query (r, beta, V) must be finite, got {p.tolist()}")
        (i0, o0), (i1, o1), (i2, o2) = self._affine_rows
        b = np.array((p0 * i0 + o0, p1 * i1 + o1, p2 * i2 + o2, 1.0))
        if self.n == 1:
            target = self._A[:, 0]
            return self._result(np.ones(1), target, float(np.linalg.norm(target - b)), p)
        if self._fast:
            # After a query outside the hull, where the support iteration cannot converge,
            # try only the warm start: the next query is likely outside too.
            lam = self._min_norm_fast(b, 1 if self._outside else _FAST_ITER)
            if lam is not None:
                self._outside = False
                # Certified by the fast path, more tightly than _result checks: weights >= 0
                # by construction, |A lambda - b| <= _FAST_RESIDUAL_TOL.
                return WeightsResult(lam, False, 0.0, p.copy())
        lam = self._min_norm(b)
        if lam is not None:
            if self._fast:
                self._set_support(lam > 0.0)  # the next query (nearby) starts from here
                self._outside = False
            return self._result(lam, b, 0.0, p)
        self._outside = True
        q, distance = self._project(b)
        lam = self._min_norm(q)
        if lam is None:  # q is in the hull by construction: this is a numerical failure
            raise RuntimeError(
                f"min-norm weights failed for the projection of {p.tolist()} "
                f"(scaled distance {distance:.3g}); P may be badly conditioned"
            )
        return self._result(lam, q, distance, p)

    # -- steps -------------------------------------------------------------------------------
    # Written with few, whole-array numpy calls: at n = 27 the per-call overhead of numpy, not
    # the arithmetic, is what a solve costs.

    def _min_norm(self, b: np.ndarray) -> np.ndarray | None:
        """Minimum-norm lambda >= 0 with A lambda = b, or None if there is none (LDP)."""
        lam = _least_norm(self._A, self._pinv, self._null, self.rank, self._ldp_E,
                          self._ldp_f, b)
        return None if lam is None else _cleaned(lam)

    def _local(self, b: np.ndarray) -> np.ndarray | None:
        """The distance-weighted weights of scaled target ``b`` = [q; 1] (module docstring),
        or None if step 1 finds none."""
        root = np.sqrt(1.0 + self.locality * _add((self._Ps - b[:3]) ** 2, axis=1))
        A = self._A / root  # columns scaled: A lambda = (A / root) mu with mu = root lambda
        U, sv, Vt = np.linalg.svd(A, full_matrices=True)
        rank = int(np.sum(sv > _RANK_RTOL * sv[0]))
        pinv = (Vt[:rank].T / sv[:rank]) @ U[:, :rank].T
        null = np.ascontiguousarray(Vt[rank:].T)
        k = null.shape[1]
        E = np.empty((k + 1, self.n))
        E[:k] = null.T
        f = np.zeros(k + 1)
        f[k] = 1.0
        mu = _least_norm(A, pinv, null, rank, E, f, b)
        return None if mu is None else _cleaned(mu / root)

    def _set_support(self, support: np.ndarray) -> None:
        """Start the next fast solve from ``support`` (a mask over the points), or from all
        points (the unconstrained minimum-norm solution) when it has fewer than
        _MIN_SUPPORT."""
        if np.count_nonzero(support) < _MIN_SUPPORT:
            support = self._all
        self._support, self._support_key = support, support.tobytes()

    def _min_norm_fast(self, b: np.ndarray, iterations: int = _FAST_ITER) -> np.ndarray | None:
        """The KKT active-set solution of the module docstring after at most ``iterations``
        support updates, or None when it cannot be certified (the caller then solves the
        LDP)."""
        A, At = self._A, self._At
        support, key = self._support, self._support_key
        for _ in range(iterations):
            if key == self._factor_key:
                y, info = _dpotrs(self._factor, b)
            else:
                if np.count_nonzero(support) < _MIN_SUPPORT:
                    return None
                As = A[:, support]
                factor, y, info = _dposv(As @ As.T, b)
                if info == 0:
                    self._factor_key, self._factor = key, factor
            if info != 0:  # not positive definite: a degenerate support
                return None
            g = At @ y
            new = g > 0.0
            new_key = new.tobytes()
            if new_key == key:
                break
            support, key = new, new_key
        else:
            return None
        # max(0, A^T y), and the LDP path's clean-up of round-off-level weights, at once.
        g[g < _ZERO] = 0.0
        g /= _add(g)
        # The residual A lambda - b, subtracted on floats (the same roundings as numpy's).
        a0, a1, a2, a3 = (A @ g).tolist()
        b0, b1, b2, b3 = b.tolist()
        tol = _FAST_RESIDUAL_TOL
        if not (abs(a0 - b0) <= tol and abs(a1 - b1) <= tol and abs(a2 - b2) <= tol
                and abs(a3 - b3) <= tol):
            return None  # ill-conditioned support (or NaN): leave it to the LDP
        # A support reached here had a factor, so it has at least _MIN_SUPPORT points.
        self._support, self._support_key = support, key
        return g

    def _project(self, b: np.ndarray) -> tuple[np.ndarray, float]:
        """Nearest hull point ([q; 1], scaled) to scaled query ``b`` = [p; 1], and ||q - p||."""
        E = self._proj_E
        E[:3] = self._A[:3] - b[:3, None]
        u, _ = nnls(E, self._proj_f)
        total = u.sum()
        if not total > 0:  # u = 0 has residual 1, never the minimum: numerical failure
            raise RuntimeError("hull projection failed (NNLS returned zero weights)")
        q = self._A @ (u / total)
        return q, float(np.linalg.norm(q[:3] - b[:3]))

    def _result(self, lam: np.ndarray, target: np.ndarray, distance: float,
                p: np.ndarray) -> WeightsResult:
        """Check ``lam`` against its scaled target [q; 1] and package it. Explicit checks, not
        ``assert``, which ``python -O`` would strip."""
        residual = self._A @ lam - target  # rows: point (3), sum - 1
        r0, r1, r2, r3 = residual.tolist()
        tol = _RESIDUAL_TOL
        # Comparisons written so that NaN fails them.
        if not (np.minimum.reduce(lam) >= 0.0 and abs(r3) <= _SUM_TOL and abs(r0) <= tol
                and abs(r1) <= tol and abs(r2) <= tol):
            raise RuntimeError(
                f"invalid weights for query {p.tolist()}: min {lam.min():.3g}, sum - 1 "
                f"{residual[3]:.3g}, point residual {np.abs(residual[:3]).max():.3g} (scaled)"
            )
        projected = distance > self.hull_tol
        used = self._center + target[:3] * self.scale if projected else p.copy()
        return WeightsResult(weights=lam, projected=projected, distance=distance,
                             query_used=used)


def _cleaned(lam: np.ndarray) -> np.ndarray:
    """Weights with their round-off-level entries set to 0, renormalised: those are zeros of
    the exact solution, so a vertex query gives exactly (1, 0, ...). Shifts P^T lambda by
    < n * _ZERO * max|P| (scaled)."""
    lam[lam < _ZERO] = 0.0
    return lam / lam.sum()


def _least_norm(A: np.ndarray, pinv: np.ndarray, null: np.ndarray, rank: int, E: np.ndarray,
                f: np.ndarray, b: np.ndarray) -> np.ndarray | None:
    """Minimum-norm x >= 0 with A x = b by step 1 of the module docstring (``pinv`` and
    ``null`` of A, ``E`` the LDP matrix with null^T in its first rows, ``f`` = (0, ..., 1)),
    before the round-off clean-up; None when there is none."""
    x0 = pinv @ b
    # A flat A: the pseudo-inverse silently drops the part of b outside its range, so check
    # that b is in it.
    if rank < 4 and np.abs(A @ x0 - b).max() > _AFFINE_TOL:
        return None
    k = null.shape[1]
    if k == 0:  # affinely independent points: the solution is unique
        x = x0
    else:
        E[k] = -_SLACK - x0
        u, _ = nnls(E, f)
        r = E @ u - f
        # -r[-1] = 1 / (1 + ||z||^2) when feasible, and ||z|| <= ~1 for convex weights,
        # so a tiny value can only mean an infeasible LDP (NNLS residual zero).
        if -r[k] < 1e-6:
            return None
        x = x0 + null @ (r[:k] / -r[k])
    if x.min() < -1e3 * _SLACK:  # far beyond the slack: infeasible (k = 0) or broken
        return None
    return x


def min_norm_weights(P, p, scales: MetricScales | tuple[float, float, float],
                     hull_tol: float = 1e-9) -> WeightsResult:
    """One-off :meth:`WeightSolver.solve` (build a :class:`WeightSolver` to solve many)."""
    return WeightSolver(P, scales, hull_tol).solve(p)
