"""The calibration pipeline end to end on a one-point grid: ideal -> MuJoCo -> library,
resume, what a config change redoes, ``calibrate.py --check`` and ``--upgrade-provenance``."""

import dataclasses
import json
import shutil
from pathlib import Path

import pytest

from mjdrift import params as _params
from mjdrift.primitives.calibration import load_calibration_config
from mjdrift.primitives.library import UNKNOWN, load_library
from mjdrift.primitives.pipeline import REPORT_FILE, STATE_FILE, calibrate_library
from mjdrift.primitives.trajopt import load_trajopt_config

ROOT = Path(__file__).resolve().parent.parent


def _script():
    from mjdrift.cli import calibrate

    return calibrate


@pytest.fixture(scope="module")
def configs():
    trajopt = load_trajopt_config()
    trajopt = dataclasses.replace(trajopt, grid=((1.9,), (-1.0,), (1.9,)))
    cal = load_calibration_config()
    # Loose acceptance so this test exercises the accept path whatever the current gap.
    cal = dataclasses.replace(cal, acceptance=dataclasses.replace(cal.acceptance,
                                                                  tolerance=50.0))
    return trajopt, cal


@pytest.fixture(scope="module")
def built(tmp_path_factory, configs):
    out = tmp_path_factory.mktemp("library")
    report = calibrate_library(out, workers=1, progress=False, log=lambda s: None,
                               trajopt_config=configs[0], calibration_config=configs[1],
                              table=False)
    return out, report


def test_one_point_grid_end_to_end(built):
    out, report = built
    assert report["total"] == 2 and report["accepted"] == 2 and report["rejected"] == []
    real = load_library(out, kind="real")
    assert len(real) == 2
    prim = real.primitives("ccw_to_cw")[0]
    assert prim.kind == "real"
    entry = json.loads((out / STATE_FILE).read_text())
    assert all(e["accepted"] for e in entry.values())
    saved = json.loads((out / REPORT_FILE).read_text())
    assert saved["accepted"] == 2 and saved["wall_time_s"] > 0
    assert (out / "calibration.png").is_file()


def test_resume_does_only_what_is_missing(built, configs):
    out, first = built
    again = calibrate_library(out, workers=1, progress=False, log=lambda s: None,
                              trajopt_config=configs[0], calibration_config=configs[1],
                              table=False)
    assert again["resumed"] == 2 and again["accepted"] == first["accepted"]
    # An interruption that lost one primitive: only that one is redone, with the same result.
    state = json.loads((out / STATE_FILE).read_text())
    lost = next(iter(state))
    (out / "real" / lost).unlink()
    del state[lost]
    (out / STATE_FILE).write_text(json.dumps(state))
    resumed = calibrate_library(out, workers=1, progress=False, log=lambda s: None,
                                trajopt_config=configs[0], calibration_config=configs[1],
                              table=False)
    assert resumed["resumed"] == 1 and resumed["accepted"] == 2


CONFIG_FILES = ("params.toml", "bicycle.toml", "trajopt.toml", "calibration.toml",
                "datadriven.toml")  # datadriven: the planner's candidates (check_library)


@pytest.fixture
def copies(built, tmp_path, monkeypatch):
    """A copy of the built library and of the config files it hashes (the copy made the
    config directory, so the tests edit it, never mjdrift/config)."""
    out = tmp_path / "library"
    shutil.copytree(built[0], out)
    cfg = tmp_path / "config"
    cfg.mkdir()
    for name in CONFIG_FILES:
        shutil.copy(_params.CONFIG_DIR / name, cfg / name)
    monkeypatch.setattr(_params, "CONFIG_DIR", cfg)
    return out, cfg


def _edit(path, old, new):
    text = path.read_text()
    assert old in text, f"{old!r} not in {path}"
    path.write_text(text.replace(old, new, 1))


