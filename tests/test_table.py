"""Lookup table of averaged primitives: build, resume, validation and nearest-neighbour query.

A tiny synthetic library (8 primitives per direction, T 40-68) and a 3 x 3 x 3 grid keep a
build at ~1 s once numba's soft-DTW is compiled; the module fixture pays that compilation
(several seconds) once, in this process, so the 2-worker pool (fork) inherits it.

Every primitive of the library is a vertex of its hull, so the min-norm weights at its state
are one-hot and the table entry there is that primitive (at an interior state of a library,
e.g. the centre of a 3 x 3 x 3 one, the weights spread over the neighbours by design).
"""

from __future__ import annotations

import io
import json
import shutil
import time
import zipfile

import numpy as np
import pytest

from mjdrift.datadriven import table as tb
from mjdrift.datadriven.table import TableConfig, TableError, build_table, load_table
from mjdrift.params import ParameterError
from mjdrift.primitives import library as lb
from mjdrift.primitives.primitive import Primitive

CONFIG = TableConfig.make(points=3)
# Box corners (r0 rad/s, beta0 rad, V0 m/s); the last one is pulled inside, so the grid's
# corner there lies outside the hull and must be projected.
STATES = [(r, b, v) for r in (1.5, 2.3) for b in (-1.3, -0.7) for v in (1.5, 2.3)]
STATES[-1] = (2.1, -0.85, 2.1)


def _ramp(s, centre, width=0.15):
    """0 -> 1 cosine ramp around ``centre`` (exactly 0 at s = 0)."""
    return 0.5 * (1 - np.cos(np.pi * np.clip((s - centre + width) / (2 * width), 0, 1)))


def _primitive(r0, b0, v0, T):
    """Drift-like primitive whose first sample is exactly (r0, b0, v0); the switch time and
    the length depend on the start, so averages are not trivial."""
    s = np.linspace(0.0, 1.0, T)
    c = 0.3 + 0.1 * (r0 - 1.5)
    f = _ramp(s, c)
    tau = np.column_stack([
        r0 + (-1.9 - r0) * f, b0 + (1.0 - b0) * f, v0 + (1.9 - v0) * s,
        90.0 - 60.0 * _ramp(s, c - 0.1) * (1 - _ramp(s, c + 0.1)), 0.1 - 0.4 * f * (1 - s),
    ])  # fmt: skip
    return Primitive("ccw_to_cw", "ideal", 0.01, tau, 1.5 + 0.2 * v0, 0.8 - 0.1 * b0, -0.5,
                     (r0, b0, v0))


def _make_library(directory):
    prims = [_primitive(*g, T=40 + 4 * i) for i, g in enumerate(STATES)]
    for prim in prims + [p.mirrored() for p in prims]:
        lb.save_primitive(directory, prim)
    lb.write_manifest(directory, {"builder": "test_table"})
    return directory


def _arrays(directory):
    return {d: dict(np.load(directory / f"{d}.npz")) for d in ("ccw_to_cw", "cw_to_ccw")}


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """(library dir, table dir): the one-shot reference build, with the 2-worker pool."""
    lib_dir = _make_library(tmp_path_factory.mktemp("lib"))
    # Compile numba here first: the forked workers inherit it instead of compiling twice.
    build_table(lib_dir, "ideal", out_dir=tmp_path_factory.mktemp("warm"), workers=1,
                config=CONFIG, progress=False)
    start = time.perf_counter()
    out = build_table(lib_dir, "ideal", workers=2, config=CONFIG, progress=False)
    print(f"\n3x3x3 x 2 directions, 2 workers: {time.perf_counter() - start:.2f} s")
    assert out == lib_dir / "table"
    return lib_dir, out


@pytest.fixture
def copy(built, tmp_path):
    """A private copy of library + table, free to corrupt."""
    lib_dir = tmp_path / "lib"
    shutil.copytree(built[0], lib_dir)
    return lib_dir, lib_dir / "table"


