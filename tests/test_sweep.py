"""mjdrift sweep: sampling, the Dask execution (LocalCluster), resuming, failing samples as
rows, the Wilson interval and config errors. Short runs only: figure8, 1 lap, from a
settled drift (no entry), the nearest-primitive reference."""

import contextlib
import json

import psutil
import pytest

from mjdrift.analysis.sweep import (
    RESULTS,
    ResultsFile,
    Row,
    RunMetrics,
    SweepError,
    breakdowns,
    judge,
    report_markdown,
    run_sweep,
    wilson,
)
from mjdrift.analysis.sweep_config import (
    DEFAULT_CONFIG,
    SWEEPS_DIR,
    SweepConfigError,
    load_sweep_config,
    sweep_config_from_dict,
)


def _config(**sections):
    data = {
        "schema_version": 1,
        "sweep": {"name": "small", "runs": 4, "seed": 3, "tasks": ["figure8"], "laps": 1,
                  "start": ["drift"]},
        "controller": {"name": "planner", "reference": "nearest"},
        "friction": [{"scale": [0.97, 1.03], "library": "nominal"}],
        "delay": {"ms": [10.0, 30.0]},
        "noise": {"probability": 0.5},
        "report": {"goal": 0.5, "bins": 2},
    }
    for name, value in sections.items():
        data[name] = value
    return data


SMALL = """schema_version = 1
[sweep]
name = "small"
runs = 8
seed = 3
tasks = ["figure8"]
laps = 1
start = ["drift"]
[controller]
reference = "nearest"
[[friction]]
scale = [0.97, 1.03]
[delay]
ms = [10.0, 30.0]
[noise]
probability = 0.5
[report]
goal = 0.5
bins = 2
"""


@pytest.fixture(scope="module")
def scheduler():
    """One LocalCluster of 2 single-threaded workers for the module's sweeps (through
    --scheduler's path); its processes must be gone afterwards."""
    from distributed import LocalCluster

    cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                           host="127.0.0.1", dashboard_address="127.0.0.1:0")
    yield cluster.scheduler_address
    cluster.close()
    assert not _dask_processes(), "dask processes left behind"


def _dask_processes():
    """This process's children but Python's multiprocessing resource tracker (which lives as
    long as the process that started it) and processes that have already exited (a zombie
    not yet reaped, or gone since the listing: on a loaded machine they linger a moment)."""
    alive = []
    for p in psutil.Process().children(recursive=True):
        try:
            if p.status() != psutil.STATUS_ZOMBIE and "resource_tracker" not in " ".join(
                    p.cmdline()):
                alive.append(p)
        except (psutil.ZombieProcess, psutil.NoSuchProcess):
            continue
    return alive


def test_sweep_of_four_runs_on_a_local_cluster(tmp_path, capsys):
    from mjdrift.cli.sweep import main

    (tmp_path / "small.toml").write_text(SMALL)
    out = tmp_path / "out"
    code = main(["--config", str(tmp_path / "small.toml"), "--runs", "4", "--out", str(out),
                 "--workers", "2", "--quiet"])
    rows = ResultsFile(out / RESULTS).read()
    config = load_sweep_config(tmp_path / "small.toml")
    assert sorted(rows) == [0, 1, 2, 3]
    ok = sum(r.success for r in rows.values())
    assert code == (0 if ok / 4 >= config.goal else 1)
    for i, row in rows.items():
        assert row.params == config.sample(i)
        assert row.metrics is not None and row.metrics.laps_requested == 1
        assert row.metrics.transitions_attempted >= 1  # one lap of figure8: both drifts
        assert (row.success, row.reason) == judge(row.metrics, row.failure)
        assert row.wall_time_s > 0
    report = (out / "report.md").read_text()
    low, high = wilson(ok, 4)
    assert f"**Success: {ok}/4 = {100 * ok / 4:.1f} %" in report
    assert f"{100 * low:.1f} % - {100 * high:.1f} %" in report
    assert "### friction scale" in report and "### actuator delay (ms)" in report
    assert (out / "success.png").stat().st_size > 0 and (out / "landing.png").is_file()
    manifest = json.loads((out / "sweep.json").read_text())
    assert manifest["sessions"][-1]["runs"] == 4 and manifest["sessions"][-1]["workers"] == 2
    assert not _dask_processes(), "the LocalCluster was left running"


