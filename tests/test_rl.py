"""The deep-RL baseline (mjdrift.rl): the shipped numpy policy against the RL library's own
actions, the controller through mjdrift.run, policy-file errors, the reward's terms, the
observation mirror and action map, the training command's bad input. Nothing here needs
torch; the parts that do are skipped without it."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

import mjdrift
from mjdrift.params import ParameterError
from mjdrift.rl.config import ActionMap, load_rl_config
from mjdrift.rl.policy import (
    DEFAULT_POLICY,
    MULTI_CIRCLE_POLICY,
    PolicyError,
    load_policy,
    policy_for_task,
    save_policy,
)
from mjdrift.rl.reward import lost, reward, reward_terms
from mjdrift.rl.spaces import FEATURES, features, to_action, to_command

CONFIG = load_rl_config()


# --- the shipped policy ----------------------------------------------------------------------

SHIPPED = {"circle": DEFAULT_POLICY, "figure8": MULTI_CIRCLE_POLICY}


@pytest.mark.parametrize("task", list(SHIPPED))
def test_shipped_policy_gives_the_rl_librarys_actions_on_its_fixture(task):
    policy = load_policy(SHIPPED[task])
    assert policy.source == str(SHIPPED[task])
    assert policy.fixture is not None, "the shipped policy has no fixture"
    obs, expected = policy.fixture
    assert obs.shape == (len(obs), len(FEATURES)) and len(obs) >= 32
    assert expected.shape == (len(obs), 2)
    # Some fixture observations reach the normalisation's clip, some actions the [-1, 1] clip.
    np.testing.assert_allclose(policy(obs), expected, atol=2e-5, rtol=0)
    # One observation at a time (the controller's path) gives the same.
    np.testing.assert_allclose(policy(obs[0]), expected[0], atol=2e-5, rtol=0)


@pytest.mark.parametrize("task", list(SHIPPED))
def test_shipped_policy_provenance(task):
    prov = load_policy(SHIPPED[task]).provenance
    for key in ("task", "timesteps", "seed", "rl_config_sha256", "versions", "wall_time_s"):
        assert key in prov, key
    assert prov["task"] == task and prov["start"] == "drift"
    assert prov["timesteps"] > 0 and prov["wall_time_s"] > 0
    assert {"stable-baselines3", "torch", "numpy", "mujoco"} <= set(prov["versions"])
    assert SHIPPED[task].with_suffix(".json").is_file()


def test_each_task_gets_the_policy_trained_for_it():
    assert policy_for_task("circle", 1) == DEFAULT_POLICY
    assert policy_for_task("figure8", 2) == MULTI_CIRCLE_POLICY
    # Tasks no policy was trained for: the one trained through the flips for several
    # circles, the one-circle policy for one.
    assert policy_for_task("olympic_rings", 5) == MULTI_CIRCLE_POLICY
    assert policy_for_task("my_circle", 1) == DEFAULT_POLICY
    # The action map is inside the actuator limits of this car.
    c, h = load_policy().action_center, load_policy().action_half_range
    assert abs(c[0]) + h[0] <= 0.45 + 1e-9 and 0 <= c[1] - h[1] and c[1] + h[1] <= 200


def test_export_matches_stable_baselines3(tmp_path):
    """With torch and stable-baselines3 installed: a fresh PPO model exported to numpy gives
    PPO's deterministic actions, also after a save/load round trip."""
    pytest.importorskip("torch")
    pytest.importorskip("stable_baselines3")
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    from mjdrift.rl.training import make_fixture, numpy_policy
    from mjdrift.rl.wrappers import DriftRLEnv

    venv = VecNormalize(DummyVecEnv([lambda: DriftRLEnv("circle", config=CONFIG, seed=0)]))
    model = PPO("MlpPolicy", venv, n_steps=64, batch_size=32, seed=0, device="cpu",
                policy_kwargs={"net_arch": {"pi": [16, 16], "vf": [16]},
                               "activation_fn": torch.nn.Tanh})
    rng = np.random.default_rng(1)
    venv.obs_rms.update(rng.normal(size=(100, len(FEATURES))) * 3.0 + 1.0)
    policy = numpy_policy(model, venv, CONFIG, {"task": "circle"})
    obs, actions = make_fixture(model, venv, rng.normal(size=(50, len(FEATURES))))
    np.testing.assert_allclose(policy(obs), actions, atol=2e-5, rtol=0)
    save_policy(tmp_path / "p.npz", policy, (obs, actions))
    again = load_policy(tmp_path / "p.npz")
    np.testing.assert_allclose(again(obs), actions, atol=2e-5, rtol=0)
    assert again.provenance == {"task": "circle"}
    venv.close()


