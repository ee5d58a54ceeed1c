"""PPO training of the drift policy (stable-baselines3; the ``rl`` extra) and its export to the
numpy policy format (:mod:`mjdrift.rl.policy`).

:func:`train` writes into ``out``:

- ``checkpoints/ckpt_<steps>.zip`` + ``vecnormalize_<steps>.pkl`` every ``checkpoint_every``
  steps and at the end (``--resume`` continues from the latest), ``state.json`` (steps done,
  wall time so far);
- ``episodes.csv``: one row per finished training episode (return of the handcrafted reward,
  its terms, length, why it ended, max |e_pos| / |e_slip|);
- ``evals.csv``: every ``eval_every`` steps the deterministic policy, exported to numpy, drives
  ``eval_laps`` laps through :func:`mjdrift.run` from the drift start (settled maxima, bounded);
- ``learning_curve.png`` (returns, episode lengths, evaluations);
- ``policy.npz`` / ``policy.json``: the best evaluated policy (bounded first, then the smallest
  settled max |e_pos| / 0.3 m + max |e_slip| / 0.3 rad), ``final.npz`` / ``final.json``: the last;
  each with its provenance and a fixture of observations with stable-baselines3's own
  deterministic actions.

Needs torch and stable-baselines3, imported only here and in :mod:`mjdrift.rl.vec_env`.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import platform
import re
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from mjdrift.files import atomic_write, json_ready, package_version
from mjdrift.rl.config import RLConfig, load_rl_config
from mjdrift.rl.policy import NumpyPolicy, save_policy
from mjdrift.rl.reward import TERMS
from mjdrift.rl.spaces import FEATURES

# (policy, task name, laps) -> (the evaluation row: bounded, laps_completed, max_e_pos,
# max_e_slip, max_e_dir, rms_e_pos, failure, score; the observations the policy met)
PolicyEvaluator = Callable[[NumpyPolicy, str, int], tuple[dict, np.ndarray]]

EPISODE_COLUMNS = ("timesteps", "episode", "return", "steps", "sim_s", "end", "max_e_pos",
                   "max_e_slip", *(f"term_{t}" for t in TERMS), "wall_s")
EVAL_COLUMNS = ("timesteps", "bounded", "laps_completed", "max_e_pos", "max_e_slip",
                "max_e_dir", "rms_e_pos", "failure", "score", "wall_s")
TARGET_E_POS, TARGET_E_SLIP = 0.3, 0.3  # m, rad: the settled targets (the eval score)
FIXTURE_SIZE = 64


class TrainingError(RuntimeError):
    """Training cannot start or go on (the message says why)."""


def require_rl_extra():
    """Raise :class:`TrainingError` (saying what to install) unless torch and
    stable-baselines3 import."""
    try:
        import stable_baselines3  # noqa: F401
        import torch  # noqa: F401
    except ImportError as exc:
        raise TrainingError(f"training needs torch and stable-baselines3 ({exc}); install "
                            f"torch==2.13.0 (CPU), then 'pip install -e \".[rl]\"'") from None


def library_versions() -> dict[str, str | None]:
    return {name: package_version(name) for name in
            ("mjdrift", "stable-baselines3", "torch", "gymnasium", "numpy", "mujoco",
             "dm-control")} | {"python": platform.python_version()}


# --- the environments ------------------------------------------------------------------------

def _env_factory(task: str, config: RLConfig, seed: int):
    def make():
        from mjdrift.rl.wrappers import DriftRLEnv

        return DriftRLEnv(task, config=config, seed=seed)

    return make


def default_processes(envs: int) -> int:
    """Worker processes for ``envs`` environments: one per core, at most one per environment."""
    import os

    return max(1, min(envs, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
                      else (os.cpu_count() or 1)))


def make_vec_env(task: str, config: RLConfig, envs: int, seed: int,
                 processes: int | None = None, batched: bool = True):
    """``envs`` training environments stepped in ``processes`` worker processes (default: one
    per core; :class:`mjdrift.rl.vec_env.BatchedVecEnv`, in this process for one environment),
    with VecMonitor (episode returns of the raw handcrafted reward). ``batched=False``:
    stable-baselines3's SubprocVecEnv, one process per environment (the benchmark's
    comparison)."""
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecMonitor

    from mjdrift.rl.vec_env import BatchedVecEnv

    fns = [_env_factory(task, config, seed + 1000 * k) for k in range(envs)]
    processes = default_processes(envs) if processes is None else processes
    if envs == 1:
        venv = DummyVecEnv(fns)
    elif batched:
        venv = BatchedVecEnv(fns, processes)
    else:
        venv = SubprocVecEnv(fns, start_method="spawn")
    return VecMonitor(venv)


def training_throughput(task: str = "figure8", envs: int = 16, rollouts: int = 2,
                        batched: bool = True, seed: int = 0,
                        config: RLConfig | None = None) -> dict:
    """Environment steps per second of PPO training (rollouts and updates, no evaluation) on
    ``task`` with ``envs`` environments: ``rollouts`` rollouts of rl.toml's ``n_steps`` per
    environment, timed after one rollout of warm-up."""
    require_rl_extra()
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecNormalize

    config = config if config is not None else load_rl_config()
    torch.set_num_threads(1)
    venv = make_vec_env(task, config, envs, seed, batched=batched)
    try:
        venv, model = _new_model(None, config, venv, seed, (PPO, VecNormalize))
        per_rollout = int(config.ppo.n_steps) * envs
        model.learn(per_rollout)
        start = time.perf_counter()
        model.learn(per_rollout * rollouts, reset_num_timesteps=False)
        wall = time.perf_counter() - start
    finally:
        venv.close()
    return {"envs": envs, "vec_env": "BatchedVecEnv" if batched else "SubprocVecEnv",
            "processes": default_processes(envs) if batched else envs,
            "steps": per_rollout * rollouts, "wall_s": wall,
            "steps_per_s": per_rollout * rollouts / wall}


# --- export ----------------------------------------------------------------------------------

def numpy_policy(model, vecnorm, config: RLConfig, provenance: dict | None = None,
                 ) -> NumpyPolicy:
    """The deterministic part of ``model``'s policy (the MLP to the Gaussian's mean) and
    ``vecnorm``'s observation statistics as a :class:`NumpyPolicy`."""
    import torch

    policy = model.policy
    layers, activations = [], set()
    for module in policy.mlp_extractor.policy_net:
        if isinstance(module, torch.nn.Linear):
            layers.append((module.weight.detach().cpu().numpy().copy(),
                           module.bias.detach().cpu().numpy().copy()))
        else:
            activations.add(type(module).__name__.lower())
    if activations - {"tanh"}:
        raise TrainingError(f"cannot export activations {sorted(activations)} (tanh only)")
    head = policy.action_net
    layers.append((head.weight.detach().cpu().numpy().copy(),
                   head.bias.detach().cpu().numpy().copy()))
    rms = vecnorm.obs_rms
    return NumpyPolicy(layers, "tanh", rms.mean.copy(), rms.var.copy(), vecnorm.epsilon,
                       vecnorm.clip_obs, config.action.center, config.action.half_range,
                       provenance)