def test_layout_provenance_and_projection(built):
    lib_dir, out = built
    assert sorted(p.name for p in out.iterdir()) == ["README.md", "ccw_to_cw.npz",
                                                     "cw_to_ccw.npz", "table.json"]
    manifest = json.loads((out / "table.json").read_text())
    assert manifest["library"]["manifest_sha256"] == lb._sha256_file(lib_dir / "manifest.json")
    assert manifest["library"]["directory"] == ".."
    assert manifest["grid"]["ccw_to_cw"] == {"lo": [1.5, -1.3, 1.5], "hi": [2.3, -0.7, 2.3],
                                             "n": [3, 3, 3], "axes": ["r", "beta", "V"]}
    assert {"numpy", "tslearn", "scipy", "python"} <= set(manifest["versions"])
    table = load_table(out, config=CONFIG)
    assert table.stale == []
    for d in ("ccw_to_cw", "cw_to_ccw"):
        a = table.arrays[d]
        assert a["weights"].shape == (27, 8)
        np.testing.assert_allclose(a["weights"].sum(axis=1), 1.0, atol=1e-9)
        # The far corner, next to the pulled-in primitive, is outside the hull.
        # (2.3, -0.7, 2.3): index (2, 2, 2); mirrored (-2.3, 0.7, 2.3): index (0, 0, 2)
        corner = 26 if d == "ccw_to_cw" else 2
        assert a["projected"][corner] and a["distance"][corner] > 0.1
        assert not np.allclose(a["query_used"][corner], a["points"][corner])
        inside = ~a["projected"]
        np.testing.assert_allclose(a["query_used"][inside], a["points"][inside])
        np.testing.assert_array_equal(a["distance"][inside], 0.0)
        assert manifest["directions"][d]["projected"] == int(a["projected"].sum()) > 0


def test_nearest_neighbour_and_info(built):
    table = load_table(built[1], config=CONFIG)
    axes = table.grid("ccw_to_cw")
    for idx in [(0, 0, 0), (1, 2, 0), (2, 1, 1), (1, 1, 1)]:
        point = np.array([axes[k][i] for k, i in enumerate(idx)])
        # A nudge of 0.2 step stays nearest to that point whatever the direction.
        step = np.array([ax[1] - ax[0] for ax in axes])
        for sign in (-1, 1):
            q = point + sign * 0.2 * step * np.array([1.0, -1.0, 1.0])
            q = np.clip(q, [ax[0] for ax in axes], [ax[-1] for ax in axes])
            prim, info = table.query("ccw_to_cw", q)
            assert info["index"] == idx and not info["outside"]
            assert info["grid_point"] == pytest.approx(tuple(point))
            assert prim.grid_point == pytest.approx(tuple(point))
            assert info["distance"] == pytest.approx(
                np.linalg.norm((q - point) / np.array(table.scale)))
            flat = (idx[0] * 3 + idx[1]) * 3 + idx[2]
            assert prim.T == table.arrays["ccw_to_cw"]["T"][flat]
            assert info["projected"] == bool(table.arrays["ccw_to_cw"]["projected"][flat])
    # Mirror direction: same index arithmetic on its own (mirrored) grid.
    _, info = table.query("cw_to_ccw", (-1.52, 1.28, 1.53))
    assert info["index"] == (2, 2, 0) and info["grid_point"] == pytest.approx((-1.5, 1.3, 1.5))


def test_outside_is_clamped_and_reported_bad_queries_raise(built):
    table = load_table(built[1], config=CONFIG)
    prim, info = table.query("ccw_to_cw", (3.0, -2.0, 1.9))
    assert info["outside"] and info["index"] == (2, 0, 1)
    assert info["outside_distance"] == pytest.approx(np.hypot(0.7 / 0.4, 0.7 / 0.3))
    assert prim.grid_point == pytest.approx((2.3, -1.3, 1.9))
    _, info = table.query("ccw_to_cw", (2.3, -0.7, 2.3))  # the grid corner itself: inside
    assert not info["outside"] and info["projected"]
    for bad in [(np.nan, -1.0, 1.9), (1.9, np.inf, 1.9), (1.9, -1.0), "abc", None]:
        with pytest.raises(ValueError):
            table.query("ccw_to_cw", bad)
    with pytest.raises(ValueError, match="direction"):
        table.query("sideways", (1.9, -1.0, 1.9))
    with pytest.raises(ValueError):  # entries are shared: read-only
        prim.tau[0, 0] = 0.0


