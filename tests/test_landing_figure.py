"""scripts/landing_figure.py: the figure of each flip's landing against its prediction, from
run folders, and one-line refusals of arguments it cannot use."""

import json
import runpy
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "landing_figure.py"


def _script(monkeypatch, *args):
    monkeypatch.setattr(sys, "argv", [str(SCRIPT), *args])
    return runpy.run_path(str(SCRIPT), run_name="__main__")


def _run_folder(path: Path, landed: float) -> Path:
    path.mkdir()
    transitions = [{"direction": d, "predicted": {"e_pos": -0.03}, "actual": {"e_pos": landed},
                    "landing_bias": 0.01 * i}
                   for i in range(4) for d in ("ccw_to_cw", "cw_to_ccw")]
    (path / "summary.json").write_text(json.dumps({"transitions": transitions}))
    return path


def test_the_figure_is_written_and_the_means_printed(tmp_path, monkeypatch, capsys):
    a, b = _run_folder(tmp_path / "a", 0.08), _run_folder(tmp_path / "b", -0.01)
    out = tmp_path / "fig.png"
    with pytest.raises(SystemExit) as done:
        _script(monkeypatch, "--out", str(out), f"off={a}", f"on={b}")
    assert done.value.code == 0 and out.stat().st_size > 0
    text = capsys.readouterr().out
    assert "off ccw_to_cw: predicted mean -0.030 m, landed mean +0.080 m" in text
    assert "on cw_to_ccw: predicted mean -0.030 m, landed mean -0.010 m" in text


def test_bad_arguments_are_refused_in_one_line(tmp_path, monkeypatch):
    with pytest.raises(SystemExit, match="expected LABEL=RUN_DIR"):
        _script(monkeypatch, "--out", str(tmp_path / "f.png"), "no-label")
    with pytest.raises(SystemExit, match="summary.json not found"):
        _script(monkeypatch, "--out", str(tmp_path / "f.png"), f"x={tmp_path / 'none'}")
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "summary.json").write_text('{"transitions": []}')
    with pytest.raises(SystemExit, match="no planner transitions"):
        _script(monkeypatch, "--out", str(tmp_path / "f.png"), f"x={tmp_path / 'empty'}")