def sb3_actions(model, vecnorm, observations: np.ndarray) -> np.ndarray:
    """stable-baselines3's deterministic actions (clipped to [-1, 1]) for raw observations."""
    obs = vecnorm.normalize_obs(np.asarray(observations, np.float32))
    actions, _ = model.predict(obs, deterministic=True)
    return np.asarray(actions, np.float64)


def make_fixture(model, vecnorm, features: np.ndarray, seed: int = 0,
                 ) -> tuple[np.ndarray, np.ndarray]:
    """:data:`FIXTURE_SIZE` observations (half from ``features``, observations of a run, half
    those with noise of the observation spread, reaching the normalisation's clip) with
    stable-baselines3's deterministic actions for them."""
    rng = np.random.default_rng(seed)
    features = np.asarray(features, np.float64).reshape(-1, len(FEATURES))
    half = FIXTURE_SIZE // 2
    picks = features[np.linspace(0, len(features) - 1, half).astype(int)] if len(features) \
        else np.zeros((half, len(FEATURES))) + vecnorm.obs_rms.mean
    spread = np.sqrt(vecnorm.obs_rms.var + vecnorm.epsilon)
    noisy = picks + rng.normal(0.0, 3.0, picks.shape) * spread
    obs = np.vstack([picks, noisy]).astype(np.float32).astype(np.float64)
    return obs, sb3_actions(model, vecnorm, obs)


# --- the CSV logs ----------------------------------------------------------------------------

