"""The trained RL policy as a controller of the run API (``mjdrift.controllers.make("rl")``).

``reset(env)`` takes the command the environment holds at the start (for ``start="drift"``,
the settled drift's), ``__call__(timestep)`` computes the policy's observation
(:func:`mjdrift.rl.spaces.features`) and maps its action to ``(delta, omega)``. It names no
mode or target: the environment's own schedule moves the target circle on
(``metrics.toml [targets]``), as in training. It was trained from ``start="drift"``: from rest
there is no entry manoeuvre and it does not find the drift.
"""

from __future__ import annotations

from pathlib import Path

from mjdrift.files import file_sha256
from mjdrift.rl.policy import DEFAULT_POLICY, NumpyPolicy, PolicyError, load_policy, policy_for_task
from mjdrift.rl.spaces import features, mirror_sign, to_command


class RLController:
    """The numpy policy of ``policy`` (a file or a :class:`~mjdrift.rl.policy.NumpyPolicy`;
    default: the shipped policy trained for the episode's task,
    :func:`~mjdrift.rl.policy.policy_for_task`, chosen at each reset) as
    ``controller(timestep) -> (delta, omega)``."""

    def __init__(self, policy: str | Path | NumpyPolicy | None = None):
        self._per_task = policy is None
        self.policy: NumpyPolicy | None = None
        self._use(policy if policy is not None else DEFAULT_POLICY)
        self.command: tuple[float, float] = (0.0, 0.0)

    def _use(self, policy: str | Path | NumpyPolicy) -> None:
        if isinstance(policy, NumpyPolicy):
            self.policy = policy
            path = policy.source
        else:
            path = str(policy)
            if self.policy is not None and self.policy.source == path:
                return  # the same file as the last episode's: loaded and hashed once
            self.policy = load_policy(path)
        prov = self.policy.provenance
        self.config = {"controller": "rl", "policy": path,
                       "policy_sha256": file_sha256(path) if path else None,
                       "policy_task": prov.get("task"),
                       "policy_timesteps": prov.get("timesteps")}

    def reset(self, env) -> None:
        """Pick the task's policy (unless one was given); check its action map against the
        environment's limits; start from the environment's command."""
        if self._per_task:
            task = env.task.task
            self._use(policy_for_task(task.name, len(task.circles)))
        spec = env.action_spec()
        c, h = self.policy.action_center, self.policy.action_half_range
        max_angle, omega_max = float(spec.maximum[0]), float(spec.maximum[1])
        if (abs(c[0]) + h[0] > max_angle + 1e-9 or c[1] - h[1] < float(spec.minimum[1]) - 1e-9
                or c[1] + h[1] > omega_max + 1e-9):
            raise PolicyError(f"policy file {self.policy.source}: its action range "
                              f"(delta {c[0]:g} +- {h[0]:g}, omega {c[1]:g} +- {h[1]:g}) "
                              f"exceeds this car's limits (|delta| <= {max_angle:g}, "
                              f"omega in [0, {omega_max:g}])")
        self.command = tuple(float(v) for v in env.task.car.command)

    def __call__(self, timestep) -> tuple[float, float]:
        obs = timestep.observation
        action = self.policy(features(obs, self.command))
        self.command = to_command(action, mirror_sign(obs), self.policy.action_center,
                                  self.policy.action_half_range)
        return self.command
