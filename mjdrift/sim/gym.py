"""gymnasium view of a drift environment (:func:`mjdrift.load`): ``gymnasium.make(
"mjdrift/Figure8-v0")``, registered by ``import mjdrift``
(:func:`mjdrift.control.environment.gym_environment` builds it).

Spaces (float32 ``Box``):

- action: (delta rad, omega rad/s) within the actuator limits (the environment's spec);
- observation: the dm_control observation flattened in the order of :data:`OBSERVATION`:
  state (x, y, psi, xdot, ydot, psidot), reduced (r, beta, V), errors (e_slip, e_pos,
  e_dir), target (xc, yc, R, beta_ref), target_index, time. ``info["observation"]`` holds
  the dict of float64 arrays.

``terminated`` is a failure (simulation fault, non-finite action) or the requested laps done;
``truncated`` the time limit. ``render_mode="rgb_array"`` renders the ``track`` camera
(``metrics.toml [video]`` size).
"""

from __future__ import annotations

import gymnasium
import numpy as np
from dm_control.rl import control
from gymnasium import spaces

OBSERVATION = (("state", 6), ("reduced", 3), ("errors", 3), ("target", 4),
               ("target_index", 1), ("time", 1))


def flatten(observation) -> np.ndarray:
    """The dm_control observation dict as the gymnasium observation vector (float32)."""
    return np.concatenate([np.asarray(observation[name], dtype=np.float32).reshape(n)
                           for name, n in OBSERVATION])


class DriftEnv(gymnasium.Env):
    """The drift environment ``env`` (its task a :class:`mjdrift.sim.env.DriftTask`) as a
    gymnasium environment."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, env: control.Environment, render_mode: str | None = None):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.env = env
        spec = self.env.action_spec()
        self.action_space = spaces.Box(spec.minimum.astype(np.float32),
                                       spec.maximum.astype(np.float32), dtype=np.float32)
        size = sum(n for _, n in OBSERVATION)
        self.observation_space = spaces.Box(-np.inf, np.inf, (size,), dtype=np.float32)
        self.metadata = dict(self.metadata,
                             render_fps=self.env.task.settings.video.fps)
        self._renderer = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self.env.task.reseed(seed)
        timestep = self.env.reset()
        return flatten(timestep.observation), {"observation": timestep.observation}

    def step(self, action):
        action = np.asarray(action, dtype=np.float64).reshape(2)
        timestep = self.env.step(action)
        task = self.env.task
        truncated = bool(timestep.last() and task.timed_out)
        terminated = bool(timestep.last() and not truncated)
        info = {"observation": timestep.observation, "failure": task.failure,
                "mode": task.mode}
        return flatten(timestep.observation), float(timestep.reward), terminated, truncated, info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        import mujoco

        physics = self.env.physics
        if self._renderer is None:
            video = self.env.task.settings.video
            self._renderer = mujoco.Renderer(physics.raw_model, int(video.height),
                                             int(video.width))
        mujoco.mj_camlight(physics.raw_model, physics.raw_data)
        self._renderer.update_scene(physics.raw_data, camera="track")
        return self._renderer.render()

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