def _append_rows(path: Path, columns, rows: list[dict]) -> None:
    new = not path.exists()
    with path.open("a", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=columns)
        if new:
            writer.writeheader()
        for row in rows:
            writer.writerow({k: _cell(row.get(k)) for k in columns})


def _cell(value):
    if isinstance(value, float):
        return f"{value:.6g}"
    return "" if value is None else value


def _truncate_csv(path: Path, steps: int) -> None:
    """Drop rows logged after ``steps`` (a resume from an earlier checkpoint)."""
    if not path.exists():
        return
    with path.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
        fields = rows[0].keys() if rows else None
    if fields is None:
        return
    kept = [r for r in rows if int(float(r["timesteps"])) <= steps]
    if len(kept) != len(rows):
        path.unlink()
        _append_rows(path, list(fields), kept)


def read_csv(path: Path) -> list[dict]:
    if not path.exists():
        return []
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def plot_learning_curve(out: Path, title: str = "") -> Path:
    """learning_curve.png from episodes.csv and evals.csv: episode returns and lengths, and
    per deterministic evaluation the laps completed and the settled error maxima."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    episodes, evals = read_csv(out / "episodes.csv"), read_csv(out / "evals.csv")
    fig, axes = plt.subplots(4, 1, figsize=(8, 11), sharex=True)
    if episodes:
        steps = np.array([float(r["timesteps"]) for r in episodes])
        returns = np.array([float(r["return"]) for r in episodes])
        seconds = np.array([float(r["sim_s"]) for r in episodes])
        window = max(1, min(25, len(returns) // 5))
        smooth = np.convolve(returns, np.ones(window) / window, mode="valid")
        axes[0].plot(steps, returns, ".", ms=2, alpha=0.4, color="tab:blue", label="episode")
        axes[0].plot(steps[window - 1:], smooth, color="tab:blue",
                     label=f"mean of {window}")
        axes[0].legend(loc="lower right")
        axes[1].plot(steps, seconds, ".", ms=2, alpha=0.5, color="tab:green")
    axes[0].set_ylabel("return (handcrafted reward)")
    axes[1].set_ylabel("episode length (s simulated)")
    if evals:
        steps = np.array([float(r["timesteps"]) for r in evals])
        laps = np.array([float(r["laps_completed"]) for r in evals])
        bounded = np.array([r["bounded"] == "True" for r in evals])
        axes[2].plot(steps, laps, "o-", ms=3, color="tab:orange", label="laps completed")
        axes[2].plot(steps[bounded], laps[bounded], "o", ms=6, mfc="none", color="k",
                     label="bounded")
        axes[2].legend(loc="upper left", fontsize=8)
        for key, label, color in (("max_e_pos", "max |e_pos| (m)", "tab:red"),
                                  ("max_e_slip", "max |e_slip| (rad)", "tab:purple")):
            values = np.array([float(r[key]) if r[key] not in ("", "nan") else np.nan
                               for r in evals])
            axes[3].semilogy(steps, values, "o-", ms=3, color=color, label=label)
        axes[3].axhline(TARGET_E_POS, color="gray", ls="--", lw=1, label="target 0.3")
        axes[3].legend(loc="upper right", fontsize=8)
    axes[2].set_ylabel("deterministic eval:\nlaps completed")
    axes[2].set_ylim(0, max([1.0] + [float(r["laps_completed"]) + 0.5 for r in evals]))
    axes[3].set_ylabel("deterministic eval:\nsettled maxima")
    axes[3].set_xlabel("environment steps")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = out / "learning_curve.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# --- training --------------------------------------------------------------------------------

_CKPT = re.compile(r"ckpt_(\d+)\.zip$")


def latest_checkpoint(out: Path) -> tuple[int, Path, Path] | None:
    """(steps, model zip, VecNormalize pickle) of the newest complete checkpoint in ``out``."""
    found = []
    for path in (out / "checkpoints").glob("ckpt_*.zip"):
        m = _CKPT.search(path.name)
        norm = path.with_name(f"vecnormalize_{m.group(1)}.pkl") if m else None
        if m and norm.exists():
            found.append((int(m.group(1)), path, norm))
    return max(found) if found else None


@dataclasses.dataclass
class _CallbackRun:
    """What the training callback records for: the run's directory, task, settings and
    state (updated in place), the steps to train to and the policies' provenance base."""

    out: Path
    task: str
    config: RLConfig
    total: int  # environment steps, the run's target
    state: dict
    progress: bool
    provenance_base: dict
    dt: float  # s, the control period (an episode's steps to simulated seconds)
    evaluate: PolicyEvaluator  # scores the exported policy (the runner's, given by the caller)


