"""The build (mjdrift.primitives.build) end to end on a one-point grid: ideal -> MuJoCo ->
library, resume, what a changed configuration value redoes (and what a comment does not), the
provenance of values, the design model from --bicycle FILE or identified in the build, and
``calibrate.py --check``."""

import dataclasses
import json
import shutil
from pathlib import Path

import pytest

from mjdrift import params as _params
from mjdrift.design import bicycle as bk
from mjdrift.primitives import build, trajopt
from mjdrift.primitives.build import REPORT_FILE, STATE_FILE, calibrate_library
from mjdrift.primitives.calibration import load_calibration_config
from mjdrift.primitives.library import load_library
from mjdrift.primitives.trajopt import load_trajopt_config

ROOT = Path(__file__).resolve().parent.parent


def _script():
    from mjdrift.cli import calibrate

    return calibrate


@pytest.fixture(scope="module")
def configs():
    trajopt_config = load_trajopt_config()
    trajopt_config = dataclasses.replace(trajopt_config, grid=((1.9,), (-1.0,), (1.9,)))
    cal = load_calibration_config()
    # Loose acceptance so this test exercises the accept path whatever the current gap.
    cal = dataclasses.replace(cal, acceptance=dataclasses.replace(cal.acceptance,
                                                                  tolerance=50.0))
    return trajopt_config, cal


@pytest.fixture(scope="module")
def quick(configs):
    """One rollout per primitive (no re-solves): for the tests about the design model."""
    trajopt_config, cal = configs
    it = dataclasses.replace(cal.iteration, iterations=0.0)
    return trajopt_config, dataclasses.replace(cal, iteration=it)


@pytest.fixture(scope="module")
def built(tmp_path_factory, configs):
    out = tmp_path_factory.mktemp("library")
    report = calibrate_library(out, workers=1, progress=False, log=lambda s: None,
                               trajopt_config=configs[0], calibration_config=configs[1],
                               table=False)
    return out, report


def _manifest(out):
    return json.loads((out / "manifest.json").read_text())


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
    assert saved["design_model"]["origin"] == build.PACKAGED
    assert (out / "calibration.png").is_file()


def test_the_manifest_records_the_values_consumed(built, configs):
    out, _ = built
    prov = _manifest(out)["provenance"]
    inputs = prov["inputs"]
    assert set(inputs) == {"design", "trajopt", "calibration", "car"}
    assert inputs["design"]["bicycle"] == bk.load_bicycle().as_record()
    assert inputs["trajopt"]["grid"] == [[1.9], [-1.0], [1.9]] and "source" not in inputs[
        "trajopt"]
    assert inputs["calibration"]["acceptance"]["tolerance"] == 50.0
    assert set(inputs["car"]) == set(build.CAR_SECTIONS)
    assert "planner" not in inputs["car"] and "estimation" not in inputs["car"]
    assert inputs["car"]["tyre"]["friction"] == _params.load_params().tyre.friction
    design = prov["design_model"]
    assert design["origin"] == build.PACKAGED
    assert design["sha256"] == build.file_sha256(_params.CONFIG_DIR / "bicycle.toml")
    assert prov["friction_scale"] == 1.0 and prov["trajopt_converged"] == "1/1"
    assert prov["calibration"]["accepted"] == 2
    # No hashes of config files or sections any more: the values are the record.
    assert not {"config_sha256", "config_section_sha256"} & set(prov)
    state = json.loads((out / STATE_FILE).read_text())
    assert {e["settings_sha256"] for e in state.values()} == {build.settings_sha256(inputs)}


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


CONFIG_FILES = ("params.toml", "bicycle.toml", "trajopt.toml", "primitive.toml",
                "calibration.toml", "datadriven.toml")


@pytest.fixture
def copies(built, tmp_path, monkeypatch):
    """A copy of the built library and of the config files (the copy made the config
    directory, so the tests edit it, never mjdrift/config)."""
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


