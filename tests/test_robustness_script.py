"""mjdrift robustness: the fixed sweep of its twelve runs, the table rows it builds from the
sweep's rows (finished rows are reused, nothing is run again), and bad input."""

import json

from mjdrift.analysis.sweep import (
    RESULTS,
    ResultsFile,
    Row,
    RunMetrics,
    error_row,
    judge,
    library_dir,
)
from mjdrift.resources import shipped_library_dir


def _script():
    from mjdrift.cli import robustness

    return robustness


SUMMARY = {
    "bounded": True, "laps_completed": 5, "laps_requested": 5, "transitions_succeeded": 10,
    "transitions_attempted": 10, "entry_time_s": 9.7, "failure": None, "sim_time_s": 120.0,
    "settled": {"max_abs_e_pos": 0.1, "max_abs_e_slip": 0.2, "max_abs_e_dir": 0.05},
    "growth": {"first_lap": 1, "last_lap": 5, "e_pos": {"ratio": 1.1}, "e_slip": {"ratio": 0.9},
               "e_dir": {"ratio": None}, "within": True},
    "confined": {"within_box": True, "max_distance_to_circles_m": 0.44},
    "transitions": [{"settled": True, "actual": {"e_pos": -0.3, "e_slip": 0.05}},
                    {"settled": True, "actual": {"e_pos": 0.1, "e_slip": -0.02}}],
    "landing": {"count": 2, "mean_e_pos": 0.2, "worst_e_pos": 0.3, "worst_e_slip": 0.05},
    "off_circle": {"p99_m": 0.25, "max_m": 0.44,
                   "by_mode": {"sustained": {"samples": 90, "p99_m": 0.2, "max_m": 0.3}}},
}


def _case(name):
    return next(c for c in _script().load_config().cases if c.name == name)


def test_the_twelve_runs_of_the_fixed_sweep():
    config = _script().load_config()
    assert config.fixed and [c.name for c in config.cases] == [
        "figure8_20", "three_circle_10", "olympic_5", "online", "f08_own_lib",
        "f08_nominal_lib", "f12_own_lib", "f12_nominal_lib", "delay40", "noise_s0",
        "noise_s1", "noise_s2"]
    runs = {c.name: c for c in config.cases}
    assert (runs["figure8_20"].task, runs["figure8_20"].laps) == ("figure8", 20)
    assert (runs["three_circle_10"].task, runs["three_circle_10"].laps) == ("three_circle", 10)
    assert (runs["olympic_5"].task, runs["olympic_5"].laps) == ("olympic_rings", 5)
    assert runs["online"].reference == "online" and runs["delay40"].delay_ms == 40.0
    for name, scale in (("f08", 0.8), ("f12", 1.2)):
        own, nominal = runs[f"{name}_own_lib"], runs[f"{name}_nominal_lib"]
        assert own.friction_scale == nominal.friction_scale == scale
        assert library_dir(own.library) == shipped_library_dir() / f"friction_{scale}"
        assert library_dir(nominal.library) is None  # the run command's default library
    assert [(runs[f"noise_s{s}"].noise, runs[f"noise_s{s}"].seed) for s in range(3)] == \
        [(True, 0), (True, 1), (True, 2)]
    others = [c for c in config.cases if not c.name.startswith("noise")]
    assert not any(c.noise for c in others)
    assert all(c.start == "rest" and c.controller == "planner" for c in config.cases)
    assert all(c.reference == "table" for c in config.cases if c.name != "online")
    assert config.save_runs  # each run's folder, as the run command writes it


def test_reuses_rows_and_tabulates(tmp_path, capsys):
    metrics = RunMetrics.from_summary(SUMMARY)
    assert (metrics.landing_e_pos_max_m, metrics.landing_e_pos_mean_m) == (0.3, 0.2)
    assert (metrics.off_circle_p99_m, metrics.off_circle_sustained_p99_m) == (0.25, 0.2)
    sample = _case("delay40")
    ResultsFile(tmp_path / RESULTS).append(
        Row(sample.index, sample.name, sample, *judge(metrics, None), None, metrics, 30.0))
    assert _script().main(["--out", str(tmp_path), "--only", "delay40", "--quiet"]) == 0
    rows = json.loads((tmp_path / "robustness.json").read_text())
    assert rows[0]["run"] == "delay40" and rows[0]["transitions"] == "10/10"
    assert rows[0]["growth"] == {"e_pos": 1.1, "e_slip": 0.9, "e_dir": None}
    assert rows[0]["success"] and rows[0]["growth_within"]
    table = (tmp_path / "robustness.md").read_text()
    assert "| delay40 | yes | 5/5 | 10/10 | 0.100 | 0.200 | 0.050 | 1.10/0.90/- ok | True |" \
        in table
    assert "reused 1 finished runs" in capsys.readouterr().out


def test_a_failed_run_is_a_row_not_bounded(tmp_path, capsys):
    failed = {**SUMMARY, "bounded": False, "laps_completed": 3,
              "failure": "time limit 170 s reached after 3 of 5 laps"}
    metrics = RunMetrics.from_summary(failed)
    sample = _case("noise_s1")
    ResultsFile(tmp_path / RESULTS).append(Row(
        sample.index, sample.name, sample, *judge(metrics, failed["failure"]),
        failed["failure"], metrics, 50.0))
    assert _script().main(["--out", str(tmp_path), "--only", "noise_s1", "--quiet"]) == 1
    rows = json.loads((tmp_path / "robustness.json").read_text())
    assert rows[0]["bounded"] is False and rows[0]["laps"] == "3/5"
    assert not rows[0]["success"] and "time limit" in rows[0]["reason"]
    table = (tmp_path / "robustness.md").read_text()
    assert "| noise_s1 | NO | 3/5 | 10/10 |" in table
    assert "noise_s1: time limit 170 s reached after 3 of 5 laps" in table


def test_rows_of_other_runs_are_refused(tmp_path, capsys):
    sample = _case("delay40")
    other = type(sample)(**{**sample.to_dict(), "delay_ms": 30.0, "translation_m": (0, 0)})
    ResultsFile(tmp_path / RESULTS).append(error_row(other, "error: x"))
    assert _script().main(["--out", str(tmp_path), "--only", "delay40", "--quiet"]) == 2
    assert "another config or seed" in capsys.readouterr().err


def test_unknown_run_name_is_a_usage_error(capsys):
    assert _script().main(["--only", "figure9"]) == 2
    err = capsys.readouterr().err
    assert "invalid choice" in err and err.count("\n") == 1
