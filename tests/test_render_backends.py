"""The two headless OpenGL backends (docs/rendering.md): each installed one renders a few tiny
frames in its own process (MuJoCo picks the backend when it is first imported), one that is
not installed is skipped with the reason; a video that cannot be rendered is recorded in
summary.json's ``video`` (and does not change the exit status), as is one that was written."""

import ctypes.util
import glob
import json
import os
import subprocess
import sys

import pytest

from mjdrift.sim import render

RUN = [sys.executable, "-m", "mjdrift.cli.run"]

# Renders 4 frames of 64 x 48 px of the circle task through render_video (the path of
# `mjdrift run --video`), and one top-camera frame whose pixel spread shows it drew the scene.
_SCRIPT = """
import os, sys
import numpy as np
import mujoco
from mjdrift.run_settings import VideoConfig
from mjdrift.sim.render import render_model, render_video
from mjdrift.tasks import load_task

task = load_task("circle")
model = render_model(task)
n = 4
times = np.arange(n) / 30.0
log = {"t": times, "x": np.linspace(0.0, 0.3, n), "y": np.zeros(n),
       "mode": np.array(["sustained"] * n)}
count = render_video(np.tile(model.qpos0, (n, 1)), times, task, log, sys.argv[1],
                     VideoConfig(fps=30, width=64, height=48, trail=1.0, samples=0))
renderer = mujoco.Renderer(model, 48, 64)
data = mujoco.MjData(model)
mujoco.mj_forward(model, data)
renderer.update_scene(data, camera="top")
spread = float(renderer.render().std())
print(count, mujoco.GLContext.__module__, spread)
"""


def _env(backend: str) -> dict[str, str]:
    """This process's environment with MUJOCO_GL=backend and no PYOPENGL_PLATFORM (MuJoCo sets
    the matching one)."""
    env = {k: v for k, v in os.environ.items() if k != "PYOPENGL_PLATFORM"}
    env["MUJOCO_GL"] = backend
    return env


def _not_installed(backend: str) -> str | None:
    """Why ``backend`` is not installed here (None: its libraries are)."""
    fix = f"Debian/Ubuntu: apt-get install {' '.join(render.GL_PACKAGES[backend])}"
    if backend == "osmesa":
        if ctypes.util.find_library("OSMesa") is None:
            return f"OSMesa is not installed (no libOSMesa; {fix})"
        return None
    if ctypes.util.find_library("EGL") is None:
        return f"EGL is not installed (no libEGL; {fix})"
    vendors = os.environ.get("__EGL_VENDOR_LIBRARY_FILENAMES") or glob.glob(
        "/usr/share/glvnd/egl_vendor.d/*.json") + glob.glob("/etc/glvnd/egl_vendor.d/*.json")
    if not vendors:
        return f"libEGL has no vendor library (no EGL driver, e.g. Mesa's; {fix})"
    return None


def _installed_backend() -> str:
    for backend in render.GL_BACKENDS:
        if _not_installed(backend) is None:
            return backend
    pytest.skip("no headless OpenGL backend installed: "
                + "; ".join(_not_installed(b) for b in render.GL_BACKENDS))


