"""Episode metrics on synthetic logs: settled window, hand-over exclusion, per-lap maxima,
growth, boundedness, and the validation of metrics.toml."""

import json

import numpy as np
import pytest

from mjdrift.analysis.metrics import landings, off_circle, settled_window, summarize, transitions
from mjdrift.params import ParameterError
from mjdrift.run_settings import BoundsConfig, MetricsConfig, load_metrics_config

DT = 0.01  # s


def make_log(segments, lap_times=()):
    """A log from (mode, duration s) segments; laps start counting at the first non-entry
    sample and lap k+1 starts at lap_times[k] (s). Errors are zero: tests poke them."""
    modes = np.concatenate([np.full(int(round(d / DT)), m) for m, d in segments])
    t = np.arange(modes.size) * DT
    start = t[np.flatnonzero(modes != "entry")[0]] if np.any(modes != "entry") else np.inf
    lap = np.where(t >= start, 1, 0)
    for lt in lap_times:
        lap = lap + (t > lt + 1e-9)
    zeros = np.zeros(t.size)
    # The target circle changes at every switch into an inertia drift, as the planner's does.
    switches = np.r_[False, (modes[1:] == "inertia") & (modes[:-1] != "inertia")]
    return {"t": t, "mode": modes, "lap": lap.astype(int), "e_pos": zeros.copy(),
            "e_slip": zeros.copy(), "e_dir": zeros.copy(), "target": np.cumsum(switches) % 2}


def poke(log, name, t, value):
    log[name][int(round(t / DT))] = value


@pytest.fixture(scope="module")
def settings():
    return load_metrics_config()


def summary_of(log, settings, laps_completed, failure=None, laps_requested=None):
    return summarize(log, task="synthetic", laps_requested=laps_requested or laps_completed,
                     laps_completed=laps_completed, failure=failure, wall_time=0.1,
                     config={"seed": 0}, settings=settings)


def test_window_starts_when_the_entry_settles(settings):
    log = make_log([("entry", 5.0), ("sustained", 10.0)], lap_times=(10.0,))
    poke(log, "e_pos", 4.0, 3.0)  # entry transient: ignored
    poke(log, "e_pos", 8.0, 0.04)
    s = summary_of(log, settings, laps_completed=1)
    assert s["entry_time_s"] == pytest.approx(5.0)
    assert s["settled"]["window"]["start_s"] == pytest.approx(5.0)
    assert s["settled"]["max_abs_e_pos"] == pytest.approx(0.04)
    assert s["settled"]["window"]["excluded"][0]["reason"] == "entry"
    assert s["settled"]["window"]["duration_s"] == pytest.approx(10.0, abs=0.02)
    assert s["bounded"] is True
    assert (s["transitions_attempted"], s["transitions_succeeded"]) == (0, 0)


def test_handover_exclusion_is_at_most_the_configured_time(settings):
    excl = settings.window.handover_exclusion
    log = make_log([("entry", 2.0), ("sustained", 3.0), ("inertia", 1.0), ("sustained", 6.0)])
    handover = 6.0
    poke(log, "e_slip", 5.5, 0.9)  # inside the inertia drift: never settled
    poke(log, "e_slip", handover + 0.5 * excl, 0.5)  # just after the hand-over: excluded
    poke(log, "e_slip", handover + excl + 0.2, 0.03)  # past the exclusion: counted
    mask, window = settled_window(log["t"], log["mode"], excl)
    s = summary_of(log, settings, laps_completed=0)
    assert s["settled"]["max_abs_e_slip"] == pytest.approx(0.03)
    reasons = [e["reason"] for e in window["excluded"]]
    assert reasons[0] == "entry" and "inertia drift" in reasons
    after = [e for e in window["excluded"] if "hand-over" in e["reason"]]
    assert len(after) == 1
    assert after[0]["start_s"] == pytest.approx(handover)
    assert after[0]["end_s"] - after[0]["start_s"] <= excl + 1e-9
    assert not mask[(log["t"] >= handover) & (log["t"] < handover + excl - 1e-9)].any()
    assert mask[log["t"] >= handover + excl + 1e-9].all()
    assert transitions(log["mode"]) == (1, 1)


def test_exclusion_ends_early_when_the_next_inertia_drift_starts(settings):
    log = make_log([("entry", 1.0), ("inertia", 1.0), ("sustained", 0.5), ("inertia", 1.0),
                    ("sustained", 3.0)])
    mask, window = settled_window(log["t"], log["mode"], 1.5)
    assert not mask[log["t"] < 5.0].any()
    assert transitions(log["mode"]) == (2, 2)
    assert window["samples"] == int(mask.sum())


