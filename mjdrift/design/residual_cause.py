"""What the design model's equation error is made of: the residual of the yaw acceleration
against chassis signals MuJoCo logs beside the identification runs (diagnostics, not the fit).

The residual of :mod:`mjdrift.design.identification` is prefiltered (Savitzky-Golay); every
signal here gets the same filter (:meth:`TransientData.prefiltered`), so both sides see the
same pass band.
Bands are split per run by FFT over its valid samples, as ``residual_bands`` splits 1 - R^2.
Units: SI; frequencies in Hz; signals are arrays (N,) or (N, k) aligned with a
:class:`~mjdrift.design.identification.TransientData`'s samples.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
from scipy.signal import bilinear, csd, lfilter, lfilter_zi, welch

from mjdrift.design import bicycle as bk
from mjdrift.design.identification import TransientData, is_fit_run, prefilter

__all__ = [
    "stack_extra",
    "band_limited",
    "explained_share",
    "coherence",
    "rdot_with_loads",
    "body_acceleration",
    "second_order_lag",
    "transfer_loads",
    "raw_content_above",
    "as_columns",
]


def stack_extra(results: Iterable[dict[str, Any]], key: str, window: int) -> np.ndarray:
    """``result[key]`` (N_run, k) of the transient runs, stacked in the order and with the
    same rule as :func:`~mjdrift.design.identification.transient_data` (equilibria and runs
    shorter than three filter windows left out), so row i belongs to that data's sample i."""
    parts = [np.asarray(res[key], float) for res in results if is_fit_run(res, window)]
    if not parts:
        return np.zeros((0, 0))
    return np.concatenate(parts)


def band_limited(x: np.ndarray, data: TransientData, lo: float, hi: float) -> np.ndarray:
    """``x`` (N,) or (N, k) on ``data``'s valid samples, keeping only the frequencies in
    [lo, hi) Hz of each run (FFT mask over the run's valid samples, mean removed with the
    zero frequency when lo > 0).  Returns the valid samples only, in order."""
    x = np.asarray(x, float)
    parts = []
    for a, b in data.segments:
        seg = x[a:b][data.valid[a:b]]
        if len(seg) == 0:
            continue
        spec = np.fft.rfft(seg, axis=0)
        freq = np.fft.rfftfreq(len(seg), data.dt)
        keep = (freq >= lo) & (freq < hi)
        spec[~keep] = 0.0
        parts.append(np.fft.irfft(spec, n=len(seg), axis=0))
    return np.concatenate(parts) if parts else np.zeros((0,) + x.shape[1:])


def explained_share(y_fit: np.ndarray, X_fit: np.ndarray, y_eval: np.ndarray,
                    X_eval: np.ndarray) -> tuple[float, np.ndarray]:
    """(1 - |y_eval - X_eval c|^2 / |y_eval|^2, c) with c the least-squares coefficients of
    y_fit on X_fit (no intercept: band-limited signals have zero mean).  The share of the
    evaluation signal's energy that the regressors, fitted elsewhere, explain."""
    X_fit = np.asarray(X_fit, float).reshape(len(y_fit), -1)
    X_eval = np.asarray(X_eval, float).reshape(len(y_eval), -1)
    c, *_ = np.linalg.lstsq(X_fit, y_fit, rcond=None)
    e = y_eval - X_eval @ c
    return float(1.0 - (e @ e) / (y_eval @ y_eval)), c