def _rerun(out, configs, **kwargs):
    logs = []
    report = calibrate_library(out, workers=1, progress=False, log=logs.append,
                               trajopt_config=configs[0], calibration_config=configs[1],
                               table=False, **kwargs)
    return report, "\n".join(logs)


def test_a_planner_edit_or_a_comment_redoes_nothing(copies, configs):
    out, cfg = copies
    _edit(cfg / "params.toml", "[planner]\n", "[planner]\n# retuned\n")
    _edit(cfg / "params.toml", "dwell = ", "dwell = 1.25 # ")
    _edit(cfg / "params.toml", "[tyre]\n", "[tyre]\n# a comment only\n")
    _edit(cfg / "bicycle.toml", "[provenance]\n", "[provenance]\nnote = \"edited\"\n")
    report, log = _rerun(out, configs)
    assert "ideal primitives: reusing 2" in log and "redoing" not in log
    assert report["resumed"] == 2 and report["accepted"] == 2


def test_a_tyre_edit_recalibrates_but_keeps_the_ideal_set(copies, configs):
    out, cfg = copies
    ideal_bytes = {p.name: p.read_bytes() for p in (out / "ideal").glob("*.json")}
    before = _params.load_params(cfg / "params.toml").tyre.friction
    _edit(cfg / "params.toml", "friction = ", "friction = 0.36 # ")
    report, log = _rerun(out, configs)
    assert "ideal primitives: reusing 2" in log
    assert (f"car.tyre.friction ({before} -> 0.36) changed since the recorded calibrations: "
            f"redoing all 2") in log
    assert report["resumed"] == 0 and report["accepted"] == 2
    assert {p.name: p.read_bytes() for p in (out / "ideal").glob("*.json")} == ideal_bytes
    assert _manifest(out)["provenance"]["inputs"]["car"]["tyre"]["friction"] == 0.36
    again, log = _rerun(out, configs)
    assert again["resumed"] == 2 and "redoing" not in log


def test_a_cleared_calibration_survives_an_interruption(copies, configs, monkeypatch):
    # The clear is recorded in the manifest at once: a resume after an interruption keeps
    # what was recalibrated since instead of clearing again.
    out, cfg = copies
    _edit(cfg / "params.toml", "beta_kp = ", "beta_kp = 1.1 # ")

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(build, "calibrate_many", interrupted)
    with pytest.raises(KeyboardInterrupt):
        _rerun(out, configs)
    assert not list((out / "real").glob("*.json"))
    assert json.loads((out / STATE_FILE).read_text()) == {}
    assert _manifest(out)["provenance"]["inputs"]["car"]["sustained"]["beta_kp"] == 1.1


def test_a_design_model_edit_re_solves(copies, configs):
    out, cfg = copies
    _edit(cfg / "bicycle.toml", "[bicycle]\n", "[bicycle]\n# comment\n")  # comments never count
    report, log = _rerun(out, configs)
    assert "reusing 2" in log and report["resumed"] == 2
    bike = bk.load_bicycle(cfg / "bicycle.toml")
    _edit(cfg / "bicycle.toml", "\nD = ", "\nD = 0.36 # ")
    report, log = _rerun(out, configs)
    assert f"design.bicycle.D ({bike.D} -> 0.36) changed since their build" in log
    assert "solving the trajectory optimisation grid" in log and report["resumed"] == 0


def test_check_command(built, capsys):
    out, _ = built
    script = _script()
    assert script.main(["--check", str(out)]) == 0
    printed = capsys.readouterr().out
    # Built with a one-point grid and a loose tolerance passed in, not the config files'
    # values: a build now would consume others, and --check says which.
    assert "2 real" in printed and "models match" in printed
    assert "stale (rebuild with mjdrift calibrate): trajopt.grid" in printed
    assert "calibration.acceptance.tolerance (50.0 ->" in printed