def test_per_lap_maxima_and_growth(settings):
    log = make_log([("entry", 3.0), ("sustained", 9.0)], lap_times=(6.0, 9.0))
    # Lap 1: 3..6 s, lap 2: 6..9 s, lap 3: 9..12 s.
    for t, (p, s_, d) in ((4.0, (0.02, 0.01, 0.05)), (7.0, (0.03, 0.02, 0.04)),
                          (10.0, (0.01, 0.04, 0.02))):
        poke(log, "e_pos", t, -p)
        poke(log, "e_slip", t, s_)
        poke(log, "e_dir", t, -d)
    s = summary_of(log, settings, laps_completed=3)
    laps = s["per_lap"]
    assert [r["lap"] for r in laps] == [1, 2, 3]
    assert [r["max_abs_e_pos"] for r in laps] == pytest.approx([0.02, 0.03, 0.01])
    assert [r["max_abs_e_slip"] for r in laps] == pytest.approx([0.01, 0.02, 0.04])
    assert [r["max_abs_e_dir"] for r in laps] == pytest.approx([0.05, 0.04, 0.02])
    assert all(r["complete"] for r in laps)
    g = s["growth"]
    assert (g["first_lap"], g["last_lap"]) == (1, 3)
    # The growth rule changed from two laps' maxima to the trend of each lap's p90 of |e|:
    # one poked sample per lap leaves every lap's p90 at 0, so there is no trend (the old
    # rule's ratios 0.5 / 4.0 / 0.4 were those single samples) and no ratio (start 0).
    assert [g["e_slip"]["per_lap"], g["e_slip"]["rise"]] == [[0.0, 0.0, 0.0], 0.0]
    assert [g[n]["ratio"] for n in ("e_pos", "e_slip", "e_dir")] == [None, None, None]
    # Judged with metrics.toml [growth]: rise <= 0.2 x start + slack. The old rule had e_slip
    # grow (0.04 against 1.2 x 0.01 + 0.02); a single sample per lap is no longer growth.
    assert (g["limit"], g["slack"]) == (1.2, {"e_pos": 0.02, "e_slip": 0.02, "e_dir": 0.03})
    assert [g[n]["within"] for n in ("e_pos", "e_slip", "e_dir")] == [True, True, True]
    assert g["within"] is True
    assert s["settled"]["max_abs_e_pos"] == pytest.approx(0.03)
    assert s["settled"]["rms_e_pos"] == pytest.approx(
        np.sqrt((0.02**2 + 0.03**2 + 0.01**2) / (9.0 / DT)), rel=1e-3)


def test_growth_compares_laps_with_the_same_hand_overs(settings):
    """Two circles: lap 1 (from the entry) has one landing, later laps two; the growth's
    reference is lap 2, the first lap like the last."""
    segments = [("entry", 2.0), ("sustained", 3.0), ("inertia", 1.0), ("sustained", 3.0),
                ("inertia", 1.0), ("sustained", 3.0), ("inertia", 1.0), ("sustained", 3.0),
                ("inertia", 1.0), ("sustained", 3.0), ("inertia", 1.0), ("sustained", 3.0)]
    # Laps close at the start of the 2nd and 4th inertia drifts (back to the first circle).
    log = make_log(segments, lap_times=(8.99, 16.99))
    # Whole laps at one level: the growth's statistic is each lap's p90 of |e| (it was the
    # lap's maximum, which a single poked sample set).
    log["e_dir"][log["lap"] == 1] = 0.01  # lap 1: only the landing on circle 1 (at 6 s)
    log["e_dir"][log["lap"] == 2] = 0.05  # lap 2: landings on circle 0 (10 s) and 1 (14 s)
    log["e_dir"][log["lap"] == 3] = 0.06  # lap 3
    s = summary_of(log, settings, laps_completed=3)
    assert [r["handovers"] for r in s["per_lap"]] == [1, 2, 2]
    g = s["growth"]
    assert (g["first_lap"], g["last_lap"]) == (2, 3)
    assert g["laps"] == [2, 3]
    assert g["e_dir"]["ratio"] == pytest.approx(1.2)


def test_partial_lap_is_reported_as_incomplete_and_growth_needs_two_laps(settings):
    log = make_log([("entry", 2.0), ("sustained", 5.0)], lap_times=(5.0,))
    s = summary_of(log, settings, laps_completed=1, laps_requested=3,
                   failure="simulation failed (rollover)")
    assert [r["complete"] for r in s["per_lap"]] == [True, False]
    assert s["growth"] is None
    assert s["bounded"] is False
    assert s["failure"].startswith("simulation failed")


