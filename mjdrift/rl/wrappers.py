"""The training environment: ``gymnasium.make("mjdrift/<Task>-v0", start="drift", ...)``
wrapped for PPO (:class:`DriftRLEnv`).

- observation: :data:`mjdrift.rl.spaces.FEATURES` (8 floats, counter-clockwise frame), not
  normalised here (VecNormalize does it in training; its statistics ship with the policy);
- action: a in [-1, 1]^2 mapped to (delta, omega) by ``rl.toml [action]``;
- reward: :mod:`mjdrift.rl.reward` (the environment's own reward is kept in
  ``info["env_reward"]``);
- ends: the environment's failure or time limit, or the drift lost (``rl.toml [reward]
  lost_*``: terminated, with the penalty). ``info["rl_episode"]`` at the end holds the
  episode's statistics (steps, return, its terms, why it ended, max |e_pos| and |e_slip|).
- start: the environment's settled drift, then the drift's command perturbed by noise for a
  random time (``rl.toml [episode] start_hold_max``, ``start_noise``) so starts vary.
"""

from __future__ import annotations

import gymnasium
import numpy as np
from gymnasium import spaces

from mjdrift.rl.config import RLConfig, load_rl_config
from mjdrift.rl.reward import TERMS, lost, reward_terms
from mjdrift.rl.spaces import FEATURES, features, mirror_sign, to_action, to_command
from mjdrift.tasks import GYM_IDS

GYM_ID_OF_TASK = {task: env_id for env_id, task in GYM_IDS.items()}


class DriftRLEnv(gymnasium.Wrapper):
    """The drift task ``task`` (a built-in name) as PPO trains on it (module docstring)."""

    def __init__(self, task: str = "circle", config: RLConfig | None = None,
                 seed: int | None = None, **kwargs):
        # The ids are registered: importing this module imported the mjdrift package.
        if task not in GYM_ID_OF_TASK:
            raise ValueError(f"unknown task {task!r} (known: {', '.join(GYM_ID_OF_TASK)})")
        self.config = config if config is not None else load_rl_config()
        env = gymnasium.make(GYM_ID_OF_TASK[task], start="drift",
                             time_limit=self.config.episode.time_limit, **kwargs)
        super().__init__(env)
        self.task_name = task
        self.action_space = spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        self.observation_space = spaces.Box(-np.inf, np.inf, (len(FEATURES),), dtype=np.float32)
        self._rng = np.random.default_rng(seed)
        amap = self.config.action
        self._center, self._half = amap.center, amap.half_range
        self._command = (0.0, 0.0)
        self._action = np.zeros(2)
        self._f = 1.0

    @property
    def drift_task(self):
        return self.env.unwrapped.env.task

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        _, info = self.env.reset(seed=seed, options=options)
        obs = info["observation"]
        task = self.drift_task
        self._command = tuple(float(v) for v in task.car.command)
        f = mirror_sign(obs)
        self._action = to_action(self._command, f, self._center, self._half)
        ep = self.config.episode
        dt = task.params.sim.control_dt
        hold = int(self._rng.uniform(0.0, ep.start_hold_max) / dt) if ep.start_hold_max else 0
        if hold and ep.start_noise > 0:
            a = np.clip(self._action + self._rng.uniform(-ep.start_noise, ep.start_noise, 2),
                        -1.0, 1.0)
            command = to_command(a, f, self._center, self._half)
            for _ in range(hold):
                _, _, terminated, truncated, info = self.env.step(np.array(command))
                if terminated or truncated:  # the perturbation itself lost it: start over
                    return self.reset(options=options)
            obs = info["observation"]
            self._command, self._action = command, a
        self._f = mirror_sign(obs)
        self._target = int(obs["target_index"])
        self._since_switch = float("inf")
        self._stats = {"steps": 0, "return": 0.0, "max_e_pos": 0.0, "max_e_slip": 0.0,
                       "terms": dict.fromkeys(TERMS, 0.0)}
        return features(obs, self._command).astype(np.float32), info

    def step(self, action):
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(2), -1.0, 1.0)
        if not np.all(np.isfinite(a)):
            a = self._action  # a NaN action holds the last one (the env would end it)
        # Mirrored for the target the action was chosen on (the last observation's).
        command = to_command(a, self._f, self._center, self._half)
        _, env_reward, terminated, truncated, info = self.env.step(np.array(command))
        obs = info["observation"]
        self._f = mirror_sign(obs)
        errors = np.asarray(obs["errors"], float)
        speed = float(np.asarray(obs["reduced"])[2])
        terms = reward_terms(errors, speed, a - self._action, self.config.reward)
        reward = sum(terms.values())
        why = None
        if terminated:  # the environment failed (no laps are set: nothing else ends it)
            why = info.get("failure") or "environment ended"
        else:
            target = int(obs["target_index"])
            dt = self.drift_task.params.sim.control_dt
            self._since_switch = 0.0 if target != self._target else self._since_switch + dt
            self._target = target
            why = lost(errors, self.config.reward, self._since_switch)
            if why is not None:
                terminated = True
                why = f"drift lost: {why}"
        if terminated:
            reward -= self.config.reward.lost_penalty
        self._command, self._action = command, a
        st = self._stats
        st["steps"] += 1
        st["return"] += reward
        for k, v in terms.items():
            st["terms"][k] += v
        if np.all(np.isfinite(errors)):
            st["max_e_pos"] = max(st["max_e_pos"], abs(float(errors[1])))
            st["max_e_slip"] = max(st["max_e_slip"], abs(float(errors[0])))
        info = dict(info, env_reward=float(env_reward))
        if terminated or truncated:
            info["rl_episode"] = dict(st, end="time limit" if truncated and not terminated
                                      else why, terms=dict(st["terms"]))
        return features(obs, command).astype(np.float32), float(reward), terminated, \
            truncated, info