def test_check_command_refuses_damage(built, tmp_path, capsys):
    out = tmp_path / "library"
    shutil.copytree(built[0], out)
    victim = next((out / "real").glob("*.json"))
    victim.write_bytes(victim.read_bytes()[:100])
    assert _script().main(["--check", str(out)]) == 2
    err = capsys.readouterr().err
    assert victim.name in err and "calibrate.py" in err


def test_check_of_a_missing_library(tmp_path, capsys):
    assert _script().main(["--check", str(tmp_path / "nowhere")]) == 2
    assert "nowhere" in capsys.readouterr().err


def test_an_old_format_library_is_stale_and_rebuilt(copies, configs, capsys):
    out, _ = copies
    manifest = _manifest(out)
    for key in ("inputs", "design_model"):
        del manifest["provenance"][key]
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1))
    assert _script().main(["--check", str(out)]) == 0
    assert "stale (rebuild with mjdrift calibrate): built before config values were " \
           "recorded" in capsys.readouterr().out
    report, log = _rerun(out, configs)
    assert "no configuration values recorded since their build" in log
    assert "solving the trajectory optimisation grid" in log and report["resumed"] == 0


def test_the_removed_options_are_gone(capsys):
    for option in ("--upgrade-provenance", "--build-config"):
        assert _script().main([option, "x"]) == 2
        assert "unrecognized arguments" in capsys.readouterr().err


# --------------------------------------------------------------------------------------------
# Another car: the friction scale perturbs only the MuJoCo car
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def other_bicycle(tmp_path_factory):
    """A design model file as ``mjdrift identify --friction-scale 1.2`` writes one (here the
    packaged model with another D, one the packaged target suits: only the plumbing is
    tested)."""
    bike = bk.load_bicycle()
    path = tmp_path_factory.mktemp("design") / "bicycle.toml"
    bk.save_bicycle(dataclasses.replace(bike, D=0.35), path, {"source": "test",
                                                              "friction_scale": 1.2})
    return path


def test_a_design_model_from_a_bicycle_file(tmp_path, quick, other_bicycle):
    report, log = _rerun(tmp_path, quick, friction_scale=1.2, bicycle=other_bicycle)
    assert report["friction_scale"] == 1.2 and report["total"] == 2
    prov = _manifest(tmp_path)["provenance"]
    assert prov["design_model"] == {"origin": build.FILE, "path": str(other_bicycle.resolve()),
                                    "sha256": build.file_sha256(other_bicycle)}
    inputs = prov["inputs"]
    # The file's model as it is (nothing multiplies it by F), the car's friction scaled.
    assert inputs["design"]["bicycle"]["D"] == 0.35
    assert inputs["car"]["tyre"]["friction"] == pytest.approx(
        1.2 * _params.load_params().tyre.friction)
    assert inputs["calibration"] == json.loads(json.dumps(build.json_ready(
        build._without_source(quick[1]))))  # not scaled either
    assert prov["friction_scale"] == 1.2
    state = json.loads((tmp_path / STATE_FILE).read_text())
    assert all(entry["friction_scale"] == 1.2 for entry in state.values())
    # The library remembers the file: a changed file makes it stale, a resume redoes it.
    assert build.library_staleness(prov, ["ideal", "real"]) != []  # grid, tolerance passed in
    again, log = _rerun(tmp_path, quick, friction_scale=1.2, bicycle=other_bicycle)
    assert again["resumed"] == 2 and "reusing 2" in log