def test_batched_environments_step_as_one_process_does():
    """Three training environments in two worker processes give, bit for bit, what the same
    three give stepped in this process: observations, rewards, episode ends and the
    finished episodes' last observations (the actions end some episodes on purpose)."""
    pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.vec_env import DummyVecEnv

    from mjdrift.rl.training import _env_factory
    from mjdrift.rl.vec_env import BatchedVecEnv
    from mjdrift.rl.wrappers import DriftRLEnv

    fns = [_env_factory("circle", CONFIG, seed) for seed in (0, 1000, 2000)]
    batched, local = BatchedVecEnv(fns, processes=2), DummyVecEnv(fns)
    try:
        for venv in (batched, local):
            venv.seed(5)
        np.testing.assert_array_equal(batched.reset(), local.reset())
        rng = np.random.default_rng(0)
        ends = 0
        for step in range(200):
            actions = rng.uniform(-1, 1, (3, 2)).astype(np.float32)
            if step % 100 > 20:
                actions[:] = (0.0, 1.0)  # straight at full wheel speed: off the circle, ended
            a, b = batched.step(actions), local.step(actions)
            for x, y in zip(a[:3], b[:3], strict=True):
                np.testing.assert_array_equal(x, y)
            for info_a, info_b, done in zip(a[3], b[3], a[2], strict=True):
                assert info_a["TimeLimit.truncated"] == info_b["TimeLimit.truncated"]
                if done:
                    ends += 1
                    np.testing.assert_array_equal(info_a["terminal_observation"],
                                                  info_b["terminal_observation"])
        assert ends > 0
        assert batched.get_attr("task_name") == ["circle"] * 3
        assert batched.get_attr("task_name", indices=[2]) == ["circle"]
        assert batched.env_is_wrapped(DriftRLEnv) == [True] * 3
    finally:
        batched.close()
        local.close()


# --- the controller --------------------------------------------------------------------------

def test_make_rl_drives_a_short_episode_from_the_drift_start():
    env = mjdrift.load("circle", start="drift")
    controller = mjdrift.controllers.make("rl")
    episode = mjdrift.run(env, controller, laps=1)
    s = episode.summary
    assert s.config["controller"] == "rl"
    assert s.config["policy"] == str(DEFAULT_POLICY) and s.config["policy_sha256"]
    assert s.config["policy_task"] == "circle"
    assert s.laps_requested == 1 and s.sim_time_s > 1.0
    assert "max_abs_e_pos" in s.settled
    # The commands stay inside the policy's action map (mirror +1 on a ccw circle).
    c, h = controller.policy.action_center, controller.policy.action_half_range
    assert np.all(episode.log["delta"] >= c[0] - h[0] - 1e-9)
    assert np.all(episode.log["delta"] <= c[0] + h[0] + 1e-9)
    assert np.all(episode.log["omega"] >= c[1] - h[1] - 1e-9)


def test_one_rl_controller_drives_each_task_with_its_own_policy():
    controller = mjdrift.controllers.make("rl")
    for task, policy in (("figure8", MULTI_CIRCLE_POLICY), ("circle", DEFAULT_POLICY)):
        episode = mjdrift.run(mjdrift.load(task, start="drift"), controller, laps=1,
                              max_time=1.0)
        assert episode.summary.config["policy"] == str(policy)
        assert episode.summary.config["policy_task"] == task


def test_controller_is_listed_and_takes_a_policy_file(tmp_path):
    assert "rl" in mjdrift.controllers.CONTROLLERS
    policy = load_policy()
    save_policy(tmp_path / "copy.npz", policy)
    controller = mjdrift.controllers.make("rl", policy=tmp_path / "copy.npz")
    assert controller.config["policy"] == str(tmp_path / "copy.npz")


@pytest.mark.parametrize("content", [None, b"not a zip file", "npz_without_format",
                                     "wrong_features", "bad_layer"])