class _TrainingCallback:
    """The training callback's steps (mixed into stable-baselines3's BaseCallback by
    :func:`_callback`, which imports it only for a training run): the progress bar, the
    episode rows, the evaluations, the exports and the checkpoints."""

    def __init__(self, run: _CallbackRun) -> None:
        super().__init__()
        self.run = run

    def _on_training_start(self) -> None:
        from tqdm import tqdm

        tr = self.run.config.training
        self.t0 = time.perf_counter()
        self.wall0 = self.run.state["wall_time_s"]
        self.bar = tqdm(total=self.run.total, initial=self.num_timesteps, unit="step",
                        desc=f"PPO {self.run.task}", disable=not self.run.progress,
                        dynamic_ncols=True, smoothing=0.05)
        self.rows: list[dict] = []
        self.recent: list[float] = []
        self.last_eval = None
        self.next_ckpt = (self.num_timesteps // int(tr.checkpoint_every) + 1) \
            * int(tr.checkpoint_every)
        self.next_eval = (self.num_timesteps // int(tr.eval_every) + 1) \
            * int(tr.eval_every)

    def wall(self) -> float:
        """s of training so far, over every session of the run."""
        return self.wall0 + time.perf_counter() - self.t0

    def _on_step(self) -> bool:
        state, dt, tr = self.run.state, self.run.dt, self.run.config.training
        n = self.training_env.num_envs
        self.bar.update(n)
        for done, info in zip(self.locals["dones"], self.locals["infos"], strict=True):
            if not done or "rl_episode" not in info:
                continue
            ep = info["rl_episode"]
            state["episodes"] += 1
            row = {"timesteps": self.num_timesteps, "episode": state["episodes"],
                   "return": ep["return"], "steps": ep["steps"],
                   "sim_s": ep["steps"] * dt, "end": ep["end"],
                   "max_e_pos": ep["max_e_pos"], "max_e_slip": ep["max_e_slip"],
                   "wall_s": self.wall()}
            row.update({f"term_{k}": v for k, v in ep["terms"].items()})
            self.rows.append(row)
            self.recent = (self.recent + [ep["return"]])[-20:]
            self.bar.set_postfix_str(f"return {np.mean(self.recent):.0f}, "
                                     f"{ep['steps'] * dt:.1f} s")
        if self.num_timesteps >= self.next_eval:
            self.next_eval += int(tr.eval_every)
            self.evaluate()
        if self.num_timesteps >= self.next_ckpt:
            self.next_ckpt += int(tr.checkpoint_every)
            self.checkpoint()
        return True

    def flush(self) -> None:
        """The episode rows so far appended to episodes.csv."""
        _append_rows(self.run.out / "episodes.csv", EPISODE_COLUMNS, self.rows)
        self.rows = []

    def evaluate(self) -> tuple[dict, np.ndarray]:
        """Evaluate the current policy (once per step count), export it if the best yet."""
        from tqdm import tqdm

        out, state, config = self.run.out, self.run.state, self.run.config
        if self.last_eval is not None and self.last_eval[0] == self.num_timesteps:
            return self.last_eval[1:]
        vecnorm = self.model.get_vec_normalize_env()
        policy = numpy_policy(self.model, vecnorm, config)
        row, feats = self.run.evaluate(policy, self.run.task,
                                       int(config.training.eval_laps))
        row.update(timesteps=self.num_timesteps, wall_s=self.wall())
        _append_rows(out / "evals.csv", EVAL_COLUMNS, [row])
        tqdm.write(f"eval at {self.num_timesteps}: bounded {row['bounded']}, laps "
                   f"{row['laps_completed']}, max e_pos {_fmt(row['max_e_pos'])} m, "
                   f"e_slip {_fmt(row['max_e_slip'])} rad"
                   + (f", {row['failure']}" if row["failure"] else ""), file=sys.stderr)
        if row["score"] > state.get("best_score", -np.inf):
            state["best_score"] = row["score"]
            state["best_timesteps"] = self.num_timesteps
            self.export("policy", feats, row)
        self.last_eval = (self.num_timesteps, row, feats)
        return row, feats

    def export(self, name: str, feats: np.ndarray, row: dict) -> None:
        """The current policy as ``name``.npz (with its fixture) and ``name``.json."""
        out = self.run.out
        vecnorm = self.model.get_vec_normalize_env()
        provenance = dict(self.run.provenance_base, timesteps=int(self.num_timesteps),
                          wall_time_s=round(self.wall(), 1),
                          selected=name, evaluation=json_ready(row),
                          created=time.strftime("%Y-%m-%dT%H:%M:%S%z"))
        policy = numpy_policy(self.model, vecnorm, self.run.config, provenance)
        fixture = make_fixture(self.model, vecnorm, feats, seed=int(self.num_timesteps))
        save_policy(out / f"{name}.npz", policy, fixture)
        atomic_write(out / f"{name}.json",
                     (json.dumps(json_ready(provenance), indent=2) + "\n").encode())

    def checkpoint(self) -> None:
        """Model and VecNormalize at this step count, the state, the learning curve."""
        out, state = self.run.out, self.run.state
        self.flush()
        ckpt = out / "checkpoints"
        ckpt.mkdir(exist_ok=True)
        steps = self.num_timesteps
        self.model.save(ckpt / f"ckpt_{steps}.zip")
        self.model.get_vec_normalize_env().save(str(ckpt / f"vecnormalize_{steps}.pkl"))
        state.update(timesteps=steps, wall_time_s=round(self.wall(), 1))
        atomic_write(out / "state.json", (json.dumps(json_ready(state), indent=2)
                                          + "\n").encode())
        plot_learning_curve(out, f"PPO on {self.run.task}")

    def _on_training_end(self) -> None:
        self.bar.close()


def _callback(out: Path, task: str, config: RLConfig, total: int, state: dict,
              progress: bool, provenance_base: dict, evaluate: PolicyEvaluator):
    """The training callback of a run (stable-baselines3 imported only here)."""
    from stable_baselines3.common.callbacks import BaseCallback

    from mjdrift.params import load_params

    class Callback(_TrainingCallback, BaseCallback):
        pass

    dt = load_params().sim.control_dt
    return Callback(_CallbackRun(out, task, config, total, state, progress, provenance_base,
                                 dt, evaluate))


def _fmt(value) -> str:
    return "n/a" if value is None else f"{value:.3f}"


def train(task: str, *, timesteps: int | None = None, seed: int = 0, envs: int = 2,
          processes: int | None = None, out: Path, evaluate: PolicyEvaluator, resume: bool = False,
          config: RLConfig | None = None, progress: bool = True,
          command_line: list[str] | None = None) -> dict:
    """Train PPO on ``task`` to ``timesteps`` environment steps in total (module docstring),
    scoring the exported policy every evaluation with ``evaluate`` (e.g.
    :func:`mjdrift.analysis.policy_evaluation.evaluate_policy`); returns the final state
    (steps, wall time, best evaluation)."""
    require_rl_extra()
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecNormalize

    config = config if config is not None else load_rl_config()
    total = int(timesteps if timesteps is not None else config.training.timesteps)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    found = latest_checkpoint(out)
    if found and not resume:
        raise TrainingError(f"{out} already holds checkpoints (latest at {found[0]} steps): "
                            f"--resume to continue, or another --out")
    if resume and not found:
        raise TrainingError(f"--resume: no checkpoint in {out / 'checkpoints'}")
    torch.set_num_threads(1)  # the environments' processes have the other cores
    venv = make_vec_env(task, config, envs, seed, processes)
    state = {"task": task, "seed": seed, "envs": envs, "timesteps": 0, "episodes": 0,
             "wall_time_s": 0.0}
    if found:
        venv, model = _resumed_model(out, found, task, config, state, venv, envs, seed,
                                     (PPO, VecNormalize))
    else:
        venv, model = _new_model(out, config, venv, seed, (PPO, VecNormalize))
    state["rl_config_sha256"] = config.sha256
    provenance = _policy_provenance(task, seed, envs, config, command_line)
    callback = _callback(out, task, config, total, state, progress, provenance, evaluate)
    remaining = total - int(model.num_timesteps)
    if remaining > 0:
        model.learn(total_timesteps=remaining, callback=callback, reset_num_timesteps=False)
    else:  # already there: evaluate and export again
        callback.init_callback(model)
        callback._on_training_start()
    callback.flush()
    row, feats = callback.evaluate()
    callback.checkpoint()
    callback.export("final", feats, row)
    callback._on_training_end()
    venv.close()
    plot_learning_curve(out, f"PPO on {task}")
    _record_run(out, state)
    return dict(state, final_evaluation=row)


def _resumed_model(out: Path, found: tuple[int, Path, Path], task: str, config: RLConfig,
                   state: dict, venv, envs: int, seed: int, classes: tuple):
    """(VecNormalize, PPO) loaded from the checkpoint ``found`` (steps, zip, pickle); the
    run's state (updated in place) and its CSV files cut back to that step count.
    ``classes``: stable-baselines3's (PPO, VecNormalize), imported by :func:`train`."""
    PPO, VecNormalize = classes
    steps, zip_path, norm_path = found
    old = json.loads((out / "state.json").read_text()) if (out / "state.json").exists() \
        else {}
    if old.get("task", task) != task:
        raise TrainingError(f"--resume: {out} trains task {old['task']!r}, not {task!r}")
    if old.get("rl_config_sha256", config.sha256) != config.sha256:
        print(f"warning: {config.source} changed since the checkpoints were written",
              file=sys.stderr)
    state.update(old)
    state.update(timesteps=steps, envs=envs, seed=seed)  # this session's
    state["episodes"] = sum(1 for r in read_csv(out / "episodes.csv")
                            if int(float(r["timesteps"])) <= steps)
    _truncate_csv(out / "episodes.csv", steps)
    _truncate_csv(out / "evals.csv", steps)
    venv = VecNormalize.load(str(norm_path), venv)
    venv.training = True
    model = PPO.load(zip_path, env=venv, device="cpu")
    return venv, model


def _new_model(out: Path | None, config: RLConfig, venv, seed: int, classes: tuple):
    """(VecNormalize, PPO) of a new run (rl.toml [ppo]); the old CSV files removed.
    ``classes``: stable-baselines3's (PPO, VecNormalize), imported by :func:`train`."""
    import torch

    PPO, VecNormalize = classes
    ppo = config.ppo
    for name in ("episodes.csv", "evals.csv") if out is not None else ():
        (out / name).unlink(missing_ok=True)
    venv = VecNormalize(venv, norm_obs=True, norm_reward=True, clip_obs=ppo.clip_obs,
                        gamma=ppo.gamma)
    model = PPO("MlpPolicy", venv, learning_rate=ppo.learning_rate,
                n_steps=int(ppo.n_steps), batch_size=int(ppo.batch_size),
                n_epochs=int(ppo.n_epochs), gamma=ppo.gamma, gae_lambda=ppo.gae_lambda,
                clip_range=ppo.clip_range, ent_coef=ppo.ent_coef, vf_coef=ppo.vf_coef,
                max_grad_norm=ppo.max_grad_norm, seed=seed, device="cpu", verbose=0,
                policy_kwargs={"net_arch": {"pi": ppo.net_arch, "vf": ppo.net_arch},
                               "activation_fn": torch.nn.Tanh,
                               "log_std_init": ppo.log_std_init})
    return venv, model


def _policy_provenance(task: str, seed: int, envs: int, config: RLConfig,
                       command_line: list[str] | None) -> dict:
    """The provenance every exported policy of the run starts from."""
    return {"task": task, "start": "drift", "seed": seed, "envs": envs,
            "algorithm": "PPO (stable-baselines3, MlpPolicy)",
            "rl_config": str(Path(config.source).name),
            "rl_config_sha256": config.sha256,
            "rl_settings": json_ready({k: dataclasses.asdict(getattr(config, k))
                                       for k in ("action", "reward", "episode", "ppo")}),
            "observation": list(FEATURES), "versions": library_versions(),
            "machine": f"{platform.machine()}, {platform.system()}",
            "command_line": command_line}


def _record_run(out: Path, state: dict) -> None:
    """Add the whole training run (steps, wall time, episodes, best) to the provenance of
    the exported policies (each was written when it was selected, mid-run)."""
    from mjdrift.rl.policy import load_policy

    run = {k: state.get(k) for k in ("timesteps", "wall_time_s", "episodes", "envs",
                                      "best_timesteps")}
    for name in ("policy", "final"):
        if not (out / f"{name}.npz").exists():
            continue
        policy = load_policy(out / f"{name}.npz")
        policy.provenance["run"] = run
        save_policy(out / f"{name}.npz", policy)
        atomic_write(out / f"{name}.json",
                     (json.dumps(json_ready(policy.provenance), indent=2) + "\n").encode())
