"""scripts/flip_prediction.py: each flip of a real closed-loop run compared with its prediction
(displacement, landing gap, speed excess), and one-line refusals of folders it cannot use."""

import json
import runpy
import sys
from pathlib import Path

import pytest

from mjdrift.cli.main import main as mjdrift_main

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "flip_prediction.py"


def _script(monkeypatch, *args):
    monkeypatch.setattr(sys, "argv", [str(SCRIPT), *args])
    return runpy.run_path(str(SCRIPT), run_name="__main__")


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("flip") / "run"
    assert mjdrift_main(["run", "figure8", "--laps", "1", "--out", str(out), "--quiet"]) == 0
    return out


def test_each_flip_is_compared_at_the_end_of_its_reference(run_dir, monkeypatch, capsys):
    with pytest.raises(SystemExit) as done:
        _script(monkeypatch, str(run_dir))
    assert done.value.code == 0
    text = capsys.readouterr().out
    assert "ccw_to_cw (1 flips)" in text and "cw_to_ccw (1 flips)" in text
    gaps = [float(line.split("landing gap")[1]) for line in text.splitlines()
            if "landing gap" in line]
    # predicted, car and reference per direction; the shipped library's flips fit the task.
    assert len(gaps) == 6 and all(abs(g) < 0.3 for g in gaps)
    assert "car speed - reference speed over the flip" in text
    assert (run_dir / "flip.png").stat().st_size > 0


def test_folders_it_cannot_use_are_refused_in_one_line(run_dir, tmp_path, monkeypatch, capsys):
    with pytest.raises(SystemExit) as done:
        _script(monkeypatch, str(tmp_path / "none"))
    assert done.value.code == 2
    err = capsys.readouterr().err
    assert "is not a finished run folder" in err and err.count("\n") == 1
    other = tmp_path / "other"
    other.mkdir()
    summary = json.loads((run_dir / "summary.json").read_text())
    summary["config"]["reference"] = "nearest"
    (other / "summary.json").write_text(json.dumps(summary))
    (other / "log.npz").write_bytes((run_dir / "log.npz").read_bytes())
    with pytest.raises(SystemExit) as done:
        _script(monkeypatch, str(other))
    assert done.value.code == 2 and "table reference" in capsys.readouterr().err
