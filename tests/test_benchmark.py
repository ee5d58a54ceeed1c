"""The benchmark's functions with tiny step counts: keys, types and positivity, no timing
thresholds (timings depend on the machine and its load)."""

import functools
import json
import math
from pathlib import Path

import numpy as np
import pytest

from mjdrift.analysis import benchmark as bench
from mjdrift.analysis.runner import Summary
from mjdrift.control.controllers import load_primitive_set
from mjdrift.sim.simulator import Simulator

STAT_KEYS = {"count", "median", "p99", "max", "mean", "over_1ms"}


def _positive(x):
    return isinstance(x, float) and math.isfinite(x) and x > 0


def _check_stats(stats, count=None):
    assert set(stats) >= STAT_KEYS
    assert isinstance(stats["count"], int) and stats["count"] > 0
    if count is not None:
        assert stats["count"] == count
    for key in ("median", "p99", "max", "mean"):
        assert _positive(stats[key]), (key, stats[key])
    assert stats["median"] <= stats["p99"] <= stats["max"]
    assert isinstance(stats["over_1ms"], int) and 0 <= stats["over_1ms"] <= stats["count"]


@pytest.fixture(scope="module")
def primitives():
    return load_primitive_set(None, "linear")


@pytest.fixture(scope="module")
def short_loop(params):
    """A planner run cut at 0.3 s (the entry only): every figure is computed all the same."""
    return bench.closed_loop(params, 1, reference="linear", max_time=0.3, raw_rate=1e5,
                             repeats=2, paired_raw=Simulator(params), paired_raw_steps=50)


def test_stats_of_durations():
    stats = bench._stats_us([1000, 2000, 3000, 2_000_000])
    _check_stats(stats, 4)
    assert stats["over_1ms"] == 1 and stats["max"] == 2000.0
    empty = bench._stats_us([])
    assert empty["count"] == 0 and empty["median"] is None


def test_raw_and_controlled_rates(sim, params):
    assert _positive(bench.mj_step_rate(sim, steps=50, repeats=1))
    assert _positive(bench.control_step_rate(sim, steps=5, repeats=1))
    rate, controller_s = bench.sustained_drift_rate(sim, params, steps=5, repeats=1)
    assert _positive(rate) and _positive(controller_s)


def test_closed_loop_figures(short_loop):
    cl = short_loop
    assert cl["task"] == "figure8" and cl["reference"] == "linear"
    assert cl["failure"].startswith("time limit")  # cut short on purpose
    assert cl["control_steps"] == 31 and cl["physics_steps"] == 300
    assert math.isclose(cl["sim_s"], 0.3)
    for key in ("wall_s", "loop_wall_s", "rtf", "loop_rtf", "physics_steps_per_s", "driver_s",
                "vs_raw", "loop_vs_raw", "raw_mj_step_per_s"):
        assert _positive(cl[key]), key
    assert cl["loop_wall_s"] <= cl["wall_s"]
    assert len(cl["all_wall_s"]) == 2 and min(cl["all_wall_s"]) == cl["wall_s"]
    assert set(cl["setup_s"]) == {"cold", "cached"}
    assert all(_positive(v) for v in cl["setup_s"].values())
    _check_stats(cl["control_step_us"], 31)
    assert cl["control_step_us_by_mode"]["entry"]["count"] == 31
    assert cl["control_step_us_by_mode"]["inertia"]["count"] == 0
    assert cl["reference_calls"] == 0 and cl["reference_s"] == 0.0
    assert _positive(cl["loop_rtf_without_reference"])
    parts = cl["breakdown_s"]
    assert math.isclose(parts["driver"] + parts["physics_at_raw_rate"] + parts["rest"],
                        parts["loop"])
    # The physics of the same trajectory alone: deterministic, so the same end state.
    replay = cl["physics_replay"]
    assert replay["matches"] and replay["steps"] == 300 and _positive(replay["s"])
    assert math.isclose(parts["physics_replayed"] + parts["stack"], parts["loop"])
    assert _positive(cl["physics_vs_raw"]) and isinstance(cl["stack_share_of_physics"], float)
    paired = cl["paired"]  # each repeat with its own raw rate and replay
    for key in ("raw_per_s", "vs_raw", "physics_vs_raw", "stack_share_of_physics"):
        assert len(paired[key]) == 2
    assert all(_positive(v) for v in paired["vs_raw"] + paired["raw_per_s"])
    assert _positive(paired["vs_raw_median"]) and _positive(paired["physics_vs_raw_median"])
    assert isinstance(cl["_result"].summary, Summary)
    json.dumps({k: v for k, v in cl.items() if not k.startswith("_")})


