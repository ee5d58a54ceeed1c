"""The deep-RL drift baseline (the paper's third comparison, after Domberg et al. 2022):
PPO trained on the gymnasium environment with a handcrafted reward, shipped as a numpy policy.

- :mod:`mjdrift.rl.config`: ``mjdrift/config/rl.toml`` (reward weights, action map, episodes,
  PPO settings);
- :mod:`mjdrift.rl.spaces`: the policy's observation and action map (shared by training and
  the controller);
- :mod:`mjdrift.rl.reward`: the handcrafted reward;
- :mod:`mjdrift.rl.wrappers`: the gymnasium training environment;
- :mod:`mjdrift.rl.policy`: the numpy policy file (``mjdrift/policies/rl_circle.npz``);
- :mod:`mjdrift.rl.controller`: the policy as a controller (``controllers.make("rl")``);
- :mod:`mjdrift.rl.training`: PPO training and export (needs torch and stable-baselines3, the
  ``rl`` extra; nothing else here does).
"""

from mjdrift.rl.policy import DEFAULT_POLICY, NumpyPolicy, PolicyError, load_policy

__all__ = ["DEFAULT_POLICY", "NumpyPolicy", "PolicyError", "load_policy"]
