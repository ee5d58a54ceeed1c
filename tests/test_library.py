"""The primitive library on disk: round trip, manifest, every corruption refused, staleness
judged on the config sections the primitives depend on, and the provenance upgrade."""

from __future__ import annotations

import json
import re
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from mjdrift import params as _params
from mjdrift.primitives import library as lb
from mjdrift.primitives.library import LibraryError, check_library, load_library
from mjdrift.primitives.primitive import Primitive


def _primitive(r0, b0, v0, kind="ideal", n=210):
    s = np.linspace(0.0, 1.0, n)
    tau = np.column_stack([
        (1 - s) * r0 - 1.9 * s, (1 - s) * b0 + s, (1 - s) * v0 + 1.9 * s,
        60.0 + 40.0 * np.sin(3 * s), 0.3 * np.cos(5 * s) / 3.0,
    ])  # fmt: skip
    return Primitive(direction="ccw_to_cw", kind=kind, dt=0.01, tau=tau, dx_b=2.0 + 0.1 * r0,
                     dy_b=1.0 / 3.0, dpsi=-0.7, grid_point=(r0, b0, v0),
                     info={"status": "Solve_Succeeded", "cost": 0.18})  # fmt: skip


GRID = [(r, b, v) for r in (1.5, 1.9, 2.3) for b in (-0.7, -1.0, -1.3) for v in (1.5, 1.9, 2.3)]


@pytest.fixture
def library_dir(tmp_path):
    prims = [_primitive(*g) for g in GRID]
    for prim in prims + [p.mirrored() for p in prims]:
        lb.save_primitive(tmp_path, prim)
    lb.write_manifest(tmp_path, {"builder": "test"})
    return tmp_path


def _manifest(directory):
    return json.loads((directory / "manifest.json").read_text())


def _rewrite_manifest(directory, manifest):
    (directory / "manifest.json").write_text(json.dumps(manifest))


def _rehash(directory, rel):
    # Make the manifest agree with an edited file, to reach the checks behind the sha256.
    manifest = _manifest(directory)
    for entry in manifest["files"]:
        if entry["path"] == rel:
            entry["sha256"] = lb._sha256_file(directory / rel)
    _rewrite_manifest(directory, manifest)


def test_round_trip_is_exact_and_fast(library_dir):
    start = time.perf_counter()
    lib = load_library(library_dir, kind="ideal")
    elapsed = time.perf_counter() - start
    assert elapsed < 1.0
    assert len(lib) == 54
    originals = {g: _primitive(*g) for g in GRID}
    for prim in lib.primitives("ccw_to_cw"):
        ref = originals[prim.grid_point]
        assert np.array_equal(prim.tau, ref.tau)  # floats written as round-trip repr
        assert prim.displacement == ref.displacement and prim.dt == ref.dt
        assert prim.info == ref.info
    cw = lib.primitives("cw_to_ccw")
    assert all(p.direction == "cw_to_ccw" and p.info["mirrored_from"] == "ccw_to_cw" for p in cw)
    states = lib.initial_states("ccw_to_cw")
    assert states.shape == (27, 3)
    assert sorted(map(tuple, states)) == sorted(GRID)
    assert lib.initial_states("cw_to_ccw") == pytest.approx(-lib.initial_states("ccw_to_cw")
                                                             * [1, 1, -1])  # fmt: skip
    prov = lib.provenance
    assert prov["builder"] == "test"
    assert set(prov["model_sha256"]) == {"rc_car.xml", "scene.xml"}
    assert set(prov["config_sha256"]) == {"params.toml", "bicycle.toml", "trajopt.toml"}
    sections = prov["config_section_sha256"]
    assert set(sections) == {"params.toml", "bicycle.toml", "trajopt.toml", "calibration.toml"}
    assert {"schema_version", "sim", "tyre", "planner"} <= set(sections["params.toml"])
    assert all(len(h) == 64 for h in sections["calibration.toml"].values())
    assert {"mjdrift", "mujoco", "casadi", "numpy"} <= set(prov["versions"])
    assert isinstance(prov["friction"], float)