@pytest.mark.parametrize("backend", render.GL_BACKENDS)
def test_backend_renders_frames(backend, tmp_path):
    reason = _not_installed(backend)
    if reason is not None:
        pytest.skip(reason)
    imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg")
    video = tmp_path / f"{backend}.mp4"
    proc = subprocess.run([sys.executable, "-c", _SCRIPT, str(video)], env=_env(backend),
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    count, context, spread = proc.stdout.split()
    assert int(count) == 4
    assert context == f"mujoco.{backend}"  # that backend, not another
    assert float(spread) > 1.0  # the scene was drawn, not a blank buffer
    assert imageio_ffmpeg.count_frames_and_secs(str(video))[0] == 4


def test_unavailable_backend_message_names_the_fix(monkeypatch):
    # The fix depends on PYOPENGL_PLATFORM, which importing MuJoCo's GL stack may have set in
    # this test process: judge the message without it, then with a contradicting value.
    monkeypatch.delenv("PYOPENGL_PLATFORM", raising=False)
    missing = render.unavailable("osmesa", "NullFunctionError: OSMesaCreateContextExt: the "
                                 "library it belongs to was not found on this machine.")
    assert "(MUJOCO_GL=osmesa)" in str(missing) and "apt-get install libosmesa6" in str(missing)
    assert "MUJOCO_GL=egl (apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri)" in str(missing)
    none = str(render.no_backend_error({"egl": "no EGL device", "osmesa": "no libOSMesa"}))
    assert "MUJOCO_GL=egl: no EGL device; MUJOCO_GL=osmesa: no libOSMesa" in none
    assert "libosmesa6" in none and "libegl-mesa0" in none
    monkeypatch.setenv("PYOPENGL_PLATFORM", "egl")
    assert "PYOPENGL_PLATFORM=egl contradicts MUJOCO_GL=osmesa" in str(
        render.unavailable("osmesa", "no context"))


# Backends that cannot render whatever is installed here: OSMesa under a contradicting
# PYOPENGL_PLATFORM (MuJoCo and dm_control refuse it), EGL with no vendor library (glvnd's
# libEGL without a driver: libegl1 without libegl-mesa0). Both used to fail the run's import.
BROKEN = {"osmesa": {"PYOPENGL_PLATFORM": "egl"},
          "egl": {"__EGL_VENDOR_LIBRARY_FILENAMES": "/nonexistent/no_vendor.json"}}


@pytest.mark.parametrize("backend", render.GL_BACKENDS)
def test_an_unrenderable_video_is_recorded_in_the_summary(backend, tmp_path):
    """The lap is bounded: exit 0, the video skipped with the reason and the fix."""
    out = tmp_path / "run"
    proc = subprocess.run([*RUN, "circle", "--laps", "1", "--video", "--out", str(out),
                           "--quiet"], env=dict(_env(backend), **BROKEN[backend]),
                          capture_output=True, text=True, timeout=300)
    if backend == "egl" and (out / "video.mp4").exists():
        pytest.skip("this libEGL renders without a glvnd vendor file")
    assert proc.returncode == 0, (proc.stdout, proc.stderr)
    assert f"video skipped: offscreen rendering unavailable (MUJOCO_GL={backend})" in proc.stderr
    assert "not counted in the exit status" in proc.stderr and "Traceback" not in proc.stderr
    assert not (out / "video.mp4").exists()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["bounded"] is True
    video = summary["video"]
    assert {k: video[k] for k in ("requested", "written", "backend", "frames")} == {
        "requested": True, "written": False, "backend": backend, "frames": 0}
    assert video["reason"].startswith(f"offscreen rendering unavailable (MUJOCO_GL={backend})")
    fix = video["reason"].split("; fix: ")[1]
    assert fix == render.render_fix(backend) or "PYOPENGL_PLATFORM" in fix
    assert ("PYOPENGL_PLATFORM" if backend == "osmesa" else "libegl-mesa0") in fix


@pytest.mark.parametrize("setting", [BROKEN["osmesa"], {"MUJOCO_GL": "nonsense"}])
def test_a_run_without_video_ignores_the_gl_setting(setting, tmp_path):
    """No video, no GL: a broken or unknown backend cannot fail the run."""
    out = tmp_path / "run"
    proc = subprocess.run([*RUN, "circle", "--laps", "1", "--out", str(out), "--quiet"],
                          env=dict(_env("osmesa"), **setting), capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "video" not in json.loads((out / "summary.json").read_text())


def test_a_rendered_video_is_recorded_in_the_summary(tmp_path):
    """Half a simulated second (stopped by --max-time, exit 1) with an installed backend."""
    backend = _installed_backend()
    out = tmp_path / "run"
    proc = subprocess.run([*RUN, "circle", "--max-time", "0.5", "--video", "--out", str(out),
                           "--quiet"], env=_env(backend), capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 1, (proc.stdout, proc.stderr)  # the time limit, not the video
    summary = json.loads((out / "summary.json").read_text())
    video = summary["video"]
    assert (out / "video.mp4").is_file(), proc.stderr
    assert video == {"requested": True, "written": True, "backend": backend,
                     "frames": video["frames"], "reason": None}
    assert 14 <= video["frames"] <= 17
    assert f"video: {video['frames']} frames (MUJOCO_GL={backend})" in proc.stdout


@pytest.mark.parametrize("value", ["nonsense", "EGL"])
def test_a_mujoco_gl_value_mujoco_rejects_is_bad_input_for_a_video(value, tmp_path):
    """(dm_control takes the value as spelled: EGL would fail its import.)"""
    proc = subprocess.run([*RUN, "circle", "--laps", "1", "--video", "--out",
                           str(tmp_path / "run")], env=_env(value), capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip().splitlines() == [
        f"python -m mjdrift.cli.run: error: MUJOCO_GL={value!r} is not a value MuJoCo accepts: "
        "for a video set MUJOCO_GL=egl or osmesa, or unset it (docs/rendering.md)"]
    assert not (tmp_path / "run").exists()
