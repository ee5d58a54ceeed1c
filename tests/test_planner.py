"""The planner's decision rules without the simulator: the switching threshold (eps_end, then
the best minimum of a watched revolution), the placed prediction and the measured
displacement."""

import dataclasses
import math

import numpy as np
import pytest

from mjdrift.control.planner import PlannerDriver
from mjdrift.control.tracking import load_tracking_gains
from mjdrift.datadriven.reference import Prediction
from mjdrift.geometry import body_to_world
from mjdrift.params import ParameterError, load_params
from mjdrift.tasks import load_task

WHEEL_RADIUS = 0.05  # m; only the entry and sustained controllers use it


class FixedPrediction:
    """Stands in for a PrimitiveSet: every state predicts the same averaged primitive."""

    def __init__(self, displacement, terminal=(-1.9, 1.0, 1.9)):
        self.displacement = tuple(displacement)
        self.terminal = np.array(terminal)

    def predict(self, direction, state):
        return Prediction(np.ones(1), False, 0.0, 300, self.displacement, self.terminal.copy())


def _planner(displacement=(2.0, -2.0, -3.6), **planner):
    params = load_params()
    params = dataclasses.replace(params, planner=dataclasses.replace(params.planner, **planner))
    return PlannerDriver(load_task("figure8"), params, WHEEL_RADIUS,
                         FixedPrediction(displacement), load_tracking_gains())


def test_threshold_is_eps_end_until_a_revolution_has_been_watched():
    planner = _planner(end_error=1.5, fallback_margin=0.1)
    planner._best_seen = 4.0  # the revolution being watched
    assert planner._threshold() == 1.5
    planner._best_last = 4.0  # a whole revolution watched, its best 4.0
    assert planner._threshold() == pytest.approx(4.4)
    planner._best_last = 1.0  # a good minimum exists: eps_end stays the bar
    assert planner._threshold() == 1.5


def test_displacement_is_measured_in_the_body_frame_of_the_switch():
    planner = _planner()
    start = (1.0, 2.0, math.pi / 2)  # facing +y: body x is world +y
    # The car went 2.4 m forward (world +y) and 2.2 m to its right (world +x).
    assert planner._displacement(start, 1.0 + 2.2, 2.0 + 2.4, -3.5) == pytest.approx(
        [2.4, -2.2, -3.5])


def test_prediction_places_the_primitive_at_the_current_pose():
    planner = _planner(displacement=(2.3, -2.2, -3.5), state_filter=0.0)
    state = np.array([1.0, 1.0, 0.3, 0.5, 1.8, 1.9])  # (x, y, psi, xdot, ydot, psidot)
    _, errors, _ = planner.predicted_error(state)
    xe, ye, _ = body_to_world(state[:3], 2.3, -2.2, -3.5)
    centre = load_task("figure8").circles[1].center
    assert errors[1] == pytest.approx(math.hypot(xe - centre[0], ye - centre[1]) - 1.0)
    assert errors[0] == pytest.approx(0.0)  # terminal beta 1 rad on the clockwise circle


def test_negative_fallback_margin_is_rejected():
    params = load_params()
    bad = dataclasses.replace(params.planner, fallback_margin=-0.1)
    with pytest.raises(ParameterError, match="fallback_margin"):
        bad.validate("planner")


def test_landing_outside_asks_for_more_sideslip_next_time():
    planner = _planner(approach_offset=0.1, approach_gain=0.2, approach_max=0.15)
    planner._learn_offset("ccw_to_cw", 0.2)  # landed 0.2 m outside the next circle
    assert planner._offset["ccw_to_cw"] == pytest.approx(0.14)
    assert planner._offset["cw_to_ccw"] == pytest.approx(0.1)  # the other direction keeps its own
    planner._learn_offset("ccw_to_cw", 0.5)
    assert planner._offset["ccw_to_cw"] == pytest.approx(0.15)  # clipped at approach_max
    planner._learn_offset("ccw_to_cw", -2.0)  # far inside: less sideslip, down to -max
    assert planner._offset["ccw_to_cw"] == pytest.approx(-0.15)