def test_layout_readme_and_no_temporaries(library_dir):
    names = sorted(p.name for p in (library_dir / "ideal").iterdir())
    assert "ccw_to_cw_r1.9_b-1.0_v1.9.json" in names
    assert "cw_to_ccw_r-1.9_b1.0_v1.9.json" in names
    assert len(names) == 54
    assert "schema_version" in (library_dir / "README.md").read_text()
    assert not list(library_dir.rglob("*.tmp"))
    manifest = _manifest(library_dir)
    assert manifest["schema_version"] == lb.LIBRARY_SCHEMA_VERSION
    assert len(manifest["files"]) == 54 and all(len(e["sha256"]) == 64 for e in manifest["files"])


def test_check_library_summary(library_dir):
    summary = check_library(library_dir, planner=False)
    assert "54 ideal" in summary and "models match" in summary and "\n" not in summary
    # The planner needs real primitives: an ideal set alone does not pass the check.
    with pytest.raises(LibraryError, match="lists no real primitives"):
        check_library(library_dir)


def test_wrong_kind_is_refused(library_dir):
    with pytest.raises(LibraryError, match="no real primitives"):
        load_library(library_dir, kind="real")


def test_unlisted_files_are_ignored(library_dir):
    lb.save_primitive(library_dir, _primitive(3.0, -1.0, 1.9))  # e.g. left by an interrupted run
    assert len(load_library(library_dir, kind="ideal")) == 54


def test_missing_directory(tmp_path):
    with pytest.raises(LibraryError, match="not found.*calibrate.py"):
        load_library(tmp_path / "nowhere", kind="ideal")


def test_missing_manifest(library_dir):
    (library_dir / "manifest.json").unlink()
    with pytest.raises(LibraryError, match="manifest.json is missing.*calibrate.py"):
        load_library(library_dir, kind="ideal")


def test_truncated_file(library_dir):
    rel = "ideal/ccw_to_cw_r1.9_b-1.0_v1.9.json"
    path = library_dir / rel
    path.write_bytes(path.read_bytes()[:500])
    with pytest.raises(LibraryError, match=r"ccw_to_cw_r1\.9_b-1\.0_v1\.9\.json: sha256"):
        load_library(library_dir, kind="ideal")
    _rehash(library_dir, rel)  # even with a matching hash, the JSON itself is refused
    with pytest.raises(LibraryError, match="corrupt or truncated JSON"):
        load_library(library_dir, kind="ideal")
    with pytest.raises(LibraryError, match="corrupt or truncated"):
        lb.write_manifest(library_dir)


def test_edited_bytes_fail_the_sha256(library_dir):
    path = library_dir / "ideal" / "cw_to_ccw_r-2.3_b1.3_v2.3.json"
    data = bytearray(path.read_bytes())
    i = data.index(b'"dx_b":') + 7
    data[i] = ord("9") if data[i] != ord("9") else ord("8")
    path.write_bytes(bytes(data))
    with pytest.raises(LibraryError, match="cw_to_ccw_r-2.3_b1.3_v2.3.json: sha256 does not"):
        load_library(library_dir, kind="ideal")


def test_missing_listed_file(library_dir):
    (library_dir / "ideal" / "ccw_to_cw_r1.5_b-0.7_v1.5.json").unlink()
    with pytest.raises(LibraryError, match="listed in the manifest but missing"):
        load_library(library_dir, kind="ideal")


def test_wrong_schema_version(library_dir):
    manifest = _manifest(library_dir)
    manifest["schema_version"] = 99
    _rewrite_manifest(library_dir, manifest)
    with pytest.raises(LibraryError, match="schema_version 99.*calibrate.py"):
        load_library(library_dir, kind="ideal")


def test_wrong_schema_version_in_a_primitive(library_dir):
    rel = "ideal/ccw_to_cw_r1.9_b-1.0_v1.9.json"
    doc = json.loads((library_dir / rel).read_text())
    doc["schema_version"] = 0
    (library_dir / rel).write_text(json.dumps(doc))
    _rehash(library_dir, rel)
    with pytest.raises(LibraryError, match=r"v1\.9\.json: schema_version 0"):
        load_library(library_dir, kind="ideal")


