"""evaluate_inertia on the shipped library: real MuJoCo inertia drifts from random states."""

import json
import math

import pytest

from mjdrift.analysis.evaluation import METHODS, evaluate
from mjdrift.primitives.library import load_library


@pytest.fixture(scope="module")
def run():
    real, ideal = load_library(kind="real"), load_library(kind="ideal")
    return evaluate(real, ideal, trials=2, seed=1, table=None)


def test_report_has_every_method(run):
    report, results = run
    assert set(report["methods"]) == set(METHODS)
    assert "error" in report["methods"]["lut_barycenter"]  # no table given: said, not skipped
    for method in ("online_barycenter", "nearest_primitive", "ideal_primitive"):
        row = report["methods"][method]
        assert 0.0 <= row["success_rate"] <= 1.0
        assert math.isfinite(row["mean_terminal_error"]) and row["mean_terminal_error"] >= 0
        assert math.isfinite(row["mean_tracking_rmse"])
        assert len(row["trials"]) == 2 and row["failed_trials"] == 0
    json.dumps(report)  # JSON-ready


def test_every_method_starts_from_the_same_state(run):
    _, results = run
    by_trial = {}
    for res in results:
        by_trial.setdefault(res.trial, []).append(res.start)
    for starts in by_trial.values():
        for s in starts[1:]:
            assert s == pytest.approx(starts[0], abs=1e-12)


def test_report_says_how_the_library_was_calibrated(run):
    report, _ = run
    calibration = report["library_calibration"]
    real = load_library(kind="real")
    assert calibration == real.provenance["calibration"]
    assert calibration["accepted"] == len(real)
