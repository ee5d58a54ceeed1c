"""The delay predictor (mjdrift.control.delay): the kinematic advance, the identity at zero
horizon, the command buffer and the actuator estimate, the bicycle advance, and the setting
that plugs it into the drivers."""

import math
from types import SimpleNamespace

import numpy as np
import pytest

from mjdrift.control.delay import DelayPredictor, kinematic_advance
from mjdrift.design.bicycle import load_bicycle
from mjdrift.params import ParameterError, load_params
from mjdrift.sim.physics import Perturbation


def test_kinematic_advance_straight_line():
    state = [1.0, 2.0, 0.3, 2.0 * math.cos(0.3), 2.0 * math.sin(0.3), 0.0]
    out = kinematic_advance(state, 0.05)
    assert out[0] == pytest.approx(1.0 + 0.1 * math.cos(0.3))
    assert out[1] == pytest.approx(2.0 + 0.1 * math.sin(0.3))
    assert out[2:] == pytest.approx(state[2:])


def test_kinematic_advance_stays_on_the_circle_of_a_steady_drift():
    # A steady drift: centre at the origin, radius 1, yaw rate 2, sideslip 0.8 (the velocity
    # tangent to the circle, the body turned 0.8 rad into it).
    r, R, beta, h = 2.0, 1.0, 0.8, 0.04
    theta = 0.4  # bearing of the car from the centre
    heading = theta + math.pi / 2  # direction of travel (ccw)
    state = [R * math.cos(theta), R * math.sin(theta), heading - beta,
             R * r * math.cos(heading), R * r * math.sin(heading), r]
    out = kinematic_advance(state, h)
    theta1 = theta + r * h
    assert out[0] == pytest.approx(R * math.cos(theta1), abs=1e-12)
    assert out[1] == pytest.approx(R * math.sin(theta1), abs=1e-12)
    assert out[2] == pytest.approx(state[2] + r * h)
    assert out[3] == pytest.approx(-R * r * math.sin(theta1))
    assert out[4] == pytest.approx(R * r * math.cos(theta1))
    # tiny yaw rate: the series branch agrees with the closed form
    slow = [0.0, 0.0, 0.2, 1.0, 0.5, 1e-12]
    assert kinematic_advance(slow, h)[:2] == pytest.approx([h * 1.0, h * 0.5], abs=1e-12)


def test_zero_horizon_is_the_identity():
    state = np.array([0.5, -1.0, 2.0, 1.5, -0.7, 3.0])
    for bicycle in (None, load_bicycle()):
        predictor = DelayPredictor((0.01, 0.01), 0.01, 0.0, (0.2, 80.0), bicycle=bicycle)
        assert predictor.steps == 0
        assert np.array_equal(predictor.predict(state), state)
    assert np.array_equal(kinematic_advance(state, 0.0), state)


def test_command_buffer_and_actuator_estimate():
    predictor = DelayPredictor((0.03, 0.02), 0.01, 0.02, (0.0, 10.0),
                               time_constants=(0.0, 0.05))
    assert predictor.steps == 2 and predictor.delay_steps == (3, 2)
    for k in range(1, 4):
        predictor.push((0.1 * k, 10.0 + k))
    # steering (3 steps): the three commands sent, oldest first, over the 2-step horizon
    assert predictor.pending(0) == pytest.approx([0.1, 0.2])
    # drive (2 steps): the last two sent
    assert predictor.pending(1) == pytest.approx([12.0, 13.0])
    # no lag on the steering: its estimate is the command that arrived at the last push
    # (sent 3 steps before it: the initial one); the drive lags behind the 11 that arrived
    assert predictor.actuators[0] == pytest.approx(0.0)
    decay = math.exp(-0.01 / 0.05)
    assert predictor.actuators[1] == pytest.approx(11.0 + (10.0 - 11.0) * decay)
    predictor.push((0.4, 14.0))
    assert predictor.actuators[0] == pytest.approx(0.1)


def test_bicycle_advance_is_close_to_kinematic_over_a_short_horizon():
    predictor = DelayPredictor((0.04, 0.04), 0.01, 0.03, (0.1, 60.0), bicycle=load_bicycle(),
                               time_constants=(0.03, 0.05))
    state = np.array([0.0, 0.0, 0.0, 2.0, 0.0, 0.0])
    out = predictor.predict(state)
    assert np.all(np.isfinite(out))
    assert out[0] == pytest.approx(0.06, abs=0.01)  # about 2 m/s over 30 ms
    assert abs(out[1]) < 0.01


def test_for_environment_takes_the_physics_delay(params):
    env = SimpleNamespace(physics=SimpleNamespace(perturbation=Perturbation(delay=0.04)))
    predictor = DelayPredictor.for_environment(env, params)
    assert predictor.delay_steps == (4, 4)
    assert predictor.horizon == pytest.approx(0.04 - params.delay_compensation.tuned_delay)
    nominal = DelayPredictor.for_environment(
        SimpleNamespace(physics=SimpleNamespace(perturbation=Perturbation())), params)
    assert nominal.steps == round((params.steering.delay
                                   - params.delay_compensation.tuned_delay) / 0.01)


def test_setting_is_validated():
    p = load_params(overlay={"delay_compensation": {"enabled": True}})
    assert p.delay_compensation.enabled
    with pytest.raises(ParameterError, match="tuned_delay"):
        load_params(overlay={"delay_compensation": {"tuned_delay": -0.01}})


def test_closed_loop_at_40_ms_lands_near_the_circles():
    # 8-shape, 2 laps (4 flips) at 40 ms: measured 0.22-0.29 m per landing without the
    # prediction, 0.01-0.06 m with the bicycle one (20 laps: mean 0.19 -> 0.03 m).
    from mjdrift.analysis.runner import run_episode
    from mjdrift.tasks import load_task

    params = load_params(overlay={"delay_compensation": {"enabled": True, "bicycle": True}})
    summary = run_episode(load_task("figure8"), 2, params=params,
                          perturbation=Perturbation(delay=0.04)).summary
    assert summary["failure"] is None and summary["bounded"]
    assert summary["transitions_succeeded"] == len(summary["transitions"]) >= 3
    assert summary["landing"]["mean_e_pos"] <= 0.08, summary["landing"]