def test_model_hash_mismatch(library_dir):
    manifest = _manifest(library_dir)
    manifest["provenance"]["model_sha256"]["rc_car.xml"] = "0" * 64
    _rewrite_manifest(library_dir, manifest)
    with pytest.raises(LibraryError, match="different car: rc_car.xml.*scripts/calibrate.py"):
        load_library(library_dir, kind="ideal")
    with pytest.raises(LibraryError, match="different car"):
        check_library(library_dir)


@pytest.mark.parametrize("edit, message", [
    (lambda d: d.update(tau=[row[:4] for row in d["tau"]]), r"tau has shape \(210, 4\)"),
    (lambda d: d.update(tau=d["tau"][:1]), r"tau has shape \(1, 5\)"),
    (lambda d: d.update(grid_point=[1.9, -1.0]), r"grid_point has shape \(2,\)"),
    (lambda d: d.pop("dpsi"), "missing field"),
    (lambda d: d.update(direction="sideways"), "invalid primitive"),
    (lambda d: d.update(dt="fast"), "must be numbers"),
])  # fmt: skip
def test_malformed_primitive(library_dir, edit, message):
    rel = "ideal/ccw_to_cw_r1.9_b-1.0_v1.9.json"
    doc = json.loads((library_dir / rel).read_text())
    edit(doc)
    (library_dir / rel).write_text(json.dumps(doc))
    _rehash(library_dir, rel)
    with pytest.raises(LibraryError, match=message):
        load_library(library_dir, kind="ideal")


def test_config_changes_are_reported_not_fatal(library_dir):
    manifest = _manifest(library_dir)
    manifest["provenance"]["config_section_sha256"]["bicycle.toml"]["bicycle"] = "0" * 64
    _rewrite_manifest(library_dir, manifest)
    lib = load_library(library_dir, kind="ideal")
    assert lib.stale == ["bicycle.toml[bicycle]"] and lib.unverified == []
    assert "changed since the build: bicycle.toml[bicycle]" in check_library(library_dir,
                                                                             planner=False)


# --------------------------------------------------------------------------------------------
# Staleness per config section, on a copy of the config files (never mjdrift/config itself)
# --------------------------------------------------------------------------------------------

CONFIG_FILES = ("params.toml", "bicycle.toml", "trajopt.toml", "calibration.toml",
                "datadriven.toml")  # datadriven: the planner's candidates (check_library)


@pytest.fixture
def config_dir(tmp_path, monkeypatch):
    """A copy of the config files the library hashes, made the config directory."""
    cfg = tmp_path / "config"
    cfg.mkdir()
    for name in CONFIG_FILES:
        shutil.copy(_params.CONFIG_DIR / name, cfg / name)
    monkeypatch.setattr(_params, "CONFIG_DIR", cfg)
    return cfg


@pytest.fixture
def both_kinds(tmp_path, config_dir):
    """A small library with ideal and real primitives, built against ``config_dir``."""
    directory = tmp_path / "library"
    for kind in ("ideal", "real"):
        for g in GRID[:3]:
            prim = _primitive(*g, kind=kind)
            lb.save_primitive(directory, prim)
            lb.save_primitive(directory, prim.mirrored())
    lb.write_manifest(directory, {"builder": "test"})
    return directory


def _set_value(path, section, key, value):
    """Set ``key`` of ``[section]`` of a TOML file to the TOML text ``value``."""
    lines = path.read_text().splitlines(keepends=True)
    current = None
    for i, line in enumerate(lines):
        stripped = line.strip()
        if stripped.startswith("["):
            current = stripped.strip("[]")
        elif current == section and re.match(rf"{re.escape(key)}\s*=", stripped):
            lines[i] = f"{key} = {value}\n"
            path.write_text("".join(lines))
            return
    raise AssertionError(f"no {key} in [{section}] of {path}")


