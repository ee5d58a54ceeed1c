"""mjdrift robustness: the table rows it builds from run summaries, and bad input."""

import json

import pytest


def _script():
    from mjdrift.cli import robustness

    return robustness


SUMMARY = {
    "bounded": True, "laps_completed": 5, "laps_requested": 5, "transitions_succeeded": 10,
    "transitions_attempted": 10, "entry_time_s": 9.7, "failure": None,
    "settled": {"max_abs_e_pos": 0.1, "max_abs_e_slip": 0.2, "max_abs_e_dir": 0.05},
    "growth": {"first_lap": 1, "last_lap": 5, "e_pos": {"ratio": 1.1}, "e_slip": {"ratio": 0.9},
               "e_dir": {"ratio": None}},
    "confined": {"within_box": True, "max_distance_to_circles_m": 0.44},
}


def test_reuses_summaries_and_tabulates(tmp_path, capsys):
    module = _script()
    (tmp_path / "delay40").mkdir()
    (tmp_path / "delay40" / "summary.json").write_text(json.dumps(SUMMARY))
    assert module.main(["--out", str(tmp_path), "--only", "delay40", "--quiet"]) == 0
    rows = json.loads((tmp_path / "robustness.json").read_text())
    assert rows[0]["run"] == "delay40" and rows[0]["transitions"] == "10/10"
    assert rows[0]["growth"] == {"e_pos": 1.1, "e_slip": 0.9, "e_dir": None}
    table = (tmp_path / "robustness.md").read_text()
    assert "| delay40 | yes | 5/5 | 10/10 | 0.100 | 0.200 | 0.050 | 1.10/0.90/- | True |" in table


def test_unknown_run_name_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as exc:
        _script().main(["--only", "figure9"])
    assert exc.value.code == 2
    assert "invalid choice" in capsys.readouterr().err
