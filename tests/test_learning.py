"""Feedforward learning by rollouts (mjdrift.primitives.learning): the basis, the corrections,
the Levenberg-Marquardt fit on a known plant, and what it refuses."""

import numpy as np
import pytest

from mjdrift.params import ParameterError
from mjdrift.primitives.learning import (
    LearningConfig,
    corrected_reference,
    hat_basis,
    learn_feedforward,
)
from mjdrift.primitives.primitive import Primitive

CONFIG = LearningConfig(iterations=5, bases=4, probe_omega=5.0, probe_delta=0.03, damping=0.01,
                        gap_scale=0.15, speed_scale=0.2)


def _reference(samples: int = 50) -> Primitive:
    tau = np.zeros((samples, 5))
    tau[:, 2] = 1.9
    tau[:, 3] = 80.0  # rad/s
    tau[:, 4] = 0.2  # rad
    return Primitive(direction="ccw_to_cw", kind="ideal", dt=0.01, tau=tau, dx_b=1.0, dy_b=0.0,
                     dpsi=0.0, grid_point=(1.9, -1.0, 1.9))


def test_hat_basis_is_a_partition_of_unity_peaking_at_the_ends():
    basis = hat_basis(31, 4)
    assert basis.shape == (31, 4)
    assert np.allclose(basis.sum(axis=1), 1.0)
    assert basis[0, 0] == 1.0 and basis[-1, -1] == 1.0
    assert basis[15, 0] == 0.0  # local support
    with pytest.raises(ValueError):
        hat_basis(1, 4)


def test_corrections_add_to_the_feedforward_and_respect_the_actuator_limits():
    ref = _reference()
    basis = hat_basis(ref.T, 4)
    weights = np.array([10.0, 10.0, 10.0, 10.0, 0.5, 0.5, 0.5, 0.5])
    out = corrected_reference(ref, weights, basis, omega_max=85.0, max_angle=0.45)
    assert np.allclose(out.tau[:, 3], 85.0)  # 80 + 10 clipped at omega_max
    assert np.allclose(out.tau[:, 4], 0.45)  # 0.2 + 0.5 clipped at the lock
    assert np.array_equal(out.tau[:, :3], ref.tau[:, :3])
    assert np.array_equal(ref.tau[:, 3], np.full(ref.T, 80.0))  # the reference is untouched


def _plant(target_weights: np.ndarray):
    """A known smooth plant of the feedforward: the residual is a fixed linear map of how far
    the corrected inputs are from the ones that make it vanish."""
    ref = _reference()
    basis = hat_basis(ref.T, 4)
    wanted = corrected_reference(ref, target_weights, basis, 200.0, 0.45)
    rng = np.random.default_rng(3)
    mix = rng.standard_normal((5, 2 * basis.shape[0]))
    calls = []

    def evaluate(reference: Primitive):
        calls.append(1)
        diff = np.concatenate([reference.tau[:, 3] - wanted.tau[:, 3],
                               (reference.tau[:, 4] - wanted.tau[:, 4]) * 100.0])
        return mix @ diff / ref.T, reference

    return ref, evaluate, calls


def test_learning_drives_the_residual_of_a_known_plant_down_and_counts_its_rollouts():
    target = np.array([6.0, -4.0, 3.0, 8.0, 0.02, -0.03, 0.01, 0.04])
    ref, evaluate, calls = _plant(target)
    start, _ = evaluate(ref)
    calls.clear()
    learned = learn_feedforward(ref, evaluate, CONFIG, 200.0, 0.45)
    assert learned.improved
    assert learned.objective < 0.05 * np.linalg.norm(start)
    assert learned.start_objective == pytest.approx(np.linalg.norm(start))
    assert learned.rollouts == len(calls)
    assert learned.rollouts <= 1 + CONFIG.count * (2 * 4 + 3)
    # the kept reference is the one whose rollout was measured
    again, _ = evaluate(learned.reference)
    assert np.allclose(again, learned.residual)
    objectives = [step.objective for step in learned.history]
    assert objectives == sorted(objectives, reverse=True)


def test_learning_never_returns_worse_than_it_started():
    ref = _reference()

    def evaluate(reference: Primitive):  # any correction makes it worse
        d = reference.tau[:, 3:] - ref.tau[:, 3:]
        return np.array([1.0 + float(np.abs(d).sum())]), reference

    learned = learn_feedforward(ref, evaluate, CONFIG, 200.0, 0.45,
                                start=(np.array([1.0]), ref))
    assert not learned.improved
    assert learned.objective == 1.0 and learned.reference is ref


def test_failed_rollouts_are_not_learned_from():
    ref = _reference()
    learned = learn_feedforward(ref, lambda r: (np.array([np.nan]), None), CONFIG, 200.0, 0.45)
    assert not learned.improved and learned.rollouts == 1


@pytest.mark.parametrize("field, value, message", [
    ("iterations", 2.5, "iterations"), ("iterations", 11, "iterations"), ("bases", 1, "bases"),
    ("probe_omega", 0.0, "probe_omega"), ("gap_scale", -1.0, "gap_scale"),
    ("damping", -0.1, "damping"),
])
def test_bad_learning_settings_are_refused_by_name(field, value, message):
    import dataclasses

    with pytest.raises(ParameterError, match=message):
        dataclasses.replace(CONFIG, **{field: value}).validate("[learning]")


# --- closed loop: step 4b on the MuJoCo car ----------------------------------------------------

def test_calibration_learns_a_shipped_flip_onto_the_next_circle(params):
    """The shipped library's optimum at (1.9, -1.0, 1.9): tracked and iterated it lands about
    0.5 m outside the next circle; learning brings it within the acceptance bound."""
    from mjdrift.primitives.calibration import calibrate_primitive, load_calibration_config
    from mjdrift.primitives.library import load_library

    ideal = next(p for p in load_library(None, "ideal").primitives("ccw_to_cw")
                 if np.allclose(p.grid_point, (1.9, -1.0, 1.9)))
    config = load_calibration_config()
    res = calibrate_primitive(ideal, params, config)
    learning = res.info["learning"]
    assert learning["enabled"] and learning["improved"]
    assert learning["objective"] < 0.5 * learning["objective_start"]
    # 2 bases + 3 per step, and a probe that failed is taken on the other side
    assert learning["rollouts"] <= config.learning.count * (4 * config.learning.bases + 3)
    assert res.accepted, res.reason
    gap = res.info["landing_gap"]
    assert abs(gap) <= config.acceptance.landing_gap_max
    # what learning started from: the kept rollout's gap, first element of its residual
    start_gap = learning["residual_start"][0] * config.learning.gap_scale
    assert start_gap > 0.3
    assert abs(gap) <= abs(start_gap)
    assert res.real.landing_gap(1.0) == pytest.approx(gap)


def test_a_start_refused_for_its_speed_is_recorded_as_json_null():
    """Calibration's residual of a rollout that loses its speed is infinite; its record goes
    into the primitive file and the build state, which are strict JSON."""
    import json
    from types import SimpleNamespace

    from mjdrift.primitives.calibration import _learning_info

    ref = _reference()
    learned = learn_feedforward(ref, lambda r: (np.full(3, np.inf), None), CONFIG, 200.0, 0.45)
    assert learned.start_objective == np.inf
    record = _learning_info(SimpleNamespace(config=SimpleNamespace(learning=CONFIG)), learned)
    assert record["objective_start"] is None and record["residual_start"] == [None] * 3
    json.dumps(record, allow_nan=False)
