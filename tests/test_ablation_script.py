"""mjdrift ablation: the cases and variants it runs, stable sample indices, the per-variant
table from the sweep's rows (finished rows are reused, nothing is run), and bad input."""

import json

from mjdrift.analysis.sweep import RESULTS, ResultsFile, Row, RunMetrics, judge
from mjdrift.cli import ablation

SUMMARY = {
    "bounded": True, "laps_completed": 5, "laps_requested": 5, "transitions_succeeded": 10,
    "transitions_attempted": 10, "entry_time_s": 9.7, "failure": None, "sim_time_s": 120.0,
    "settled": {"max_abs_e_pos": 0.1, "max_abs_e_slip": 0.2, "max_abs_e_dir": 0.05},
    "growth": {"first_lap": 1, "last_lap": 5, "e_pos": {"ratio": 1.1}, "e_slip": {"ratio": 0.9},
               "e_dir": {"ratio": None}, "within": True},
    "confined": {"within_box": True, "max_distance_to_circles_m": 0.44},
    "landing": {"count": 10, "mean_e_pos": 0.2, "worst_e_pos": 0.3, "worst_e_slip": 0.05},
    "off_circle": {"p99_m": 0.25, "max_m": 0.44,
                   "by_mode": {"sustained": {"samples": 90, "p99_m": 0.2, "max_m": 0.3}}},
}


def test_the_cases_and_the_variants():
    config = ablation.load_config()
    assert [c.name for c in config.cases] == [
        "figure8_10", "three_circle_5", "olympic_3", "f08_own_lib", "f12_own_lib", "delay40",
        *(f"noise_s{s}" for s in range(5))]
    assert all(c.reference == "table" for c in config.cases)
    names = ablation.variants()
    assert names[:2] == ["tuned", "paper"] and len(names) == 2 + 2 * 8
    assert "tuned-approach" in names and "paper+approach" in names


def test_a_subset_keeps_the_indices_of_the_whole():
    config = ablation.load_config()
    whole = {s.name: s.index for s in ablation.samples(config, ablation.variants(),
                                                       [c.name for c in config.cases])}
    part = ablation.samples(config, ["paper+dwell"], ["delay40"])
    assert len(whole) == 18 * 11 and len(set(whole.values())) == len(whole)
    assert [(s.name, s.planner) for s in part] == [("paper+dwell/delay40", "paper+dwell")]
    assert part[0].index == whole["paper+dwell/delay40"]
    # A combination outside the eighteen comes after them.
    (combo,) = ablation.samples(config, ["tuned-dwell-approach"], ["delay40"])
    assert combo.index == 18 * 11 + 5 and combo.planner == "tuned-dwell-approach"


def test_the_table_from_finished_rows(tmp_path, capsys):
    config = ablation.load_config()
    metrics = RunMetrics.from_summary(SUMMARY)
    sample = ablation.samples(config, ["tuned"], ["delay40"])[0]
    ResultsFile(tmp_path / RESULTS).append(
        Row(sample.index, sample.name, sample, *judge(metrics, None), None, metrics, 30.0))
    assert ablation.main(["--out", str(tmp_path), "--variants", "tuned", "--cases", "delay40",
                          "--quiet"]) == 0
    data = json.loads((tmp_path / "ablation.json").read_text())
    (record,) = data["variants"]
    assert record["variant"] == "tuned" and record["bounded"] == 1
    assert record["landing_e_pos_mean_m"] == 0.2 and record["off_circle_p99_worst_m"] == 0.25
    assert record["off_circle_sustained_p99_mean_m"] == 0.2
    assert "| tuned | 1/1 | 1/1 | 10/10 | 0.200 | 0.300 | 0.250 | 0.250 | 0.200 | - |" in (
        tmp_path / "ablation.md").read_text()


def test_bad_input_is_one_line(tmp_path, capsys):
    assert ablation.main(["--variants", "tuned-warp", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "unknown planner addition(s) warp" in err and err.count("\n") == 1


def test_a_missing_case_library_is_one_line(tmp_path, capsys, monkeypatch):
    from mjdrift.analysis import sweep_config

    def missing(*args, **kwargs):
        raise sweep_config.SweepConfigError("ablation.toml: [[case]] 'f08_own_lib' library: "
                                            "'friction_0.8' is neither 'nominal', ...")

    monkeypatch.setattr(ablation, "load_sweep_config", missing)
    assert ablation.main(["--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "'friction_0.8'" in err and err.count("\n") == 1 and "Traceback" not in err
