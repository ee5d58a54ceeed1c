"""Offscreen video of a finished episode, replayed from the qpos logged during the run.

No second simulation: each frame sets the logged MuJoCo ``qpos`` and runs the kinematics
only. The target circles and the car's recent trail (world frame, m) are drawn into the
scene: the circles as static ring meshes of a render-only copy of the scene, the trail as
thin capsules added to ``renderer.scene`` each frame. Frames come from a scene camera
(``track`` follows the chassis, ``top`` looks straight down) and are written as H.264 with
the ffmpeg binary of imageio-ffmpeg.

MuJoCo picks its OpenGL backend from ``MUJOCO_GL`` when ``mujoco`` is *first imported*, so
this module imports mujoco only inside its functions, and :func:`select_gl_backend` must run
before anything else imports mujoco (the script entry point calls it first). The two headless
back-ends and the system packages they need are in docs/rendering.md (:data:`GL_PACKAGES`); a
:class:`RenderError`'s message names the missing piece and the fix.
"""

from __future__ import annotations

import os
import platform
import subprocess
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from mjdrift.run_settings import VideoConfig
from mjdrift.tasks import Task

if TYPE_CHECKING:
    import mujoco

GL_BACKENDS = ("egl", "osmesa")  # headless backends, in order of preference
# The Debian/Ubuntu packages each headless backend needs (EGL: the vendor-neutral loader and
# Mesa's EGL with its software driver; a GPU driver's EGL works in their place).
GL_PACKAGES = {"egl": ("libegl1", "libegl-mesa0", "libgl1-mesa-dri"), "osmesa": ("libosmesa6",)}
GL_NAMES = {"egl": "EGL", "osmesa": "OSMesa"}
# The MUJOCO_GL values both MuJoCo and dm_control accept on Linux, as spelled (any other fails
# the import of one of them; dm_control is case-sensitive and has no "glx").
_MUJOCO_GL_LINUX = ("", "egl", "osmesa", "glfw", "enable", "enabled", "on", "true", "1",
                    "disable", "disabled", "off", "false", "0")
CAMERAS = ("track", "top")
LINE_Z = 0.004  # m, height of the trail above the floor (above the rings: no z-fighting)
RING_WIDTH = 0.02  # m, drawn width of a target circle
RING_HEIGHT = 0.002  # m
TRAIL_WIDTH = 0.012  # m, capsule radius of the trail segments
TRAIL_RATE = 10.0  # 1/s, trail points per second: each segment is one draw call
# The paper's figure colours, the circles a little darker: the floor is mid grey.
CIRCLE_RGBA = (0.6, 0.6, 0.6, 1.0)
TRAIL_RGBA = {"entry": (0.05, 0.05, 0.05, 1.0), "sustained": (0.12, 0.47, 0.71, 1.0),
              "inertia": (0.84, 0.15, 0.16, 1.0)}

_PROBE = ("import mujoco; m = mujoco.MjModel.from_xml_string('<mujoco/>'); "
          "r = mujoco.Renderer(m, 16, 16); d = mujoco.MjData(m); r.update_scene(d); r.render()")


class RenderError(RuntimeError):
    """Offscreen rendering is not possible here (no working OpenGL backend) or failed."""


def _install(backend: str) -> str:
    packages = " ".join(GL_PACKAGES[backend])
    return f"apt-get install {packages}"


def render_fix(backend: str | None) -> str:
    """What to do when offscreen rendering with ``backend`` (a MUJOCO_GL value; None: no
    backend works) is impossible: the system packages to install, or the other backend."""
    key = (backend or "").lower().strip()
    pyopengl = os.environ.get("PYOPENGL_PLATFORM", "").lower().strip()
    if key in GL_BACKENDS and pyopengl and pyopengl != key:
        return (f"PYOPENGL_PLATFORM={pyopengl} contradicts MUJOCO_GL={key}: unset "
                f"PYOPENGL_PLATFORM or set it to {key}")
    if key in GL_BACKENDS:
        other = next(b for b in GL_BACKENDS if b != key)
        return (f"install {GL_NAMES[key]}'s system packages (Debian/Ubuntu: {_install(key)}) or "
                f"use MUJOCO_GL={other} ({_install(other)}); see docs/rendering.md")
    either = " or ".join(f"MUJOCO_GL={b} ({_install(b)})" for b in GL_BACKENDS)
    if backend is None:
        unset = f", with PYOPENGL_PLATFORM unset (it is {pyopengl})" if pyopengl else ""
        return f"install one headless backend's system packages (Debian/Ubuntu): {either}{unset}"
    return f"use a headless backend: {either}; see docs/rendering.md"