def test_bad_policy_file_is_a_clear_error_naming_it(tmp_path, content):
    path = tmp_path / "bad.npz"
    if content == "npz_without_format":
        np.savez(path, W0=np.zeros((2, 8)))
    elif content in ("wrong_features", "bad_layer"):
        policy = load_policy()
        save_policy(path, policy)
        with np.load(path) as data:
            arrays = dict(data)
        if content == "wrong_features":
            arrays["features"] = np.array(FEATURES[::-1])
        else:
            arrays["W0"] = np.zeros((3, 5), np.float32)
        np.savez(path, **arrays)
    elif content is not None:
        path.write_bytes(content)
    with pytest.raises(PolicyError) as info:
        mjdrift.controllers.make("rl", policy=path)
    message = str(info.value)
    assert str(path) in message and "\n" not in message
    expected = {None: "not found", b"not a zip file": "not a readable .npz",
                "npz_without_format": "not an mjdrift RL policy",
                "wrong_features": "observation features", "bad_layer": "layer 0"}[content]
    assert expected in message


# --- the reward ------------------------------------------------------------------------------

def _weights(**kw):
    base = dict(w_pos=1.0, pos_scale=0.1, w_slip=2.0, slip_scale=0.2, w_dir=0.5,
                dir_scale=0.4, w_speed=0.25, speed_ref=2.0, w_du=3.0, lost_e_pos=0.8,
                lost_e_slip=0.7, lost_grace=3.0, lost_penalty=100.0, w_pos_broad=0.5,
                pos_scale_broad=0.5, w_slip_broad=0.25, slip_scale_broad=0.8)
    base.update(kw)
    return dataclasses.replace(CONFIG.reward, **base)


def test_reward_terms_on_hand_made_inputs():
    w = _weights()
    perfect = reward_terms((0.0, 0.0, 0.0), 2.5, (0.0, 0.0), w)
    assert perfect == {"pos": 1.0, "slip": 2.0, "dir": 0.5, "pos_broad": 0.5,
                       "slip_broad": 0.25, "speed": 0.25, "du": -0.0}
    assert reward((0.0, 0.0, 0.0), 2.5, (0.0, 0.0), w) == pytest.approx(4.5)
    # Each error at its scale: its kernel at exp(-1); the sign of an error does not matter.
    t = reward_terms((-0.2, 0.1, 0.4), 1.0, (0.1, -0.2), w)
    assert t["slip"] == pytest.approx(2.0 * math.exp(-1))
    assert t["pos"] == pytest.approx(math.exp(-1))
    assert t["dir"] == pytest.approx(0.5 * math.exp(-1))
    # The broad kernels still answer far from the circle, where the narrow ones are flat.
    far = reward_terms((-1.6, 1.0, 0.0), 1.0, (0.0, 0.0), w)
    assert far["pos"] < 1e-40 and far["pos_broad"] == pytest.approx(0.5 * math.exp(-4))
    assert far["slip"] < 1e-20 and far["slip_broad"] == pytest.approx(0.25 * math.exp(-4))
    assert t["speed"] == pytest.approx(0.25 * 0.5)  # half the reference speed
    assert t["du"] == pytest.approx(-3.0 * (0.01 + 0.04))
    assert reward((-0.2, 0.1, 0.4), 1.0, (0.1, -0.2), w) == pytest.approx(sum(t.values()))
    assert reward_terms((0, 0, 0), -1.0, (0, 0), w)["speed"] == 0.0  # no negative speed
    assert reward_terms((0, 0.3, 0), 2.0, (0, 0), w)["pos"] == pytest.approx(math.exp(-9))


def test_lost_drift():
    w = _weights()
    assert lost((0.69, -0.79, 3.0), w) is None  # e_dir never ends an episode
    assert "e_pos" in lost((0.0, -0.81, 0.0), w)
    assert "e_slip" in lost((-0.71, 0.0, 0.0), w)
    assert lost((math.nan, 0.0, 0.0), w) == "non-finite errors"
    # Right after the target moved to the next circle the sideslip may be far off (the flip).
    assert lost((-2.0, 0.0, 0.0), w, since_switch=1.0) is None
    assert "e_slip" in lost((-2.0, 0.0, 0.0), w, since_switch=3.0)
    # ... and the flip swings the car off the new circle: e_pos is held to the wider limit.
    assert lost((-2.0, 0.9, 0.0), w, since_switch=0.0) is None
    assert "e_pos" in lost((-2.0, w.lost_e_pos_switch + 0.01, 0.0), w, since_switch=0.0)
    assert "e_pos" in lost((0.0, 0.9, 0.0), w, since_switch=3.0)