def _stale(directory):
    return {kind: load_library(directory, kind).stale for kind in ("ideal", "real")}


def _to_old_style(directory):
    # The provenance of a library built before section hashes were recorded.
    manifest = _manifest(directory)
    del manifest["provenance"]["config_section_sha256"]
    _rewrite_manifest(directory, manifest)


def _comments_and_layout(cfg):
    path = cfg / "params.toml"
    text = path.read_text().replace("[tyre]\n", "[tyre]\n# a new comment\n\n")
    path.write_text(text + "\n# trailing comment\n")


@pytest.mark.parametrize("edit", [
    _comments_and_layout,
    lambda cfg: _set_value(cfg / "params.toml", "planner", "dwell", "2.0"),
    lambda cfg: _set_value(cfg / "params.toml", "planner", "tracking_yaw_gain", "0.5"),
    lambda cfg: _set_value(cfg / "params.toml", "estimation", "accel_psd", "3.0"),
    lambda cfg: _set_value(cfg / "params.toml", "entry", "speed", "1.0"),
    lambda cfg: _set_value(cfg / "params.toml", "settle", "hold", "2.0"),
    lambda cfg: (cfg / "calibration.toml").write_text(
        (cfg / "calibration.toml").read_text() + "# only a comment\n"),
], ids=["comments", "planner", "planner-yaw-gain", "estimation", "entry", "settle",
        "calibration-comment"])  # fmt: skip
def test_edits_the_library_does_not_depend_on_are_not_stale(both_kinds, config_dir, edit):
    edit(config_dir)
    assert _stale(both_kinds) == {"ideal": [], "real": []}
    summary = check_library(both_kinds)
    assert "changed since the build" not in summary and "not verified" not in summary


@pytest.mark.parametrize("edit, ideal, real", [
    (lambda cfg: _set_value(cfg / "params.toml", "tyre", "friction", "0.3"),
     [], ["params.toml[tyre]"]),
    (lambda cfg: _set_value(cfg / "params.toml", "sustained", "beta_kp", "1.5"),
     [], ["params.toml[sustained]"]),
    (lambda cfg: _set_value(cfg / "params.toml", "checks", "max_tilt", "0.9"),
     [], ["params.toml[checks]"]),
    (lambda cfg: _set_value(cfg / "params.toml", "sim", "gravity", "9.8"),
     ["params.toml[sim]"], ["params.toml[sim]"]),
    (lambda cfg: _set_value(cfg / "params.toml", "steering", "max_angle", "0.4"),
     ["params.toml[steering]"], ["params.toml[steering]"]),
    (lambda cfg: _set_value(cfg / "calibration.toml", "tracking", "k_V", "41.0"),
     [], ["calibration.toml[tracking]"]),
    (lambda cfg: _set_value(cfg / "calibration.toml", "iteration", "gain", "0.5"),
     [], ["calibration.toml[iteration]"]),
    (lambda cfg: _set_value(cfg / "trajopt.toml", "ocp", "N", "61"),
     ["trajopt.toml[ocp]"], ["trajopt.toml[ocp]"]),
    (lambda cfg: _set_value(cfg / "bicycle.toml", "provenance", "date", '"2030-01-01"'),
     ["bicycle.toml[provenance]"], ["bicycle.toml[provenance]"]),
])  # fmt: skip
def test_edits_of_a_dependency_are_stale_and_named(both_kinds, config_dir, edit, ideal, real):
    edit(config_dir)
    assert _stale(both_kinds) == {"ideal": ideal, "real": real}
    assert f"; changed since the build: {', '.join(real)}" in check_library(both_kinds)


def test_another_control_period_is_refused_not_stale(both_kinds, config_dir):
    # The planner steps primitives one sample per control period: other samples cannot be used.
    _set_value(config_dir / "params.toml", "sim", "control_dt", "0.02")
    for kind in ("ideal", "real"):
        with pytest.raises(LibraryError, match=r"dt 0\.01 s is not the control period 0\.02 s"):
            load_library(both_kinds, kind)
    assert len(load_library(both_kinds, "real", control_dt=0.01)) == 6


