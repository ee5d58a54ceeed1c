"""The drift estimator's filter algebra in numpy: the readable reference of the numba kernels
(:mod:`mjdrift.control.ekf_kernels`, which the estimator runs and which agree with these bit
for bit, tested).

Units and shapes as in :mod:`mjdrift.control.estimator`: X the filter state (N,), P its
covariance (N, N); SI units.
"""

from __future__ import annotations

import numpy as np


def predict(out: np.ndarray, X: np.ndarray, P: np.ndarray, h: float, qi: np.ndarray,
            qj: np.ndarray, qv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(X, P) propagated ``h`` s: ``out`` the model step's output (X_next, then the Jacobian
    column-major), non-finite anywhere: constant velocity for this step (outside the model's
    reach); the process noise's entries ``qv`` added at (``qi``, ``qj``)."""
    n = X.shape[0]
    if np.isfinite(out).all():
        Xn = out[:n].copy()
        A = out[n:].reshape(n, n, order="F")  # CasADi stores column-major
    else:
        A = np.eye(n)
        A[0, 3] = A[1, 4] = A[2, 5] = h
        Xn = A @ X
    Pn = A @ P @ A.T
    Pn[qi, qj] += qv
    return Xn, Pn


def correct_pose(X: np.ndarray, P: np.ndarray, innovation: np.ndarray, R: np.ndarray,
                 r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(X, P) corrected by a pose of ``innovation`` (3,), H = [I 0], ``R`` its covariance
    (3x3), ``r`` its diagonal."""
    Pc = P[:, :3]
    K = Pc @ inverse3(Pc[:3] + R)  # P H' S^-1
    # Joseph form (I - K H) P (I - K H)' + K R K', with H = [I 0] written out: P stays
    # symmetric positive definite even with the tiny floor R of a noise-free capture.
    M = P - K @ Pc.T
    return X + K @ innovation, sym(M - M[:, :3] @ K.T + (K * r) @ K.T)


def scalar_update(X: np.ndarray, P: np.ndarray, i: int, innovation: float, r: float
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(X, P) corrected by a measurement of state ``i`` with ``innovation`` and variance ``r``.

    Joseph form (I - K e_i') P (I - K e_i')' + r K K', expanded: P stays symmetric positive
    definite even with the tiny floor r of a noise-free capture."""
    Pi = P[:, i].copy()
    s = Pi[i] + r
    K = Pi / s
    KPi = np.outer(K, Pi)
    return X + K * innovation, P - KPi - KPi.T + s * np.outer(K, K)


def sym(P: np.ndarray) -> np.ndarray:
    """The symmetric part of ``P``."""
    return 0.5 * (P + P.T)


def inverse3(S: np.ndarray) -> np.ndarray:
    """The inverse of the 3x3 matrix S by cofactors (plain floats: a numpy solve on 3x3 costs
    ten times as much)."""
    (a, b, c), (d, e, f), (g, h, i) = S.tolist()
    A, B, C = e * i - f * h, f * g - d * i, d * h - e * g
    det = a * A + b * B + c * C
    return np.array(((A, c * h - b * i, b * f - c * e),
                     (B, a * i - c * g, c * d - a * f),
                     (C, b * g - a * h, a * e - b * d))) / det

