"""The primitive library on disk: round trip, manifest, every corruption refused; and
``--check``'s staleness: the configuration values the build consumed against those a build
would consume now (a value change is stale, a comment is not, an old manifest is stale)."""

from __future__ import annotations

import json
import re
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from mjdrift import params as _params
from mjdrift.primitives import build
from mjdrift.primitives import library as lb
from mjdrift.primitives.check import check_library
from mjdrift.primitives.library import LibraryError, load_library
from mjdrift.primitives.primitive import Primitive

ROOT = Path(__file__).resolve().parent.parent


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
    assert {"mjdrift", "mujoco", "casadi", "numpy"} <= set(prov["versions"])
    assert not {"config_sha256", "config_section_sha256"} & set(prov)  # values, not hashes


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
    assert "landing gap" in summary  # how the flips fit touching circles (+ lands outside)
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


# --------------------------------------------------------------------------------------------
# Staleness by values, on a copy of the config files (never mjdrift/config itself)
# --------------------------------------------------------------------------------------------

CONFIG_FILES = ("params.toml", "bicycle.toml", "trajopt.toml", "primitive.toml",
                "calibration.toml", "datadriven.toml")


@pytest.fixture
def config_dir(tmp_path, monkeypatch):
    """A copy of the config files, made the config directory."""
    cfg = tmp_path / "config"
    cfg.mkdir()
    for name in CONFIG_FILES:
        shutil.copy(_params.CONFIG_DIR / name, cfg / name)
    monkeypatch.setattr(_params, "CONFIG_DIR", cfg)
    return cfg


def _inputs():
    now = build.current_inputs()
    assert not isinstance(now, str), now
    return now


@pytest.fixture
def both_kinds(tmp_path, config_dir):
    """A small library with ideal and real primitives whose manifest records the values a
    build would consume from ``config_dir`` now."""
    directory = tmp_path / "library"
    for kind in ("ideal", "real"):
        for g in GRID[:3]:
            prim = _primitive(*g, kind=kind)
            lb.save_primitive(directory, prim)
            lb.save_primitive(directory, prim.mirrored())
    lb.write_manifest(directory, {"builder": "test", **_inputs().provenance()})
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
    prov = lb.read_manifest(directory)["provenance"]
    return {kind: build.library_staleness(prov, [kind]) for kind in ("ideal", "real")}


def _comments_and_layout(cfg):
    path = cfg / "params.toml"
    text = path.read_text().replace("[tyre]\n", "[tyre]\n# a new comment\n\n")
    path.write_text(text + "\n# trailing comment\n")


def test_the_recorded_values(both_kinds):
    prov = lb.read_manifest(both_kinds)["provenance"]
    inputs = prov["inputs"]
    assert set(inputs) == {"design", "trajopt", "calibration", "car"}
    assert set(inputs["car"]) == set(build.CAR_SECTIONS)
    assert prov["design_model"]["origin"] == build.PACKAGED
    assert len(prov["design_model"]["sha256"]) == 64
    assert _stale(both_kinds) == {"ideal": [], "real": []}
    summary = check_library(both_kinds)
    assert "models match" in summary and "stale" not in summary


@pytest.mark.parametrize("edit", [
    _comments_and_layout,
    lambda cfg: _set_value(cfg / "params.toml", "planner", "dwell", "2.0"),
    lambda cfg: _set_value(cfg / "params.toml", "planner", "tracking_yaw_gain", "0.5"),
    lambda cfg: _set_value(cfg / "params.toml", "estimation", "accel_psd", "3.0"),
    lambda cfg: _set_value(cfg / "params.toml", "entry", "speed", "1.0"),
    lambda cfg: _set_value(cfg / "params.toml", "settle", "hold", "2.0"),
    lambda cfg: (cfg / "calibration.toml").write_text(
        (cfg / "calibration.toml").read_text() + "# only a comment\n"),
    lambda cfg: _set_value(cfg / "bicycle.toml", "provenance", "date", '"2030-01-01"'),
], ids=["comments", "planner", "planner-yaw-gain", "estimation", "entry", "settle",
        "calibration-comment", "bicycle-provenance"])  # fmt: skip