def test_add_raw_ratios_recomputes(short_loop):
    cl = dict(short_loop)
    bench.add_raw_ratios(cl, 2e5)
    assert math.isclose(cl["vs_raw"], short_loop["vs_raw"] / 2)
    assert cl["raw_mj_step_per_s"] == 2e5


def test_timed_driver_delegates_and_records(params):
    from mjdrift.tasks import load_task

    task = load_task("figure8")
    inner = bench._make_driver(task, params, "linear", None)
    driver = bench.TimedDriver(inner)
    state = np.array([*task.start, 0.0, 0.0, 0.0])
    command = driver(state, 0.0)
    assert len(command) == 2 and len(driver.durations) == 1
    assert driver.call_modes == ["entry"] and driver.mode == inner.mode
    assert driver.events is inner.events and driver.busy is inner.busy
    # The primitive set is instrumented: predict records, reference is timed.
    pred = inner.primitives.predict("ccw_to_cw", (1.9, -1.0, 1.9))
    assert driver.queries[0][0] == "ccw_to_cw" and pred.T > 0
    inner.primitives.reference("ccw_to_cw", (1.9, -1.0, 1.9), pred)
    assert len(driver.reference_ns) == 1 and driver.reference_ns[0] > 0


def test_profile_of_a_short_run(params):
    prof = bench.profile_closed_loop(params, 1, reference="linear", max_time=0.2, top=5)
    assert _positive(prof["total_own_s"]) and _positive(prof["wall_s_profiled"])
    for key in ("top_own", "top_cum", "by_module"):
        rows = prof[key]
        assert 0 < len(rows) <= 5
        for row in rows:
            assert 0.0 <= row["share"] <= 1.0 + 1e-9
            assert row["own_s"] >= 0.0
    assert {"function", "calls", "own_s", "cum_s", "share"} <= set(prof["top_own"][0])
    assert prof["top_cum"][0]["cum_s"] >= prof["top_cum"][-1]["cum_s"]
    assert any("mj_step" in row["module"] for row in prof["by_module"])


def test_realistic_queries_and_switch_states(short_loop):
    queries = bench.realistic_queries(short_loop["_result"])
    assert set(queries) == {"ccw_to_cw", "cw_to_ccw"}
    assert all(q.ndim == 2 and q.shape[1] == 3 for q in queries.values())
    summary = {"transitions": [{"direction": "ccw_to_cw", "state": [1.9, -1.0, 1.9]}]}
    assert bench.switch_states(summary) == [("ccw_to_cw", (1.9, -1.0, 1.9))]
    assert bench.switch_states({}) == []


def test_weights_timing(primitives):
    queries = {d: q[:4] for d, q in bench._fallback_queries().items()}
    wt = bench.weights_timing(primitives, queries, repeats=1)
    _check_stats(wt["weights_us"], 8)
    _check_stats(wt["predict_us"], 8)
    assert wt["queries"] == 8 and 0.0 <= wt["projected_share"] <= 1.0
    # No queries: the jittered nominal states stand in.
    assert bench.weights_timing(primitives, {"ccw_to_cw": np.zeros((0, 3))},
                                repeats=1)["queries"] > 0


def test_table_timing_with_the_shipped_table():
    table, why = bench._usable_table(bench._library_dir())
    if table is None:
        pytest.skip(f"no usable shipped table: {why}")
    queries = {d: q[:3] for d, q in bench._fallback_queries().items()}
    tq = bench.table_timing(None, queries, repeats=1)
    _check_stats(tq, 6)
    assert tq["why_not_shipped"] is None and tq["source"].endswith("table")


def test_table_timing_reports_null_with_a_reason(tmp_path):
    # A directory without a library: no table, and none can be built.
    tq = bench.table_timing(tmp_path, {"ccw_to_cw": np.array([[1.9, -1.0, 1.9]])},
                            repeats=1)
    assert tq["median"] is None and isinstance(tq["reason"], str) and tq["reason"]


