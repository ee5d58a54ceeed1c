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