def coherence(y: np.ndarray, x: np.ndarray, data: TransientData, nperseg: int = 64
              ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """(frequencies Hz, magnitude-squared coherence) between ``y`` and ``x`` (N,), Welch
    spectra summed over ``data``'s runs (valid samples; runs shorter than ``nperseg`` left
    out), weighted by run length."""
    fs = 1.0 / data.dt
    pyy = pxx = pxy = 0.0
    freq = np.fft.rfftfreq(nperseg, data.dt)
    for a, b in data.segments:
        m = data.valid[a:b]
        ys, xs = y[a:b][m], x[a:b][m]
        if len(ys) < nperseg:
            continue
        w = len(ys)
        freq, p1 = welch(ys, fs, nperseg=nperseg)
        _, p2 = welch(xs, fs, nperseg=nperseg)
        _, p12 = csd(ys, xs, fs, nperseg=nperseg)
        pyy, pxx, pxy = pyy + w * p1, pxx + w * p2, pxy + w * p12
    with np.errstate(invalid="ignore", divide="ignore"):
        coh = np.abs(pxy) ** 2 / (pyy * pxx)
    return freq, np.nan_to_num(np.asarray(coh, float))


def rdot_with_loads(state: np.ndarray, inputs: np.ndarray, fz: np.ndarray,
                    p: bk.BicycleParams) -> np.ndarray:
    """Yaw acceleration (rad/s^2) of the double-track model ``p`` with the normal loads
    ``fz`` (N, 4: FL, FR, RL, RR, N) given instead of its quasi-static ones: the tyre forces
    per newton of load at (state, inputs) times the given loads, their moment about the CoM
    over the yaw inertia.  What the model would predict if it knew the wheel loads."""
    if p.single_track:
        raise ValueError("rdot_with_loads needs a double-track model (track > 0)")
    r, beta, v = (state[:, i] for i in range(3))
    w = bk._double_track(bk._NUMPY, v * np.cos(beta), v * np.sin(beta), r, inputs[:, 0],
                         inputs[:, 1], p)
    mz = sum(w.px[i] * w.uy[i] * fz[:, i] - w.py[i] * w.ux[i] * fz[:, i] for i in range(4))
    return mz / p.yaw_inertia


def as_columns(signals: Sequence[np.ndarray]) -> np.ndarray:
    """Signals (N,) each side by side as (N, k)."""
    return np.column_stack([np.asarray(s, float) for s in signals])


def body_acceleration(state: np.ndarray, deriv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """CoM acceleration (ax, ay) (m/s^2) along the body x (forward) and y (left) axes from
    the reduced state (r, beta, V) and its derivative: the velocity turns at beta-dot + r."""
    r, beta, v = state[:, 0], state[:, 1], state[:, 2]
    turn = v * (deriv[:, 1] + r)
    return (deriv[:, 2] * np.cos(beta) - turn * np.sin(beta),
            deriv[:, 2] * np.sin(beta) + turn * np.cos(beta))


def second_order_lag(x: np.ndarray, data: TransientData, wn: float, zeta: float) -> np.ndarray:
    """``x`` (N,) through wn^2 / (s^2 + 2 zeta wn s + wn^2) (``wn`` rad/s), run by run
    (bilinear transform at ``data.dt``), each run starting at rest at its first value."""
    bz, az = bilinear([wn * wn], [1.0, 2.0 * zeta * wn, wn * wn], fs=1.0 / data.dt)
    out = np.empty_like(np.asarray(x, float))
    zi = lfilter_zi(bz, az)
    for a, b in data.segments:
        out[a:b], _ = lfilter(bz, az, x[a:b], zi=zi * x[a])
    return out


def transfer_loads(ax: np.ndarray, ay: np.ndarray, p: bk.BicycleParams) -> np.ndarray:
    """Wheel loads (N, 4: FL, FR, RL, RR; N) of the double-track model's load transfer for
    the body-frame CoM acceleration (ax, ay) (m/s^2) given, not solved for: the front unloads
    by m ax h / L, the left side by m ay h / track, half on each wheel."""
    fz0, kx, ky = bk.load_transfer(p)
    fx, fy = p.mass * np.asarray(ax, float), p.mass * np.asarray(ay, float)
    return np.column_stack([fz0[i] + kx[i] * fx + ky[i] * fy for i in range(4)])


def raw_content_above(r: np.ndarray, data: TransientData, cutoff: float) -> np.ndarray:
    """The part of ``data``'s prefiltered yaw acceleration (N,) (rad/s^2) that comes from
    raw yaw-acceleration content at or above ``cutoff`` Hz: per run, the sample-to-sample
    yaw-rate increments ``r`` (N,) (rad/s) keep only those frequencies, are summed back into a
    yaw rate and differentiated by the prefilter.  What leaks through the prefilter's
    transition band and side lobes."""
    out = np.zeros(len(r))
    for a, b in data.segments:
        acc = np.diff(r[a:b]) / data.dt
        spec = np.fft.rfft(acc)
        spec[np.fft.rfftfreq(len(acc), data.dt) < cutoff] = 0.0
        part = np.concatenate([[0.0], np.cumsum(np.fft.irfft(spec, n=len(acc))) * data.dt])
        out[a:b] = prefilter(part, data.window, data.order, 1, data.dt)
    return out
