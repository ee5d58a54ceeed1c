"""Offscreen video of a finished episode, replayed from the qpos logged during the run.

No second simulation: each frame sets the logged MuJoCo ``qpos`` and runs the kinematics
only. The target circles and the car's recent trail (world frame, m) are drawn into the scene
as thin capsules. Frames come from a scene camera (``track`` follows the chassis, ``top``
looks straight down) and are written as H.264 with the ffmpeg binary of imageio-ffmpeg.

MuJoCo picks its OpenGL backend from ``MUJOCO_GL`` when ``mujoco`` is *first imported*, so
this module imports mujoco only inside its functions, and :func:`select_gl_backend` must run
before anything else imports mujoco (the script entry point calls it first).
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from mjdrift.metrics import VideoConfig
from mjdrift.tasks import Task

if TYPE_CHECKING:
    import mujoco

GL_BACKENDS = ("egl", "osmesa")  # headless backends, in order of preference
CAMERAS = ("track", "top")
LINE_Z = 0.003  # m, height of the drawn lines above the floor (avoids z-fighting)
# Lighter than the paper's figure colours: the floor is dark grey.
CIRCLE_RGBA = (0.75, 0.75, 0.75, 1.0)
TRAIL_RGBA = {"entry": (0.9, 0.9, 0.9, 1.0), "sustained": (0.12, 0.47, 0.71, 1.0),
              "inertia": (0.84, 0.15, 0.16, 1.0)}

_PROBE = ("import mujoco; m = mujoco.MjModel.from_xml_string('<mujoco/>'); "
          "r = mujoco.Renderer(m, 16, 16); d = mujoco.MjData(m); r.update_scene(d); r.render()")


class RenderError(RuntimeError):
    """Offscreen rendering is not possible here (no working OpenGL backend) or failed."""


def select_gl_backend(candidates: Sequence[str] = GL_BACKENDS) -> str | None:
    """Make ``MUJOCO_GL`` name a working headless backend; return it (None if none works).

    A value the user set is kept. Otherwise each candidate is tried in a short subprocess
    (a failed GL initialisation cannot be undone in this process) and the first that
    renders is exported. Without effect once mujoco has been imported.
    """
    if os.environ.get("MUJOCO_GL"):
        return os.environ["MUJOCO_GL"]
    if "mujoco" in sys.modules:
        return None
    for backend in candidates:
        env = dict(os.environ, MUJOCO_GL=backend)
        try:
            ok = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True,
                                timeout=60).returncode == 0
        except (OSError, subprocess.TimeoutExpired):
            ok = False
        if ok:
            os.environ["MUJOCO_GL"] = backend
            return backend
    return None


def _add_segment(scene: mujoco.MjvScene, a: np.ndarray, b: np.ndarray, width: float,
                 rgba: Sequence[float]) -> bool:
    """Append a capsule from a to b (world, m) to the scene; False when the scene is full."""
    import mujoco

    if scene.ngeom >= scene.maxgeom:
        return False
    geom = scene.geoms[scene.ngeom]
    mujoco.mjv_initGeom(geom, mujoco.mjtGeom.mjGEOM_CAPSULE, np.zeros(3), np.zeros(3),
                        np.eye(3).ravel(), np.asarray(rgba, dtype=np.float32))
    mujoco.mjv_connector(geom, mujoco.mjtGeom.mjGEOM_CAPSULE, width, a, b)
    scene.ngeom += 1
    return True


def circle_polylines(task: Task, segments: int = 96) -> list[np.ndarray]:
    """Each distinct target circle as a closed (segments + 1, 3) polyline at LINE_Z (m)."""
    theta = np.linspace(0.0, 2.0 * np.pi, segments + 1)
    lines = []
    for circle in {c.center: c for c in task.circles}.values():
        lines.append(np.column_stack([circle.center[0] + task.radius * np.cos(theta),
                                      circle.center[1] + task.radius * np.sin(theta),
                                      np.full(theta.size, LINE_Z)]))
    return lines


def render_video(model: mujoco.MjModel, frames: np.ndarray, frame_times: np.ndarray,
                 task: Task, log: Mapping[str, np.ndarray], path: str | Path,
                 settings: VideoConfig, camera: str = "track", progress: bool = False) -> int:
    """Write ``path`` (mp4) from logged qpos rows ``frames`` taken at ``frame_times`` (s).

    ``log`` gives the trail (columns t, x, y, mode). Returns the number of frames written;
    raises :class:`RenderError` with the reason when rendering is impossible.
    """
    import imageio_ffmpeg
    import mediapy
    import mujoco
    from tqdm import tqdm

    if camera not in CAMERAS:
        raise ValueError(f"camera must be one of {', '.join(CAMERAS)}, got {camera!r}")
    if len(frames) == 0:
        raise RenderError("no frames were recorded (run the episode with record_frames=True)")
    width, height = int(settings.width), int(settings.height)
    try:
        renderer = mujoco.Renderer(model, height, width)
    except Exception as exc:  # the GL stack raises many types; all mean "cannot render"
        backend = os.environ.get("MUJOCO_GL", "<unset>")
        raise RenderError(f"offscreen rendering unavailable (MUJOCO_GL={backend}): "
                          f"{type(exc).__name__}: {exc}") from None
    # Shadows, reflections and the skybox cost most of the frame time on software Mesa.
    for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION,
                 mujoco.mjtRndFlag.mjRND_SKYBOX):
        renderer.scene.flags[flag] = False
    mediapy.set_ffmpeg(imageio_ffmpeg.get_ffmpeg_exe())

    data = mujoco.MjData(model)
    circles = circle_polylines(task)
    t = np.asarray(log["t"], dtype=float)
    xy = np.column_stack([log["x"], log["y"], np.full(t.size, LINE_Z)])
    mode = np.asarray(log["mode"])
    # Trail points every ~1/30 s: finer adds geoms without visible gain.
    stride = max(1, int(round(1.0 / (settings.fps * np.median(np.diff(t)))))) if t.size > 1 \
        else 1
    count = 0
    try:
        with mediapy.VideoWriter(path, shape=(height, width), fps=settings.fps) as writer:
            for qpos, tf in tqdm(list(zip(frames, frame_times, strict=True)), unit="frame",
                                 desc="video", leave=False, disable=None if progress else True):
                data.qpos[:] = qpos
                mujoco.mj_forward(model, data)
                renderer.update_scene(data, camera=camera)
                scene = renderer.scene
                for line in circles:
                    for a, b in zip(line[:-1], line[1:], strict=True):
                        _add_segment(scene, a, b, 0.008, CIRCLE_RGBA)
                lo, hi = np.searchsorted(t, [tf - settings.trail, tf + 1e-9])
                idx = np.arange(lo, hi, stride)
                if hi - 1 > lo and (idx.size == 0 or idx[-1] != hi - 1):
                    idx = np.r_[idx, hi - 1]
                for i, j in zip(idx[:-1], idx[1:], strict=True):
                    _add_segment(scene, xy[i], xy[j], 0.012, TRAIL_RGBA[str(mode[j])])
                writer.add_image(renderer.render())
                count += 1
    finally:
        renderer.close()
    return count
