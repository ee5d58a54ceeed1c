"""Where the planner's lookup table comes from (mjdrift.datadriven.table_cache.table_for): the
library's own table first, then the user cache, built there at first use (resumably); an
unusable cached table is a clear TableError naming its folder and the fix.

The tiny synthetic library of test_table (8 real primitives per direction, T 40-68) on a
3 x 3 x 3 grid keeps a build at about a second once numba's soft-DTW is compiled.
"""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest
from test_table import CONFIG, STATES, _make_library, _primitive

from mjdrift.datadriven import table as tb
from mjdrift.datadriven import table_cache as tc
from mjdrift.datadriven.table import TableConfig, TableError, build_table, load_table
from mjdrift.primitives import library as lb
from mjdrift.primitives.primitive import Primitive


def _real_library(directory):
    """The test library plus real primitives starting exactly at its ideal ones' states."""
    _make_library(directory)
    for i, g in enumerate(STATES):
        prim = _primitive(*g, T=44 + 3 * i)
        prim = Primitive("ccw_to_cw", "real", prim.dt, prim.tau, prim.dx_b, prim.dy_b,
                         prim.dpsi, g)
        for p in (prim, prim.mirrored()):
            lb.save_primitive(directory, p)
    lb.write_manifest(directory, {"builder": "test_table_cache"})
    return directory


@pytest.fixture
def lib(tmp_path, monkeypatch):
    """A library without a table, and an empty user cache (MJDRIFT_CACHE_DIR)."""
    monkeypatch.setenv("MJDRIFT_CACHE_DIR", str(tmp_path / "cache"))
    return _real_library(tmp_path / "lib")


def _key(lib_dir):
    return hashlib.sha256((lib_dir / "manifest.json").read_bytes()).hexdigest()[:16]


def _no_build(monkeypatch):
    def fail(*args, **kwargs):
        raise AssertionError("built a table")

    monkeypatch.setattr(tc, "build_table", fail)


