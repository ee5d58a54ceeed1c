"""The trained policy as plain numpy: an MLP's weights and the observation normalisation,
read from a ``.npz`` file (the shipped one: ``mjdrift/policies/rl_circle.npz``).

The file (written by :func:`mjdrift.rl.training.export_policy`) holds

- ``format`` ("mjdrift-rl-policy"), ``format_version`` (1), ``features`` (the observation's
  names, :data:`mjdrift.rl.spaces.FEATURES`);
- ``obs_mean``, ``obs_var``, ``obs_epsilon``, ``obs_clip``: VecNormalize's statistics, the
  policy's input is ``clip((x - mean) / sqrt(var + epsilon), -clip, clip)``;
- ``n_layers``, ``activation`` ("tanh"), ``W0``, ``b0``, ... : the policy network, hidden
  layers with the activation, the last layer linear (the Gaussian's mean: the deterministic
  action), clipped to [-1, 1];
- ``action_center``, ``action_half_range``: the action map (``rl.toml [action]``);
- ``provenance``: JSON text (task, timesteps, seed, reward config sha256, library versions,
  wall time, ...);
- ``fixture_features``, ``fixture_actions``: observations met in training and the RL library's
  own deterministic actions for them, so a test can check this numpy version against it.

Only numpy is needed to run it (no torch, no stable-baselines3).
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np

from mjdrift.rl.spaces import FEATURES

FORMAT = "mjdrift-rl-policy"
FORMAT_VERSION = 1
POLICY_DIR = Path(__file__).resolve().parent.parent / "policies"
DEFAULT_POLICY = POLICY_DIR / "rl_circle.npz"
MULTI_CIRCLE_POLICY = POLICY_DIR / "rl_figure8.npz"  # the one trained through the flips
ACTIVATIONS = {"tanh": np.tanh, "relu": lambda x: np.maximum(x, 0.0)}


class PolicyError(ValueError):
    """A policy file is missing, unreadable or malformed (the message names the file)."""


class NumpyPolicy:
    """``policy(features) -> a`` (normalised action in [-1, 1]^2) with numpy alone."""

    def __init__(self, layers: list[tuple[np.ndarray, np.ndarray]], activation: str,
                 obs_mean: np.ndarray, obs_var: np.ndarray, obs_epsilon: float,
                 obs_clip: float, action_center, action_half_range,
                 provenance: dict | None = None, source: str | None = None,
                 fixture: tuple[np.ndarray, np.ndarray] | None = None):
        self.layers = [(np.asarray(w, np.float64), np.asarray(b, np.float64))
                       for w, b in layers]
        self.activation = activation
        self._act = ACTIVATIONS[activation]
        self.obs_mean = np.asarray(obs_mean, np.float64)
        self.obs_scale = 1.0 / np.sqrt(np.asarray(obs_var, np.float64) + float(obs_epsilon))
        self.obs_var = np.asarray(obs_var, np.float64)
        self.obs_epsilon, self.obs_clip = float(obs_epsilon), float(obs_clip)
        self.action_center = tuple(float(v) for v in action_center)
        self.action_half_range = tuple(float(v) for v in action_half_range)
        self.provenance = dict(provenance or {})
        self.source = source
        self.fixture = fixture

    def normalise(self, x: np.ndarray) -> np.ndarray:
        return np.clip((np.asarray(x, np.float64) - self.obs_mean) * self.obs_scale,
                       -self.obs_clip, self.obs_clip)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """The deterministic action(s) for feature vector(s) ``x`` (shape (..., F))."""
        h = self.normalise(x)
        last = len(self.layers) - 1
        for i, (w, b) in enumerate(self.layers):
            h = h @ w.T + b
            if i < last:
                h = self._act(h)
        return np.clip(h, -1.0, 1.0)


def policy_for_task(name: str, circles: int) -> Path:
    """The shipped policy trained for the task ``name`` (``rl_<name>.npz``), else the one
    trained on the 8-shape for a task of several circles, else the one-circle policy."""
    own = POLICY_DIR / f"rl_{name}.npz"
    if own.is_file():
        return own
    return MULTI_CIRCLE_POLICY if circles > 1 and MULTI_CIRCLE_POLICY.is_file() \
        else DEFAULT_POLICY


def _fail(path: Path, why: str) -> PolicyError:
    return PolicyError(f"policy file {path}: {why}")


def load_policy(path: str | Path | None = None) -> NumpyPolicy:
    """Read a policy file (default: the shipped ``rl_circle.npz``); every problem raises
    :class:`PolicyError` naming the file."""
    path = Path(path) if path is not None else DEFAULT_POLICY
    if not path.is_file():
        hint = (" (the shipped policy is missing: reinstall mjdrift or train one with "
                "scripts/train_rl.py)" if path.parent == POLICY_DIR else "")
        raise _fail(path, f"not found{hint}")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise _fail(path, f"not a readable .npz policy ({type(exc).__name__}: {exc})") from None
    if str(arrays.get("format", "")) != FORMAT:
        raise _fail(path, f"not an mjdrift RL policy (no format '{FORMAT}' entry)")
    version = arrays.get("format_version")
    if version is None or int(version) != FORMAT_VERSION:
        raise _fail(path, f"format_version {None if version is None else int(version)}, "
                          f"this mjdrift reads {FORMAT_VERSION}")
    required = ("features", "obs_mean", "obs_var", "obs_epsilon", "obs_clip", "n_layers",
                "activation", "action_center", "action_half_range")
    missing = [k for k in required if k not in arrays]
    if missing:
        raise _fail(path, f"missing entries {', '.join(missing)}")
    names = tuple(str(v) for v in arrays["features"])
    if names != FEATURES:
        raise _fail(path, f"observation features {names}, this mjdrift computes {FEATURES}")
    activation = str(arrays["activation"])
    if activation not in ACTIVATIONS:
        raise _fail(path, f"unknown activation {activation!r} (known: {', '.join(ACTIVATIONS)})")
    n = int(arrays["n_layers"])
    layers = []
    width = len(FEATURES)
    for i in range(n):
        if f"W{i}" not in arrays or f"b{i}" not in arrays:
            raise _fail(path, f"missing layer {i} (W{i}, b{i}) of {n}")
        w, b = np.asarray(arrays[f"W{i}"]), np.asarray(arrays[f"b{i}"])
        if w.ndim != 2 or w.shape[1] != width or b.shape != (w.shape[0],):
            raise _fail(path, f"layer {i}: weights {w.shape} / bias {b.shape} do not take "
                              f"{width} inputs")
        layers.append((w, b))
        width = w.shape[0]
    if n < 1 or width != 2:
        raise _fail(path, f"the network must end in 2 actions, it gives {width}")
    vectors = {k: np.asarray(arrays[k], np.float64) for k in
               ("obs_mean", "obs_var", "action_center", "action_half_range")}
    for key, size in (("obs_mean", len(FEATURES)), ("obs_var", len(FEATURES)),
                      ("action_center", 2), ("action_half_range", 2)):
        if vectors[key].shape != (size,):
            raise _fail(path, f"{key} has shape {vectors[key].shape}, expected ({size},)")
    everything = [*vectors.values(), *(a for layer in layers for a in layer),
                  np.asarray(arrays["obs_epsilon"], float), np.asarray(arrays["obs_clip"], float)]
    if not all(np.all(np.isfinite(np.asarray(a, float))) for a in everything):
        raise _fail(path, "non-finite numbers in the weights or normalisation")
    if np.any(vectors["obs_var"] < 0) or np.any(vectors["action_half_range"] <= 0):
        raise _fail(path, "negative variance or non-positive action range")
    provenance = {}
    if "provenance" in arrays:
        try:
            provenance = json.loads(str(arrays["provenance"]))
        except json.JSONDecodeError as exc:
            raise _fail(path, f"provenance is not JSON ({exc})") from None
    fixture = None
    if "fixture_features" in arrays and "fixture_actions" in arrays:
        fixture = (np.asarray(arrays["fixture_features"], np.float64),
                   np.asarray(arrays["fixture_actions"], np.float64))
    return NumpyPolicy(layers, activation, vectors["obs_mean"], vectors["obs_var"],
                       float(arrays["obs_epsilon"]), float(arrays["obs_clip"]),
                       vectors["action_center"], vectors["action_half_range"], provenance,
                       str(path), fixture)


def save_policy(path: str | Path, policy: NumpyPolicy,
                fixture: tuple[np.ndarray, np.ndarray] | None = None) -> None:
    """Write ``policy`` (with ``fixture``: observations and the RL library's actions) in the
    format :func:`load_policy` reads, atomically."""
    import io

    from mjdrift.files import atomic_write

    arrays: dict[str, np.ndarray] = {
        "format": np.array(FORMAT), "format_version": np.array(FORMAT_VERSION),
        "features": np.array(FEATURES), "obs_mean": policy.obs_mean, "obs_var": policy.obs_var,
        "obs_epsilon": np.array(policy.obs_epsilon), "obs_clip": np.array(policy.obs_clip),
        "n_layers": np.array(len(policy.layers)), "activation": np.array(policy.activation),
        "action_center": np.array(policy.action_center),
        "action_half_range": np.array(policy.action_half_range),
        "provenance": np.array(json.dumps(policy.provenance, sort_keys=True)),
    }
    for i, (w, b) in enumerate(policy.layers):
        arrays[f"W{i}"], arrays[f"b{i}"] = w.astype(np.float32), b.astype(np.float32)
    fixture = fixture if fixture is not None else policy.fixture
    if fixture is not None:
        arrays["fixture_features"] = np.asarray(fixture[0], np.float64)
        arrays["fixture_actions"] = np.asarray(fixture[1], np.float64)
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    atomic_write(path, buffer.getvalue())