@pytest.mark.parametrize("name, bound", [("e_pos", 0.6), ("e_slip", 0.6), ("e_dir", 1.0)])
def test_bounded_flag(name, bound):
    settings = MetricsConfig(BoundsConfig(e_pos=0.6, e_slip=0.6, e_dir=1.0),
                             load_metrics_config().window, load_metrics_config().episode,
                             load_metrics_config().video)
    log = make_log([("entry", 2.0), ("sustained", 4.0)], lap_times=(4.0,))
    poke(log, name, 1.0, 5.0 * bound)  # during the entry: does not count
    poke(log, name, 3.0, 0.99 * bound)
    assert summary_of(log, settings, laps_completed=2)["bounded"] is True
    poke(log, name, 5.0, -1.01 * bound)  # lap 2 exceeds the bound
    s = summary_of(log, settings, laps_completed=2)
    assert s["bounded"] is False
    assert [r["bounded"] for r in s["per_lap"]] == [True, False]


def test_never_settled_is_not_bounded(settings):
    log = make_log([("entry", 4.0)])
    s = summary_of(log, settings, laps_completed=0, laps_requested=2,
                   failure="time limit 4 s reached before the entry settled")
    assert s["entry_time_s"] is None
    assert s["settled"]["max_abs_e_pos"] is None
    assert s["per_lap"] == []
    assert s["bounded"] is False
    json.dumps(s, allow_nan=False)  # JSON-ready as it is


def test_unknown_mode_is_rejected():
    log = make_log([("entry", 1.0), ("sustained", 1.0)])
    log["mode"][5] = "drifting"
    with pytest.raises(ValueError, match="unknown mode"):
        settled_window(log["t"], log["mode"], 1.5)


def test_packaged_settings():
    s = load_metrics_config()
    assert s.window.handover_exclusion == pytest.approx(1.5)
    assert s.episode.max_time(laps=20, circles=1) > 12.0 + 20 * 2 * np.pi / 1.9
    assert (s.video.width, s.video.height, s.video.fps) == (640, 480, 30)


@pytest.mark.parametrize("edit, match", [
    (("e_pos = 0.6", "e_pos = -0.6"), r"\[bounds\]\.e_pos: must be > 0"),
    (("handover_exclusion = 1.5", "handover_exclusion = \"1.5\""), "expected a number"),
    (("width = 640", "width = 640.5"), "whole number"),
    (("schema_version = 1", "schema_version = 7"), "schema_version"),
    (("[video]", "[vidoe]"), "unknown section"),
    (("trail = 3.0", "trail = 3.0\nspeed = 2"), "unknown key"),
])
def test_bad_settings_file(tmp_path, edit, match):
    text = load_metrics_config().source
    body = open(text).read()
    assert edit[0] in body
    bad = tmp_path / "metrics.toml"
    bad.write_text(body.replace(edit[0], edit[1], 1))
    with pytest.raises(ParameterError, match=match):
        load_metrics_config(bad)


def test_growth_slack_is_the_resolution_of_a_lap_maximum():
    """A ratio of two small maxima above the limit is within it once the slack is counted;
    the slack is configured, validated, and absent without a config."""
    from mjdrift.analysis.metrics import growth
    from mjdrift.params import ParameterError
    from mjdrift.run_settings import GrowthConfig

    def lap(n, e_dir):
        # The rule reads the lap's p90 of |e| (it read the maximum): both given the same values.
        return {"lap": n, "complete": True, "settled_samples": 10, "handovers": 2,
                "max_abs_e_pos": 0.1, "max_abs_e_slip": 0.19, "max_abs_e_dir": e_dir,
                "p90_abs_e_pos": 0.1, "p90_abs_e_slip": 0.19, "p90_abs_e_dir": e_dir}

    laps = [lap(1, 0.047), lap(2, 0.05), lap(3, 0.061)]
    judged = growth(laps, GrowthConfig(1.2, 0.02, 0.02, 0.03))
    # Theil-Sen through 0.047, 0.05, 0.061: slope 0.007 per lap, start 0.047, end 0.061.
    assert judged["e_dir"]["ratio"] == pytest.approx(0.061 / 0.047)
    assert judged["e_dir"]["rise"] == pytest.approx(0.014)
    assert judged["e_dir"]["within"] and judged["within"]
    strict = growth(laps, GrowthConfig(1.2, 0.0, 0.0, 0.0))
    assert not strict["e_dir"]["within"] and not strict["within"]
    assert "within" not in growth(laps) and "within" not in growth(laps)["e_dir"]
    with pytest.raises(ParameterError, match="limit"):
        GrowthConfig(0.9, 0.0, 0.0, 0.0).validate("[growth]")
    with pytest.raises(ParameterError, match="slack_e_dir"):
        GrowthConfig(1.2, 0.0, 0.0, -0.01).validate("[growth]")