def unavailable(backend: str | None, problem: str) -> RenderError:
    """The RenderError of a backend that cannot render here: ``problem``, then the fix."""
    where = "" if backend is None else f" (MUJOCO_GL={backend})"
    problem = problem.strip().rstrip(".")
    return RenderError(f"offscreen rendering unavailable{where}: {problem}; fix: "
                       f"{render_fix(backend)}")


def gl_setting_problem() -> str | None:
    """Why ``MUJOCO_GL`` as set would fail the import of mujoco or dm_control (None: it would
    not)."""
    value = os.environ.get("MUJOCO_GL")
    if value is None or platform.system() != "Linux" or value in _MUJOCO_GL_LINUX:
        return None
    return (f"MUJOCO_GL={value!r} is not a value MuJoCo accepts: for a video set "
            f"MUJOCO_GL={' or '.join(GL_BACKENDS)}, or unset it (docs/rendering.md)")


def _last_line(text: str, limit: int = 300) -> str:
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    line = lines[-1] if lines else "failed without a message"
    return line if len(line) <= limit else line[:limit - 3] + "..."


def probe_gl_backend(backend: str) -> str | None:
    """Why MuJoCo cannot render offscreen with ``MUJOCO_GL=backend`` here (its error line), or
    None when it can: tried in a short subprocess (a failed GL initialisation cannot be undone
    in a process)."""
    env = dict(os.environ, MUJOCO_GL=backend)
    try:
        proc = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True,
                              text=True, timeout=60)
    except subprocess.TimeoutExpired:
        return "the probe timed out after 60 s"
    except OSError as exc:
        return f"the probe could not start: {exc}"
    return None if proc.returncode == 0 else _last_line(proc.stderr)


def select_gl_backend(candidates: Sequence[str] = GL_BACKENDS,
                      failures: dict[str, str] | None = None) -> str | None:
    """Make ``MUJOCO_GL`` name a working headless backend; return it (None if none works).

    A value the user set is kept (not probed). Otherwise each candidate is probed
    (:func:`probe_gl_backend`) and the first that renders is exported; ``failures`` (if
    given) receives each failed candidate's error line. Without effect once mujoco has been
    imported.
    """
    if os.environ.get("MUJOCO_GL"):
        return os.environ["MUJOCO_GL"]
    if "mujoco" in sys.modules:
        if failures is not None:
            failures.update(dict.fromkeys(candidates, "not tried: mujoco was already imported"))
        return None
    for backend in candidates:
        error = probe_gl_backend(backend)
        if error is None:
            os.environ["MUJOCO_GL"] = backend
            return backend
        if failures is not None:
            failures[backend] = error
    return None


def choose_gl_backend(candidates: Sequence[str] = GL_BACKENDS
                      ) -> tuple[str | None, RenderError | None]:
    """The backend of a video rendered later in this process, chosen before mujoco is imported:
    ``(backend, None)`` when it renders here (MUJOCO_GL as the user set it, else the first
    candidate that works, exported), else ``(MUJOCO_GL as set or None, the RenderError saying
    why and the fix)``. In that case MUJOCO_GL becomes ``disable`` in this process: MuJoCo
    and dm_control set up the backend when imported, and a broken one (e.g. EGL without a
    driver) would fail the import, and with it the run, not just the video.
    """
    user = os.environ.get("MUJOCO_GL") or None
    if user is None:
        failures: dict[str, str] = {}
        backend = select_gl_backend(candidates, failures)
        return (backend, None) if backend is not None else (None, no_backend_error(failures))
    if "mujoco" in sys.modules:
        return user, None  # already set up: render_video will say if it cannot render
    error = probe_gl_backend(user)
    if error is None:
        return user, None
    os.environ["MUJOCO_GL"] = "disable"
    return user, unavailable(user, error)


def no_backend_error(failures: Mapping[str, str]) -> RenderError:
    """The RenderError of :func:`select_gl_backend` finding no backend (its ``failures``)."""
    tried = "; ".join(f"MUJOCO_GL={b}: {e}" for b, e in failures.items()) or "none tried"
    return unavailable(None, f"no OpenGL backend works here ({tried})")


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


def ring_mesh(radius: float, width: float, height: float,
              segments: int = 128) -> tuple[np.ndarray, np.ndarray]:
    """A closed annular prism centred on the origin (vertices (n, 3) in m, faces (m, 3)).

    Closed so that MuJoCo can compute its volume; faces wound counter-clockwise seen from
    outside.
    """
    th = np.linspace(0.0, 2.0 * np.pi, segments, endpoint=False)
    blocks = [np.column_stack([r * np.cos(th), r * np.sin(th), np.full(segments, z)])
              for r in (radius - width / 2, radius + width / 2) for z in (0.0, height)]
    verts = np.concatenate(blocks)
    ib, it, ob, ot = (k * segments for k in range(4))  # inner/outer x bottom/top rings
    faces = []
    for i in range(segments):
        j = (i + 1) % segments
        for a, b, c, d in ((it + i, ot + i, ot + j, it + j), (ib + i, ib + j, ob + j, ob + i),
                           (ob + i, ob + j, ot + j, ot + i), (ib + i, it + i, it + j, ib + j)):
            faces += [(a, b, c), (a, c, d)]
    return verts, np.array(faces)


