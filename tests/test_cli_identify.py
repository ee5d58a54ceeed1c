"""``mjdrift identify --friction-scale F``: only the MuJoCo car's tyre friction changes, F is
recorded in the report and the bicycle file, and a perturbed car's model never overwrites the
nominal one by default."""

from __future__ import annotations

import json

import pytest

from mjdrift.cli import identify
from mjdrift.design import bicycle as bk
from mjdrift.design import identification as ident
from mjdrift.params import load_params


def test_the_plan_carries_the_friction_scale():
    plan = ident.tiny_plan(friction_scale=0.8)
    assert plan.params().tyre.friction == pytest.approx(0.8 * load_params().tyre.friction)
    assert plan.to_dict()["friction_scale"] == 0.8
    assert ident.default_plan(friction_scale=1.2).friction_scale == 1.2
    assert ident.tiny_plan().params() == load_params()  # F = 1: the file's parameters as read


@pytest.mark.parametrize("argv, message", [
    (["--friction-scale", "0.8"], "--friction-scale needs its own --bicycle-out FILE"),
    (["--friction-scale", "9", "--dry-run"], "must be in [0.2, 5]"),
])
def test_friction_scale_bad_input(argv, message, tmp_path, capsys):
    assert identify.main([*argv, "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    assert not (tmp_path / "run").exists()


def test_tiny_identification_of_a_perturbed_car(tmp_path):
    out_file = tmp_path / "bicycle_0.8.toml"
    assert identify.main(["--tiny", "--friction-scale", "0.8", "--out", str(tmp_path / "run"),
                          "--workers", "2", "--no-progress", "--bicycle-out",
                          str(out_file)]) == 0
    report = json.loads((tmp_path / "run" / "identification.json").read_text())
    nominal = load_params().tyre.friction
    assert report["plan"]["friction_scale"] == 0.8
    assert "friction" not in report["vehicle"]  # nobody tells the identification the grip
    # The experiments start from the file's friction and measure the car's own grip.
    grip = report["grip"]
    assert grip["prior"] == nominal
    assert abs(grip["measured"] - 0.8 * nominal) < abs(grip["measured"] - nominal)
    assert report["provenance"]["friction_scale"] == 0.8
    _, prov = bk.load_bicycle_file(out_file)
    assert prov["friction_scale"] == 0.8 and prov["grip_measured"] == grip["measured"]
    assert report["bicycle_file"] == str(out_file)  # the final name, not the staged one
    assert _hidden(tmp_path, tmp_path / "run") == []


def _fake_identify(interrupt_after_model=False):
    """identify_car writing what the real one writes (the model to ``bicycle_path``, the
    report naming ``bicycle_record``), optionally interrupted after the model file."""

    def fake(plan, out_dir, *, bicycle_path=None, bicycle_record=None, log=print, **_):
        from pathlib import Path

        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        if bicycle_path is not None:
            Path(bicycle_path).write_text("new model\n")
            log(f"wrote {bicycle_path}")
        if interrupt_after_model:
            raise KeyboardInterrupt
        (out_dir / "identification.png").write_bytes(b"png")
        (out_dir / "identification.json").write_text(json.dumps(
            {"bicycle_file": None if bicycle_record is None else str(bicycle_record)}))
        return {}

    return fake


def _old_set(tmp_path):
    out, model = tmp_path / "run", tmp_path / "models" / "bicycle.toml"
    out.mkdir()
    model.parent.mkdir()
    (out / "identification.json").write_text('{"old": true}')
    model.write_text("old model\n")
    return out, model


def _hidden(*folders):
    return [p.name for f in folders for p in f.iterdir() if p.name.startswith(".")]


def test_the_model_and_its_report_are_replaced_as_one_set(tmp_path, monkeypatch, capsys):
    out, model = _old_set(tmp_path)
    monkeypatch.setattr(identify, "identify_car", _fake_identify())
    argv = ["--tiny", "--out", str(out), "--overwrite", "--bicycle-out", str(model),
            "--no-progress"]
    assert identify.main(argv) == 0
    assert model.read_text() == "new model\n"
    assert json.loads((out / "identification.json").read_text()) == {"bicycle_file": str(model)}
    assert f"wrote {model}" in capsys.readouterr().out  # the final name, not the staged one
    assert _hidden(out, model.parent) == []


def test_an_interrupt_before_the_report_keeps_the_old_model(tmp_path, monkeypatch, capsys):
    out, model = _old_set(tmp_path)
    monkeypatch.setattr(identify, "identify_car", _fake_identify(interrupt_after_model=True))
    argv = ["--tiny", "--out", str(out), "--overwrite", "--bicycle-out", str(model),
            "--no-progress"]
    assert identify.main(argv) == 130
    assert "interrupted by SIGINT" in capsys.readouterr().err
    assert model.read_text() == "old model\n"  # the old set: no new model without its report
    assert not (out / "identification.json").exists()  # --overwrite cleared the old report
    assert _hidden(out, model.parent) == []


def test_a_signal_while_the_files_move_waits_for_all_of_them(tmp_path, monkeypatch, capsys):
    import os
    import signal

    out, model = _old_set(tmp_path)
    monkeypatch.setattr(identify, "identify_car", _fake_identify())
    real_replace = os.replace
    calls = []

    def replace(source, target):
        if not calls:
            os.kill(os.getpid(), signal.SIGTERM)  # arrives between the first and second move
        calls.append(target)
        real_replace(source, target)

    monkeypatch.setattr(identify.os, "replace", replace)
    argv = ["--tiny", "--out", str(out), "--bicycle-out", str(model), "--no-progress",
            "--overwrite"]
    assert identify.main(argv) == 143
    assert "interrupted by SIGTERM" in capsys.readouterr().err
    assert [p.name for p in calls] == ["bicycle.toml", "identification.png",
                                       "identification.json"]  # the report last
    assert model.read_text() == "new model\n"
    assert json.loads((out / "identification.json").read_text()) == {"bicycle_file": str(model)}
    assert _hidden(out, model.parent) == []
