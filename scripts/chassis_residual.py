"""Measure what the design model's yaw-acceleration residual above 4 Hz is made of.

    python scripts/chassis_residual.py --report runs/identify/identification.json --out DIR

Runs ``mjdrift identify``'s default plan in MuJoCo again with the chassis log on
(``collect(..., chassis=True)``: roll, pitch, their rates, the four tyre contact forces, wheel
speeds, suspension travel, knuckle angles; the runs take the same steps, so the data are the
report's), takes the fitted design model from ``--report`` (an ``identify`` run's
identification.json) and prints, for the fit and the held-out runs, R^2 of rdot and 1 - R^2
by band (0-2, 2-4, >4 Hz) of:

- the design model as fitted;
- the same model given MuJoCo's measured wheel loads instead of its quasi-static ones;
- a Coulomb tyre (the parameter file's friction) given those loads, and given them low-passed
  at 4 and 8 Hz (which band of the loads the yaw acceleration needs);
- the same model with its load transfer lagged by a second-order filter of the measured body
  acceleration, natural frequency and damping fitted (the roll/pitch hypothesis' model);
- MuJoCo's own tyre contact yaw moment over the yaw inertia (no model at all);
- the design model against the measured rdot without its raw content above 8 / 12 Hz;

and which chassis signals explain the >4 Hz residual (least squares fitted on the fit runs'
band, evaluated on the held-out runs') and their coherence with it.  The MuJoCo results are
cached in DIR/results.pkl (delete it to run MuJoCo again).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pickle
import sys
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares
from scipy.signal import welch

from mjdrift.design import bicycle as bk
from mjdrift.design import identification as ident
from mjdrift.design import residual_cause as rc
from mjdrift.params import load_params
from mjdrift.primitives.experiments import CHASSIS_CHANNELS, collect

HIGH = (4.0, np.inf)  # Hz: the band the design model misses
BANDS = ident.RESIDUAL_BANDS
LAG_STARTS = ((40.0, 0.9), (20.0, 0.5), (80.0, 0.3))  # (wn rad/s, zeta): suspension-like
LAG_BOUNDS = ([3.0, 0.05, 3.0, 0.05], [600.0, 4.0, 600.0, 4.0])


def _results(out: Path, workers: int) -> list[dict]:
    cache = out / "results.pkl"
    if cache.is_file():
        return pickle.loads(cache.read_bytes())
    results = collect(ident.default_plan(), workers=workers, progress=False, chassis=True)
    cache.write_bytes(pickle.dumps(results))
    return results


def _centred(x: np.ndarray, data: ident.TransientData) -> np.ndarray:
    """Per-control-period means (logged at the period's end) moved onto the sample: the mean
    of a sample's and the next one's."""
    out = x.copy()
    for a, b in data.segments:
        out[a : b - 1] = 0.5 * (x[a : b - 1] + x[a + 1 : b])
    return out


def _low_passed(x: np.ndarray, data: ident.TransientData, cutoff: float) -> np.ndarray:
    """``x`` (N, k) without its content at or above ``cutoff`` Hz, run by run (FFT mask)."""
    out = np.zeros_like(x)
    for a, b in data.segments:
        spec = np.fft.rfft(x[a:b], axis=0)
        spec[np.fft.rfftfreq(b - a, data.dt) >= cutoff] = 0.0
        out[a:b] = np.fft.irfft(spec, n=b - a, axis=0)
    return out


class _Split:
    """The fit and held-out runs of ``data`` and the scores of a prediction on them."""

    def __init__(self, data: ident.TransientData):
        self.data = data
        val = set(ident.validation_runs(data.kinds))
        runs = {"fit": [i for i in range(len(data.segments)) if i not in val],
                "held out": sorted(val)}  # fmt: skip
        self.sub = {k: data.subset(v) for k, v in runs.items()}
        self.idx = {k: np.concatenate([np.arange(*data.segments[i]) for i in v])
                    for k, v in runs.items()}  # fmt: skip

    def score(self, rdot_pred: np.ndarray, rdot_meas: np.ndarray | None = None) -> str:
        """R^2 of the prefiltered prediction against the measured (default: the data's)
        prefiltered rdot, and 1 - R^2 by band, on both splits."""
        y_all = self.data.deriv[:, 0] if rdot_meas is None else rdot_meas
        out = []
        for k, d in self.sub.items():
            y = y_all[self.idx[k]]
            yv = y[d.valid]
            ss = ((yv - yv.mean()) ** 2).sum()
            e = y - rdot_pred[self.idx[k]]
            ev = e[d.valid]
            bands = [rc.band_limited(e, d, lo, hi) for lo, hi in BANDS]
            out.append(f"{k} R^2 {1 - (ev @ ev) / ss:.3f} (bands " +
                       ", ".join(f"{(x @ x) / ss:.3f}" for x in bands) + ")")
        return "; ".join(out)

    def high(self, x: np.ndarray, k: str) -> np.ndarray:
        return rc.band_limited(x[self.idx[k]], self.sub[k], *HIGH)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--report", type=Path, required=True, help="identify's identification.json")
    ap.add_argument("--out", type=Path, required=True, help="folder for the cached runs")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    report = json.loads(args.report.read_text())
    p = bk.BicycleParams(**report["params"])
    results = _results(args.out, args.workers)
    data = ident.transient_data(results, report["fit"]["prefilter"]["dt"])
    ch = rc.stack_extra(results, "chassis", data.window)
    col = {n: ch[:, i] for i, n in enumerate(CHASSIS_CHANNELS)}
    cols = lambda *names: np.column_stack([col[n] for n in names])  # noqa: E731
    fz = _centred(cols("fz_fl", "fz_fr", "fz_rl", "fz_rr"), data)
    mz_contact = _centred(cols("mz_fl", "mz_fr", "mz_rl", "mz_rr").sum(axis=1), data)
    split = _Split(data)
    print(f"{len(data.segments)} transient runs ({len(split.idx['fit'])} fit, "
          f"{len(split.idx['held out'])} held-out samples); 1 - R^2 bands: "
          + ", ".join(f"{lo:g}-{hi:g} Hz" for lo, hi in BANDS))
    pf = data.prefiltered
    model = data.predict(p)[:, 0]
    print("design model:                               " + split.score(model))
    rdot_fz = rc.rdot_with_loads(data.state, data.inputs, fz, p)
    print("... given MuJoCo's measured wheel loads:    " + split.score(pf(rdot_fz)))
    # MuJoCo's tyre is Coulomb (every tyre's force is the friction times its load once it
    # slides): with it, how much of the residual do the loads carry, and in which band?
    mu = load_params().tyre.friction
    coulomb = dataclasses.replace(p, B=60.0, C=1.0, D=mu, E=0.0, B_rear=60.0, C_rear=1.0,
                                  D_rear=mu, E_rear=0.0)
    print(f"a Coulomb tyre (mu {mu:g}) given the measured loads: " + split.score(
        pf(rc.rdot_with_loads(data.state, data.inputs, fz, coulomb))))
    for cutoff in (4.0, 8.0):
        low = _low_passed(fz, data, cutoff)
        print(f"  ... the loads low-passed at {cutoff:g} Hz:         " + split.score(
            pf(rc.rdot_with_loads(data.state, data.inputs, low, coulomb))))
    ax, ay = rc.body_acceleration(data.state, data.deriv)

    def lagged(z: np.ndarray) -> np.ndarray:
        loads = rc.transfer_loads(rc.second_order_lag(ax, data, z[0], z[1]),
                                  rc.second_order_lag(ay, data, z[2], z[3]), p)
        return pf(rc.rdot_with_loads(data.state, data.inputs, loads, p))

    d_fit = split.sub["fit"]
    fit_rows = split.idx["fit"]

    def lag_residual(z: np.ndarray) -> np.ndarray:
        return (data.deriv[:, 0] - lagged(z))[fit_rows][d_fit.valid]

    best = min((least_squares(lag_residual, [*z0, *z0], bounds=LAG_BOUNDS)
                for z0 in LAG_STARTS), key=lambda s: s.cost)  # fmt: skip
    z = best.x
    print("... load transfer as a 2nd-order lag of the measured acceleration, fitted "
          f"(longitudinal {z[0] / (2 * np.pi):.2f} Hz, zeta {z[1]:.3f}; lateral "
          f"{z[2] / (2 * np.pi):.2f} Hz, zeta {z[3]:.3f}):\n"
          "                                            " + split.score(lagged(z)))
    print("MuJoCo's contact yaw moment / Iz:           " + split.score(
        pf(mz_contact / p.yaw_inertia)))
    r = data.state[:, 0]
    inc = np.concatenate([np.diff(r[a:b]) / data.dt for a, b in data.segments])
    mz_raw = np.concatenate([col["mz_fl"][a + 1 : b] + col["mz_fr"][a + 1 : b]
                             + col["mz_rl"][a + 1 : b] + col["mz_rr"][a + 1 : b]
                             for a, b in data.segments]) / p.yaw_inertia  # fmt: skip
    e = inc - mz_raw
    print(f"  unfiltered, per 10 ms period: R^2 of (r[k+1] - r[k]) / dt against the period's "
          f"mean contact moment / Iz {1 - e.var() / inc.var():.4f}")
    freq, psd = welch(inc - inc.mean(), 1.0 / data.dt, nperseg=256)
    print("  raw yaw acceleration variance by band: " + ", ".join(
        f"{lo:g}-{hi:g} Hz {psd[(freq >= lo) & (freq < hi)].sum() / psd.sum():.3f}"
        for lo, hi in ((0, 4), (4, 8), (8, 15), (15, 30), (30, 51))))
    for cutoff in (8.0, 12.0):
        leak = rc.raw_content_above(r, data, cutoff)
        print(f"design model against measured rdot without raw content >= {cutoff:g} Hz: "
              + split.score(model, data.deriv[:, 0] - leak))
    static = np.array(bk.load_transfer(p)[0])
    v = data.valid
    period = cols("fz_fl", "fz_fr", "fz_rl", "fz_rr")  # each 10 ms period's mean
    print("control periods with a wheel's mean load below 20 % of static (FL, FR, RL, RR): "
          + ", ".join(f"{x:.3f}" for x in (period[v] < 0.2 * static).mean(axis=0)))
    loads = np.concatenate([period[a:b, 0] - period[a:b, 0].mean() for a, b in data.segments])
    freq, psd = welch(loads, 1.0 / data.dt, nperseg=256)
    above = freq > HIGH[0]
    psd_r = welch(inc - inc.mean(), 1.0 / data.dt, nperseg=256)[1]
    print(f"front-left load spectrum above {HIGH[0]:g} Hz peaks at "
          f"{freq[above][np.argmax(psd[above])]:.1f} Hz; raw yaw acceleration at "
          f"{freq[above][np.argmax(psd_r[above])]:.1f} Hz")

    omega = data.inputs[:, 1]
    lat = (fz[:, 0] + fz[:, 2]) - (fz[:, 1] + fz[:, 3])
    groups = {
        "roll, pitch": [col["roll"], col["pitch"]],
        "roll rate, pitch rate": [col["roll_rate"], col["pitch_rate"]],
        "gyroscopic (roll, pitch rate x wheel speed)": [col["roll_rate"] * omega,
                                                        col["pitch_rate"] * omega],
        "measured load differences (left-right, front-rear, diagonal, total)": [
            lat, (fz[:, 0] + fz[:, 1]) - (fz[:, 2] + fz[:, 3]),
            (fz[:, 0] + fz[:, 3]) - (fz[:, 1] + fz[:, 2]), fz.sum(axis=1)],
        "rdot(measured loads) - rdot(model loads)": [rdot_fz - bk.reduced_dynamics(
            data.state, data.inputs, p)[:, 0]],
    }
    err = data.deriv[:, 0] - model
    y = {k: split.high(err, k) for k in split.sub}
    print("share of the >4 Hz rdot residual energy explained by (fit / held out):")
    for name, sigs in groups.items():
        x = {k: rc.as_columns([split.high(pf(s), k) for s in sigs]) for k in split.sub}
        share_fit, _ = rc.explained_share(y["fit"], x["fit"], y["fit"], x["fit"])
        share_val, _ = rc.explained_share(y["fit"], x["fit"], y["held out"], x["held out"])
        print(f"  {name}: {share_fit:.3f} / {share_val:.3f}")
    d_val, rows = split.sub["held out"], split.idx["held out"]
    bands = ((0, 4), (4, 6), (6, 8), (8, 12))

    def coh(a: np.ndarray, b: np.ndarray) -> str:
        f, c = rc.coherence(a[rows], b[rows], d_val)
        return ", ".join(f"{lo}-{hi} Hz {c[(f >= lo) & (f < hi)].mean():.2f}" for lo, hi in bands)

    print("coherence (held out):")
    print("  rdot residual ~ rdot(measured loads) - rdot(model loads): "
          + coh(err, pf(groups["rdot(measured loads) - rdot(model loads)"][0])))
    print("  rdot residual ~ roll rate: " + coh(err, col["roll_rate"]))
    print("  left-right load difference ~ roll: " + coh(pf(lat), col["roll"]))
    print("  left-right load difference ~ lateral acceleration: " + coh(pf(lat), ay))
    print("  rdot residual ~ steering, ~ wheel speed: " + coh(err, data.inputs[:, 0]) + "; "
          + coh(err, omega))
    return 0


if __name__ == "__main__":
    sys.exit(main())
