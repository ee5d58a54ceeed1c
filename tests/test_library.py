"""The primitive library on disk: round trip, manifest, and every corruption refused."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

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
    summary = check_library(library_dir)
    assert "54 ideal" in summary and "models match" in summary and "\n" not in summary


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
    manifest["provenance"]["config_sha256"]["bicycle.toml"] = "0" * 64
    _rewrite_manifest(library_dir, manifest)
    lib = load_library(library_dir, kind="ideal")
    assert lib.stale == ["bicycle.toml"]
    assert "changed since the build: bicycle.toml" in check_library(library_dir)


def test_library_error_is_a_value_error():
    assert issubclass(LibraryError, ValueError)