def _rerun(out, configs):
    logs = []
    report = calibrate_library(out, workers=1, progress=False, log=logs.append,
                               trajopt_config=configs[0], calibration_config=configs[1],
                               table=False)
    return report, "\n".join(logs)


def test_the_build_records_what_it_can_vouch_for(built):
    prov = json.loads((built[0] / "manifest.json").read_text())["provenance"]
    sections = prov["config_section_sha256"]
    assert {"sim", "tyre", "planner"} <= set(sections["params.toml"])
    # The calibration settings were passed in (loose tolerance), not calibration.toml's.
    assert sections["calibration.toml"] == UNKNOWN
    assert load_library(built[0], "real").unverified == ["calibration.toml"]


def test_a_planner_edit_or_a_comment_redoes_nothing(copies, configs):
    out, cfg = copies
    _edit(cfg / "params.toml", "[planner]\n", "[planner]\n# retuned\n")
    _edit(cfg / "params.toml", "dwell = ", "dwell = 1.25 # ")
    _edit(cfg / "params.toml", "[tyre]\n", "[tyre]\n# a comment only\n")
    report, log = _rerun(out, configs)
    assert "ideal primitives: reusing 2" in log and "redoing" not in log
    assert report["resumed"] == 2 and report["accepted"] == 2


def test_a_tyre_edit_recalibrates_but_keeps_the_ideal_set(copies, configs):
    out, cfg = copies
    ideal_bytes = {p.name: p.read_bytes() for p in (out / "ideal").glob("*.json")}
    _edit(cfg / "params.toml", "friction = ", "friction = 0.36 # ")
    report, log = _rerun(out, configs)
    assert "ideal primitives: reusing 2" in log
    assert "params.toml[tyre] changed since the recorded calibrations: redoing all 2" in log
    assert report["resumed"] == 0 and report["accepted"] == 2
    assert {p.name: p.read_bytes() for p in (out / "ideal").glob("*.json")} == ideal_bytes
    assert load_library(out, "real").stale == []  # the manifest records the new [tyre]
    again, log = _rerun(out, configs)
    assert again["resumed"] == 2 and "redoing" not in log


def test_a_cleared_calibration_survives_an_interruption(copies, configs, monkeypatch):
    # The clear is recorded in the manifest at once: a resume after an interruption keeps
    # what was recalibrated since instead of clearing again.
    from mjdrift.primitives import pipeline

    out, cfg = copies
    _edit(cfg / "params.toml", "beta_kp = ", "beta_kp = 1.1 # ")

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(pipeline, "calibrate_many", interrupted)
    with pytest.raises(KeyboardInterrupt):
        _rerun(out, configs)
    assert not list((out / "real").glob("*.json"))
    assert json.loads((out / STATE_FILE).read_text()) == {}
    assert pipeline._stale_calibrations(out) == []


def test_an_ideal_dependency_edit_re_solves(copies, configs):
    out, cfg = copies
    _edit(cfg / "trajopt.toml", "[ocp]\n", "[ocp]\n# comment\n")  # comments never count
    report, log = _rerun(out, configs)
    assert "reusing 2" in log and report["resumed"] == 2
    _edit(cfg / "params.toml", "[steering]\n", "[steering]\nunused = 1\n")  # hash only
    report, log = _rerun(out, configs)
    assert "params.toml[steering] changed since their build" in log
    assert "solving the trajectory optimisation grid" in log and report["resumed"] == 0


def _old_style(out):
    manifest = json.loads((out / "manifest.json").read_text())
    for key in ("config_section_sha256", "section_hashes_added"):
        manifest["provenance"].pop(key, None)
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")


