"""scripts/contact_chatter.py: the tyres' load chatter in a held drift, step by step."""

import importlib.util
from pathlib import Path

import numpy as np

SCRIPT = Path(__file__).resolve().parent.parent / "scripts" / "contact_chatter.py"


def _script():
    spec = importlib.util.spec_from_file_location("contact_chatter", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_a_held_drift_logs_every_physics_step_and_the_car_carries_its_weight():
    """20 s of the identification's drift: 10 s of 1 kHz loads on four tyres whose mean adds
    up to the car's weight (the chatter moves load in time, not away), the drift held."""
    from mjdrift.design.identification import vehicle_constants

    weight = vehicle_constants().mass * vehicle_constants().gravity
    fz, state, inputs = _script().held_drift_loads(1.0, 1.0, "cw")
    assert fz.shape[1] == 4 and len(fz) >= 9000
    assert np.all(fz >= 0.0)
    assert abs(fz.mean(axis=0).sum() - weight) < 0.05 * weight
    assert abs(state[:, 1].mean() - 1.0) < 0.05 and abs(state[:, 0].mean() + 1.9) < 0.1


def test_out_of_map_drifts_are_refused_in_one_line(capsys):
    assert _script().main(["--beta", "2.5"]) == 2
    err = capsys.readouterr().err
    assert "--beta must be in [0.3, 1.5] rad" in err and "Traceback" not in err
