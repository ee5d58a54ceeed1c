"""Reliability (issue 16): interrupts, failures inside a run, library content, output folders,
files the OS refuses, upper bounds and the one-line convention of every command.

The interrupt tests signal the real process (``subprocess.Popen`` of ``python -m
mjdrift.cli.<command>``) once it has started: its output folder's lock file
(``.mjdrift.lock``) appears just before the work begins."""

from __future__ import annotations

import hashlib
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from mjdrift import interrupts
from mjdrift.cli import benchmark, calibrate, compare, evaluate, guard, identify, run
from mjdrift.files import is_partial

ROOT = Path(__file__).resolve().parent.parent
SHIPPED = ROOT / "primitives"
LOCK = guard.LOCK_NAME
EXIT = {signal.SIGINT: 130, signal.SIGTERM: 143}


def _popen(*args, cwd=None):
    return subprocess.Popen([sys.executable, *map(str, args)], cwd=cwd, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def _wait_for(condition, proc, timeout=120.0, what="the condition"):
    """Poll until ``condition()``; fail if ``proc`` ends first or the time runs out."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if condition():
            return
        if proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"the process ended (rc {proc.returncode}) before {what}:\n{out}\n{err}")
        time.sleep(0.05)
    proc.kill()
    pytest.fail(f"timed out waiting for {what}")


def _stop(proc, signum, within=8.0):
    """Send ``signum``; (rc, stdout, stderr, seconds until the process ended)."""
    t0 = time.monotonic()
    proc.send_signal(signum)
    try:
        out, err = proc.communicate(timeout=within + 20)
    except subprocess.TimeoutExpired:
        proc.kill()
        pytest.fail(f"{signal.Signals(signum).name} did not stop the process")
    return proc.returncode, out, err, time.monotonic() - t0


def _wait_until_blocked(pid: int, timeout: float = 20.0) -> None:
    """Return once the main thread of process ``pid`` is blocked in the kernel (state S in
    /proc/PID/task/PID/stat) at two reads 50 ms apart: out of Python's bytecode, in a call."""
    stat = Path(f"/proc/{pid}/task/{pid}/stat")
    if not stat.exists():
        pytest.skip("needs /proc to see the child's main thread")
    t_end, seen = time.monotonic() + timeout, 0
    while time.monotonic() < t_end:
        # The state follows the parenthesised command name, which may itself hold spaces.
        seen = seen + 1 if stat.read_text().rsplit(")", 1)[1].split()[0] == "S" else 0
        if seen == 2:
            return
        time.sleep(0.05)
    pytest.fail(f"process {pid}'s main thread never blocked in {timeout:g} s")


def _one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err and "WARNING" not in err, err
    return lines[0]


def _leftovers(folder: Path) -> list[str]:
    """Temporaries or a lock left behind (none may be)."""
    return [p.name for p in folder.rglob("*") if is_partial(p.name) or p.name == LOCK]


# --------------------------------------------------------------------------------------------
# Interrupts
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_an_interrupted_run_writes_a_summary_saying_so(tmp_path, signum):
    out = tmp_path / "run"
    proc = _popen("-m", "mjdrift.cli.run", "circle", "--laps", "50", "--out", out, "--quiet")
    _wait_for(lambda: (out / LOCK).exists(), proc, what="the run to start")
    if signum == signal.SIGTERM:  # meanwhile: a second process on the same folder is refused
        second = subprocess.run([sys.executable, "-m", "mjdrift.cli.run", "circle", "--out",
                                 str(out), "--quiet"], capture_output=True, text=True,
                                timeout=120)
        assert second.returncode == 2, second.stderr
        assert "is in use by another mjdrift process" in _one_line(second.stderr)
    else:
        time.sleep(1.0)
    rc, _, err, seconds = _stop(proc, signum)
    name = signal.Signals(signum).name
    assert rc == EXIT[signum] and seconds < 8, (rc, seconds, err)
    assert f"interrupted by {name}" in _one_line(err)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"]["signal"] == name
    assert summary["interrupted"]["during"] == "the run"
    assert summary["failure"].startswith(f"interrupted by {name}") and summary["bounded"] is False
    rows = (out / "log.csv").read_text().splitlines()
    assert len(rows) > 100  # the log so far, header first
    assert float(rows[-1].split(",")[0]) == pytest.approx(summary["sim_time_s"], abs=0.02)
    assert _leftovers(out) == []


def test_an_interrupted_video_is_removed_and_marked(tmp_path):
    out = tmp_path / "video"
    proc = _popen("-m", "mjdrift.cli.run", "circle", "--laps", "1", "--video", "--out", out,
                  "--quiet")
    deadline = time.monotonic() + 180
    while not any(".partial" in p.name for p in out.glob(".video.mp4.*")):
        if proc.poll() is not None:
            _, err = proc.communicate()
            if "video skipped" in err:
                pytest.skip(f"no OpenGL backend for offscreen rendering: {err.strip()}")
            pytest.fail(f"the run ended before rendering: {err}")
        assert time.monotonic() < deadline
        time.sleep(0.05)
    rc, _, err, seconds = _stop(proc, signal.SIGTERM)
    assert rc == 143 and seconds < 8, (rc, err)
    assert "while writing the video" in _one_line(err)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] == {"signal": "SIGTERM", "during": "writing the video",
                                      "missing": ["video.mp4"]}
    assert not (out / "video.mp4").exists() and (out / "log.csv").is_file()
    assert _leftovers(out) == []