def test_resumed_sweep_skips_finished_rows_and_reproduces_them(tmp_path, scheduler):
    config = sweep_config_from_dict(_config(), base=tmp_path)
    first = run_sweep(config.with_overrides(runs=2), tmp_path / "a", scheduler=scheduler)
    assert (first.session.runs, first.session.skipped) == (2, 0)
    results = tmp_path / "a" / RESULTS
    before = results.read_text().splitlines()
    with results.open("a") as fh:  # an interrupted write: half a line
        fh.write('{"index": 2, "name": "s000')
    second = run_sweep(config.with_overrides(runs=3), tmp_path / "a", scheduler=scheduler)
    assert (second.session.runs, second.session.skipped) == (1, 2)
    lines = results.read_text().splitlines()
    assert lines[:2] == before and len(lines) == 3  # finished rows untouched, the cut one gone
    assert [r.index for r in second.rows] == [0, 1, 2]
    # All three in one go elsewhere (other workers, other order): the same rows.
    fresh = run_sweep(config.with_overrides(runs=3), tmp_path / "b", scheduler=scheduler)
    assert [r.without_wall_time() for r in fresh.rows] == \
        [r.without_wall_time() for r in second.rows]
    # Nothing left to run: no cluster needed, the rows come back as they are.
    again = run_sweep(config.with_overrides(runs=3), tmp_path / "b", scheduler="tcp://0:1")
    assert again.session.runs == 0 and again.rows == fresh.rows
    # Rows of another seed in the folder are refused, not mixed in.
    with pytest.raises(SweepError, match="another config or seed"):
        run_sweep(config.with_overrides(runs=3, seed=4), tmp_path / "b", scheduler=scheduler)


def test_same_seed_same_samples():
    config = sweep_config_from_dict(_config())
    assert config.samples(6) == sweep_config_from_dict(_config()).samples(6)
    assert config.samples(3) == config.samples(10)[:3]  # sample i depends on (seed, i) only
    assert config.with_overrides(seed=4).samples(3) != config.samples(3)
    values = [(s.friction_scale, s.delay_ms) for s in config.samples(50)]
    assert all(0.97 <= f <= 1.03 and 10.0 <= d <= 30.0 for f, d in values)
    noisy = [s for s in config.samples(50) if s.noise]
    assert 10 < len(noisy) < 40 and len({s.seed for s in noisy}) == len(noisy)
    # Another delay range leaves every other parameter of every sample as it was.
    other = sweep_config_from_dict(_config(delay={"ms": [0.0, 5.0]}))
    for a, b in zip(config.samples(10), other.samples(10), strict=True):
        assert (a.friction_scale, a.noise, a.seed) == (b.friction_scale, b.noise, b.seed)
        assert a.delay_ms != b.delay_ms and 0.0 <= b.delay_ms <= 5.0


def test_failing_samples_are_rows_with_their_reason(tmp_path, scheduler):
    (tmp_path / "not_a_library").mkdir()
    config = sweep_config_from_dict({
        "schema_version": 1,
        "sweep": {"name": "failing", "tasks": ["figure8"], "laps": 1, "start": ["drift"]},
        "controller": {"reference": "nearest"},
        "case": [{"name": "tiny_time", "max_time_s": 0.5},
                 {"name": "ice", "friction_scale": 0.02},
                 {"name": "broken_library", "library": "not_a_library"}],
    }, base=tmp_path)
    outcome = run_sweep(config, tmp_path / "out", scheduler=scheduler)
    rows = {r.name: r for r in outcome.rows}
    assert not any(r.success for r in rows.values())
    assert "time limit" in rows["tiny_time"].failure and rows["tiny_time"].metrics is not None
    assert rows["ice"].reason and rows["ice"].metrics is not None
    assert rows["broken_library"].failure.startswith("error: ")
    assert rows["broken_library"].metrics is None
    assert len(ResultsFile(tmp_path / "out" / RESULTS).read()) == 3
    # Again: the runs that have a summary are kept, the one that raised is tried again.
    again = run_sweep(config, tmp_path / "out", scheduler=scheduler)
    assert (again.session.runs, again.session.skipped) == (1, 2)
    assert [r.without_wall_time() for r in again.rows] == \
        [r.without_wall_time() for r in outcome.rows]


