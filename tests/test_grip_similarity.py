"""The library used on a car of other grip (mjdrift.control.grip, mjdrift.datadriven.similarity,
[planner] grip_similarity): the estimate, the similarity's arithmetic, the prediction and its
reference made with the same ratio, bad settings refused, and the closed loop on a grippier car."""

import json
import math

import numpy as np
import pytest

from mjdrift.control.grip import GripEstimate, target_lateral_acceleration
from mjdrift.datadriven.reference import Prediction
from mjdrift.datadriven.similarity import (
    GripSimilarity,
    car_state,
    library_state,
    prediction_for_car,
    trajectory_for_car,
)
from mjdrift.params import ParameterError, load_params
from mjdrift.primitives.primitive import Primitive

DT = 0.01


def _drift_state(a: float, v: float = 1.9) -> np.ndarray:
    """A full state (x, y, psi, xdot, ydot, psidot) whose V |r| is ``a`` m/s^2."""
    return np.array([0.0, 0.0, 0.0, v * 0.6, v * 0.8, a / v])


def test_the_estimate_is_the_ratio_of_lateral_accelerations_after_the_settling():
    grip = load_params().grip
    a_t = target_lateral_acceleration((-1.9, 1.0, 1.9))
    assert a_t == pytest.approx(3.61)
    est = GripEstimate(grip, a_t, DT)
    t, state = 0.0, _drift_state(1.2 * a_t)
    while t < grip.settle_time - DT:  # the first samples after a gap do not count
        assert est.observe(state, t) == 1.0
        t += DT
    for _ in range(int(10 * grip.time_constant / DT)):
        est.observe(state, t)
        t += DT
    assert est.ratio == pytest.approx(1.2, rel=1e-6)
    # A gap (an inertia drift) starts a new settling: its first samples change nothing.
    t += 2.0
    assert est.observe(_drift_state(0.3 * a_t), t) == pytest.approx(1.2, rel=1e-6)
    # Clipped to [min_ratio, max_ratio].
    far = GripEstimate(grip, a_t, DT, start=5.0)
    assert far.ratio == grip.max_ratio


def test_bad_grip_settings_are_refused():
    with pytest.raises(ParameterError, match="min_ratio"):
        load_params(overlay={"grip": {"min_ratio": 1.5}})
    with pytest.raises(ParameterError, match="time_constant"):
        load_params(overlay={"grip": {"time_constant": 0.0}})
    with pytest.raises(ValueError, match="target lateral acceleration"):
        GripEstimate(load_params().grip, 0.0, DT)


def test_the_similarity_maps_states_predictions_and_trajectories():
    root = math.sqrt(1.21)
    assert library_state((2.2, -1.0, 2.2), root) == pytest.approx((2.0, -1.0, 2.0))
    assert car_state(library_state((2.2, -1.0, 2.2), root), root) == pytest.approx(
        (2.2, -1.0, 2.2))
    pred = Prediction(np.ones(1), False, 0.0, 221, (2.0, -1.5, -3.0), np.array([-1.9, 1.0, 1.9]))
    car = prediction_for_car(pred, root)
    assert car.T == 201 and car.displacement == pred.displacement
    assert car.terminal == pytest.approx([-1.9 * 1.1, 1.0, 1.9 * 1.1])
    assert prediction_for_car(pred, 1.0) is pred
    tau = np.column_stack([np.linspace(0, 1, 221), np.full(221, 0.5), np.ones(221),
                           np.full(221, 80.0), np.full(221, -0.2)])
    out = trajectory_for_car(tau, root)
    assert len(out) == 201  # 2.2 s -> 2.0 s at the control period
    assert out[0] == pytest.approx([0.0, 0.5, 1.1, 88.0, -0.2])
    assert out[-1] == pytest.approx([1.1, 0.5, 1.1, 88.0, -0.2])
    same = trajectory_for_car(tau, 1.0)
    assert np.array_equal(same, tau) and same is not tau


class _Base:
    """A stand-in primitive set: records the states it is asked about."""

    method = "table"

    def __init__(self):
        self.asked = []

    def predict(self, direction, state):
        self.asked.append(tuple(state))
        return Prediction(np.ones(1), False, 0.0, 101, (1.0, 2.0, 3.0),
                          np.array([-1.9, 1.0, 1.9]), query=tuple(state))

    def reference(self, direction, state, prediction=None):
        tau = np.tile([1.9, -1.0, 1.9, 80.0, 0.1], (101, 1))
        return Primitive(direction, "real", DT, tau, 1.0, 2.0, 3.0, (1.9, -1.0, 1.9))


def test_a_reference_is_stretched_with_the_ratio_its_prediction_was_made_for():
    base = _Base()
    look = GripSimilarity(base)
    assert look.predict("ccw_to_cw", (1.9, -1.0, 1.9)).grip == 1.0
    look.set_grip(1.21)
    pred = look.predict("ccw_to_cw", (2.2, -1.0, 2.2))
    assert base.asked[-1] == pytest.approx((2.0, -1.0, 2.0)) and pred.grip == 1.21
    assert pred.T == round(101 / 1.1)
    look.set_grip(1.0)  # the estimate moved after the prediction: its reference does not
    ref = look.reference("ccw_to_cw", (2.2, -1.0, 2.2), pred)
    assert len(ref.tau) == 1 + round(100 / 1.1) and ref.tau[0, 0] == pytest.approx(1.9 * 1.1)
    plain = look.reference("ccw_to_cw", (1.9, -1.0, 1.9))
    assert len(plain.tau) == 101 and look.method == "table"  # the rest is the base's


def _run(tmp_path, name, *extra):
    from mjdrift.cli.run import main as run

    out = tmp_path / name
    code = run(["figure8", "--laps", "3", "--friction-scale", "1.05", "--out", str(out),
                "--quiet", *extra])
    assert code == 0
    return json.loads((out / "summary.json").read_text())


def test_a_grippier_car_lands_on_the_next_circle_through_the_similarity(tmp_path):
    """A car with 5 % more grip than the nominal library's, 3 laps of the 8-shape: with the
    similarity its flips land 0.05 m from the next circle on average, without it 0.2 m out
    (the counter-clockwise-bound flips too slow for the grip; measured, docs/results.md)."""
    on = _run(tmp_path, "on")
    off = _run(tmp_path, "off", "--set", "planner.grip_similarity=false")
    ratios = [t["grip_ratio"] for t in on["transitions"]]
    assert all(abs(g - 1.05) < 0.03 for g in ratios), ratios
    assert all("grip_ratio" not in t for t in off["transitions"])
    landing = {k: float(np.mean([abs(t["actual"]["e_pos"]) for t in s["transitions"]]))
               for k, s in (("on", on), ("off", off))}
    assert landing["on"] < 0.10 < landing["off"], landing