def test_identification_inside_the_build(tmp_path, quick, other_bicycle, monkeypatch):
    """F != 1 without a file: the design model is identified on the perturbed car (here a
    stand-in for identify_car(), which takes a minute; its own tests are elsewhere)."""
    calls = []

    def fake_identify(plan, out_dir, *, bicycle_path, structure, **kwargs):
        calls.append(plan)
        # The shipped libraries are planned on the paper's bicycle, not identify's default.
        assert structure == "bicycle"
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        shutil.copy(other_bicycle, bicycle_path)
        return {}

    from mjdrift.primitives import experiments

    monkeypatch.setattr(experiments, "identify_car", fake_identify)
    report, log = _rerun(tmp_path, quick, friction_scale=1.2)
    assert len(calls) == 1 and calls[0].friction_scale == 1.2
    assert calls[0].params().tyre.friction == pytest.approx(
        1.2 * _params.load_params().tyre.friction)
    assert "identifying the car with 1.2 x the tyre friction" in log
    prov = _manifest(tmp_path)["provenance"]
    assert prov["design_model"]["origin"] == build.IDENTIFIED
    design = prov["inputs"]["design"]
    assert design["bicycle"]["D"] == 0.35
    assert design["identified_on"]["car"] == prov["inputs"]["car"]
    assert design["identified_on"]["plan"]["friction_scale"] == 1.2
    assert report["accepted"] + len(report["rejected"]) == 2
    # Resumed: the identification is reused (same car, same plan), so is everything else.
    again, log = _rerun(tmp_path, quick, friction_scale=1.2)
    assert len(calls) == 1 and "reusing the one identified" in log and again["resumed"] == 2
    # The reuse key holds the car's MJCF: another model (its parameter values the same) does
    # not reuse the identification.
    key = build._identified_on(calls[0], calls[0].params())
    assert design["identified_on"]["models"] == key["models"] == build.lib.model_hashes()
    real_hashes = build.lib.model_hashes
    monkeypatch.setattr(build.lib, "model_hashes",
                        lambda: {**real_hashes(), "rc_car.xml": "0" * 64})
    assert build._identified_on(calls[0], calls[0].params()) != key


def test_a_fresh_build_deletes_the_identification_too(tmp_path):
    """calibrate --overwrite starts afresh: the design model identified in the library's
    folder goes with the rest, so it is identified again on the car as it is now."""
    from mjdrift.cli import guard

    (tmp_path / "identification").mkdir()
    (tmp_path / "identification" / "bicycle.toml").write_text("stale")
    (tmp_path / "manifest.json").write_text("{}")
    (tmp_path / "calibration_state.json").write_text("{}")
    (tmp_path / "notes.txt").write_text("the user's")
    with guard.OutputFolder("calibrate", tmp_path, overwrite=True):
        pass
    assert not (tmp_path / "identification").exists()
    assert not (tmp_path / "manifest.json").exists()
    assert (tmp_path / "notes.txt").read_text() == "the user's"


@pytest.mark.parametrize("argv, message", [
    (["--friction-scale", "0.8"], "needs its own --out"),
    (["--friction-scale", "9", "--out", "x"], "must be in [0.2, 5]"),
])
def test_calibrate_friction_scale_bad_input(argv, message, capsys):
    assert _script().main(argv) == 2
    assert message in capsys.readouterr().err


def test_calibrate_bicycle_bad_input(tmp_path, capsys):
    missing = tmp_path / "none.toml"
    assert _script().main(["--out", str(tmp_path / "a"), "--bicycle", str(missing)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--bicycle" in err and "none.toml" in err
    broken = tmp_path / "broken.toml"
    broken.write_text("schema_version = 1\n[bicycle]\nmass = 3.0\n")
    assert _script().main(["--out", str(tmp_path / "b"), "--bicycle", str(broken)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "missing key(s)" in err and "mjdrift identify" in err
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_no_converged_ideal_primitive_is_a_build_error(tmp_path, quick, monkeypatch):
    def nothing_converges(bike, config, progress=False):
        return [trajopt.IdealResult(p, False, "cold: IPOPT: Infeasible_Problem_Detected", None,
                                    0.0, 0.0, 0.0, 0)
                for p in trajopt.grid_points(config)]

    monkeypatch.setattr(trajopt, "solve_grid", nothing_converges)
    with pytest.raises(build.BuildError, match="converged at none of the 1 grid points with "
                                               "the design model .packaged bicycle.toml"):
        _rerun(tmp_path, quick)