def test_wilson_interval_against_a_hand_computation():
    # z = 1.959964 (two-sided 95 %), z^2 = 3.841459
    # 0 of 10: [0, z^2 / (n + z^2)] = [0, 3.841459 / 13.841459]
    assert wilson(0, 10) == pytest.approx((0.0, 0.277533), abs=1e-6)
    # 10 of 10: [n / (n + z^2), 1] = [10 / 13.841459, 1]
    assert wilson(10, 10) == pytest.approx((0.722467, 1.0), abs=1e-6)
    # 8 of 10: centre (0.8 + 3.841459 / 20) / (1 + 3.841459 / 10) = 0.992073 / 1.384146
    # = 0.716740; half width 1.959964 / 1.384146 * sqrt(0.16 / 10 + 3.841459 / 400)
    # = 1.415991 * 0.160011 = 0.226578
    assert wilson(8, 10) == pytest.approx((0.490162, 0.943318), abs=1e-6)
    # 196 of 200 (the 98 % goal): centre 0.989604 / 1.019207 = 0.970954, half width
    # 1.923027 * sqrt(0.0196 / 200 + 3.841459 / 160000) = 1.923027 * 0.011046 = 0.021241
    assert wilson(196, 200) == pytest.approx((0.949713, 0.992196), abs=1e-6)


def test_wilson_interval_always_holds_the_rate():
    """At 0 or n successes rounding once put a bound a few ulp past the rate (0 of 7: low
    2.8e-17), and the sweep's figure refused the negative error bar."""
    for n in range(1, 300):
        for s in range(n + 1):
            low, high = wilson(s, n)
            assert 0.0 <= low <= s / n <= high <= 1.0, (s, n, low, high)
    assert wilson(0, 0) == (0.0, 1.0)


def _metrics(**changes):
    values = dict(bounded=True, growth_within=True, transitions_attempted=10,
                  transitions_settled=10, within_box=True, laps_completed=5, laps_requested=5,
                  max_e_pos_m=0.1, max_e_slip_rad=0.2, max_e_dir_rad=0.05, rms_e_pos_m=0.03,
                  growth_e_pos=1.1, growth_e_slip=0.9, growth_e_dir=None,
                  landing_e_pos_max_m=0.3, landing_e_pos_mean_m=0.2,
                  landing_e_slip_max_rad=0.1, max_distance_to_circles_m=0.4, entry_time_s=9.7,
                  sim_time_s=120.0)
    values.update(changes)
    return RunMetrics(**values)


def test_success_needs_every_criterion():
    assert judge(_metrics(), None) == (True, None)
    assert judge(_metrics(growth_within=None, laps_requested=1, laps_completed=1), None)[0]
    assert "growth" in judge(_metrics(growth_within=False), None)[1]
    assert "growth not judged" in judge(_metrics(growth_within=None), None)[1]
    assert "1 of 10 transitions" in judge(_metrics(transitions_settled=9), None)[1]
    assert "box" in judge(_metrics(within_box=False), None)[1]
    assert "bounded" in judge(_metrics(bounded=False), None)[1]
    assert judge(None, "error: boom") == (False, "error: boom")


def test_report_says_which_bins_fall_short():
    config = sweep_config_from_dict(_config(report={"goal": 0.9, "bins": 2}))
    rows = []
    for sample in config.samples(40):
        failed = sample.friction_scale > 1.0 and sample.noise
        m = _metrics(growth_within=not failed)
        rows.append(Row(sample.index, sample.name, sample, *judge(m, None), None, m, 1.0))
    parts = {b.parameter: b for b in breakdowns(config, rows)}
    low_f, high_f = parts["friction_scale"].bins
    assert low_f.successes == low_f.runs > 0 and high_f.successes < high_f.runs
    off, on = parts["noise"].bins
    assert off.successes == off.runs and on.successes < on.runs
    assert sum(b.runs for b in parts["delay_ms"].bins) == 40
    text = report_markdown(config, rows)
    assert "Below the goal in: friction scale [1.000, 1.030] (nominal)" in text
    assert "| on |" in text and "lap-to-lap growth beyond the limit" in text


BAD = [
    ({"friction": [{"scale": [1.1, 0.9]}]}, "[[friction]] 0 scale"),
    ({"delay": {"msec": [1, 2]}}, "[delay].msec"),
    ({"delay": {"ms": [10, 900]}}, "[delay] ms[1]"),
    ({"noise": {"probability": 1.5}}, "[noise] probability"),
    ({"controller": {"name": "autopilot"}}, "[controller] name"),
    ({"controller": {"name": "planner", "planner": "papr"}}, "[controller] planner"),
    ({"controller": {"name": "planner", "planner": "tuned-warp"}}, "[controller] planner"),
    ({"controller": {"name": "sustained", "planner": "paper"}}, "[controller] planner"),
    ({"sweep": {"tasks": ["figure9"], "laps": 1}}, "[sweep] tasks[0]"),
    ({"sweep": {"tasks": ["figure8"], "start": ["flying"]}}, "[sweep] start[0]"),
    ({"sweep": {"laps": 1}}, "[sweep] tasks"),
    ({"schema_version": 2}, "schema_version"),
    ({"friction": [{"scale": [0.9, 1.1], "library": "friction_9"}]}, "[[friction]] 0 library"),
    ({"case": [{"name": "x"}]}, "friction"),  # cases sample nothing: the distributions go
]