def render_model(task: Task, scene: str | Path | None = None,
                 samples: int = 0) -> mujoco.MjModel:
    """The scene with the task's target circles as static, non-colliding ring meshes, and
    ``samples`` multisample anti-aliasing samples for the offscreen buffer.

    One mesh per circle is one draw call; the same circles as capsule segments in
    ``renderer.scene`` cost ~0.5 ms each on software Mesa (a 48-segment circle halves the
    frame rate). Only world geoms are added, so the qpos layout is the simulated model's.
    """
    import mujoco

    from mjdrift.sim.simulator import SCENE_FILE

    spec = mujoco.MjSpec.from_file(str(scene if scene is not None else SCENE_FILE))
    spec.visual.quality.offsamples = int(samples)
    for i, circle in enumerate({c.center: c for c in task.circles}.values()):
        verts, faces = ring_mesh(task.radius, RING_WIDTH, RING_HEIGHT)
        spec.add_mesh(name=f"target_ring_{i}", uservert=verts.ravel().tolist(),
                      userface=faces.ravel().tolist())
        spec.worldbody.add_geom(name=f"target_ring_{i}", type=mujoco.mjtGeom.mjGEOM_MESH,
                                meshname=f"target_ring_{i}", pos=[*circle.center, 0.0005],
                                contype=0, conaffinity=0, rgba=list(CIRCLE_RGBA))
    return spec.compile()


def render_video(frames: np.ndarray, frame_times: np.ndarray, task: Task,
                 log: Mapping[str, np.ndarray], path: str | Path, settings: VideoConfig,
                 camera: str = "track", progress: bool = False,
                 scene: str | Path | None = None) -> int:
    """Write ``path`` (mp4) from logged qpos rows ``frames`` taken at ``frame_times`` (s).

    ``log`` gives the trail (columns t, x, y, mode); ``scene`` is the scene file the run
    simulated (default: the packaged one). Returns the number of frames written; raises
    :class:`RenderError` with the reason when rendering is impossible.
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
    model = render_model(task, scene, int(settings.samples))
    if model.nq != np.shape(frames)[1]:
        raise RenderError(f"the logged qpos has {np.shape(frames)[1]} entries, the scene's "
                          f"model {model.nq}: render with the scene the run simulated")
    try:
        renderer = mujoco.Renderer(model, height, width)
    except Exception as exc:  # the GL stack raises many types; all mean "cannot render"
        raise unavailable(os.environ.get("MUJOCO_GL", "<unset>"),
                          f"{type(exc).__name__}: {exc}") from None
    # Shadows, reflections and the skybox cost most of the frame time on software Mesa.
    for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION,
                 mujoco.mjtRndFlag.mjRND_SKYBOX):
        renderer.scene.flags[flag] = False
    mediapy.set_ffmpeg(imageio_ffmpeg.get_ffmpeg_exe())

    data = mujoco.MjData(model)
    t = np.asarray(log["t"], dtype=float)
    xy = np.column_stack([log["x"], log["y"], np.full(t.size, LINE_Z)])
    mode = np.asarray(log["mode"])
    dt = float(np.median(np.diff(t))) if t.size > 1 else 1.0
    stride = max(1, int(round(1.0 / (TRAIL_RATE * dt))))
    count = 0
    try:
        with mediapy.VideoWriter(path, shape=(height, width), fps=settings.fps) as writer:
            for qpos, tf in tqdm(list(zip(frames, frame_times, strict=True)), unit="frame",
                                 desc="video", leave=False, disable=None if progress else True):
                data.qpos[:] = qpos
                mujoco.mj_kinematics(model, data)
                mujoco.mj_camlight(model, data)  # the track camera aims at the chassis
                renderer.update_scene(data, camera=camera)
                scene = renderer.scene
                lo, hi = np.searchsorted(t, [tf - settings.trail, tf + 1e-9])
                idx = np.arange(lo, hi, stride)
                if hi - 1 > lo and (idx.size == 0 or idx[-1] != hi - 1):
                    idx = np.r_[idx, hi - 1]
                for i, j in zip(idx[:-1], idx[1:], strict=True):
                    _add_segment(scene, xy[i], xy[j], TRAIL_WIDTH, TRAIL_RGBA[str(mode[j])])
                writer.add_image(renderer.render())
                count += 1
    finally:
        renderer.close()
    return count
