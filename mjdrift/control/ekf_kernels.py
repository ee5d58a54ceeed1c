"""The drift estimator's filter algebra (:mod:`mjdrift.control.estimator`) as numba kernels.

Each kernel does what its numpy reference (:mod:`mjdrift.control.ekf_reference`) does, in the
same operations and order: its products of matrices are BLAS calls as numpy's ``@`` makes them, its
element-wise work is written in the reference's order. So the two agree bit for bit (the tests
check it on random states). What the kernels save is the numpy call overhead on small
matrices: a prediction's algebra takes ~13 us in numpy (three products, an indexed add, a
copy, a reshape) and ~3 us here, a pose correction ~20 us and ~4 us.

Units and shapes as in the estimator: X the filter state (N,), P its covariance (N, N).
numba compiles the kernels at their first call (cached on disk, ``cache=True``): importing this
module compiles nothing, and :func:`warm_up` (the estimator's constructor calls it) makes that
first call outside the control loop.
"""

from __future__ import annotations

import functools
import math

import numpy as np
from numba import njit


@njit(cache=True)
def predict(out, X, P, h, qi, qj, qv):  # pragma: no cover - numba
    """(X, P) propagated ``h`` s: ``out`` the model step's output (X_next, then the Jacobian
    column-major), non-finite anywhere: constant velocity for this step; the process noise's
    entries ``qv`` added at (``qi``, ``qj``)."""
    n = X.shape[0]
    finite = True
    for k in range(out.shape[0]):
        if not math.isfinite(out[k]):
            finite = False
            break
    if finite:
        Xn = out[:n].copy()
        A = out[n:].reshape((n, n)).T  # CasADi stores column-major: a Fortran-order view
    else:
        A = np.eye(n).T  # Fortran order, as the model's
        A[0, 3] = h
        A[1, 4] = h
        A[2, 5] = h
        Xn = A @ X
    Pn = (A @ P) @ A.T
    for k in range(qi.shape[0]):
        Pn[qi[k], qj[k]] += qv[k]
    return Xn, Pn


@njit(cache=True)
def correct_pose(X, P, innovation, R, r):  # pragma: no cover - numba
    """(X, P) corrected by a pose of ``innovation`` (3,), H = [I 0], ``R`` its covariance
    (3x3), ``r`` its diagonal; Joseph form with H written out."""
    n = X.shape[0]
    Pc = np.ascontiguousarray(P[:, :3])
    S = Pc[:3] + R
    Sinv = _inverse3(S)
    K = Pc @ Sinv  # P H' S^-1
    M = P - K @ Pc.T
    Mc = np.ascontiguousarray(M[:, :3])
    Kr = np.empty_like(K)
    for a in range(n):
        for b in range(3):
            Kr[a, b] = K[a, b] * r[b]
    Pn = M - Mc @ K.T + Kr @ K.T
    return X + K @ innovation, _sym(Pn)


@njit(cache=True)
def scalar_update(X, P, i, innovation, r):  # pragma: no cover - numba
    """(X, P) corrected by a measurement of state ``i`` (``innovation``, variance ``r``);
    Joseph form, expanded."""
    n = X.shape[0]
    Pi = P[:, i].copy()
    s = Pi[i] + r
    K = Pi / s
    Pn = np.empty_like(P)
    for a in range(n):
        for b in range(n):
            Pn[a, b] = P[a, b] - K[a] * Pi[b] - K[b] * Pi[a] + s * (K[a] * K[b])
    return X + K * innovation, Pn


@njit(cache=True)
def _sym(P):  # pragma: no cover - numba
    n = P.shape[0]
    out = np.empty_like(P)
    for a in range(n):
        for b in range(n):
            out[a, b] = 0.5 * (P[a, b] + P[b, a])
    return out


@njit(cache=True)
def _inverse3(S):  # pragma: no cover - numba
    """:func:`mjdrift.control.ekf_reference.inverse3`, term for term."""
    a, b, c = S[0, 0], S[0, 1], S[0, 2]
    d, e, f = S[1, 0], S[1, 1], S[1, 2]
    g, h, i = S[2, 0], S[2, 1], S[2, 2]
    A, B, C = e * i - f * h, f * g - d * i, d * h - e * g
    det = a * A + b * B + c * C
    out = np.empty((3, 3))
    out[0, 0], out[0, 1], out[0, 2] = A / det, (c * h - b * i) / det, (b * f - c * e) / det
    out[1, 0], out[1, 1], out[1, 2] = B / det, (a * i - c * g) / det, (c * d - a * f) / det
    out[2, 0], out[2, 1], out[2, 2] = C / det, (b * g - a * h) / det, (a * e - b * d) / det
    return out


@functools.cache
def warm_up() -> None:
    """Compile every kernel for the estimator's argument types, or load it from numba's cache,
    once per process: a first call inside the control loop would make its step take ~30 ms
    (loading) or ~5 s (compiling, the first run on a machine)."""
    X, P, out, index = np.zeros(3), np.eye(3), np.zeros(12), np.zeros(1, dtype=np.int64)
    predict(out, X, P, 0.01, index, index, np.zeros(1))
    correct_pose(X, P, np.zeros(3), np.eye(3), np.ones(3))
    scalar_update(X, P, 2, np.float64(0.0), 1.0)