def test_several_edits_name_each_section(both_kinds, config_dir):
    _set_value(config_dir / "params.toml", "tyre", "friction", "0.3")
    _set_value(config_dir / "params.toml", "planner", "dwell", "2.0")
    _set_value(config_dir / "calibration.toml", "guide", "window", "1.5")
    assert _stale(both_kinds)["real"] == ["params.toml[tyre]", "calibration.toml[guide]"]


def test_a_missing_or_broken_config_file_is_stale_not_an_error(both_kinds, config_dir):
    (config_dir / "calibration.toml").write_text("not [valid toml")
    assert load_library(both_kinds, "real").stale == ["calibration.toml"]
    (config_dir / "calibration.toml").unlink()
    assert load_library(both_kinds, "real").stale == ["calibration.toml (missing)"]
    assert load_library(both_kinds, "ideal").stale == []


def test_old_style_provenance_is_judged_on_whole_files(both_kinds, config_dir):
    _to_old_style(both_kinds)
    real = load_library(both_kinds, "real")
    assert real.stale == [] and real.unverified == ["calibration.toml"]
    assert load_library(both_kinds, "ideal").unverified == []
    assert check_library(both_kinds).endswith(
        "; not verified (content at the build unknown): calibration.toml")
    _comments_and_layout(config_dir)  # any byte counts for the old provenance
    assert _stale(both_kinds) == {"ideal": ["params.toml"], "real": ["params.toml"]}
    assert "; changed since the build: params.toml;" in check_library(both_kinds)


def test_unknown_calibration_config_is_reported_not_stale(both_kinds, config_dir):
    manifest = _manifest(both_kinds)
    manifest["provenance"]["config_section_sha256"]["calibration.toml"] = lb.UNKNOWN
    _rewrite_manifest(both_kinds, manifest)
    _set_value(config_dir / "calibration.toml", "tracking", "k_V", "41.0")
    real = load_library(both_kinds, "real")
    assert real.stale == [] and real.unverified == ["calibration.toml"]
    assert "not verified (content at the build unknown): calibration.toml" in check_library(
        both_kinds)
    assert load_library(both_kinds, "ideal").unverified == []  # not an ideal dependency


def test_every_dependency_is_a_known_section():
    # A typo in LIBRARY_DEPENDENCIES would silently never be judged.
    params_sections = set(lb.config_section_hashes()["params.toml"])
    for kind, deps in lb.LIBRARY_DEPENDENCIES.items():
        assert kind in lb.KINDS
        sections = deps["params.toml"]
        assert set(sections) <= params_sections, set(sections) - params_sections
        assert not {"planner", "estimation", "entry", "settle"} & set(sections)
    assert set(lb.LIBRARY_DEPENDENCIES["ideal"]["params.toml"]) < set(
        lb.LIBRARY_DEPENDENCIES["real"]["params.toml"])


# --------------------------------------------------------------------------------------------
# upgrade_provenance: section hashes for libraries built before they were recorded
# --------------------------------------------------------------------------------------------


def test_upgrade_adds_section_hashes_when_the_files_match(both_kinds, config_dir):
    _to_old_style(both_kinds)
    before = _manifest(both_kinds)
    message = lb.upgrade_provenance(both_kinds, by="test")
    assert "added config section hashes" in message and "recorded as unknown" in message
    after = _manifest(both_kinds)
    prov = after["provenance"]
    now = lb.config_section_hashes()
    for name in ("params.toml", "bicycle.toml", "trajopt.toml"):
        assert prov["config_section_sha256"][name] == now[name]
    # No calibration state in this library: calibration.toml cannot be vouched for.
    assert prov["config_section_sha256"]["calibration.toml"] == lb.UNKNOWN
    added = prov["section_hashes_added"]
    assert added["by"] == "test" and added["utc"]
    assert added["calibration.toml"].startswith("unknown: no readable calibration_state.json")
    assert set(added["from"]) == {"params.toml", "bicycle.toml", "trajopt.toml"}
    # Only the provenance changed; the library still loads, now judged per section.
    assert {k: v for k, v in after.items() if k != "provenance"} == {
        k: v for k, v in before.items() if k != "provenance"}
    assert {k: v for k, v in prov.items() if k not in (
        "config_section_sha256", "section_hashes_added")} == before["provenance"]
    _set_value(config_dir / "params.toml", "planner", "dwell", "2.0")
    assert _stale(both_kinds) == {"ideal": [], "real": []}
    assert "not verified (content at the build unknown): calibration.toml" in check_library(
        both_kinds)
    data = (both_kinds / "manifest.json").read_bytes()
    assert "already" in lb.upgrade_provenance(both_kinds)  # idempotent, nothing rewritten
    assert (both_kinds / "manifest.json").read_bytes() == data