def test_reference_timing(primitives):
    states = [("ccw_to_cw", (1.9, -1.0, 1.9)), ("cw_to_ccw", (-1.9, 1.0, 1.9))]
    ob = bench.online_barycenter_timing(primitives, states, method="linear")
    assert ob["count"] == 2 and ob["method"] == "linear"
    assert _positive(ob["median"]) and ob["max"] >= ob["median"]
    assert len(ob["all"]) == 2
    assert _positive(bench.warm_up_reference(primitives))


def test_calibration_timing_plumbing(monkeypatch, tmp_path):
    """The pipeline itself is tested elsewhere (and takes minutes): here only that both parts
    are timed and reported."""
    import mjdrift.datadriven.table as table_mod
    import mjdrift.primitives.build as build

    calls = {}

    def fake_calibrate(out, **kwargs):
        calls["calibrate"] = kwargs
        return {"accepted": 2, "total": 2}

    def fake_build(library_dir, **kwargs):
        calls["table"] = kwargs
        return Path(library_dir) / "table"

    monkeypatch.setattr(build, "calibrate_library", fake_calibrate)
    monkeypatch.setattr(table_mod, "build_table", fake_build)
    out = bench.calibration_timing(workers=1, table=True, progress=False)
    assert calls["calibrate"]["table"] is False and calls["calibrate"]["resume"] is False
    assert calls["table"]["resume"] is False
    assert out["accepted"] == 2 and out["total"] == 2 and out["workers"] == 1
    for key in ("library_s", "table_s", "total_s"):
        assert isinstance(out[key], float) and out[key] >= 0.0
    no_table = bench.calibration_timing(workers=1, table=False, progress=False)
    assert no_table["table_s"] is None


@pytest.fixture(scope="module")
def quick_results(params):
    mp = pytest.MonkeyPatch()
    # No switch happens in 0.3 s; time the cheap "linear" reference instead of the online one
    # (numba would compile for ~10 s).
    mp.setattr(bench, "warm_up_reference", lambda prims: 1.0)
    mp.setattr(bench, "online_barycenter_timing",
               functools.partial(bench.online_barycenter_timing, method="linear"))
    try:
        yield bench.run_benchmarks(params, laps=1, reference="linear", table_repeats=1,
                                   raw_steps=50, control_steps=5, max_time=0.3)
    finally:
        mp.undo()


def test_run_benchmarks_keys_and_types(quick_results):
    res = quick_results
    for key in ("mj_step_per_s", "control_steps_per_s", "control_vs_raw",
                "sustained_drift_steps_per_s", "sustained_drift_rtf", "sustained_controller_us",
                "closed_loop_rtf", "closed_loop_vs_raw", "weights_us", "predict_us"):
        assert _positive(res[key]), key
    assert res["physics_dt"] == 0.001 and res["control_dt"] == 0.01
    _check_stats(res["control_step_us"])
    assert set(res["online_barycenter_ms"]) == {"median", "max", "count"}
    assert res["table_query_us"] is None or _positive(res["table_query_us"])
    assert "profile" in res and res["profile"]["top_own"]
    assert "calibration_s" not in res  # only with calibrate=True
    assert set(res["targets"]) >= {"reference"}
    assert set(res["targets"]["reference"]) == {"closed_loop_vs_raw", "closed_loop_rtf",
                                                "control_step_p99_us", "stack_share_of_physics"}
    for target in res["targets"]["reference"].values():
        assert isinstance(target["met"], bool) and "target" in target
    assert res["targets"]["reference"]["closed_loop_vs_raw"]["ceiling"] == res["control_vs_raw"]
    assert res["machine"]["mujoco"]
    json.dumps(res)


def test_script_writes_json(monkeypatch, tmp_path, quick_results):
    from mjdrift.cli import benchmark as script

    seen = {}

    def fake_run(**kwargs):
        seen.update(kwargs)
        return quick_results

    monkeypatch.setattr(script, "run_benchmarks", fake_run)
    out = tmp_path / "sub" / "bench.json"
    assert script.main(["--out", str(out), "--laps", "3", "--quiet"]) == 0
    assert seen["laps"] == 3 and seen["calibrate"] is False
    data = json.loads(out.read_text())
    assert data["mj_step_per_s"] == quick_results["mj_step_per_s"]
    assert set(data["control_step_us"]) >= STAT_KEYS