def test_calibrate_stops_inside_ipopt_and_writes_nothing(tmp_path):
    """The ideal grid (about 20 s of IPOPT solves) interrupted: exit 130 at once, no CasADi
    warning, no ideal primitive or manifest written."""
    out = tmp_path / "library"
    proc = _popen("-m", "mjdrift.cli.calibrate", "--out", out, "--workers", "1", "--no-table")
    _wait_for(lambda: (out / LOCK).exists(), proc, what="calibrate to start")
    time.sleep(3.0)  # inside the grid of solves (or CasADi still building the solver)
    rc, _, err, seconds = _stop(proc, signal.SIGINT)
    assert rc == 130 and seconds < interrupts.GRACE_S + 5, (rc, seconds, err)
    assert "interrupted by SIGINT" in _one_line(err) and "resume" in err
    assert list(out.iterdir()) == []


def test_an_ipopt_solve_raises_the_interrupt(capfd):
    """IPOPT inside CasADi swallows the KeyboardInterrupt of a signal handler and returns
    NonIpopt_Exception_Thrown: the solve raises it instead of returning a failed solution
    (which the grid would follow with a cold start), without CasADi's warning."""
    from mjdrift.design.bicycle import load_bicycle
    from mjdrift.primitives.trajopt import InertiaDriftOcp, load_trajopt_config

    ocp = InertiaDriftOcp(load_bicycle(), load_trajopt_config())
    x0 = np.array([1.9, -1.0, 1.9])
    guess = ocp._unpack(ocp.cold_guess(x0, np.asarray(ocp.config.target)))  # a 2-3 s solve

    def solve_interrupted(signum):
        timer = threading.Timer(0.3, os.kill, (os.getpid(), signum))
        timer.start()
        t0 = time.monotonic()
        try:
            ocp.solve(x0, guess=guess)
        finally:
            timer.join()
        return time.monotonic() - t0

    # Python's own SIGINT handler (a plain KeyboardInterrupt), installed explicitly: a
    # process started in the background by a non-interactive shell inherits SIGINT ignored.
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt, match="IPOPT was interrupted"):
            solve_interrupted(signal.SIGINT)
    finally:
        signal.signal(signal.SIGINT, previous)
    with interrupts.handling_signals(), pytest.raises(interrupts.Interrupted) as info:
        solve_interrupted(signal.SIGTERM)
    assert info.value.signum == signal.SIGTERM and info.value.exit_status == 143
    assert "KeyboardInterruptException" not in capfd.readouterr().err
    # Not interrupted: the same solve converges as before.
    assert ocp.solve(x0, guess=guess).success


SMALL_CALIBRATE = textwrap.dedent("""\
    # calibrate on a one-point grid (as tests/test_build.py), through the command itself
    import dataclasses, sys
    from mjdrift.primitives import build, trajopt
    _load = trajopt.load_trajopt_config
    build.load_trajopt_config = lambda *a, **k: dataclasses.replace(
        _load(*a, **k), grid=((1.9,), (-1.0,), (1.9,)))
    if __name__ == "__main__":
        from mjdrift.cli import calibrate
        sys.exit(calibrate.main(sys.argv[1:], prog="calibrate"))
    """)


def _content(directory: Path) -> dict[str, dict]:
    """Every primitive file of a library with the wall-clock fields of its provenance taken
    out (solve times differ between any two builds; nothing else may)."""
    def strip(value):
        if isinstance(value, dict):
            return {k: strip(v) for k, v in value.items() if k != "solve_time_s"}
        if isinstance(value, list):
            return [strip(v) for v in value]
        if isinstance(value, str) and value.endswith(" s)"):  # "warm: ok (24 it, 0.340 s)"
            return value[:value.rfind(",")]
        return value

    return {f"{p.parent.name}/{p.name}": strip(json.loads(p.read_text()))
            for kind in ("ideal", "real") for p in sorted((directory / kind).glob("*.json"))}


