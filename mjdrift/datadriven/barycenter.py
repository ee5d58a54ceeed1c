"""Weighted average of primitives (paper Definition 2, eq. barycenter).

For primitives P_1..P_n and convex weights lambda:

- T_bar = round(sum lambda_i T_i) samples; dx_b, dy_b, dpsi are averaged linearly (m, m, rad);
- tau_bar = argmin_Z sum lambda_i sdtw_gamma(Z, tau_i), the lambda-weighted soft-DTW barycenter
  (:func:`softdtw_average`, via ``tslearn.barycenters.softdtw_barycenter``), or, as a fast
  fallback and for comparison, the lambda-average of the trajectories linearly resampled to
  T_bar (:func:`linear_average`).

Soft-DTW is not scale invariant, so the channels (r rad/s, beta rad, V m/s, omega rad/s,
delta rad) are standardised with a :class:`ChannelScaler` fitted once on the whole library
(not per call: the barycenter must not depend on which primitives happen to be averaged),
and the result is un-scaled. ``gamma`` is therefore in squared standardised units.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mjdrift.datadriven import BarycenterParams, load_datadriven_config
from mjdrift.primitives.primitive import COLUMNS, Primitive

with warnings.catch_warnings():
    # tslearn warns at import that h5py (its HDF5 model I/O, unused here) is missing.
    warnings.filterwarnings("ignore", message="h5py not installed")
    from tslearn.barycenters import softdtw_barycenter

_SUM_TOL = 1e-9


@dataclass(frozen=True)
class ChannelScaler:
    """Per-channel mean and standard deviation of (r, beta, V, omega, delta) over a library
    (units of each channel: rad/s, rad, m/s, rad/s, rad)."""

    mean: np.ndarray  # (5,)
    std: np.ndarray  # (5,), > 0

    def __post_init__(self):
        mean = np.asarray(self.mean, dtype=float)
        std = np.asarray(self.std, dtype=float)
        n = len(COLUMNS)
        if mean.shape != (n,) or std.shape != (n,):
            raise ValueError(f"mean and std must have shape ({n},)")
        if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(std)) and np.all(std > 0)):
            raise ValueError("mean must be finite and std finite and > 0")
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "std", std)

    @classmethod
    def fit(cls, primitives: Sequence[Primitive]) -> ChannelScaler:
        """Mean/std of every channel over all samples of ``primitives``. Fit one direction's
        library: mirrored primitives flip r, beta and delta and would blur the scales."""
        primitives = list(primitives)
        if not primitives:
            raise ValueError("cannot fit a ChannelScaler on no primitives")
        samples = np.concatenate([p.tau for p in primitives], axis=0)
        std = samples.std(axis=0)
        # A constant channel carries no shape to align: leave it unscaled instead of dividing
        # by zero.
        std = np.where(std > 1e-9 * (1.0 + np.abs(samples).max(axis=0)), std, 1.0)
        return cls(samples.mean(axis=0), std)

    def transform(self, tau: np.ndarray) -> np.ndarray:
        """Physical (T, 5) -> standardised (T, 5)."""
        return (np.asarray(tau, dtype=float) - self.mean) / self.std

    def inverse(self, z: np.ndarray) -> np.ndarray:
        """Standardised (T, 5) -> physical (T, 5)."""
        return np.asarray(z, dtype=float) * self.std + self.mean

    def to_dict(self) -> dict:
        """JSON-ready form (for a lookup table file)."""
        return {"columns": list(COLUMNS), "mean": self.mean.tolist(), "std": self.std.tolist()}

    @classmethod
    def from_dict(cls, data: dict) -> ChannelScaler:
        if list(data.get("columns", COLUMNS)) != list(COLUMNS):
            raise ValueError(f"scaler columns {data.get('columns')} are not {list(COLUMNS)}")
        return cls(np.asarray(data["mean"]), np.asarray(data["std"]))


def resample(tau: np.ndarray, T: int) -> np.ndarray:
    """Linear time warp of ``tau`` (T0, c) onto ``T`` samples spanning the same start and end
    (first and last samples are kept exactly)."""
    tau = np.asarray(tau, dtype=float)
    if T < 2:
        raise ValueError(f"cannot resample to {T} samples (need >= 2)")
    if tau.shape[0] == T:
        return tau.copy()
    s_old = np.linspace(0.0, 1.0, tau.shape[0])
    s_new = np.linspace(0.0, 1.0, T)
    return np.stack([np.interp(s_new, s_old, tau[:, j]) for j in range(tau.shape[1])], axis=1)


def linear_average(primitives: Sequence[Primitive], weights, *,
                   grid_point: tuple[float, float, float] | None = None) -> Primitive:
    """Definition 2 with a linear time warp: every trajectory resampled to T_bar, then
    lambda-averaged. Milliseconds cheaper than soft-DTW, but misaligned features blur."""
    prims, lam = _check_inputs(primitives, weights)
    T_bar, linear = _linear_part(prims, lam)
    tau = sum(w * resample(p.tau, T_bar) for p, w in zip(prims, lam, strict=True) if w > 0)
    return _make(prims, lam, tau, linear, grid_point, {"method": "linear"})


def softdtw_average(primitives: Sequence[Primitive], weights, scaler: ChannelScaler,
                    params: BarycenterParams | None = None, *, init: np.ndarray | None = None,
                    grid_point: tuple[float, float, float] | None = None) -> Primitive:
    """Definition 2: the lambda-weighted soft-DTW barycenter of the trajectories (T_bar
    samples), with T, dx_b, dy_b, dpsi averaged linearly over all the weights.

    ``weights`` must have one entry per primitive, be >= 0 and sum to 1 (ValueError
    otherwise). Primitives with weight below ``params.min_weight`` are left out of the
    barycenter (the others renormalised); if only one is left its trajectory is returned
    (resampled to T_bar if needed). ``init`` (physical units, any length, resampled to T_bar)
    starts the optimiser, e.g. from the nearest lookup-table entry; default: the
    lambda-weighted mean of the trajectories resampled to T_bar. ``grid_point`` defaults to
    the lambda-weighted initial state. ``params`` defaults to ``datadriven.toml``.
    """
    prims, lam = _check_inputs(primitives, weights)
    if params is None:
        params = load_datadriven_config().barycenter
    T_bar, linear = _linear_part(prims, lam)
    keep = lam >= params.min_weight
    keep[int(np.argmax(lam))] = True  # min_weight < 0.5 is validated, but never keep none
    active = np.flatnonzero(keep)
    lam_active = lam[active] / lam[active].sum()
    info = {
        "method": "softdtw", "gamma": params.gamma, "tol": params.tol,
        "max_iter": params.iterations, "active": active.tolist(),
    }
    if active.size == 1:
        # The barycenter of one series is that series; soft-DTW would only add its smoothing
        # bias (and cost).
        tau = resample(prims[active[0]].tau, T_bar)
        info["init"] = "single"
        return _make(prims, lam, tau, linear, grid_point, info)
    X = [scaler.transform(prims[i].tau) for i in active]
    if init is None:
        z0 = sum(w * resample(x, T_bar) for x, w in zip(X, lam_active, strict=True))
        info["init"] = "resampled_mean"
    else:
        init = np.asarray(init, dtype=float)
        if init.ndim != 2 or init.shape[1] != len(COLUMNS) or not np.all(np.isfinite(init)):
            raise ValueError(f"init must be a finite (T, {len(COLUMNS)}) array, "
                             f"got shape {init.shape}")
        z0 = resample(scaler.transform(init), T_bar)
        info["init"] = "given"
    # tslearn replaces a weights vector of the wrong length by uniform weights without a word.
    if lam_active.shape != (len(X),):
        raise AssertionError("internal: weights and series out of step")
    z = softdtw_barycenter(X, gamma=params.gamma, weights=lam_active, tol=params.tol,
                           max_iter=params.iterations, init=z0)
    if z.shape != (T_bar, len(COLUMNS)) or not np.all(np.isfinite(z)):
        raise RuntimeError(f"soft-DTW barycenter returned shape {z.shape} (expected "
                           f"({T_bar}, {len(COLUMNS)})) or non-finite values")
    return _make(prims, lam, scaler.inverse(z), linear, grid_point, info)


def _check_inputs(primitives: Sequence[Primitive], weights) -> tuple[list[Primitive],
                                                                     np.ndarray]:
    prims = list(primitives)
    if not prims:
        raise ValueError("need at least one primitive to average")
    lam = np.asarray(weights, dtype=float)
    if lam.ndim != 1 or lam.shape[0] != len(prims):
        raise ValueError(f"weights must have one entry per primitive ({len(prims)}), got shape "
                         f"{lam.shape}")
    if not np.all(np.isfinite(lam)) or lam.min() < 0 or abs(lam.sum() - 1.0) > _SUM_TOL:
        raise ValueError(f"weights must be finite, >= 0 and sum to 1 (within {_SUM_TOL}); "
                         f"min {lam.min()}, sum {lam.sum()!r}")
    for attr in ("direction", "kind"):
        values = {getattr(p, attr) for p in prims}
        if len(values) > 1:
            raise ValueError(f"cannot average primitives of different {attr}s: {sorted(values)}")
    dts = [p.dt for p in prims]
    if max(dts) - min(dts) > 1e-12 * max(dts):
        raise ValueError(f"cannot average primitives sampled at different dt: {sorted(set(dts))}")
    return prims, lam / lam.sum()


def _linear_part(prims: list[Primitive], lam: np.ndarray) -> tuple[int, dict]:
    """T_bar and the linearly averaged scalars of Definition 2 (all weights)."""
    T_bar = int(round(float(lam @ np.array([p.T for p in prims], dtype=float))))
    disp = lam @ np.array([p.displacement for p in prims])
    start = lam @ np.array([p.initial_state for p in prims])
    return T_bar, {"dx_b": float(disp[0]), "dy_b": float(disp[1]), "dpsi": float(disp[2]),
                   "start": tuple(float(v) for v in start)}


def _make(prims: list[Primitive], lam: np.ndarray, tau: np.ndarray, linear: dict,
          grid_point: tuple[float, float, float] | None, info: dict) -> Primitive:
    gp = linear["start"] if grid_point is None else grid_point
    if not all(math.isfinite(v) for v in gp):
        raise ValueError(f"grid_point must be finite, got {gp}")
    info = {**info, "weights": lam.tolist(), "T_bar": int(tau.shape[0])}
    return Primitive(direction=prims[0].direction, kind=prims[0].kind, dt=prims[0].dt, tau=tau,
                     dx_b=linear["dx_b"], dy_b=linear["dy_b"], dpsi=linear["dpsi"],
                     grid_point=tuple(gp), info=info)
