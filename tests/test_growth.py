"""The lap-to-lap growth rule on synthetic laps: a trend (Theil-Sen line through each lap's p90
of |e|) that noise around a flat level does not flip and a steady rise does not pass."""

import numpy as np
import pytest

from mjdrift.analysis.metrics import growth, per_lap, settled_window, theil_sen
from mjdrift.params import ParameterError
from mjdrift.run_settings import ERRORS, GrowthConfig, load_metrics_config

DT = 0.01  # s
CONFIG = load_metrics_config().growth


def laps_of(levels, handovers=2, first_handovers=1):
    """Lap records of complete laps whose p90 of |e| is ``levels[k]`` for every error (the
    8-shape's lap 1 has one hand-over, later laps two)."""
    out = []
    for k, v in enumerate(levels, start=1):
        rec = {"lap": k, "complete": True, "settled_samples": 100,
               "handovers": first_handovers if k == 1 else handovers}
        for name in ERRORS:
            rec[f"p90_abs_{name}"] = v
            rec[f"max_abs_{name}"] = v
        out.append(rec)
    return out


def test_theil_sen_ignores_one_outlier():
    x = np.arange(1.0, 6.0)
    slope, intercept = theil_sen(x, 0.1 + 0.01 * x + np.array([0, 0, 0.5, 0, 0]))
    assert slope == pytest.approx(0.01) and intercept == pytest.approx(0.1)


def test_flat_level_with_noise_is_within():
    """Per-lap statistics scattered +-30 % around 0.1 rad with no trend: within on at least
    95 % of 200 draws of 5 laps (4 compared). (With 4 laps a fitted rise is barely less
    scattered than last minus first: the noise robustness comes mostly from the statistic, a
    lap's p90 instead of its maximum, see docs/tuning.md.)"""
    rng = np.random.default_rng(0)
    within = [growth(laps_of(0.1 * (1 + 0.3 * rng.uniform(-1, 1, 5))), CONFIG)["within"]
              for _ in range(200)]
    assert np.mean(within) >= 0.95


def test_steady_rise_is_not_within():
    """+0.03 rad per lap from 0.1: the fitted rise over laps 2-5 (0.09) exceeds 0.2 x 0.13 +
    0.03 = 0.056, also with +-10 % scatter on the laps; the slope and its ends are reported."""
    levels = 0.1 + 0.03 * np.arange(5)
    g = growth(laps_of(levels), CONFIG)
    assert g["laps"] == [2, 3, 4, 5] and g["statistic"] == "p90_abs"
    d = g["e_dir"]
    assert d["slope_per_lap"] == pytest.approx(0.03)
    assert (d["start"], d["end"], d["rise"]) == pytest.approx((0.13, 0.22, 0.09))
    assert d["allowance"] == pytest.approx(0.2 * 0.13 + 0.03)
    assert d["within"] is False and g["within"] is False
    rng = np.random.default_rng(1)
    noisy = [growth(laps_of(levels * (1 + 0.1 * rng.uniform(-1, 1, 5))), CONFIG)["within"]
             for _ in range(200)]
    assert np.mean(noisy) <= 0.05


def test_one_bad_lap_does_not_decide():
    """One lap twice as high as the others (a noise burst) is not growth when it is not the
    last of four compared laps; from five compared laps on (7 laps of the 8-shape) not even
    as the last. As the last of four it moves the slope half-way, and is growth."""
    for n, bad in ((5, 2), (5, 3), (7, 6), (7, 3)):
        levels = [0.1] * n
        levels[bad] = 0.2
        assert growth(laps_of(levels), CONFIG)["within"] is True, (n, bad)
    assert growth(laps_of([0.1, 0.1, 0.1, 0.1, 0.2]), CONFIG)["within"] is False


def test_two_and_three_laps():
    """Two laps: the line passes through both, so the rule is last <= limit x first + slack
    on the statistic (with laps of unlike hand-overs, every complete lap is compared); three:
    the median of three slopes."""
    g = growth(laps_of([0.10, 0.16]), CONFIG)
    assert g["laps"] == [1, 2]
    assert g["e_dir"]["ratio"] == pytest.approx(1.6) and g["e_dir"]["within"] is False
    assert growth(laps_of([0.10, 0.145]), CONFIG)["e_dir"]["within"] is True
    g = growth(laps_of([0.2, 0.10, 0.16]), CONFIG)  # laps 2, 3 are compared: two points
    assert g["laps"] == [2, 3] and g["e_dir"]["within"] is False
    g = growth(laps_of([0.1, 0.10, 0.16, 0.11], handovers=0, first_handovers=0), CONFIG)
    assert g["laps"] == [1, 2, 3, 4] and g["e_dir"]["within"] is True
    assert growth(laps_of([0.1]), CONFIG) is None


def test_per_lap_p90_is_set_by_the_lap_not_a_spike():
    """A lap at 0.05 rad with one 0.3 rad sample: its maximum is the spike, its p90 the level."""
    t = np.arange(0, 12.0, DT)
    mode = np.where(t < 2.0, "entry", "sustained")
    lap = np.where(t < 2.0, 0, np.where(t < 7.0, 1, 2))
    e = np.where(t < 2.0, 0.0, 0.05)
    e[int(5.0 / DT)] = 0.3
    log = {"t": t, "mode": mode, "lap": lap, "e_pos": e.copy(), "e_slip": e.copy(),
           "e_dir": e.copy()}
    mask, _ = settled_window(t, mode, 1.5)
    rec = per_lap(log, mask, 2, load_metrics_config().bounds, CONFIG.percentile)[0]
    assert rec["max_abs_e_dir"] == pytest.approx(0.3)
    assert rec["p90_abs_e_dir"] == pytest.approx(0.05)


def test_percentile_is_validated():
    GrowthConfig(1.2, 0.0, 0.0, 0.0, percentile=100.0).validate("[growth]")
    with pytest.raises(ParameterError, match="percentile"):
        GrowthConfig(1.2, 0.0, 0.0, 0.0, percentile=101.0).validate("[growth]")
    with pytest.raises(ParameterError, match="percentile"):
        GrowthConfig(1.2, 0.0, 0.0, 0.0, percentile=10.0).validate("[growth]")