def test_upgrade_provenance_command(copies, capsys):
    out, cfg = copies
    _old_style(out)
    script = _script()
    assert script.main(["--check", str(out)]) == 0
    assert "not verified (content at the build unknown): calibration.toml" in (
        capsys.readouterr().out)
    assert script.main(["--upgrade-provenance", str(out)]) == 0
    printed = capsys.readouterr().out
    # Built with a loose tolerance, not calibration.toml's: the library disproves the file.
    assert "added config section hashes" in printed and "recorded as unknown" in printed
    assert "calibrated with other settings" in printed and "models match" in printed
    prov = json.loads((out / "manifest.json").read_text())["provenance"]
    assert prov["section_hashes_added"]["by"] == "scripts/calibrate.py --upgrade-provenance"
    assert prov["config_section_sha256"]["calibration.toml"] == UNKNOWN
    assert len(load_library(out, "real")) == 2
    assert script.main(["--upgrade-provenance", str(out)]) == 0
    assert "already records" in capsys.readouterr().out


def test_upgrade_provenance_command_refuses(copies, capsys, tmp_path):
    out, cfg = copies
    _old_style(out)
    data = (out / "manifest.json").read_bytes()
    _edit(cfg / "params.toml", "[planner]\n", "[planner]\n# retuned\n")
    script = _script()
    assert script.main(["--upgrade-provenance", str(out)]) == 2
    err = capsys.readouterr().err
    assert "cannot add config section hashes" in err and "params.toml has sha256" in err
    assert (out / "manifest.json").read_bytes() == data
    assert script.main(["--build-config", str(cfg)]) == 2
    assert "needs --upgrade-provenance" in capsys.readouterr().err
    assert script.main(["--upgrade-provenance", str(out), "--build-config",
                        str(tmp_path / "nowhere")]) == 2
    assert "not a directory" in capsys.readouterr().err


def test_check_command(built, capsys):
    out, _ = built
    script = _script()
    assert script.main(["--check", str(out)]) == 0
    assert "real" in capsys.readouterr().out
    victim = next((out / "real").glob("*.json"))
    victim.write_bytes(victim.read_bytes()[:100])
    assert script.main(["--check", str(out)]) == 2
    err = capsys.readouterr().err
    assert victim.name in err and "calibrate.py" in err


def test_check_of_a_missing_library(tmp_path, capsys):
    assert _script().main(["--check", str(tmp_path / "nowhere")]) == 2
    assert "nowhere" in capsys.readouterr().err


def test_scaled_design_moves_the_drift_with_the_grip():
    from mjdrift.bicycle import load_bicycle
    from mjdrift.primitives.pipeline import _scaled_design

    bike, config = load_bicycle(), load_trajopt_config()
    assert _scaled_design(bike, config, 1.0) == (bike, config)
    bike2, config2 = _scaled_design(bike, config, 0.81)
    assert bike2.D == pytest.approx(0.81 * bike.D)
    assert config2.target == pytest.approx((0.9 * config.target[0], config.target[1],
                                            0.9 * config.target[2]))
    assert config2.grid[1] == config.grid[1]  # sideslip angles stay
    assert config2.grid[2] == pytest.approx(tuple(0.9 * v for v in config.grid[2]))
    assert config2.ocp.V_max == pytest.approx(0.9 * config.ocp.V_max)


def test_one_point_library_at_other_friction_records_it(tmp_path, configs):
    trajopt, cal = configs
    report = calibrate_library(tmp_path, workers=1, progress=False, log=lambda _: None,
                               trajopt_config=trajopt, calibration_config=cal, table=False,
                               friction_scale=0.8)
    assert report["friction_scale"] == 0.8
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["provenance"]["friction_scale"] == 0.8
    assert manifest["provenance"]["bicycle"]["D"] < load_library(
        ROOT / "primitives", kind="ideal").provenance["bicycle"]["D"]
    state = json.loads((tmp_path / STATE_FILE).read_text())
    assert all(entry["friction_scale"] == 0.8 for entry in state.values())


@pytest.mark.parametrize("argv, message", [
    (["--friction-scale", "0.8"], "needs its own --out"),
    (["--friction-scale", "9", "--out", "x"], "must be in [0.2, 5]"),
])
def test_calibrate_friction_scale_bad_input(argv, message, capsys):
    assert _script().main(argv) == 2
    assert message in capsys.readouterr().err
