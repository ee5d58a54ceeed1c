"""The landing's miss of its prediction learned on the car (mjdrift.control.landing_bias,
[planner] landing_bias_gain): the running mean, its limit, bad settings refused, and the closed
loop on the 8-shape, where the flips do not land where the library predicts."""

import json

import numpy as np
import pytest

from mjdrift.control.landing_bias import LandingBias
from mjdrift.params import ParameterError, load_params


def test_each_direction_learns_its_own_miss_and_the_prediction_moves_with_it():
    bias = LandingBias(gain=0.5, limit=0.3, dir_limit=0.2)
    assert bias.corrected("ccw_to_cw", -0.03) == -0.03
    # The car lands 0.1 m further out than predicted, three times: 0.05, 0.075, 0.0875.
    for _ in range(3):
        predicted = bias.corrected("ccw_to_cw", -0.03)
        bias.learn("ccw_to_cw", predicted, predicted + 0.1 - bias.bias["ccw_to_cw"])
    assert bias.bias["ccw_to_cw"] == pytest.approx(0.0875)
    assert bias.corrected("ccw_to_cw", -0.03) == pytest.approx(0.0575)
    assert bias.bias["cw_to_ccw"] == 0.0


def test_the_heading_miss_is_learned_beside_the_position_miss():
    bias = LandingBias(gain=0.5, limit=0.3, dir_limit=0.2)
    # cw_to_ccw flips land 0.04 rad straighter than predicted: 0.02, then 0.03.
    for _ in range(2):
        predicted = bias.corrected_dir("cw_to_ccw", 0.10)
        bias.learn_dir("cw_to_ccw", predicted, predicted - 0.04 - bias.dir_bias["cw_to_ccw"])
    assert bias.dir_bias["cw_to_ccw"] == pytest.approx(-0.03)
    assert bias.corrected_dir("cw_to_ccw", 0.10) == pytest.approx(0.07)
    assert bias.bias == {"ccw_to_cw": 0.0, "cw_to_ccw": 0.0}
    assert bias.dir_bias["ccw_to_cw"] == 0.0
    bias.learn_dir("ccw_to_cw", 0.0, 5.0)
    assert bias.dir_bias["ccw_to_cw"] == 0.2


def test_the_bias_is_bounded_and_a_zero_gain_never_learns():
    bias = LandingBias(gain=1.0, limit=0.3, dir_limit=0.2)
    bias.learn("cw_to_ccw", 0.0, 5.0)
    assert bias.bias["cw_to_ccw"] == 0.3
    bias.learn("cw_to_ccw", 0.3, -5.0)
    assert bias.bias["cw_to_ccw"] == -0.3
    off = LandingBias(gain=0.0, limit=0.3, dir_limit=0.2)
    off.learn("ccw_to_cw", 0.0, 1.0)
    off.learn_dir("ccw_to_cw", 0.0, 1.0)
    assert off.bias == off.dir_bias == {"ccw_to_cw": 0.0, "cw_to_ccw": 0.0}


@pytest.mark.parametrize("key, value, message", [
    ("landing_bias_gain", 1.5, r"landing_bias_gain"),
    ("landing_bias_gain", -0.1, r"landing_bias_gain"),
    ("landing_bias_max", -0.2, r"landing_bias_max"),
    ("landing_bias_max_dir", -0.1, r"landing_bias_max_dir"),
])
def test_bad_landing_bias_settings_are_refused(key, value, message):
    with pytest.raises(ParameterError, match=message):
        load_params(overlay={"planner": {key: value}})


def _run(tmp_path, name, *extra):
    from mjdrift.cli.run import main as run

    out = tmp_path / name
    assert run(["figure8", "--laps", "4", "--out", str(out), "--quiet", *extra]) == 0
    return json.loads((out / "summary.json").read_text())["transitions"]


def test_the_learned_miss_brings_the_landings_onto_the_next_circle(tmp_path):
    """The nominal car on its library, 4 laps of the 8-shape: without the bias its flips land
    0.08 m from the next circle on average over the last four; with it the planner learns each
    direction's miss and they land 0.02 m from the circle (measured, docs/tuning.md)."""
    on = _run(tmp_path, "on")
    off = _run(tmp_path, "off", "--set", "planner.landing_bias_gain=0")
    assert all("landing_bias" not in t for t in off)
    biases = [t["landing_bias"] for t in on]
    assert biases[:2] == [0.0, 0.0] and min(abs(b) for b in biases[-2:]) > 0.01, biases
    landing = {k: float(np.mean([abs(t["actual"]["e_pos"]) for t in s[-4:]]))
               for k, s in (("on", on), ("off", off))}
    assert landing["on"] < 0.04 < 0.05 < landing["off"], landing