@pytest.mark.parametrize(("change", "key"), BAD)
def test_bad_config_is_a_one_line_error_naming_the_key(change, key):
    with pytest.raises(SweepConfigError) as exc:
        sweep_config_from_dict(_config(**change), "bad.toml")
    message = str(exc.value)
    assert message.startswith("bad.toml: ") and key in message and "\n" not in message


def test_cli_bad_input_is_one_line_exit_2(tmp_path, capsys):
    from mjdrift.cli.sweep import main

    (tmp_path / "bad.toml").write_text(SMALL.replace("probability = 0.5", "probabilty = 0.5"))
    assert main(["--config", str(tmp_path / "bad.toml"), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "[noise].probabilty: unknown key" in err
    assert main(["--runs", "0"]) == 2
    assert "--runs must be >= 1" in capsys.readouterr().err
    assert main(["--config", str(tmp_path / "missing.toml")]) == 2
    assert "sweep config not found" in capsys.readouterr().err


def test_every_controller_and_reference_is_accepted_and_shipped_configs_load():
    from mjdrift.control.controllers import CONTROLLERS
    from mjdrift.datadriven import REFERENCE_METHODS

    for name in CONTROLLERS:
        for reference in REFERENCE_METHODS:
            config = sweep_config_from_dict(_config(controller={"name": name,
                                                                "reference": reference}))
            assert (config.sample(0).controller, config.sample(0).reference) == \
                (name, reference)
    default = load_sweep_config(DEFAULT_CONFIG)
    assert (default.runs, default.laps, default.tasks, default.reference) == \
        (200, 5, ("figure8",), "table")
    assert [(f.low, f.high, f.library) for f in default.friction] == [(0.95, 1.05, "nominal")]
    assert (default.delay_ms.low, default.delay_ms.high, default.sensing) == \
        (10.0, 40.0, (("mocap", 1.0),))
    assert {default.sample(i).sensing for i in range(20)} == {"mocap"}
    assert load_sweep_config(SWEEPS_DIR / "robustness.toml").fixed
    # The held-out runs share no noise seed with the ablation's, on which the planner's
    # tolerances were chosen.
    heldout = load_sweep_config(SWEEPS_DIR / "heldout.toml")
    ablation = load_sweep_config(SWEEPS_DIR / "ablation.toml")
    assert heldout.fixed and heldout.planner == "paper" and len(heldout.cases) == 17
    seeds = [{c.seed for c in config.cases if c.noise} for config in (heldout, ablation)]
    assert seeds[0] and seeds[1] and not seeds[0] & seeds[1]
    assert default.goal == 0.98


def test_a_second_sweep_on_a_busy_folder_is_refused(tmp_path):
    import fcntl

    config = sweep_config_from_dict(_config(), base=tmp_path)
    with (tmp_path / "sweep.lock").open("a") as fh:  # what a running sweep holds
        fcntl.flock(fh, fcntl.LOCK_EX)
        with pytest.raises(SweepError, match="another sweep is running"):
            run_sweep(config, tmp_path, scheduler="tcp://127.0.0.1:1")
    assert not (tmp_path / RESULTS).exists()


# --- the command's conventions: interrupts, the output folder, [params] --------------------

def _children(pid):
    """The pids of ``pid``'s descendants but multiprocessing's resource tracker (it ends on
    its own once its parent has gone)."""
    out = set()
    with contextlib.suppress(psutil.NoSuchProcess):
        for p in psutil.Process(pid).children(recursive=True):
            with contextlib.suppress(psutil.NoSuchProcess, psutil.ZombieProcess):
                if "resource_tracker" not in " ".join(p.cmdline()):
                    out.add(p.pid)
    return out


def _alive(pids, within=5.0):
    """The ``pids`` still running after ``within`` s (zombies aside)."""
    import time

    end = time.monotonic() + within
    while True:
        alive = []
        for pid in pids:
            with contextlib.suppress(psutil.NoSuchProcess):
                if psutil.Process(pid).status() != psutil.STATUS_ZOMBIE:
                    alive.append(pid)
        if not alive or time.monotonic() > end:
            return alive
        time.sleep(0.1)


@pytest.mark.parametrize("signum", ["SIGINT", "SIGTERM"])
def test_an_interrupted_sweep_stops_its_workers_and_resumes(tmp_path, signum):
    """Two runs on one worker, signalled once the first row is in: exit 130 / 143 with one
    line, the Dask processes gone, the finished row kept; meanwhile a second sweep on the
    folder is refused (SIGTERM); the same command again finishes the sweep (SIGINT)."""
    import signal
    import subprocess
    import sys
    import time

    (tmp_path / "small.toml").write_text(SMALL)
    out = tmp_path / "out"
    argv = [sys.executable, "-m", "mjdrift.cli.sweep", "--config", str(tmp_path / "small.toml"),
            "--runs", "2", "--out", str(out), "--workers", "1", "--quiet"]
    proc = subprocess.Popen(argv, text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    workers: set[int] = set()
    while not ((out / RESULTS).is_file() and (out / RESULTS).read_text().count("\n") >= 1):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "no row within 120 s"
        workers |= _children(proc.pid)
        time.sleep(0.05)
    workers |= _children(proc.pid)
    if signum == "SIGTERM":
        second = subprocess.run(argv, capture_output=True, text=True, timeout=120)
        assert second.returncode == 2, second.stderr
        assert second.stderr.count("\n") == 1
        assert "is in use by another mjdrift process" in second.stderr
    t0 = time.monotonic()
    proc.send_signal(getattr(signal, signum))
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == {"SIGINT": 130, "SIGTERM": 143}[signum], err
    assert time.monotonic() - t0 < 20
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert f"interrupted by {signum}: 1 finished run(s) saved in {out / RESULTS}; run the same " \
           "command again to resume" in lines[0]
    assert workers and not _alive(workers), "Dask processes left behind"
    assert not (out / ".mjdrift.lock").exists()
    assert sorted(ResultsFile(out / RESULTS).read()) == [0]
    if signum == "SIGINT":
        again = subprocess.run(argv, capture_output=True, text=True, timeout=120)
        assert again.returncode in (0, 1), again.stderr
        assert sorted(ResultsFile(out / RESULTS).read()) == [0, 1]
        assert json.loads((out / "sweep.json").read_text())["sessions"][-1]["skipped"] == 1


def _manifest(folder, config):
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "sweep.json").write_text(json.dumps({"config": config.to_dict(), "sessions": []}))


def test_another_sweeps_folder_is_refused_the_same_one_resumed(tmp_path, capsys):
    from mjdrift.cli.sweep import SweepFolder, main

    (tmp_path / "small.toml").write_text(SMALL)
    config = load_sweep_config(tmp_path / "small.toml")
    out = tmp_path / "out"
    _manifest(out, config.with_overrides(seed=9))
    assert main(["--config", str(tmp_path / "small.toml"), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "holds the outputs of another sweep (`small` from " in err
    assert "its seed differs); pass --overwrite to replace them" in err
    # The same sweep (more runs, another goal, an earlier version's manifest) is resumed.
    recorded = config.to_dict()
    del recorded["params"]
    (out / "sweep.json").write_text(json.dumps({"config": recorded}))
    SweepFolder(out, config.with_overrides(runs=20)).check()
    # Another command's folder is refused with --overwrite too; a sweep's is refused by run.
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "summary.json").write_text("{}")
    assert main(["--config", str(tmp_path / "small.toml"), "--out", str(tmp_path / "run"),
                 "--overwrite", "--quiet"]) == 2
    assert "holds the outputs of `run` (summary.json)" in capsys.readouterr().err
    from mjdrift.cli import guard

    with pytest.raises(guard.UsageError, match="holds the outputs of `sweep`"):
        guard.OutputFolder("run", out).check()


def test_overwrite_deletes_the_sweeps_outputs_and_nothing_else(tmp_path):
    from mjdrift.analysis.sweep import error_row
    from mjdrift.cli.sweep import SweepFolder

    config = sweep_config_from_dict(_config(), base=tmp_path)
    out = tmp_path / "out"
    _manifest(out, config.with_overrides(seed=9))
    results = ResultsFile(out / RESULTS)
    for sample in config.samples(2):
        results.append(error_row(sample, "error: x"))
        (out / sample.name).mkdir()
        (out / sample.name / "summary.json").write_text("{}")
    for name in ("report.md", "success.png", "notes.txt"):
        (out / name).write_text("x")
    (out / "mine").mkdir()
    with pytest.raises(Exception, match="another sweep"):
        SweepFolder(out, config).check()
    folder = SweepFolder(out, config, overwrite=True)
    folder.check()
    with folder:
        assert sorted(p.name for p in out.iterdir()) == [".mjdrift.lock", "mine", "notes.txt"]
    assert not (out / ".mjdrift.lock").exists()


def test_params_overrides_apply_to_every_run_and_each_case(tmp_path):
    config = sweep_config_from_dict(_config(params={"planner": {"dwell": 0.5}}), base=tmp_path)
    assert config.params == {"planner": {"dwell": 0.5}}
    assert all(s.overrides == {"planner": {"dwell": 0.5}} for s in config.samples(3))
    row = Row.from_dict(json.loads(_row_json(config.sample(0))))  # recorded, read back
    assert row.params.overrides == {"planner": {"dwell": 0.5}} and row.params == config.sample(0)
    report = report_markdown(config, [row])
    assert "Parameter overrides ([params], every run): planner.dwell=0.5." in report
    cases = sweep_config_from_dict({
        "schema_version": 1, "sweep": {"tasks": ["figure8"]},
        "params": {"planner": {"dwell": 0.5}},
        "case": [{"name": "a", "params": {"planner": {"dwell": 0.7}, "tyre": {"friction": 0.3}}},
                 {"name": "b"}]}, base=tmp_path)
    assert [c.overrides for c in cases.cases] == [
        {"planner": {"dwell": 0.7}, "tyre": {"friction": 0.3}}, {"planner": {"dwell": 0.5}}]
    assert "a: planner.dwell=0.7, tyre.friction=0.3; b: planner.dwell=0.5" in report_markdown(
        cases, [])


def _row_json(sample):
    from mjdrift.analysis.sweep import error_row

    return error_row(sample, "error: x").to_json()


def test_a_planner_variant_reaches_every_run_and_the_report():
    """[controller] planner: the variant of every sample and case (the ablation's own
    replaces it), its overlay loaded under the file's [params], named in report.md."""
    from mjdrift.analysis.sweep import report_markdown, sample_params
    from mjdrift.params import load_params

    config = sweep_config_from_dict(_config(controller={"name": "planner",
                                                        "planner": "paper+dwell"},
                                            params={"planner": {"end_error": 0.9}}))
    assert {config.sample(i).planner for i in range(4)} == {"paper+dwell"}
    params = sample_params(config.sample(0)).planner
    assert (params.end_error, params.switch_at_minimum, params.dwell) == (
        0.9, False, load_params().planner.dwell)
    assert "(table reference, planner paper+dwell)" in report_markdown(config, [])
    cases = _config(case=[{"name": "a"}], controller={"planner": "paper"})
    for key in ("friction", "delay", "noise"):
        cases.pop(key)
    cases["sweep"].pop("runs")
    assert sweep_config_from_dict(cases).cases[0].planner == "paper"
    assert sweep_config_from_dict(_config()).sample(0).planner == "tuned"


def test_a_run_loads_params_with_the_overrides():
    import dataclasses

    from mjdrift.analysis.sweep import sample_params

    config = sweep_config_from_dict(_config(params={"planner": {"dwell": 0.25}}))
    params = sample_params(config.sample(0))
    assert params.planner.dwell == 0.25 and params.overrides == (("planner", "dwell", 0.25),)
    # A planner variant's overlay first, then the overrides (they win).
    variant = dataclasses.replace(config.sample(0), planner="paper")
    assert sample_params(variant).planner.dwell == 0.25


@pytest.mark.parametrize("params, fragment", [
    ({"planner": {"dwel": 0.5}}, "[params]: unknown key planner.dwel (known keys of [planner]"),
    ({"plannr": {"dwell": 0.5}}, "[params]: unknown section [plannr]"),
    ({"planner": {"dwell": -1}}, "dwell: must be >= 0, got -1.0 (overridden: planner.dwell=-1)"),
])
def test_bad_params_are_one_line_before_any_run(tmp_path, capsys, params, fragment):
    from mjdrift.cli.sweep import main

    (section, table), = params.items()
    (key, value), = table.items()
    (tmp_path / "p.toml").write_text(SMALL + f"[params]\n{section}.{key} = {value}\n")
    out = tmp_path / "out"
    assert main(["--config", str(tmp_path / "p.toml"), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and fragment in err, err
    assert not out.exists()
