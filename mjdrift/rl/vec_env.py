"""Training environments stepped in batches, several per process (a stable-baselines3
``VecEnv``; the ``rl`` extra).

stable-baselines3's ``SubprocVecEnv`` runs one environment per process and exchanges one
message per environment per step: on a 2-core machine, 16 such processes spend more time being
scheduled and pickled than simulating (1.4 k steps/s against 2.7 k for one environment in
one process). :class:`BatchedVecEnv` runs ``processes`` workers, each stepping its share of
the environments in a loop and answering with one message per step. The semantics are
``DummyVecEnv``'s: a finished episode's last observation in ``info["terminal_observation"]``,
``info["TimeLimit.truncated"]``, the environment reset at once.
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable, Sequence

import gymnasium
import numpy as np
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.common.vec_env.base_vec_env import CloudpickleWrapper


def _step(env: gymnasium.Env, action):
    obs, reward, terminated, truncated, info = env.step(action)
    done = terminated or truncated
    info["TimeLimit.truncated"] = truncated and not terminated
    reset_info = {}
    if done:
        info["terminal_observation"] = obs
        obs, reset_info = env.reset()
    return obs, reward, done, info, reset_info


def _worker(remote, parent_remote, fns: CloudpickleWrapper) -> None:
    """A worker's loop: build its environments, answer each command for all of them."""
    parent_remote.close()
    envs = [fn() for fn in fns.var]
    try:
        while True:
            command, data = remote.recv()
            if command == "step":
                remote.send([_step(env, a) for env, a in zip(envs, data, strict=True)])
            elif command == "reset":
                remote.send([env.reset(seed=seed, **({"options": opt} if opt else {}))
                             for env, (seed, opt) in zip(envs, data, strict=True)])
            elif command == "spaces":
                remote.send((envs[0].observation_space, envs[0].action_space))
            elif command == "get_attr":
                idx, name = data
                remote.send([getattr(envs[i], name) for i in idx])
            elif command == "set_attr":
                idx, name, value = data
                for i in idx:
                    setattr(envs[i], name, value)
                remote.send(None)
            elif command == "env_method":
                idx, name, args, kwargs = data
                remote.send([getattr(envs[i], name)(*args, **kwargs) for i in idx])
            elif command == "is_wrapped":
                idx, wrapper = data
                remote.send([_wrapped(envs[i], wrapper) for i in idx])
            elif command == "close":
                break
            else:
                raise NotImplementedError(f"unknown command {command!r}")
    except (KeyboardInterrupt, EOFError):
        pass  # the parent ends the run
    finally:
        for env in envs:
            env.close()
        remote.close()


def _wrapped(env, wrapper) -> bool:
    while isinstance(env, gymnasium.Wrapper):
        if isinstance(env, wrapper):
            return True
        env = env.env
    return isinstance(env, wrapper)


class BatchedVecEnv(VecEnv):
    """``len(env_fns)`` environments in ``processes`` worker processes (module docstring)."""

    def __init__(self, env_fns: Sequence[Callable[[], gymnasium.Env]], processes: int,
                 start_method: str = "spawn"):
        n = len(env_fns)
        processes = max(1, min(int(processes), n))
        # Worker k owns environments [bounds[k], bounds[k + 1]).
        self._bounds = np.linspace(0, n, processes + 1).round().astype(int)
        ctx = mp.get_context(start_method)
        self.remotes, self.processes = [], []
        for k in range(processes):
            parent, child = ctx.Pipe()
            fns = CloudpickleWrapper(list(env_fns[self._bounds[k]:self._bounds[k + 1]]))
            proc = ctx.Process(target=_worker, args=(child, parent, fns), daemon=True)
            proc.start()
            child.close()
            self.remotes.append(parent)
            self.processes.append(proc)
        self.closed = False
        self.remotes[0].send(("spaces", None))
        observation_space, action_space = self.remotes[0].recv()
        super().__init__(n, observation_space, action_space)

    def _split(self, items) -> list:
        return [items[a:b] for a, b in zip(self._bounds[:-1], self._bounds[1:], strict=True)]

    def _gather(self) -> list:
        return [item for remote in self.remotes for item in remote.recv()]

    def step_async(self, actions: np.ndarray) -> None:
        for remote, part in zip(self.remotes, self._split(list(actions)), strict=True):
            remote.send(("step", part))

    def step_wait(self):
        results = self._gather()
        obs, rewards, dones, infos, reset_infos = zip(*results, strict=True)
        for i, reset_info in enumerate(reset_infos):
            if reset_info:
                self.reset_infos[i] = reset_info
        return (np.stack(obs), np.asarray(rewards, np.float32), np.asarray(dones, bool),
                list(infos))

    def reset(self):
        pairs = list(zip(self._seeds, self._options, strict=True))
        for remote, part in zip(self.remotes, self._split(pairs), strict=True):
            remote.send(("reset", part))
        obs, self.reset_infos = zip(*self._gather(), strict=True)
        self.reset_infos = list(self.reset_infos)
        self._reset_seeds()
        self._reset_options()
        return np.stack(obs)

    def close(self) -> None:
        if self.closed:
            return
        for remote in self.remotes:
            try:
                remote.send(("close", None))
            except (BrokenPipeError, OSError):
                pass
        for proc in self.processes:
            proc.join(timeout=10)
            if proc.is_alive():
                proc.terminate()
        self.closed = True

    def _targets(self, indices) -> dict[int, list[int]]:
        """Worker -> the local indices of ``indices`` (all environments if None)."""
        wanted = self._get_indices(indices)
        by_worker: dict[int, list[int]] = {}
        for i in wanted:
            k = int(np.searchsorted(self._bounds, i, side="right")) - 1
            by_worker.setdefault(k, []).append(i - int(self._bounds[k]))
        return by_worker

    def _ask(self, command: str, indices, *payload) -> list:
        by_worker = self._targets(indices)
        for k, local in by_worker.items():
            self.remotes[k].send((command, (local, *payload)))
        return [item for k in by_worker for item in (self.remotes[k].recv() or [])]

    def get_attr(self, attr_name: str, indices=None) -> list:
        return self._ask("get_attr", indices, attr_name)

    def set_attr(self, attr_name: str, value, indices=None) -> None:
        self._ask("set_attr", indices, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list:
        return self._ask("env_method", indices, method_name, method_args, method_kwargs)

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return self._ask("is_wrapped", indices, wrapper_class)
