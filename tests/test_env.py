"""The dm_control environment, its gymnasium view and the one run API: dm_env conformance on
every built-in task, gymnasium's env checker on every id, a random-action episode that ends
with a reason, a user's own controller through mjdrift.run."""

import math
import unittest

import gymnasium
import numpy as np
import pytest
from dm_env import test_utils
from gymnasium.utils.env_checker import check_env

import mjdrift
from mjdrift.control.sustained import SustainedDriftController
from mjdrift.sim.car import StartState
from mjdrift.sim.env import DriftTask
from mjdrift.sim.gym import OBSERVATION, flatten
from mjdrift.sim.physics import CarPhysics
from mjdrift.sim.recorder import STATE_SIZE, Recorder

TASKS = ("circle", "figure8", "three_circle", "olympic_rings")


class _Conformance(test_utils.EnvironmentTestMixin):
    task_name = "circle"

    def make_object_under_test(self):
        # A short time limit: the action sequence below reaches the end of an episode.
        return mjdrift.load(self.task_name, time_limit=0.2, seed=3, noise=True)

    def make_action_sequence(self):
        rng = np.random.default_rng(0)
        spec = self.environment.action_spec()
        for _ in range(45):
            yield rng.uniform(spec.minimum, spec.maximum)


def _conformance_case(name):
    return type(f"TestConformance_{name}", (_Conformance, unittest.TestCase),
                {"task_name": name})


for _name in TASKS:
    globals()[f"TestConformance_{_name}"] = _conformance_case(_name)


def test_specs_name_units_and_limits():
    env = mjdrift.load("figure8")
    spec = env.action_spec()
    params = env.task.params
    assert spec.shape == (2,)
    assert list(spec.minimum) == [-params.steering.max_angle, 0.0]
    assert list(spec.maximum) == [params.steering.max_angle, params.drive.omega_max]
    obs = env.reset().observation
    assert set(obs) == {name for name, _ in OBSERVATION}
    assert obs["target"].tolist() == [0.0, 1.0, 1.0, -1.0]  # ccw first circle, beta_ref < 0
    assert env.control_timestep() == pytest.approx(params.sim.control_dt)
    assert isinstance(env.physics, CarPhysics)


def test_observation_is_the_estimate_under_noise_and_the_log_the_truth():
    env = mjdrift.load("circle", start="drift", noise=True, seed=1)
    task: DriftTask = env.task
    task.recorder = Recorder(task.task)
    ts = env.reset()
    for _ in range(20):
        ts = env.step([0.1, 100.0])
    true = task.sensor.true
    assert not np.allclose(ts.observation["state"][:2], true[:2], atol=1e-6)
    assert np.allclose(ts.observation["state"][:2], true[:2], atol=0.05)
    log = task.recorder.log()
    assert np.array_equal(np.array(task.recorder.record.states[-STATE_SIZE:][:2]),
                          [log["x"][-1], log["y"][-1]])


def test_random_actions_end_with_a_clear_reason():
    env = mjdrift.load("figure8", time_limit=2.0)
    rng = np.random.default_rng(5)
    spec = env.action_spec()
    ts = env.reset()
    steps = 0
    while not ts.last():
        ts = env.step(rng.uniform(spec.minimum, spec.maximum))
        steps += 1
    assert steps == 201  # 2 s at 10 ms, the step after the last sample ends it
    assert "time limit 2 s" in env.task.failure
    assert ts.discount == 1.0  # truncated, not a terminal state


def test_a_non_finite_action_ends_the_episode_as_failed():
    env = mjdrift.load("circle")
    env.reset()
    ts = env.step([math.nan, 10.0])
    assert ts.last() and ts.discount == 0.0
    assert "non-finite" in env.task.failure


def test_drift_start_is_a_settled_sustained_drift_on_circle_0():
    env = mjdrift.load("figure8", start="drift")
    obs = env.reset().observation
    e_slip, e_pos, e_dir = obs["errors"]
    settle = env.task.params.settle
    assert abs(e_slip) <= settle.e_slip and abs(e_pos) <= settle.e_pos
    assert abs(e_dir) <= settle.e_dir
    assert obs["reduced"][1] < 0 and obs["target_index"] == 0  # ccw drift, beta < 0
    again = env.reset().observation  # cached: the same state every episode
    assert np.array_equal(again["state"], obs["state"])


def test_a_task_records_only_with_a_recorder():
    env = mjdrift.load("circle")
    task: DriftTask = env.task
    assert task.recorder is None  # load without laps: nothing to count, nothing kept
    env.reset()
    env.step([0.0, 10.0])
    task.recorder = Recorder(task.task)
    env.reset()
    for _ in range(3):
        env.step([0.0, 10.0])
    assert len(task.recorder.record.times) == 3
    assert task.recorder.log()["t"].tolist() == task.recorder.record.times
    assert mjdrift.load("circle", laps=2).task.recorder is not None  # laps are counted