def test_query_at_a_library_state_returns_that_primitive(built):
    lib_dir, out = built
    table = load_table(out, config=CONFIG)
    library = lb.load_library(lib_dir, "ideal")
    hits = 0
    for d in ("ccw_to_cw", "cw_to_ccw"):
        for original in library.primitives(d):
            prim, info = table.query(d, original.initial_state)
            if info["distance"] > 1e-9:  # the pulled-in primitive is not on the grid
                continue
            hits += 1
            assert prim.T == original.T
            np.testing.assert_allclose(prim.tau, original.tau, atol=1e-9)
            assert prim.displacement == pytest.approx(original.displacement)
    assert hits == 14  # 7 on-grid corners per direction


def test_query_time_is_reported(built):
    table = load_table(built[1], config=CONFIG)
    rng = np.random.default_rng(0)
    queries = [tuple(q) for q in rng.uniform([1.4, -1.4, 1.4], [2.4, -0.6, 2.4], (2000, 3))]
    times = []
    for q in queries:
        t0 = time.perf_counter()
        table.query("ccw_to_cw", q)
        times.append(time.perf_counter() - t0)
    print(f"\nquery: median {1e6 * np.median(times):.1f} us, "
          f"p99 {1e6 * np.percentile(times, 99):.1f} us")


def test_interrupted_build_resumes_to_the_one_shot_table(built, tmp_path, monkeypatch):
    lib_dir, reference = built
    out = tmp_path / "table"
    calls = []
    compute = tb._compute_entry

    def interrupted(task):
        if len(calls) == 23:
            raise KeyboardInterrupt  # Ctrl-C in the middle of the build
        calls.append(task)
        return compute(task)

    monkeypatch.setattr(tb, "_compute_entry", interrupted)
    with pytest.raises(KeyboardInterrupt):
        build_table(lib_dir, "ideal", out_dir=out, workers=1, config=CONFIG, progress=False,
                    chunk=5)
    # Nothing finished is lost: the 23 entries are in chunk files; the table is not valid yet.
    chunks = sorted((out / ".partial").glob("*.npz"))
    assert sum(len(np.load(c)["indices"]) for c in chunks) == 23
    with pytest.raises(TableError, match="incomplete.*interrupted"):
        load_table(out)

    calls.clear()
    monkeypatch.setattr(tb, "_compute_entry", lambda task: (calls.append(task), compute(task))[1])
    build_table(lib_dir, "ideal", out_dir=out, workers=1, config=CONFIG, progress=False,
                chunk=5)
    assert len(calls) == 54 - 23  # only the missing entries
    assert not (out / ".partial").exists()
    assert _arrays(out)["ccw_to_cw"].keys() == _arrays(reference)["ccw_to_cw"].keys()
    got, want = load_table(out).arrays, load_table(reference).arrays
    for d in want:
        assert got[d].keys() == want[d].keys()
        for key in want[d]:
            if want[d][key].dtype.kind == "f":
                # The weight solver warm-starts from its previous query, so a resumed build
                # (other query order) agrees to the solver's tolerance, not to the last bit;
                # the trajectories, stored as float32, to their last bit (one float32 step).
                rtol = 2.0**-23 if key == "tau" else 0.0
                np.testing.assert_allclose(got[d][key], want[d][key], rtol=rtol, atol=1e-9,
                                           err_msg=f"{d}:{key}")
            else:
                np.testing.assert_array_equal(got[d][key], want[d][key], err_msg=f"{d}:{key}")

    # Complete and up to date: a resumed build computes nothing; resume=False recomputes.
    calls.clear()
    build_table(lib_dir, "ideal", out_dir=out, workers=1, config=CONFIG, progress=False)
    assert calls == []
    # A different grid does not reuse stale chunks or the old table.
    build_table(lib_dir, "ideal", out_dir=out, workers=1, config=TableConfig.make(points=2),
                progress=False)
    assert len(calls) == 16
    assert load_table(out, config=TableConfig.make(points=2)).shape("ccw_to_cw") == (2, 2, 2)


