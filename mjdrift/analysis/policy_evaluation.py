"""The RL baseline's evaluation during training: ``laps`` deterministic laps of the exported
numpy policy from the drift start, through the same runner and metrics as every controller
(:func:`evaluate_policy`, the ``evaluate`` that :func:`mjdrift.rl.training.train` is given).
Errors in m and rad (the summary's settled maxima)."""

from __future__ import annotations

import numpy as np

from mjdrift.analysis.runner import run
from mjdrift.control.environment import load
from mjdrift.rl.policy import NumpyPolicy
from mjdrift.rl.training import TARGET_E_POS, TARGET_E_SLIP


class _RecordingController:
    """The RL controller, keeping the observations it computed (for the fixture)."""

    def __init__(self, policy: NumpyPolicy):
        from mjdrift.rl.controller import RLController

        self.inner = RLController(policy)
        self.config = self.inner.config
        self.features: list[np.ndarray] = []

    def reset(self, env) -> None:
        self.inner.reset(env)

    def __call__(self, timestep):
        from mjdrift.rl.spaces import features

        self.features.append(features(timestep.observation, self.inner.command))
        return self.inner(timestep)


def evaluate_policy(policy: NumpyPolicy, task: str, laps: int) -> tuple[dict, np.ndarray]:
    """``laps`` laps of ``task`` from the drift start with the numpy policy through
    :func:`~mjdrift.analysis.runner.run`; (the evaluation row, the observations met)."""
    controller = _RecordingController(policy)
    env = load(task, start="drift")
    # A revolution of a 1 m circle takes about 3.3 s: a policy that
    # circles elsewhere is stopped well before the default time limit.
    max_time = 10.0 + 6.0 * laps * len(env.task.task.circles)
    episode = run(env, controller, laps=laps, max_time=max_time)
    s = episode.summary
    settled = s.settled or {}
    e_pos, e_slip = settled.get("max_abs_e_pos"), settled.get("max_abs_e_slip")
    ok = e_pos is not None and e_slip is not None and np.isfinite(e_pos) and np.isfinite(e_slip)
    # Bounded runs first, then more laps, then the smaller settled errors against the targets.
    score = (2.0 if s.bounded else 0.0) + s.laps_completed / laps \
        - (e_pos / TARGET_E_POS + e_slip / TARGET_E_SLIP if ok and s.bounded else 0.0) / 100.0
    row = {"bounded": bool(s.bounded),
           "laps_completed": s.laps_completed, "max_e_pos": e_pos, "max_e_slip": e_slip,
           "max_e_dir": settled.get("max_abs_e_dir"), "rms_e_pos": settled.get("rms_e_pos"),
           "failure": s.failure, "score": score}
    return row, np.array(controller.features)