def test_edits_of_values_no_build_consumes_are_not_stale(both_kinds, config_dir, edit):
    edit(config_dir)
    assert _stale(both_kinds) == {"ideal": [], "real": []}
    assert "stale" not in check_library(both_kinds)


@pytest.mark.parametrize("edit, ideal, real", [
    (lambda cfg: _set_value(cfg / "params.toml", "tyre", "friction", "0.3"),
     [], ["car.tyre.friction (0.37 -> 0.3)"]),
    (lambda cfg: _set_value(cfg / "params.toml", "sustained", "beta_kp", "1.5"),
     [], ["car.sustained.beta_kp ("]),
    (lambda cfg: _set_value(cfg / "params.toml", "checks", "max_tilt", "0.9"),
     [], ["car.checks.max_tilt ("]),
    (lambda cfg: _set_value(cfg / "params.toml", "sim", "gravity", "9.8"),
     [], ["car.sim.gravity (9.81 -> 9.8)"]),
    (lambda cfg: _set_value(cfg / "params.toml", "steering", "max_angle", "0.4"),
     ["trajopt.delta_max (0.45 -> 0.4)"],
     ["trajopt.delta_max (0.45 -> 0.4)", "car.steering.max_angle (0.45 -> 0.4)"]),
    (lambda cfg: _set_value(cfg / "calibration.toml", "tracking", "k_V", "41.0"),
     [], ["calibration.tracking.k_V ("]),
    (lambda cfg: _set_value(cfg / "calibration.toml", "iteration", "gain", "0.5"),
     [], ["calibration.iteration.gain ("]),
    (lambda cfg: _set_value(cfg / "trajopt.toml", "ocp", "N", "61"),
     ["trajopt.ocp.N ("], ["trajopt.ocp.N ("]),
    (lambda cfg: _set_value(cfg / "bicycle.toml", "bicycle", "D", "0.4"),
     ["design.bicycle.D ("], ["design.bicycle.D ("]),
])  # fmt: skip
def test_value_changes_are_stale_and_named(both_kinds, config_dir, edit, ideal, real):
    edit(config_dir)
    stale = _stale(both_kinds)
    for kind, expected in (("ideal", ideal), ("real", real)):
        assert len(stale[kind]) == len(expected), stale
        for got, want in zip(stale[kind], expected, strict=True):
            assert got.startswith(want), (got, want)
    assert f"; stale (rebuild with mjdrift calibrate): {stale['real'][0]}" in check_library(
        both_kinds)


def test_another_control_period_is_refused_not_stale(both_kinds, config_dir):
    # The planner steps primitives one sample per control period: other samples cannot be used.
    _set_value(config_dir / "params.toml", "sim", "control_dt", "0.02")
    for kind in ("ideal", "real"):
        with pytest.raises(LibraryError, match=r"dt 0\.01 s is not the control period 0\.02 s"):
            load_library(both_kinds, kind)
    assert len(load_library(both_kinds, "real", control_dt=0.01)) == 6


def test_several_edits_name_each_value(both_kinds, config_dir):
    _set_value(config_dir / "params.toml", "tyre", "friction", "0.3")
    _set_value(config_dir / "params.toml", "planner", "dwell", "2.0")
    _set_value(config_dir / "calibration.toml", "guide", "window", "1.5")
    stale = _stale(both_kinds)["real"]
    assert [s.split(" ")[0] for s in stale] == ["calibration.guide.window", "car.tyre.friction"]


def test_a_broken_config_file_is_stale_not_an_error(both_kinds, config_dir):
    (config_dir / "calibration.toml").write_text("not [valid toml")
    (stale,) = _stale(both_kinds)["real"]
    assert stale.startswith("the current configuration does not load") and "calibration.toml" \
        in stale
    assert "stale" in check_library(both_kinds)