def test_landings_are_judged_at_the_handover_and_over_the_window_after_it(settings):
    log = make_log([("entry", 2.0), ("sustained", 3.0), ("inertia", 1.0), ("sustained", 4.0),
                    ("inertia", 1.0), ("sustained", 1.0)])
    poke(log, "e_pos", 5.5, 9.0)  # inside the inertia drift: not a landing error
    poke(log, "e_pos", 6.0, -0.20)  # the first hand-over
    poke(log, "e_pos", 6.5, 0.30)  # within 1.5 s after it
    poke(log, "e_pos", 7.6, 5.0)  # after the window
    poke(log, "e_dir", 11.0, 0.10)  # the second hand-over
    out = landings(log, settings.window.handover_exclusion)
    assert out["count"] == 2 and out["unlanded"] == 0
    first, second = out["per_transition"]
    assert first["t_switch_s"] == pytest.approx(5.0) and first["t_landing_s"] == pytest.approx(6.0)
    assert first["e_pos"] == pytest.approx(0.20) and first["max_e_pos"] == pytest.approx(0.30)
    assert second["e_dir"] == pytest.approx(0.10) and second["max_e_pos"] == 0.0
    assert out["mean_e_pos"] == pytest.approx(0.10)
    assert out["worst_max_e_pos"] == pytest.approx(0.30)
    # The summary carries them; the settled window sees only what comes after the window.
    s = summary_of(log, settings, laps_completed=1)
    assert s["landing"]["count"] == 2
    assert s["settled"]["max_abs_e_pos"] == pytest.approx(5.0)


def test_a_switch_the_run_ended_in_is_not_a_landing(settings):
    log = make_log([("entry", 1.0), ("sustained", 2.0), ("inertia", 1.0)])
    out = landings(log, 1.5)
    assert out["count"] == 0 and out["unlanded"] == 1 and out["mean_e_pos"] is None


def test_a_controller_without_inertia_drifts_lands_at_the_target_change():
    log = make_log([("entry", 1.0), ("sustained", 4.0)])
    log["target"][int(round(3.0 / DT)):] = 1
    poke(log, "e_slip", 3.0, -0.4)
    out = landings(log, 1.5)
    assert out["count"] == 1 and out["per_transition"][0]["t_landing_s"] == pytest.approx(3.0)
    assert out["per_transition"][0]["e_slip"] == pytest.approx(0.4)


def test_off_circle_distance_after_the_entry():
    n = 200
    theta = np.linspace(0, 2 * np.pi, n)
    radius = 1.0 + np.r_[np.zeros(n - 2), 0.3, 0.0]  # one sample 0.3 m outside
    log = {"x": 2.0 + radius * np.cos(theta), "y": radius * np.sin(theta),
           "mode": np.array(["entry"] * 10 + ["sustained"] * (n - 10))}
    log["x"][:10] += 5.0  # the entry is far away: not counted
    out = off_circle(log, np.array([[-2.0, 0.0], [2.0, 0.0]]), 1.0)
    assert out["samples"] == n - 10
    assert out["max_m"] == pytest.approx(0.3) and out["p99_m"] < 0.3
    assert out["by_mode"]["sustained"]["samples"] == n - 10
    assert out["by_mode"]["sustained"]["max_m"] == pytest.approx(0.3)
    assert out["by_mode"]["inertia"] == {"samples": 0, "p99_m": None, "max_m": None}
    # A flip's samples are split off: the far sample inside one counts only there.
    flip = {**log, "mode": log["mode"].copy()}
    flip["mode"][n - 3 : n - 1] = "inertia"
    split = off_circle(flip, np.array([[-2.0, 0.0], [2.0, 0.0]]), 1.0)["by_mode"]
    assert split["inertia"]["samples"] == 2 and split["inertia"]["max_m"] == pytest.approx(0.3)
    assert split["sustained"]["samples"] == n - 12 and split["sustained"]["max_m"] < 0.01
    only_entry = {**log, "mode": np.array(["entry"] * n)}
    assert off_circle(only_entry, np.zeros((1, 2)), 1.0)["max_m"] is None