@pytest.mark.parametrize("edit, message", [
    (_comments_and_layout, r"params\.toml has sha256 \w+, the build recorded"),
    (lambda cfg: _set_value(cfg / "trajopt.toml", "ocp", "N", "61"), r"trajopt\.toml has"),
])  # fmt: skip
def test_upgrade_refuses_if_a_file_changed_since_the_build(both_kinds, config_dir, edit,
                                                           message):
    _to_old_style(both_kinds)
    data = (both_kinds / "manifest.json").read_bytes()
    edit(config_dir)
    with pytest.raises(LibraryError, match=message + ".*proves what the library was built"):
        lb.upgrade_provenance(both_kinds)
    assert (both_kinds / "manifest.json").read_bytes() == data


def test_upgrade_refuses_without_recorded_hashes_or_intact_files(both_kinds, config_dir):
    _to_old_style(both_kinds)
    manifest = _manifest(both_kinds)
    del manifest["provenance"]["config_sha256"]["bicycle.toml"]
    _rewrite_manifest(both_kinds, manifest)
    with pytest.raises(LibraryError, match="bicycle.toml: no sha256 recorded"):
        lb.upgrade_provenance(both_kinds)
    victim = next((both_kinds / "real").glob("*.json"))
    victim.write_bytes(victim.read_bytes()[:100])
    with pytest.raises(LibraryError, match="sha256 does not match"):
        lb.upgrade_provenance(both_kinds)


def test_upgrade_from_the_build_files_when_the_working_copy_moved_on(both_kinds, config_dir,
                                                                    tmp_path):
    _to_old_style(both_kinds)
    build = tmp_path / "build_config"
    build.mkdir()
    shutil.copy(config_dir / "params.toml", build / "params.toml")  # e.g. from `git show`
    built_sections = lb.config_section_hashes()["params.toml"]
    _set_value(config_dir / "params.toml", "planner", "dwell", "2.0")
    with pytest.raises(LibraryError, match="params.toml has sha256"):
        lb.upgrade_provenance(both_kinds)
    lb.upgrade_provenance(both_kinds, build_config=build)
    prov = _manifest(both_kinds)["provenance"]
    assert prov["config_section_sha256"]["params.toml"] == built_sections  # the build's
    assert str(build / "params.toml") in prov["section_hashes_added"]["from"]["params.toml"]
    assert _stale(both_kinds) == {"ideal": [], "real": []}  # the planner is no dependency


def test_upgrade_refuses_a_build_file_that_is_not_the_builds(both_kinds, config_dir, tmp_path):
    _to_old_style(both_kinds)
    build = tmp_path / "build_config"
    build.mkdir()
    shutil.copy(config_dir / "params.toml", build / "params.toml")
    _set_value(build / "params.toml", "planner", "dwell", "2.0")
    with pytest.raises(LibraryError, match="build_config.*params.toml has sha256"):
        lb.upgrade_provenance(both_kinds, build_config=build)