def test_an_old_format_manifest_is_stale_not_an_error(both_kinds):
    manifest = _manifest(both_kinds)
    for key in ("inputs", "design_model"):
        del manifest["provenance"][key]
    manifest["provenance"]["config_sha256"] = {"params.toml": "0" * 64}  # as the old builds
    _rewrite_manifest(both_kinds, manifest)
    assert _stale(both_kinds) == {"ideal": [build.NOT_RECORDED], "real": [build.NOT_RECORDED]}
    assert check_library(both_kinds).endswith(
        "; stale (rebuild with mjdrift calibrate): built before config values were recorded")


# Accepted real primitives of each shipped library, at least: the offline-pipeline issue asks
# for 50 of 54 on every car.
MIN_ACCEPTED = {"": 50, "friction_0.8": 50, "friction_1.2": 50}


@pytest.mark.parametrize("name", ["", "friction_0.8", "friction_1.2"])
def test_the_shipped_libraries_are_current(name):
    # Rebuilt by `mjdrift calibrate` from the configuration values a build consumes now.
    directory = ROOT / "primitives" / name
    assert len(load_library(directory, "real")) >= MIN_ACCEPTED[name]
    summary = check_library(directory)
    assert "stale" not in summary, summary


@pytest.mark.parametrize("name", ["", "friction_0.8", "friction_1.2"])
def test_every_shipped_primitive_starts_within_the_gap_goal(name):
    # The guide's switch state (r, beta, V) of every accepted primitive is within
    # calibration.toml's gap goal of its grid point (the offline-pipeline issue's maximum).
    from mjdrift.primitives.calibration import load_calibration_config

    goal = load_calibration_config().guide.gap_goal
    library = load_library(ROOT / "primitives" / name, "real")
    for prim in [p for d in ("ccw_to_cw", "cw_to_ccw") for p in library.primitives(d)]:
        gap = np.abs(np.array(prim.info["calibration"]["reached_gap"]))
        assert np.all(gap <= goal), (prim.direction, prim.grid_point, gap.tolist())


@pytest.mark.parametrize("name", ["", "friction_0.8", "friction_1.2"])
def test_every_shipped_primitive_lands_on_the_next_circle(name):
    # The flips-issue's targets: every accepted flip within landing_gap_max of a circle
    # touching the one it leaves (on the target drift's circle), the median within 0.10 m.
    from mjdrift.primitives.calibration import load_calibration_config
    from mjdrift.primitives.target import target_radius

    bound = load_calibration_config().acceptance.landing_gap_max
    library = load_library(ROOT / "primitives" / name, "real")
    radius = target_radius(library.provenance["inputs"]["trajopt"]["target"])
    gaps = [p.landing_gap(radius) for d in ("ccw_to_cw", "cw_to_ccw")
            for p in library.primitives(d)]
    assert max(abs(g) for g in gaps) <= bound
    assert abs(float(np.median(gaps))) <= 0.10


def test_the_first_sample_is_checked_in_the_recorded_metric(both_kinds):
    rel = "real/ccw_to_cw_r1.5_b-0.7_v1.9.json"
    doc = json.loads((both_kinds / rel).read_text())
    doc["info"] = {"calibration": {"distance_from_grid": 0.0}}  # the recorded gap: none
    doc["tau"][0][2] += 0.05  # but the first sample is 0.05 m/s off the grid point
    (both_kinds / rel).write_text(json.dumps(doc))
    _rehash(both_kinds, rel)
    with pytest.raises(LibraryError, match=r"b-0\.7_v1\.9\.json: the first sample is .* \(scaled\) "
                                           r"from grid point"):
        load_library(both_kinds, "real")
    manifest = _manifest(both_kinds)
    del manifest["provenance"]["inputs"]  # no metric recorded: nothing to measure it in
    _rewrite_manifest(both_kinds, manifest)
    assert len(load_library(both_kinds, "real")) == 6


def test_library_error_is_a_value_error():
    assert issubclass(LibraryError, ValueError)


def test_check_reports_how_far_the_real_flips_stray_from_their_optima():
    summary = check_library(lb.DEFAULT_DIR)
    found = re.search(r"real \(.*path off its optimum median/max (\d+\.\d+)/(\d+\.\d+) m", summary)
    assert found, summary
    assert 0.0 < float(found.group(1)) <= float(found.group(2))
    assert "ideal (" in summary and "mean speed median" in summary