def test_the_shipped_config_loads_and_its_action_map_is_checked(tmp_path):
    assert CONFIG.sha256 and CONFIG.action.check_limits(0.45, 200.0, "x") is None
    with pytest.raises(ParameterError, match="outside the steering limit"):
        ActionMap(0.2, 0.3, 82.0, 60.0).check_limits(0.45, 200.0, "rl.toml[action]")
    with pytest.raises(ParameterError, match="wheel-speed limits"):
        ActionMap(0.0, 0.3, 82.0, 90.0).check_limits(0.45, 200.0, "rl.toml[action]")
    text = CONFIG_TEXT().replace("w_du = ", "w_dux = ", 1)
    (tmp_path / "rl.toml").write_text(text)
    with pytest.raises(ParameterError, match=r"rl.toml\[reward\]: missing key\(s\) w_du"):
        load_rl_config(tmp_path / "rl.toml")


def CONFIG_TEXT() -> str:
    from mjdrift.rl.config import RL_FILE

    return RL_FILE.read_text()


# --- observation and action ------------------------------------------------------------------

def _obs(beta_ref, r=1.9, beta=-1.0, speed=1.9, errors=(0.01, -0.02, 0.03)):
    return {"reduced": np.array([r, beta, speed]), "errors": np.array(errors),
            "target": np.array([0.0, 1.0, 1.0, beta_ref])}


def test_observation_is_mirrored_for_a_clockwise_target():
    ccw = features(_obs(-1.0), (0.15, 80.0))
    np.testing.assert_allclose(ccw, [1.9, -1.0, 1.9, 0.01, -0.02, 0.03, 0.15, 80.0])
    cw = features(_obs(1.0, r=-1.9, beta=1.0, errors=(-0.01, -0.02, -0.03)), (-0.15, 80.0))
    np.testing.assert_allclose(cw, ccw)


def test_action_map_and_its_inverse():
    c, h = (0.15, 82.0), (0.3, 60.0)
    assert to_command((0.0, 0.0), 1.0, c, h) == (0.15, 82.0)
    assert to_command((1.0, -1.0), 1.0, c, h) == pytest.approx((0.45, 22.0))
    assert to_command((5.0, 5.0), -1.0, c, h) == pytest.approx((-0.45, 142.0))  # clipped
    for f in (1.0, -1.0):
        a = np.array([0.3, -0.7])
        np.testing.assert_allclose(to_action(to_command(a, f, c, h), f, c, h), a)
    with pytest.raises(ValueError, match="not finite"):
        to_command((math.nan, 0.0), 1.0, c, h)


def test_training_environment_steps_with_the_handcrafted_reward():
    from mjdrift.rl.reward import reward as step_reward
    from mjdrift.rl.wrappers import DriftRLEnv

    env = DriftRLEnv("circle", config=CONFIG, seed=3)
    obs, info = env.reset(seed=3)
    assert obs.shape == (len(FEATURES),) and obs.dtype == np.float32
    assert env.observation_space.contains(obs)
    a = np.zeros(2, np.float32)
    before = env._action.copy()
    obs, r, terminated, truncated, info = env.step(a)
    o = info["observation"]
    expected = step_reward(o["errors"], o["reduced"][2], a - before, CONFIG.reward)
    assert r == pytest.approx(expected) and not terminated and not truncated
    np.testing.assert_allclose(obs[-2:], [CONFIG.action.delta_center,
                                          CONFIG.action.omega_center], rtol=1e-6)
    env.close()


# --- the training command --------------------------------------------------------------------

@pytest.mark.parametrize("argv, message", [
    (["nowhere"], "unknown task 'nowhere'"),
    (["circle", "--envs", "0"], "--envs must be between 1 and 64"),
    (["circle", "--timesteps", "0"], "--timesteps must be >= 1"),
    (["circle", "--bogus"], "unrecognized arguments: --bogus"),
    ([], "the following arguments are required: TASK"),
])
def test_train_rl_bad_input_is_one_line_exit_2(capsys, argv, message):
    from mjdrift.cli.train_rl import main

    assert main(argv, prog="train_rl.py") == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and err.startswith("train_rl.py: error:") and message in err


def test_train_rl_resume_without_checkpoint(tmp_path, capsys):
    pytest.importorskip("torch")
    pytest.importorskip("stable_baselines3")
    from mjdrift.cli.train_rl import main

    assert main(["circle", "--resume", "--out", str(tmp_path), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "no checkpoint" in err
