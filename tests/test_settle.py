"""The settle monitor: errors inside the thresholds for the hold time; its float path is the
numpy formulation of the errors and of their low-pass filter, bit for bit."""

import math

import numpy as np
import pytest

from mjdrift.control.settle import SettleMonitor
from mjdrift.geometry import Circle, drift_errors, wrap_angle
from mjdrift.params import SettleParams

CIRCLE = Circle((0.5, -1.0), 1.0, "ccw")
THRESHOLDS = SettleParams(e_pos=0.1, e_slip=0.1, e_dir=0.2, hold=0.05)
DT = 0.01


def _reference_errors(states, filter_tau):
    """The filtered errors as numpy 3-vectors (the formulation the monitor replaces)."""
    out, errors = [], None
    for x, y, psi, xdot, ydot, _ in states:
        beta = wrap_angle(math.atan2(ydot, xdot) - psi)
        new = np.array(drift_errors(x, y, psi, beta, CIRCLE, -1.0))
        if errors is None or filter_tau <= 0:
            errors = new
        else:
            step = new - errors
            step[2] = wrap_angle(step[2])
            errors = errors + min(1.0, DT / filter_tau) * step
            errors[2] = wrap_angle(errors[2])
        out.append(errors)
    return np.array(out)


def _drift_states(n=300, seed=0):
    """Noisy states around a counter-clockwise drift on CIRCLE (errors cross the thresholds
    and e_dir wraps now and then)."""
    rng = np.random.default_rng(seed)
    bearing = np.cumsum(np.full(n, 0.02))
    r = 1.0 + rng.normal(scale=0.1, size=n)
    x, y = 0.5 + r * np.cos(bearing), -1.0 + r * np.sin(bearing)
    heading = bearing + math.pi / 2 + rng.normal(scale=1.2, size=n)  # velocity direction
    psi = heading + 1.0 + rng.normal(scale=0.1, size=n)
    speed = 1.9
    return np.column_stack([x, y, psi, speed * np.cos(heading), speed * np.sin(heading),
                            np.full(n, 1.9)])


@pytest.mark.parametrize("filter_tau", [0.0, 0.05, 0.2])
def test_errors_are_the_numpy_formulation_bit_for_bit(filter_tau):
    states = _drift_states()
    monitor = SettleMonitor(CIRCLE, -1.0, THRESHOLDS, DT, filter_tau)
    assert monitor.errors is None
    got = []
    for k, state in enumerate(states):
        monitor.update(state, k * DT)
        assert isinstance(monitor.errors, np.ndarray)
        got.append(monitor.errors)
    assert np.array_equal(np.array(got), _reference_errors(states, filter_tau))


def test_settles_after_the_hold_time_inside_the_thresholds():
    on_circle = np.array([1.5, -1.0, math.pi / 2 + 1.0, 0.0, 1.9, 1.9])  # beta = -1, tangent
    far = on_circle + [0.5, 0.0, 0.0, 0.0, 0.0, 0.0]
    monitor = SettleMonitor(CIRCLE, -1.0, THRESHOLDS, DT)
    assert not monitor.update(far, 0.0)
    assert not monitor.update(on_circle, 0.01)
    assert not monitor.update(on_circle, 0.05)
    assert monitor.update(on_circle, 0.06)  # inside since 0.01 s, for the 0.05 s hold
    assert monitor.update(far, 0.07)  # settled stays settled


def test_reference_of_the_wrong_sign_is_refused():
    with pytest.raises(ValueError, match="wrong sign"):
        SettleMonitor(CIRCLE, 1.0, THRESHOLDS, DT)