def test_the_simulation_alone_has_no_drift_start():
    from mjdrift.sim.env import make_environment

    with pytest.raises(ValueError, match="drift start"):
        make_environment("circle", start="drift")


def test_explicit_start_state():
    env = mjdrift.load("circle", start=StartState((0.5, -0.2, 1.0), (0.3, 0.4, 0.0)))
    state = env.reset().observation["state"]
    assert state[:3] == pytest.approx([0.5, -0.2, 1.0], abs=1e-9)
    assert state[3:5] == pytest.approx([0.3, 0.4], abs=1e-9)


def test_bad_load_arguments_are_named():
    with pytest.raises(ValueError, match="start must be one of"):
        mjdrift.load("circle", start="flying")
    with pytest.raises(ValueError, match="time_limit"):
        mjdrift.load("circle", time_limit=-1.0)
    with pytest.raises(ValueError, match="friction scale"):
        mjdrift.load("circle", friction_scale=0.0)


class HoldTheDrift:
    """A user's controller, written against the public API only."""

    def reset(self, env):
        task = env.task
        self.controller = SustainedDriftController(task.params, task.task.circles[0],
                                                   task.task.beta_ref, env.physics.wheel_radius)
        self.controller.reset(alat=task.params.tyre.friction * task.params.sim.gravity)

    def __call__(self, timestep):
        return self.controller(timestep.observation["state"])


def test_a_user_controller_gets_the_same_metrics(tmp_path):
    env = mjdrift.load("circle", start="drift")
    episode = mjdrift.run(env, HoldTheDrift(), laps=2)
    summary = episode.summary
    assert summary.bounded and summary.failure is None
    assert summary.laps_completed == 2
    assert summary.settled["max_abs_e_pos"] < 0.1
    assert summary.config["controller"] == "HoldTheDrift"
    written = {p.name for p in episode.save(tmp_path)}
    assert {"summary.json", "log.csv", "log.npz", "log.columns.json", "path.png",
            "errors.png"} <= written
    header = (tmp_path / "log.csv").read_text().splitlines()[0]
    assert header.split(",")[:3] == ["t", "x", "y"]  # no comment line before the header
    npz = np.load(tmp_path / "log.npz")
    assert np.array_equal(npz["e_pos"], episode.log["e_pos"])


def test_a_controller_that_raises_ends_the_run_with_its_reason():
    def broken(timestep):
        raise ZeroDivisionError("oops")

    episode = mjdrift.run(mjdrift.load("circle"), broken, laps=1)
    assert not episode.summary.bounded
    assert episode.summary.failure == "controller raised ZeroDivisionError: oops"


@pytest.mark.parametrize("env_id", sorted(mjdrift.GYM_IDS))
def test_gymnasium_ids_pass_the_env_checker(env_id):
    env = gymnasium.make(env_id, time_limit=1.0)
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=0)
    assert obs.shape == env.observation_space.shape
    assert np.array_equal(obs, flatten(info["observation"]))
    terminated = truncated = False
    while not (terminated or truncated):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert np.isfinite(reward)
    assert truncated and "time limit" in info["failure"]
    env.close()


def test_gymnasium_seed_reproduces_the_noise():
    env = gymnasium.make("mjdrift/Circle-v0", noise=True, start="drift")
    first = [env.reset(seed=7)[0]] + [env.step([0.1, 100.0])[0] for _ in range(5)]
    second = [env.reset(seed=7)[0]] + [env.step([0.1, 100.0])[0] for _ in range(5)]
    assert all(np.array_equal(a, b) for a, b in zip(first, second, strict=True))


def test_physics_named_reads_agree_with_dm_control_indexing():
    env = mjdrift.load("circle", start="drift")
    env.reset()
    physics = env.physics
    from mjdrift.sim.physics import STEER_JOINTS, WHEEL_JOINTS

    assert np.array_equal(physics.wheel_speeds(), physics.named.data.qvel[list(WHEEL_JOINTS)])
    assert np.array_equal(physics.steer_angles(), physics.named.data.qpos[list(STEER_JOINTS)])
    x, y, psi, xdot, ydot, psidot = physics.full_state()
    assert physics.pose().tolist() == [x, y, psi]
    assert physics.planar_velocity().tolist() == [xdot, ydot, psidot]
    r, beta, speed = physics.reduced_state()
    assert r == psidot and speed == pytest.approx(math.hypot(xdot, ydot))
    assert beta == pytest.approx(-1.0, abs=0.1)  # the counter-clockwise drift of the start