def test_approach_ramps_the_sideslip_reference():
    planner = _planner(approach_offset=0.12, approach_time=1.0)
    planner.mode = "sustained"
    planner._revolutions = 5.0  # dwell done
    circle = planner.task.circles[0]
    # On the circle in steady counter-clockwise drift (beta = -1), errors small: calm.
    beta, speed = -1.0, 1.9
    pos = (circle.center[0] + 1.0, circle.center[1])
    psi = math.pi / 2 - beta
    state = np.array([*pos, psi, 0.0, speed, speed])
    planner._sustained(state, 10.0)
    assert planner._approach_since == 10.0
    planner._sustained(state, 10.5)
    assert abs(planner.sustained.beta_ref) == pytest.approx(1.0 + 0.5 * 0.12)
    assert not planner._armed  # no prediction before the ramp is complete


def test_approach_offset_beyond_its_limit_is_rejected():
    params = load_params()
    bad = dataclasses.replace(params.planner, approach_offset=0.3, approach_max=0.15)
    with pytest.raises(ParameterError, match="approach_offset"):
        bad.validate("planner")


@pytest.mark.parametrize("scale, gain", [("tracking_rate_scale", "k_r"),
                                         ("tracking_speed_scale", "k_V")])
def test_each_tracker_scale_multiplies_only_its_own_gain(scale, gain):
    gains = load_tracking_gains()
    planner = _planner(**{scale: 0.5})
    scaled = planner._tracking_gains
    assert getattr(scaled, gain) == pytest.approx(0.5 * getattr(gains, gain))
    others = {"k_r", "k_V", "k_beta"} - {gain}
    assert all(getattr(scaled, k) == getattr(gains, k) for k in others)
    assert planner.gains == gains  # calibration's law itself is untouched
    assert getattr(load_params().planner, scale) == 1.0  # the shipped libraries' law
    negative = dataclasses.replace(load_params().planner, **{scale: -0.1})
    with pytest.raises(ParameterError, match=scale):
        negative.validate("[planner]")


def _on_circle(bearing, slip_error=0.0, speed=1.9):
    """A steady counter-clockwise drift state (beta -1) on the 8-shape's first circle, the
    car's yaw turned by ``slip_error`` (so |e_slip| is that)."""
    centre = load_task("figure8").circles[0].center
    course = bearing + math.pi / 2
    psi = course + 1.0 + slip_error
    return np.array([centre[0] + math.cos(bearing), centre[1] + math.sin(bearing), psi,
                     speed * math.cos(course), speed * math.sin(course), speed])


def _watch(planner, calm_every, steps=400):
    """Drive the approach around the circle (1.33 revolutions in ``steps``); every step is
    calm except where ``step % 10 >= calm_every``."""
    planner.mode, planner._revolutions = "sustained", 5.0  # dwell done
    for k in range(steps):
        state = _on_circle(2 * math.pi * k / 300, 0.3 if k % 10 >= calm_every else 0.0)
        planner._sustained(state, 10.0 + 0.01 * k)
        assert planner.mode == "sustained"  # end_error unreachable, fallback off: no switch


def test_a_step_that_is_not_calm_does_not_restart_the_watch():
    # One step in ten not calm (pose noise): the state filter and the watched revolution go
    # on, so a revolution is watched and its best becomes the bar.
    planner = _planner(approach_offset=0.0, approach_time=0.0, end_error=0.01, fallback=False)
    _watch(planner, calm_every=9)
    assert planner._armed and planner._reduced_mean is not None
    assert math.isfinite(planner._best_last)


def test_a_revolution_mostly_not_calm_sets_no_bar():
    # Two calm steps in ten: 1.33 revolutions driven, but only one step in ten (from one
    # prediction to the next) watched, about 0.13 revolutions.
    planner = _planner(approach_offset=0.0, approach_time=0.0, end_error=0.01, fallback=False)
    _watch(planner, calm_every=2)
    assert planner._best_last == math.inf
    assert planner._watched == pytest.approx(0.133, abs=0.02)