def test_trajectories_are_stored_compactly_and_schema_1_still_loads(copy, monkeypatch):
    """Schema 2: the trajectories as compressed float32 byte planes (loaded as float64, the
    float32 rounding of what the build computed); a schema-1 table (float64, uncompressed)
    still loads, to the same numbers up to that rounding."""
    lib_dir, out = copy
    built = {}
    finish = tb._finish

    def keep(out_dir, header, header_sha, done, *args):
        built.update({d: np.concatenate([done[d][i]["tau"] for i in range(len(done[d]))])
                      for d in done})
        return finish(out_dir, header, header_sha, done, *args)

    monkeypatch.setattr(tb, "_finish", keep)
    build_table(lib_dir, "ideal", out_dir=out, workers=1, config=CONFIG, progress=False,
                resume=False)
    table = load_table(out, config=CONFIG)
    manifest = json.loads((out / "table.json").read_text())
    assert manifest["schema_version"] == 2
    for d in ("ccw_to_cw", "cw_to_ccw"):
        with np.load(out / f"{d}.npz") as npz:
            assert "tau" not in npz.files
            planes = npz["tau_planes"]
            assert planes.dtype == np.uint8 and planes.shape == (5, 4, built[d].shape[0])
            compressed = {i.compress_type for i in zipfile.ZipFile(out / f"{d}.npz").infolist()}
            assert compressed == {zipfile.ZIP_DEFLATED}
        tau = table.arrays[d]["tau"]
        assert tau.dtype == np.float64 and tau.shape == built[d].shape
        np.testing.assert_array_equal(tau, built[d].astype(np.float32))
        # Every other array as built (float64).
        assert table.arrays[d]["weights"].dtype == np.float64

    # The same table in schema 1.
    for d in ("ccw_to_cw", "cw_to_ccw"):
        with np.load(out / f"{d}.npz") as npz:
            arrays = {k: npz[k] for k in npz.files if k != "tau_planes"}
        arrays["tau"] = built[d]
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        (out / f"{d}.npz").write_bytes(buf.getvalue())
        manifest["directions"][d]["sha256"] = tb._sha256(buf.getvalue())
    (out / "table.json").write_text(json.dumps({**manifest, "schema_version": 1}))
    old = load_table(out, config=CONFIG)
    for d in ("ccw_to_cw", "cw_to_ccw"):
        np.testing.assert_array_equal(old.arrays[d]["tau"], built[d])
        np.testing.assert_allclose(table.arrays[d]["tau"], built[d], rtol=2.0**-23, atol=0)