@pytest.mark.slow
def test_a_resumed_calibration_builds_the_same_library(tmp_path):
    """Interrupted while its workers calibrate, resumed: the primitives equal an uninterrupted
    in-process build's exactly (tau, displacements, every recorded value but solve times), so
    IPOPT and MuJoCo are deterministic across processes here."""
    script = tmp_path / "small_calibrate.py"
    script.write_text(SMALL_CALIBRATE)
    reference, resumed = tmp_path / "reference", tmp_path / "resumed"
    done = subprocess.run([sys.executable, script, "--out", reference, "--workers", "1",
                           "--no-table"], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    proc = _popen(script, "--out", resumed, "--workers", "2", "--no-table")
    _wait_for(lambda: (resumed / "manifest.json").exists(), proc, what="the ideal set")
    time.sleep(2.0)  # both workers started and calibrating
    rc, _, err, seconds = _stop(proc, signal.SIGINT)
    assert rc == 130 and seconds < 5, (rc, seconds, err)
    assert "run the same command again to resume" in _one_line(err)
    state = json.loads((resumed / "calibration_state.json").read_text()) if (
        resumed / "calibration_state.json").exists() else {}
    assert len(list((resumed / "real").glob("*.json"))) == sum(
        e["accepted"] for e in state.values())
    assert _leftovers(resumed) == []
    again = subprocess.run([sys.executable, script, "--out", resumed, "--workers", "2",
                            "--no-table"], capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr
    assert f"{len(state)} of 2 already done" in again.stdout
    assert _content(resumed) == _content(reference)
    # The numbers themselves are byte-identical: tau as written, shortest round-trip floats.
    for rel in _content(reference):
        a, b = (json.loads((d / rel).read_text()) for d in (reference, resumed))
        assert a["tau"] == b["tau"] and a["dx_b"] == b["dx_b"], rel


# --------------------------------------------------------------------------------------------
# Failures inside a run end in a summary
# --------------------------------------------------------------------------------------------

class _Planner:
    """A controller that drives straight, then fails in one of several ways."""

    def __init__(self, how: str, after: int = 20):
        self.how, self.after, self.steps = how, after, 0

    def __call__(self, timestep):
        self.steps += 1
        if self.steps < self.after:
            return 0.0, 40.0
        if self.how == "overflow":  # as a reference whose displacement overflows
            return float(np.exp(np.float64(1e308)) * 0), 40.0
        if self.how == "raises":
            raise OverflowError("math range error in the reference")
        if self.how == "malformed":
            return "straight"
        return (0.1,)  # too short


@pytest.mark.parametrize("how, failure", [
    ("overflow", "non-finite command"),
    ("raises", "controller raised OverflowError: math range error"),
    ("malformed", "simulation step raised ValueError"),
    ("short", "simulation step raised IndexError"),
])
def test_every_failure_inside_a_run_ends_in_its_summary(tmp_path, how, failure):
    import mjdrift

    env = mjdrift.load("circle")
    with np.errstate(all="ignore"):
        episode = mjdrift.run(env, _Planner(how), laps=1, max_time=5.0)
    assert failure in episode.summary.failure and episode.summary.bounded is False
    assert len(episode.log["t"]) >= 19
    episode.save(tmp_path)  # the outputs still write
    assert json.loads((tmp_path / "summary.json").read_text())["failure"] == episode.summary.failure


def test_a_failing_start_ends_in_a_summary():
    import mjdrift

    class BadReset:
        def reset(self, env):
            raise RuntimeError("no such primitive")

        def __call__(self, timestep):
            return 0.0, 0.0

    episode = mjdrift.run(mjdrift.load("circle"), BadReset(), laps=1)
    assert episode.summary.failure == "start failed: RuntimeError: no such primitive"


def test_a_library_of_another_control_period_is_bad_input(capsys):
    assert run.main(["figure8", "--set", "sim.control_dt=0.02", "--laps", "1"]) == 2
    line = _one_line(capsys.readouterr().err)
    assert "primitives/real/" in line and "dt 0.01 s is not the control period 0.02 s" in line


# --------------------------------------------------------------------------------------------
# Library content: damaged copies of the shipped library, re-hashed so only the content check
# can catch them
# --------------------------------------------------------------------------------------------

REAL = "real/ccw_to_cw_r1.9_b-1.0_v1.9.json"


@pytest.fixture(scope="module")
def shipped_copy(tmp_path_factory):
    base = tmp_path_factory.mktemp("shipped")
    for name in ("manifest.json", "ideal", "real"):
        src = SHIPPED / name
        (shutil.copytree if src.is_dir() else shutil.copy)(src, base / name)
    return base


@pytest.fixture
def library(shipped_copy, tmp_path):
    lib = tmp_path / "lib"
    shutil.copytree(shipped_copy, lib)
    return lib


def _manifest(lib):
    return json.loads((lib / "manifest.json").read_text())


def _write_manifest(lib, manifest):
    (lib / "manifest.json").write_text(json.dumps(manifest, indent=1))


def _damage(lib, rel, edit):
    """Apply ``edit`` to primitive file ``rel`` (its JSON) and re-hash it in the manifest."""
    path = lib / rel
    doc = json.loads(path.read_text())
    edit(doc)
    path.write_text(json.dumps(doc))
    manifest = _manifest(lib)
    for entry in manifest["files"]:
        if entry["path"] == rel:
            entry["sha256"] = hashlib.sha256(path.read_bytes()).hexdigest()
    _write_manifest(lib, manifest)


def _check_refuses(lib, capsys, *fragments):
    assert calibrate.main(["--check", str(lib)]) == 2
    line = _one_line(capsys.readouterr().err)
    assert line.startswith("calibrate.py: error: --check: ")
    for fragment in fragments:
        assert fragment in line, line
    return line


def _column(doc, j, f):
    for row in doc["tau"]:
        row[j] = f(row[j])


def _same_as(lib, other):
    def edit(doc):
        src = json.loads((lib / other).read_text())
        doc.update({k: src[k] for k in ("tau", "dx_b", "dy_b", "dpsi", "info")})
    return edit


DAMAGES = {
    "tau of 2 rows": (lambda d: d.update(tau=d["tau"][:2]), "lasts 0.01 s"),
    "direction swapped": (lambda d: d.update(direction="cw_to_ccw"), "the file name says"),
    "sideslip sign flipped": (lambda d: _column(d, 1, lambda b: -b), "has the wrong sign"),
    "delta of 10 rad": (lambda d: d["tau"][50].__setitem__(4, 10.0), "|delta| reaches 10"),
    "dt of 1e6": (lambda d: d.update(dt=1e6), "dt 1e+06 s is not the control period"),
    "dx_b of 1e308": (lambda d: d.update(dx_b=1e308), "displacement"),
    "dpsi of 100 rad": (lambda d: d.update(dpsi=100.0), "yaw change"),
    "negative omega": (lambda d: d["tau"][5].__setitem__(3, -50.0), "omega must be >= 0"),
    "grid point not the name": (lambda d: d.update(grid_point=[1.9, -1.0, 2.3]),
                                "the file name says"),
    "first sample far from the grid point": (
        lambda d: d["tau"][0].__setitem__(2, 0.5), "the first sample"),
    "implausible recorded gap": (
        lambda d: d["info"]["calibration"].update(distance_from_grid=1e9), "distance_from_grid"),
    "ends in the wrong drift": (lambda d: d["tau"][-1].__setitem__(1, -1.0), "the last sample"),
    "NaN in tau": (lambda d: d["tau"][3].__setitem__(0, float("nan")), "NaN or inf"),
}


@pytest.mark.parametrize("damage", list(DAMAGES))
def test_check_refuses_damaged_content(library, capsys, damage):
    edit, fragment = DAMAGES[damage]
    _damage(library, REAL, edit)
    _check_refuses(library, capsys, Path(REAL).name, fragment)


def test_check_refuses_27_identical_primitives(library, capsys):
    """Every ccw_to_cw real primitive replaced by the same one (each keeping its own grid
    point and name): refused, naming a file."""
    names = sorted(p.name for p in (library / "real").glob("ccw_to_cw_*.json"))
    for name in names:
        if name != Path(REAL).name:
            _damage(library, f"real/{name}", _same_as(library, REAL))
    _check_refuses(library, capsys, "real/ccw_to_cw_")


def test_check_refuses_a_duplicate(library, capsys):
    other = "real/ccw_to_cw_r1.5_b-1.0_v1.9.json"  # the same samples, gap widened to pass
    def edit(doc):
        _same_as(library, REAL)(doc)
        doc["info"]["calibration"]["distance_from_grid"] = 1.2
        doc["info"]["calibration"]["reached_state"] = doc["tau"][0][:3]
    _damage(library, other, edit)
    _check_refuses(library, capsys, "the same samples as", Path(REAL).name, Path(other).name)


@pytest.mark.parametrize("edit, fragment", [
    (lambda m: m.update(files=[e for e in m["files"] if e["kind"] != "real"]),
     "lists no real primitives"),
    (lambda m: m["files"].append({**m["files"][-1], "path": "real/../../../../etc/hostname"}),
     "'real/../../../../etc/hostname' is not an '<ideal|real>/<name>.json' path"),
    (lambda m: m["files"].append({**m["files"][-1], "path": "/etc/passwd"}), "/etc/passwd"),
    (lambda m: m["files"].append(dict(m["files"][-1])), "is listed twice"),
    (lambda m: m.update(files=[e for e in m["files"] if not e["path"].startswith(
        "real/cw_to_ccw")]), "no real primitives for cw_to_ccw"),
], ids=["no-real", "outside", "absolute", "twice", "one-direction"])
def test_check_refuses_a_bad_manifest(library, capsys, edit, fragment):
    manifest = _manifest(library)
    edit(manifest)
    _write_manifest(library, manifest)
    _check_refuses(library, capsys, "manifest.json", fragment)


def test_check_refuses_files_the_os_refuses(library, capsys, tmp_path):
    path = library / REAL
    path.write_bytes(b'{"kind": "\xff\xfe"}')
    _damage_hash = hashlib.sha256(path.read_bytes()).hexdigest()
    manifest = _manifest(library)
    next(e for e in manifest["files"] if e["path"] == REAL)["sha256"] = _damage_hash
    _write_manifest(library, manifest)
    _check_refuses(library, capsys, Path(REAL).name, "corrupt")
    path.unlink()
    path.mkdir()
    _check_refuses(library, capsys, Path(REAL).name, "a directory")
    path.rmdir()
    path.symlink_to(path)  # a symlink loop
    _check_refuses(library, capsys, Path(REAL).name, "symlink loop")
    path.unlink()
    outside = tmp_path / "outside.json"
    shutil.copy(SHIPPED / REAL, outside)
    path.symlink_to(outside)
    _check_refuses(library, capsys, Path(REAL).name, "a link out of the library")


def test_a_truncated_table_is_refused_by_check_and_by_a_run(library, capsys, tmp_path):
    """The shipped table beside a copy of the library, one of its files cut to 100 bytes:
    `calibrate --check` and a run on that library each say so in one line naming the file
    (exit 2) instead of passing or building a new table for minutes."""
    shutil.copytree(SHIPPED / "table", library / "table")
    assert calibrate.main(["--check", str(library)]) == 0
    assert "table table/ matches" in capsys.readouterr().out
    damaged = library / "table" / "ccw_to_cw.npz"
    damaged.write_bytes(damaged.read_bytes()[:100])
    _check_refuses(library, capsys, str(damaged), "sha256", "calibrate")
    assert run.main(["figure8", "--laps", "1", "--library", str(library),
                     "--out", str(tmp_path / "out")]) == 2
    line = _one_line(capsys.readouterr().err)
    assert line.startswith("run_task.py: error: the library's lookup table is unusable"), line
    assert str(damaged) in line and "--rebuild-table" in line
    assert not (tmp_path / "out").exists()


def test_fuzz_gross_damage_is_always_refused(library, capsys):
    """Seeded random damage: one sample of one column, or one scalar, set to +-1e6."""
    rng = random.Random(16)
    originals = {p: p.read_bytes() for p in (library / "real").glob("*.json")}
    manifest_bytes = (library / "manifest.json").read_bytes()
    names = sorted(p.name for p in originals)
    for _ in range(12):
        rel = f"real/{rng.choice(names)}"
        value = rng.choice([1e6, -1e6])
        if rng.random() < 0.7:
            column, row = rng.randrange(5), rng.randrange(250)
            def edit(d, c=column, r=row, v=value):
                d["tau"][r % len(d["tau"])][c] = v  # primitives are 1.9-3.3 s long
        else:
            key = rng.choice(["dt", "dx_b", "dy_b", "dpsi"])
            def edit(d, k=key, v=value):
                d[k] = v
        _damage(library, rel, edit)
        _check_refuses(library, capsys, Path(rel).name)
        for path, data in originals.items():  # restore
            path.write_bytes(data)
        (library / "manifest.json").write_bytes(manifest_bytes)
    assert calibrate.main(["--check", str(library)]) == 0  # the undamaged copy passes


def test_a_run_refuses_a_damaged_library(library, capsys, tmp_path):
    _damage(library, REAL, DAMAGES["dx_b of 1e308"][0])
    assert run.main(["figure8", "--library", str(library), "--out", str(tmp_path / "r")]) == 2
    assert Path(REAL).name in _one_line(capsys.readouterr().err)
    assert not (tmp_path / "r").exists()


# --------------------------------------------------------------------------------------------
# Task and parameter files: malformed, refused by the OS, implausible
# --------------------------------------------------------------------------------------------

GOOD_TASK = 'name = "t"\n[[circles]]\ncenter = [0.0, 0.0]\ndirection = "ccw"\n'
TASKS = {
    "deep.toml": ('name = "t"\ncircles = ' + "[" * 5000 + "]" * 5000 + "\n",
                  "nested too deeply"),
    "latin1.toml": ('name = "vitesse réduite"\n'.encode("latin-1"), "not UTF-8"),
    "huge_radius.toml": ('radius = 1e300\n' + GOOD_TASK, "radius must be in (0, 20] m"),
    "far.toml": (GOOD_TASK.replace("[0.0, 0.0]", "[1e9, 0.0]"), "at most 1000 m"),
    "start.toml": (GOOD_TASK + "[start]\nx = 1e300\ny = 0.0\npsi = 0.0\n", "at most 1000 m"),
    "newline.toml": (GOOD_TASK.replace('"t"', '"a\\nb"'), "no control characters"),
    "long.toml": (GOOD_TASK.replace('"t"', '"' + "x" * 500 + '"'), "at most 100"),
    "many.toml": ('name = "t"\n' + '[[circles]]\ncenter = [0.0, 0.0]\ndirection = "ccw"\n' * 101,
                  "at most 100"),
    "direction.toml": (GOOD_TASK.replace('"ccw"', "[1, 2]"), "direction"),
}


@pytest.mark.parametrize("name", list(TASKS))
def test_malformed_task_files_are_one_line(tmp_path, capsys, name):
    text, fragment = TASKS[name]
    path = tmp_path / name
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    assert run.main([str(path), "--out", str(tmp_path / "out")]) == 2
    line = _one_line(capsys.readouterr().err)
    assert str(path) in line and fragment in line
    assert not (tmp_path / "out").exists()


def test_a_task_directory_or_symlink_loop_is_named_as_such(tmp_path, capsys):
    (tmp_path / "dir.toml").mkdir()
    (tmp_path / "loop.toml").symlink_to(tmp_path / "loop.toml")
    for name, fragment in (("dir.toml", "is a directory"), ("loop.toml", "symlink loop")):
        assert run.main([str(tmp_path / name)]) == 2
        line = _one_line(capsys.readouterr().err)
        assert name in line and fragment in line and "not found" not in line


def test_fuzz_mutated_task_files_never_crash(tmp_path):
    """Seeded byte mutations of figure8.toml: each loads or raises TaskError naming the file."""
    from mjdrift.tasks import TASK_DIR, TaskError, load_task

    original = (TASK_DIR / "figure8.toml").read_bytes()
    rng = random.Random(1616)
    alphabet = b'[]{}="\'.,-+e0123456789\n#\\\xff abcxyz'
    for i in range(300):
        data = bytearray(original)
        for _ in range(rng.randint(1, 4)):
            pos = rng.randrange(len(data))
            op = rng.random()
            if op < 0.4:
                data[pos] = rng.choice(alphabet)
            elif op < 0.7:
                del data[pos]
            else:
                data[pos:pos] = bytes(rng.choice(alphabet) for _ in range(rng.randint(1, 8)))
        path = tmp_path / f"m{i}.toml"
        path.write_bytes(bytes(data))
        try:
            load_task(path)
        except TaskError as exc:
            assert str(path) in str(exc) and "\n" not in str(exc), exc


@pytest.mark.parametrize("setup, fragment", [
    (lambda p: p.mkdir(), "is a directory"),
    (lambda p: p.write_bytes("[planner]\n# réglé\ndwell = 1.0\n".encode("latin-1")),
     "not UTF-8"),
    (lambda p: p.write_text("[planner]\ndwell = " + "[" * 3000 + "]" * 3000 + "\n"),
     "nested too deeply"),
    (lambda p: p.symlink_to(p), "symlink loop"),
], ids=["directory", "latin1", "deep", "loop"])
def test_parameter_files_the_os_refuses(tmp_path, capsys, setup, fragment):
    path = tmp_path / "overlay.toml"
    setup(path)
    assert run.main(["circle", "--params", str(path), "--out", str(tmp_path / "out")]) == 2
    line = _one_line(capsys.readouterr().err)
    assert str(path) in line and fragment in line


@pytest.mark.parametrize("argv, fragment", [
    (["--set", "steering.kp=1e26"], "params.toml[steering].kp: |value| must be at most"),
    (["--set", "drive.omega_max=1e300"], "params.toml[drive].omega_max: |value| must be at most"),
    (["--set", "entry.speed=500"], "params.toml[entry].speed"),
    (["--friction-scale", "9"], "--friction-scale must be in [0.2, 5]"),
    (["--laps", "100000"], "--laps must be >= 1 and at most 1000"),
    (["--max-time", "1e9"], "--max-time must be a positive number of seconds up to"),
    (["--seed", str(2 ** 40)], "--seed must be between 0 and 2**32 - 1"),
])
def test_run_upper_bounds(capsys, argv, fragment):
    assert run.main(["circle", *argv]) == 2
    assert fragment in _one_line(capsys.readouterr().err)


def test_metrics_upper_bounds(tmp_path):
    from mjdrift.params import ParameterError
    from mjdrift.run_settings import METRICS_FILE, load_metrics_config

    path = tmp_path / "metrics.toml"
    path.write_text(METRICS_FILE.read_text().replace("max_time_base = 20.0",
                                                     "max_time_base = 1e300"))
    with pytest.raises(ParameterError, match=r"metrics\.toml\[episode\]\.max_time_base: must "
                                             r"be at most 3600"):
        load_metrics_config(path)


# --------------------------------------------------------------------------------------------
# Output folders
# --------------------------------------------------------------------------------------------

def test_a_reused_folder_is_refused_unless_overwrite(tmp_path, capsys):
    out = tmp_path / "run"
    args = ["circle", "--laps", "1", "--quiet", "--out", str(out)]
    assert run.main(args) == 0
    first = json.loads((out / "summary.json").read_text())
    assert run.main(args) == 2
    line = _one_line(capsys.readouterr().err)
    assert "already holds the outputs of an earlier run" in line and "--overwrite" in line
    (out / "video.mp4").write_bytes(b"stale")  # e.g. from an earlier --video run
    (out / "notes.txt").write_text("mine")  # not a run's output: kept
    assert run.main([*args, "--overwrite"]) == 0
    assert not (out / "video.mp4").exists() and (out / "notes.txt").read_text() == "mine"
    assert json.loads((out / "summary.json").read_text())["config"]["command_line"] != \
        first["config"]["command_line"]
    assert _leftovers(out) == []


def test_task_names_are_sanitised_for_the_default_folder(tmp_path):
    task = tmp_path / "evil.toml"
    task.write_text(GOOD_TASK.replace('"t"', '"../../../../x"'))
    work = tmp_path / "work"
    work.mkdir()
    proc = subprocess.run([sys.executable, "-m", "mjdrift.cli.run", str(task), "--max-time",
                           "0.5", "--quiet"], cwd=work, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 1, proc.stderr  # the time limit
    (folder,) = (work / "runs").iterdir()
    assert folder.name.endswith("-x") and (folder / "summary.json").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["evil.toml", "work"]


COMMANDS = {  # command module, arguments (before --out), the output is a file
    "run": (run, ["circle"], False),
    "calibrate": (calibrate, [], False),
    "evaluate": (evaluate, [], False),
    "compare": (compare, [], False),
    "identify": (identify, ["--dry-run"], False),
    "benchmark": (benchmark, [], True),
}


@pytest.mark.parametrize("command", list(COMMANDS))
def test_output_locations_are_checked_before_any_work(tmp_path, capsys, command):
    module, args, is_file = COMMANDS[command]
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    cases = [("", "invalid path value: ''"),
             (str(a_file / "sub"), "cannot be created: " + str(a_file))]
    cases.append((str(tmp_path), "is a directory") if is_file
                 else (str(a_file), "exists and is not a directory"))
    for out, fragment in cases:
        t0 = time.perf_counter()
        assert module.main([*args, "--out", out]) == 2, out
        line = _one_line(capsys.readouterr().err)
        assert fragment in line, line
        assert time.perf_counter() - t0 < 15  # refused up front, not after the work


def test_another_commands_folder_is_refused(tmp_path, capsys):
    (tmp_path / "summary.json").write_text("{}")  # a run's folder
    for module, args in ((evaluate, []), (calibrate, []), (identify, ["--dry-run"])):
        assert module.main([*args, "--out", str(tmp_path), "--overwrite"]) == 2
        assert "holds the outputs of `run` (summary.json)" in _one_line(capsys.readouterr().err)
    bench = tmp_path / "bench.json"
    bench.write_text("{}")
    assert benchmark.main(["--out", str(bench)]) == 2
    assert "already exists" in _one_line(capsys.readouterr().err)


def test_the_lock_is_exclusive_and_removed(tmp_path):
    folder = guard.OutputFolder("run", tmp_path / "f")
    folder.check()
    with folder:
        assert (tmp_path / "f" / LOCK).read_text().strip() == str(os.getpid())
        other = guard.OutputFolder("run", tmp_path / "f")
        # flock is per open file: a second open in this process conflicts like another one's
        with pytest.raises(guard.UsageError, match=rf"in use by another mjdrift process \(pid "
                                                   rf"{os.getpid()}\)"):
            other.__enter__()
    assert not (tmp_path / "f" / LOCK).exists()


# --------------------------------------------------------------------------------------------
# The one-line convention of every command
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("command, argv, fragment", [
    ("run", ["circle", "--bogus"], "unrecognized arguments: --bogus"),
    ("calibrate", ["--workers", "0"], "--workers must be between 1 and 64"),
    ("calibrate", ["--bogus"], "unrecognized arguments"),
    ("identify", ["--workers", "0"], "--workers must be between 1 and 64"),
    ("identify", ["--betas", "2.0"], "--betas must be sideslip magnitudes"),
    ("identify", ["--radii", "x"], "--radii"),
    ("evaluate", ["--trials", "0"], "--trials must be between 1 and"),
    ("evaluate", ["--library", "/no/such/library"], "--library: no such directory"),
    ("compare", ["--laps", "0"], "--laps must be >= 1"),
    ("benchmark", ["--workers", "0"], "--workers must be between 1 and 64"),
    ("benchmark", ["--laps", "x"], "--laps"),
])
def test_every_command_reports_bad_input_in_one_line(capsys, command, argv, fragment):
    module = COMMANDS[command][0]
    assert module.main(argv, prog=f"mjdrift {command}") == 2
    line = _one_line(capsys.readouterr().err)
    assert line.startswith(f"mjdrift {command}: error: ") and fragment in line, line


def test_the_watchdog_line_reaches_stderr_while_it_is_redirected():
    """The main thread stuck in a call that does not check for interrupts while sys.stderr
    is redirected (an IPOPT solve captures CasADi's warnings): the watchdog's line still
    reaches the process's stderr, with how to resume, and the exit status is 128 + signal.
    (The call is a sleep with SIGINT blocked in the main thread, so the signal reaches the
    watchdog's thread only and the main thread's handler cannot run before it ends.)"""
    code = textwrap.dedent("""
        import contextlib, io, signal, time
        from mjdrift import interrupts
        with interrupts.handling_signals("stuck", resume="run it again to resume"):
            signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
            with contextlib.redirect_stderr(io.StringIO()):
                print("ready", flush=True)
                time.sleep(60)
    """)
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    line = proc.stdout.readline().strip()
    if line != "ready":
        out, err = proc.communicate(timeout=20)
        pytest.fail(f"child not ready: rc {proc.returncode}, stdout {line + out!r}, "
                    f"stderr {err[-2000:]!r}")
    # Signalled between print() and the sleep, the main thread's handler would still run
    # (the mask only keeps the signal's C handler off that thread): wait for the sleep.
    _wait_until_blocked(proc.pid)
    rc, _, err, seconds = _stop(proc, signal.SIGINT)
    assert rc == 130 and seconds < interrupts.GRACE_S + 3, (rc, seconds, err)
    line = _one_line(err)
    assert line.startswith("stuck: interrupted by SIGINT; stopped at once inside a "
                           "computation that does not check for interrupts"), line
    assert "run it again to resume" in line, line


def test_an_interrupt_that_c_code_drops_still_ends_the_command():
    """C code that calls back into Python (CasADi building a solver) may print and drop the
    Interrupted its handler raised; the watchdog then ends the command with 128 + signal."""
    # "ready" is printed inside the dropping block: the parent signals as soon as it reads
    # the line, and an Interrupted raised while print() returned would end the child with a
    # traceback (exit 1) instead of reaching the watchdog.
    code = textwrap.dedent("""
        import sys, time
        from mjdrift import interrupts
        with interrupts.handling_signals("dropper"):
            t0, ready = time.monotonic(), False
            while time.monotonic() - t0 < 60:
                try:
                    if not ready:
                        ready = True
                        print("ready", flush=True)
                    time.sleep(0.05)
                except interrupts.Interrupted:
                    pass  # dropped, as a C callback layer would
    """)
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    line = proc.stdout.readline().strip()
    if line != "ready":  # say why the child did not start (once seen on a loaded machine)
        proc.kill()
        out, err = proc.communicate()
        pytest.fail(f"child not ready: rc {proc.returncode}, stdout {line + out!r}, "
                    f"stderr {err[-2000:]!r}")
    rc, _, err, seconds = _stop(proc, signal.SIGINT)
    assert rc == 130 and seconds < interrupts.GRACE_S + interrupts.SWALLOWED_S + 3, (rc, err)
    assert "dropper: interrupted by SIGINT" in err and "dropped the interrupt" in err
