"""The run command line (python -m mjdrift.cli.run): exit codes and one-line messages for bad
input, a real short run and its outputs, and a tiny video (skipped only without OpenGL)."""

import csv
import json
import subprocess
import sys

import numpy as np
import pytest

COMMAND = [sys.executable, "-m", "mjdrift.cli.run"]


def run_cli(*args, cwd=None, timeout=300):
    return subprocess.run([*COMMAND, *map(str, args)], capture_output=True,
                          text=True, cwd=cwd, timeout=timeout)


def assert_bad_input(proc, *fragments):
    """Exit 2 with one line on stderr naming the problem, never a traceback."""
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    for fragment in fragments:
        assert fragment in lines[0], lines[0]


def test_bad_toml_syntax(tmp_path):
    bad = tmp_path / "broken.toml"
    bad.write_text('name = "broken"\n[[circles]\ncenter = [0, 0]\n')
    assert_bad_input(run_cli(bad, "--out", tmp_path / "out"), "broken.toml", "not valid TOML")
    assert not (tmp_path / "out").exists()


def test_task_file_without_circles(tmp_path):
    bad = tmp_path / "empty.toml"
    bad.write_text('name = "empty"\n')
    assert_bad_input(run_cli(bad), "empty.toml", "circles")


def test_task_file_with_a_bad_direction(tmp_path):
    bad = tmp_path / "dir.toml"
    bad.write_text('name = "d"\n[[circles]]\ncenter = [0.0, 0.0]\ndirection = "left"\n')
    assert_bad_input(run_cli(bad), "direction", "left")


def test_missing_task_file(tmp_path):
    assert_bad_input(run_cli(tmp_path / "nope.toml"), "task file not found")


def test_unknown_builtin():
    assert_bad_input(run_cli("no_such_task"), "unknown task", "no_such_task", "circle")


@pytest.mark.parametrize("args, fragment", [
    (("--laps", "-2"), "--laps must be >= 1"),
    (("--laps", "0"), "--laps must be >= 1"),
    (("--laps", "two"), "--laps"),
    (("--friction-scale", "-0.5"), "--friction-scale must be in [0.2, 5]"),
    (("--friction-scale", "6"), "--friction-scale must be in [0.2, 5]"),
    (("--laps", "1001"), "at most 1000"),
    (("--friction-scale", "nan"), "--friction-scale"),
    (("--delay-ms", "-5"), "--delay-ms"),
    (("--seed", "-1"), "--seed"),
    (("--max-time", "0"), "--max-time"),
    (("--bogus",), "unrecognized arguments"),
])
def test_bad_option_values(args, fragment):
    assert_bad_input(run_cli("circle", *args), fragment)


def test_missing_library_directory(tmp_path):
    assert_bad_input(run_cli("circle", "--library", tmp_path / "nolib"), "--library", "nolib")


def test_multi_circle_needs_a_valid_library(tmp_path):
    (tmp_path / "lib").mkdir()
    assert_bad_input(run_cli("figure8", "--library", tmp_path / "lib"), "manifest.json",
                     "calibrate.py")


def test_circle_two_laps(tmp_path):
    out = tmp_path / "run"
    proc = run_cli("circle", "--laps", "2", "--out", out, "--quiet")
    assert proc.returncode == 0, (proc.stdout, proc.stderr)
    for name in ("summary.json", "log.csv", "path.png", "errors.png"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    assert not (out / "video.mp4").exists()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["task"] == "circle"
    assert summary["laps_requested"] == summary["laps_completed"] == 2
    assert summary["bounded"] is True and summary["failure"] is None
    assert (summary["transitions_attempted"], summary["transitions_succeeded"]) == (0, 0)
    assert [lap["lap"] for lap in summary["per_lap"]] == [1, 2]
    assert summary["growth"]["last_lap"] == 2
    cfg = summary["config"]
    assert cfg["laps"] == 2 and cfg["friction_scale"] == 1.0 and cfg["noise"] is False
    assert len(cfg["params_sha256"]) == 64 and cfg["params_file"].endswith("params.toml")
    assert cfg["task"]["circles"] == [{"center": [0.0, 0.0], "direction": "ccw"}]
    assert cfg["command_line"][-4:] == ["2", "--out", str(out), "--quiet"]
    lines = (out / "log.csv").read_text().splitlines()
    rows = list(csv.DictReader(lines))  # the header is the first line: pandas-readable
    columns = json.loads((out / "log.columns.json").read_text())["columns"]
    assert columns["e_pos"] == "m" and list(columns) == list(rows[0])
    assert set(np.load(out / "log.npz").files) == set(columns)
    assert list(rows[0])[:14] == ["t", "x", "y", "psi", "r", "beta", "V", "delta", "omega",
                                  "mode", "target", "e_slip", "e_pos", "e_dir"]
    assert {r["mode"] for r in rows} == {"entry", "sustained"}
    assert float(rows[-1]["t"]) == pytest.approx(summary["sim_time_s"], abs=0.01)
    assert "2/2 laps" in proc.stdout and str(out) in proc.stdout


def test_tiny_video(tmp_path):
    """One simulated second (the run stops at --max-time, exit 1) gives a ~31-frame video."""
    imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg")
    out = tmp_path / "video"
    proc = run_cli("circle", "--max-time", "1", "--video", "--out", out, "--quiet")
    if "video skipped: offscreen rendering unavailable" in proc.stderr:
        pytest.skip(f"no OpenGL backend for offscreen rendering: {proc.stderr.strip()}")
    assert proc.returncode == 1, (proc.stdout, proc.stderr)  # stopped before the entry settled
    summary = json.loads((out / "summary.json").read_text())
    assert summary["failure"].startswith("time limit 1 s reached")
    video = out / "video.mp4"
    assert video.is_file(), proc.stderr
    frames, seconds = imageio_ffmpeg.count_frames_and_secs(str(video))
    assert 29 <= frames <= 32
    assert seconds == pytest.approx(frames / 30.0, abs=0.05)


def test_rl_controller_from_the_drift_start(tmp_path):
    out = tmp_path / "rl"
    proc = run_cli("circle", "--controller", "rl", "--start", "drift", "--laps", "1",
                   "--out", out, "--quiet")
    assert proc.returncode == 0, (proc.stdout, proc.stderr)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["config"]["controller"] == "rl" and summary["config"]["start"] == "drift"
    assert summary["bounded"] and summary["laps_completed"] == 1
    assert_bad_input(run_cli("circle", "--policy", tmp_path / "p.npz"), "--policy",
                     "--controller rl")