def test_missing_corrupt_and_mismatched_tables_are_refused(copy):
    lib_dir, out = copy
    npz = out / "ccw_to_cw.npz"
    data = npz.read_bytes()

    npz.write_bytes(data[: len(data) // 2])  # truncated
    with pytest.raises(TableError, match=r"ccw_to_cw\.npz: sha256.*calibrate\.py"):
        load_table(out)
    npz.unlink()
    with pytest.raises(TableError, match=r"ccw_to_cw\.npz: listed in table\.json but missing"):
        load_table(out)
    npz.write_bytes(data)

    # Corrupt but re-hashed: the content checks behind the sha256 still catch it (in a zip
    # header, or inside the compressed trajectories).
    manifest = json.loads((out / "table.json").read_text())
    for at in (100, len(data) // 2):
        bad = data[:at] + b"\0" * 64 + data[at + 64:]
        npz.write_bytes(bad)
        manifest["directions"]["ccw_to_cw"]["sha256"] = tb._sha256(bad)
        (out / "table.json").write_text(json.dumps(manifest))
        with pytest.raises(TableError, match=r"ccw_to_cw\.npz: (corrupt|.*shape|.*missing)"):
            load_table(out)
    npz.write_bytes(data)

    (out / "table.json").write_text('{"schema_version": 1, "libr')
    with pytest.raises(TableError, match=r"table\.json: corrupt or truncated JSON"):
        load_table(out)
    manifest["directions"]["ccw_to_cw"]["sha256"] = tb._sha256(data)
    (out / "table.json").write_text(json.dumps({**manifest, "schema_version": 99}))
    with pytest.raises(TableError, match="schema_version 99"):
        load_table(out)
    (out / "table.json").write_text(json.dumps(manifest))
    load_table(out)  # restored: loads again

    # The library was rebuilt (new manifest): the table belongs to the old one.
    lb.write_manifest(lib_dir, {"builder": "another build"})
    with pytest.raises(TableError, match=r"built for another library.*calibrate\.py"):
        load_table(out)
    (out / "table.json").unlink()
    with pytest.raises(TableError, match=r"table\.json is missing"):
        load_table(out)


def test_table_config_is_validated(tmp_path):
    assert tb.load_table_config().table.points >= 9
    path = tmp_path / "table.toml"
    path.write_text("schema_version = 1\n[table]\npoints = 2.5\nmargin = 0\nworkers = 2\n"
                    "chunk = 8\nentry_seconds = 0.5\n")
    with pytest.raises(ParameterError, match="points"):
        tb.load_table_config(path)
    path.write_text("schema_version = 1\n[table]\npoints = 9\nmargin = 0\nworkers = 2\n"
                    "entry_seconds = 0.5\n")
    with pytest.raises(ParameterError, match="chunk"):
        tb.load_table_config(path)


def test_real_kind_with_scattered_starts(tmp_path):
    """Recorded primitives start near, not at, their grid points: the grid spans their
    bounding box, corners outside their hull are projected, and the ideal ones beside them in
    the same library are ignored."""
    rng = np.random.default_rng(3)
    _make_library(tmp_path)  # ideal primitives, kept in the manifest
    for i, g in enumerate(STATES[:7]):
        start = np.array(g) + rng.uniform(-0.05, 0.05, 3)
        prim = _primitive(*start, T=44 + 3 * i)
        prim = Primitive("ccw_to_cw", "real", prim.dt, prim.tau, prim.dx_b, prim.dy_b,
                         prim.dpsi, g)
        for p in (prim, prim.mirrored()):
            lb.save_primitive(tmp_path, p)
    lb.write_manifest(tmp_path, {"builder": "test_table real"})
    out = build_table(tmp_path, "real", workers=1, config=CONFIG, progress=False)
    table = load_table(out, config=CONFIG)
    assert table.kind == "real"
    states = lb.load_library(tmp_path, "real").initial_states("ccw_to_cw")
    axes = table.grid("ccw_to_cw")
    np.testing.assert_allclose([ax[0] for ax in axes], states.min(axis=0))
    np.testing.assert_allclose([ax[-1] for ax in axes], states.max(axis=0))
    a = table.arrays["ccw_to_cw"]
    assert a["weights"].shape == (27, 7) and a["projected"].sum() > 0
    prim, info = table.query("ccw_to_cw", states[0])
    assert prim.kind == "real" and info["index"] == (0, 0, 0) and info["distance"] < 0.5


def test_the_reference_is_the_entry_the_planner_predicted_from(built):
    """The planner predicts from a filtered state and switches a step later: the tracked
    table entry must be the predicted one, not the entry of the state at the switch."""
    from mjdrift.datadriven.reference import PrimitiveSet
    from mjdrift.primitives.library import load_library

    lib_dir, out = built
    table = load_table(out, config=CONFIG)
    primitives = PrimitiveSet.from_library(load_library(lib_dir, kind="ideal"), "table",
                                           table=table)
    axes = table.grid("ccw_to_cw")
    planned = np.array([axes[0][0], axes[1][1], axes[2][1]])
    moved = np.array([axes[0][2], axes[1][1], axes[2][1]])  # two grid steps away in r
    prediction = primitives.predict("ccw_to_cw", planned)
    tracked = primitives.reference("ccw_to_cw", moved, prediction)
    assert tracked.grid_point == pytest.approx(tuple(planned))
    assert tracked.displacement == pytest.approx(prediction.displacement)
    alone = primitives.reference("ccw_to_cw", moved)
    assert alone.grid_point == pytest.approx(tuple(moved))


def test_nearest_method_predicts_and_tracks_the_same_primitive(built):
    """``nearest``: the prediction is the nearest primitive's own outcome, and the tracked
    primitive is the predicted one even after the state has moved to another's."""
    from mjdrift.datadriven.reference import PrimitiveSet
    from mjdrift.primitives.library import load_library

    lib_dir, _ = built
    primitives = PrimitiveSet.from_library(load_library(lib_dir, kind="ideal"), "nearest")
    prims = primitives.primitives["ccw_to_cw"]
    planned = np.asarray(prims[0].initial_state) + np.array([0.05, 0.0, 0.0])
    prediction = primitives.predict("ccw_to_cw", planned)
    assert prediction.entry is prims[0]
    assert prediction.displacement == pytest.approx(prims[0].displacement)
    assert prediction.T == prims[0].T
    assert prediction.weights[0] == 1.0 and prediction.weights.sum() == 1.0
    moved = prims[-1].initial_state
    assert primitives.reference("ccw_to_cw", moved, prediction) is prims[0]
    assert primitives.reference("ccw_to_cw", moved) is prims[-1]