@pytest.fixture
def calibrated(both_kinds, config_dir):
    """``both_kinds`` as the pipeline leaves it before section hashes: old-style provenance,
    a calibration state and real primitives' info recording the current calibration.toml."""
    from mjdrift.bicycle import load_bicycle
    from mjdrift.primitives import pipeline as pl
    from mjdrift.primitives.calibration import Design, load_calibration_config
    from mjdrift.primitives.trajopt import load_trajopt_config

    params = _params.load_params(config_dir / "params.toml")
    cal = load_calibration_config(config_dir / "calibration.toml")
    design = Design(load_bicycle(config_dir / "bicycle.toml"),
                    load_trajopt_config(config_dir / "trajopt.toml", params=params))
    settings = pl.settings_sha256(pl._scaled_calibration(cal, 1.0), design)
    t, it = cal.tracking, cal.iteration
    info = {"gains": [t.k_V, t.k_beta, t.k_r, t.feedforward_advance], "tolerance":
            cal.acceptance.tolerance, "iteration": {"iterations": it.count, "gain": it.gain}}
    for path in (both_kinds / "real").glob("*.json"):
        doc = json.loads(path.read_text())
        doc["info"] = {"calibration": info}
        path.write_text(json.dumps(doc))
    lb.write_manifest(both_kinds, {"builder": "test", "friction_scale": 1.0})
    state = {Path(e["path"]).name: {"ideal_sha256": e["sha256"], "accepted": True,
                                     "friction_scale": 1.0, "settings_sha256": settings}
             for e in _manifest(both_kinds)["files"] if e["kind"] == "ideal"}
    (both_kinds / "calibration_state.json").write_text(json.dumps(state))
    _to_old_style(both_kinds)
    return both_kinds


def test_upgrade_records_calibration_toml_when_the_library_proves_it(calibrated, config_dir):
    message = lb.upgrade_provenance(calibrated)
    assert "calibration.toml verified" in message
    prov = _manifest(calibrated)["provenance"]
    assert prov["config_section_sha256"]["calibration.toml"] == lb.config_section_hashes()[
        "calibration.toml"]
    assert prov["section_hashes_added"]["calibration.toml"].startswith("current file, verified")
    summary = check_library(calibrated)
    assert "not verified" not in summary and "changed since" not in summary
    _set_value(config_dir / "calibration.toml", "tracking", "k_r", "0.7")
    assert load_library(calibrated, "real").stale == ["calibration.toml[tracking]"]


@pytest.mark.parametrize("edit, why", [
    (lambda cfg, lib: _set_value(cfg / "calibration.toml", "guide", "window", "1.5"),
     "calibrated with other settings"),
    (lambda cfg, lib: _set_value(cfg / "calibration.toml", "tracking", "k_V", "41.0"),
     "calibrated with other settings"),
    (lambda cfg, lib: (lib / "calibration_state.json").unlink(),
     "no readable calibration_state.json"),
])  # fmt: skip
def test_upgrade_records_calibration_toml_as_unknown_when_not_proven(calibrated, config_dir,
                                                                    edit, why):
    edit(config_dir, calibrated)
    message = lb.upgrade_provenance(calibrated)
    assert "calibration.toml recorded as unknown" in message and why in message
    prov = _manifest(calibrated)["provenance"]
    assert prov["config_section_sha256"]["calibration.toml"] == lb.UNKNOWN
    assert load_library(calibrated, "real").unverified == ["calibration.toml"]


def test_upgrade_checks_the_real_primitives_info(calibrated):
    from mjdrift.primitives import pipeline as pl

    manifest = _manifest(calibrated)
    assert pl.calibration_settings_match(calibrated, manifest)[0]
    rel = next(e["path"] for e in manifest["files"] if e["kind"] == "real")
    doc = json.loads((calibrated / rel).read_text())
    doc["info"]["calibration"]["gains"][0] += 1.0  # calibrated with another k_V
    (calibrated / rel).write_text(json.dumps(doc))
    _rehash(calibrated, rel)
    ok, why = pl.calibration_settings_match(calibrated, _manifest(calibrated))
    assert not ok and rel in why and "other settings" in why


def test_library_error_is_a_value_error():
    assert issubclass(LibraryError, ValueError)