def test_cache_folder(tmp_path, monkeypatch):
    lib_dir = _real_library(tmp_path / "lib")
    key = _key(lib_dir)
    monkeypatch.setenv("MJDRIFT_CACHE_DIR", str(tmp_path / "own"))
    assert tc.cache_dir_for(lib_dir) == tmp_path / "own" / "tables" / key
    monkeypatch.delenv("MJDRIFT_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert tc.cache_dir_for(lib_dir) == tmp_path / "xdg" / "mjdrift" / "tables" / key
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert tc.cache_dir_for(lib_dir) == tmp_path / "home" / ".cache" / "mjdrift" / "tables" / key
    with pytest.raises(TableError, match="manifest.json: cannot be read"):
        tc.cache_dir_for(tmp_path / "nothing")


def test_the_library_table_comes_first(lib, tmp_path, monkeypatch):
    build_table(lib, "real", workers=1, config=CONFIG, progress=False)
    _no_build(monkeypatch)
    table = tc.table_for(lib, progress=False, config=CONFIG)
    assert table.directory == lib / "table" and table.kind == "real"
    assert not (tmp_path / "cache").exists()


def test_built_into_the_cache_at_first_use_then_loaded(lib, tmp_path, monkeypatch, capsys):
    cache = tmp_path / "cache" / "tables" / _key(lib)
    table = tc.table_for(lib, config=CONFIG, workers=1)
    assert table.directory == cache and table.stale == []
    assert not (lib / "table").exists()  # the library is left alone
    err = capsys.readouterr().err
    announce = [line for line in err.splitlines() if "entries to compute" in line]
    assert len(announce) == 1
    assert f"lookup table of {lib} into {cache}: 54 of 54" in announce[0]
    assert "about" in announce[0] and "resumes" in announce[0]
    # The same entries as a table built beside the library.
    build_table(lib, "real", workers=1, config=CONFIG, progress=False)
    beside = load_table(lib / "table", config=CONFIG)
    for d in ("ccw_to_cw", "cw_to_ccw"):
        np.testing.assert_allclose(table.arrays[d]["tau"], beside.arrays[d]["tau"], atol=1e-9)
    # A damaged table beside the library is refused, naming the file and the way out...
    (lib / "table" / "table.json").unlink()
    _no_build(monkeypatch)
    with pytest.raises(TableError, match=r"table\.json is missing.*--rebuild-table"):
        tc.table_for(lib, config=CONFIG)
    capsys.readouterr()
    # ... and on request the cached table serves instead (found again without building).
    again = tc.table_for(lib, config=CONFIG, rebuild=True)
    assert again.directory == cache
    assert "not using" in capsys.readouterr().err  # why the library's own table is skipped


def test_a_truncated_table_file_is_refused_not_rebuilt(lib, monkeypatch):
    """A direction's file cut to 100 bytes: a one-line TableError naming that file (its
    sha256 no longer the recorded one), no build into the cache."""
    build_table(lib, "real", workers=1, config=CONFIG, progress=False)
    damaged = lib / "table" / "cw_to_ccw.npz"
    damaged.write_bytes(damaged.read_bytes()[:100])
    _no_build(monkeypatch)
    with pytest.raises(TableError) as err:
        tc.table_for(lib, progress=False, config=CONFIG)
    message = str(err.value)
    assert str(damaged) in message and "sha256" in message and "\n" not in message
    assert "--rebuild-table" in message


def test_an_interrupted_cache_build_resumes_at_the_next_use(lib, tmp_path, monkeypatch):
    calls = []
    compute = tb._compute_entry

    def interrupted(task):
        if len(calls) == 20:
            raise KeyboardInterrupt
        calls.append(task)
        return compute(task)

    monkeypatch.setattr(tb, "_compute_entry", interrupted)
    with pytest.raises(KeyboardInterrupt):
        tc.table_for(lib, progress=False, config=CONFIG, workers=1)
    cache = tmp_path / "cache" / "tables" / _key(lib)
    assert (cache / ".partial").is_dir() and not (cache / "table.json").exists()
    calls.clear()
    monkeypatch.setattr(tb, "_compute_entry", lambda t: (calls.append(t), compute(t))[1])
    table = tc.table_for(lib, progress=False, config=CONFIG, workers=1)
    assert len(calls) == 54 - 20 and table.directory == cache


def test_a_table_of_another_library_is_refused_unless_rebuilt(lib, tmp_path):
    build_table(lib, "real", workers=1, config=CONFIG, progress=False)
    lb.write_manifest(lib, {"builder": "rebuilt library"})  # its table is now the old one's
    with pytest.raises(TableError, match="--rebuild-table"):
        tc.table_for(lib, progress=False, config=CONFIG, workers=1)
    table = tc.table_for(lib, progress=False, config=CONFIG, workers=1, rebuild=True)
    assert table.directory == tmp_path / "cache" / "tables" / _key(lib)


def test_an_unusable_cached_table_is_a_clear_error(lib, tmp_path, monkeypatch):
    tc.table_for(lib, progress=False, config=CONFIG, workers=1)
    cache = tmp_path / "cache" / "tables" / _key(lib)
    _no_build(monkeypatch)
    fix = f"delete {cache} (it is rebuilt at the next use)"

    def refused(match, **kwargs):
        with pytest.raises(TableError, match=match) as info:
            tc.table_for(lib, progress=False, **{"config": CONFIG, **kwargs})
        message = str(info.value)
        assert message.startswith(f"cached lookup table {cache} ") and message.endswith(fix)
        assert "calibrate" not in message
        return message

    # Other settings than it was built with.
    refused("built with other settings", config=TableConfig.make(points=3, margin=0.5))
    npz = cache / "ccw_to_cw.npz"
    data = npz.read_bytes()
    npz.write_bytes(data[: len(data) // 2])
    refused(r"ccw_to_cw\.npz: sha256 does not match")
    npz.write_bytes(data)
    manifest = (cache / "table.json").read_text()
    (cache / "table.json").write_text(manifest[:100])
    refused("corrupt or truncated JSON")
    # Malformed where no check looks (grid sizes that are not numbers): still no traceback.
    doc = json.loads(manifest)
    doc["grid"]["ccw_to_cw"]["n"] = ["x", "y", "z"]
    (cache / "table.json").write_text(json.dumps(doc))
    refused("unreadable")
    (cache / "table.json").write_text(manifest)
    assert tc.table_for(lib, progress=False, config=CONFIG).directory == cache  # restored


def test_the_planner_loads_its_table_through_table_for(lib, monkeypatch):
    from mjdrift.control.controllers import load_primitive_set

    build_table(lib, "real", workers=1, config=CONFIG, progress=False)
    asked = []

    def table_for(library_dir, progress=True, **kwargs):
        asked.append(library_dir)
        return load_table(lib / "table", config=CONFIG)

    monkeypatch.setattr(tc, "table_for", table_for)
    primitives = load_primitive_set(lib, "table")
    assert asked == [lib] and primitives.method == "table"
    assert primitives.table.directory == lib / "table"
