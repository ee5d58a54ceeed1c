"""Primitive tracking law (mjdrift.control.tracking): the law itself, and its gain signs in
MuJoCo on a reference the car is known to be able to follow (a recorded manoeuvre)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from mjdrift.control.sustained import SustainedDriftController
from mjdrift.control.tracking import PrimitiveTracker, TrackingGains, load_tracking_gains
from mjdrift.geometry import Circle
from mjdrift.params import ParameterError
from mjdrift.primitives.primitive import Primitive
from mjdrift.sim.simulator import Simulator, reduced_from_full

SCALE = np.array([0.4, 0.3, 0.4])  # rad/s, rad, m/s: one grid step of the primitive grid


@pytest.fixture(scope="module")
def gains():
    return load_tracking_gains()


def _primitive(tau, direction="ccw_to_cw") -> Primitive:
    tau = np.asarray(tau, float)
    return Primitive(direction, "ideal", 0.01, tau, 0.0, 0.0, 0.0, tuple(tau[0, :3]))


def _state(r, beta, v, psi=0.3):
    """Full state (x, y, psi, xdot, ydot, psidot) with the given reduced state."""
    return np.array([0.0, 0.0, psi, v * math.cos(psi + beta), v * math.sin(psi + beta), r])


# --- the law ------------------------------------------------------------------------------

def test_gains_file_loads_with_sensible_signs(gains):
    assert gains.k_V >= 0 and gains.k_beta > 0 and gains.k_r > 0
    assert 0 <= gains.feedforward_advance <= 0.5


def test_bad_gains_file_is_refused(tmp_path):
    bad = tmp_path / "calibration.toml"
    bad.write_text("schema_version = 1\n[tracking]\nk_V = 1\nk_beta = 1\nk_r = 'x'\n"
                   "feedforward_advance = 0\n")
    with pytest.raises(ParameterError, match="k_r"):
        load_tracking_gains(bad)


def test_law_feedforward_plus_feedback(params):
    g = TrackingGains(k_V=20.0, k_beta=100.0, k_r=0.5, feedforward_advance=0.0)
    ref = _primitive(np.tile([1.9, -1.0, 1.9, 80.0, 0.1], (5, 1)))
    tracker = PrimitiveTracker(params, g, ref)
    delta, omega = tracker(_state(2.1, -1.1, 2.0), 0)
    assert omega == pytest.approx(80.0 - 20.0 * 0.1 - 100.0 * 0.1)
    assert delta == pytest.approx(0.1 - 0.5 * 0.2)
    s = tracker.status
    assert (s.e_r, s.e_beta, s.e_V) == pytest.approx((0.2, 0.1, 0.1))
    assert not (s.delta_saturated or s.omega_saturated)


def test_yaw_feedback_steers_a_car_that_turns_too_little(params):
    """r_bar = 2 rad/s: after 0.1 s the reference has turned 0.2 rad; a car that has not
    turned at all (but has the reference's yaw rate now) steers 0.2 k_psi more into the turn.
    Without yaw_gain the command is the plain law."""
    g = TrackingGains(k_V=20.0, k_beta=100.0, k_r=0.5, feedforward_advance=0.0)
    ref = _primitive(np.tile([2.0, -1.0, 1.9, 80.0, 0.1], (20, 1)))
    with_yaw, plain = PrimitiveTracker(params, g, ref, 0.8), PrimitiveTracker(params, g, ref)
    for k in range(11):
        d_yaw, _ = with_yaw(_state(2.0, -1.0, 1.9, psi=0.3), k)
        d_plain, _ = plain(_state(2.0, -1.0, 1.9, psi=0.3), k)
    assert d_plain == pytest.approx(0.1)
    assert d_yaw == pytest.approx(0.1 + 0.8 * 0.2)
    # Turning with the reference: no correction.
    exact = PrimitiveTracker(params, g, ref, 0.8)
    for k in range(11):
        d, _ = exact(_state(2.0, -1.0, 1.9, psi=0.3 + 0.02 * k), k)
    assert d == pytest.approx(0.1)
    with pytest.raises(ValueError, match="yaw_gain"):
        PrimitiveTracker(params, g, ref, -1.0)


def test_error_filter_low_passes_the_feedback_errors(params):
    """A yaw-rate excess of 0.2 rad/s from the second sample on: unfiltered, the law answers
    at once; with a 0.03 s filter at dt 0.01 s a quarter of the remaining error enters per
    step, and the answer converges to the unfiltered one. The feedforward is not filtered."""
    g = TrackingGains(k_V=20.0, k_beta=100.0, k_r=0.5, feedforward_advance=0.0)
    ref = _primitive(np.tile([2.0, -1.0, 1.9, 80.0, 0.1], (60, 1)))
    plain, filtered = PrimitiveTracker(params, g, ref), PrimitiveTracker(params, g, ref,
                                                                         error_filter=0.03)
    assert plain(_state(2.0, -1.0, 1.9), 0) == filtered(_state(2.0, -1.0, 1.9), 0)
    deltas = [filtered(_state(2.2, -1.0, 1.9), k)[0] for k in range(1, 50)]
    assert plain(_state(2.2, -1.0, 1.9), 1)[0] == pytest.approx(0.1 - 0.5 * 0.2)
    assert deltas[0] == pytest.approx(0.1 - 0.5 * 0.25 * 0.2)
    assert deltas[1] == pytest.approx(0.1 - 0.5 * (1 - 0.75 ** 2) * 0.2)
    assert deltas[-1] == pytest.approx(0.1 - 0.5 * 0.2, abs=1e-6)
    assert filtered.status.e_r == pytest.approx(0.2, abs=1e-6)  # the error the law used
    for bad in (-0.01, float("nan")):
        with pytest.raises(ValueError, match="error_filter"):
            PrimitiveTracker(params, g, ref, error_filter=bad)


def test_commands_clip_to_actuator_limits(params):
    g = TrackingGains(k_V=20.0, k_beta=100.0, k_r=0.5, feedforward_advance=0.0)
    ref = _primitive(np.tile([1.9, -1.0, 1.9, 80.0, 0.1], (5, 1)))
    tracker = PrimitiveTracker(params, g, ref)
    delta, omega = tracker(_state(4.0, -1.8, 3.0), 0)  # far too much of everything
    assert omega == 0.0 and delta == -params.steering.max_angle
    assert tracker.status.omega_saturated and tracker.status.delta_saturated
    delta, omega = tracker(_state(-2.0, 0.0, 0.1), 1)
    assert omega == params.drive.omega_max and delta == params.steering.max_angle


def test_feedforward_advance_and_done(params):
    tau = np.zeros((4, 5))
    tau[:, 2] = 1.9
    tau[:, 3] = [10.0, 20.0, 30.0, 40.0]
    g = TrackingGains(k_V=20.0, k_beta=100.0, k_r=0.5, feedforward_advance=0.02)
    tracker = PrimitiveTracker(params, g, _primitive(tau))
    assert tracker.steps == 3 and not tracker.done
    on_ref = _state(0.0, 0.0, 1.9)
    assert tracker(on_ref, 0)[1] == pytest.approx(30.0)  # two samples ahead
    assert not tracker.done
    assert tracker(on_ref, 1)[1] == pytest.approx(40.0)  # held at the last sample
    assert tracker(on_ref, 2)[1] == pytest.approx(40.0)
    assert tracker.done  # the command for the last interval has been issued


def test_law_is_mirror_invariant(params, gains):
    rng = np.random.default_rng(1)
    tau = np.column_stack([rng.uniform(1, 2, 6), rng.uniform(-1.2, -0.6, 6),
                           rng.uniform(1.5, 2.3, 6), rng.uniform(40, 120, 6),
                           rng.uniform(-0.2, 0.2, 6)])
    ref = _primitive(tau)
    a = PrimitiveTracker(params, gains, ref)
    b = PrimitiveTracker(params, gains, ref.mirrored())
    d1, w1 = a(_state(1.7, -0.9, 1.8, psi=0.4), 2)
    d2, w2 = b(_state(-1.7, 0.9, 1.8, psi=-0.4), 2)
    assert d2 == pytest.approx(-d1) and w2 == pytest.approx(w1)


def test_sample_period_must_match_control_period(params, gains):
    tau = np.tile([1.9, -1.0, 1.9, 80.0, 0.1], (5, 1))
    prim = Primitive("ccw_to_cw", "ideal", 0.02, tau, 0.0, 0.0, 0.0, (1.9, -1.0, 1.9))
    with pytest.raises(ValueError, match="control period"):
        PrimitiveTracker(params, gains, prim)


# --- gain signs in MuJoCo -------------------------------------------------------------------

@pytest.fixture(scope="module")
def recorded(params):
    """A feasible reference: 1.5 s of the MuJoCo car under the sustained-drift controller while
    its sideslip target steps 1.0 -> 0.75 -> 1.15 rad (a transient on the 1 m circle), with
    the commands actually applied. Returns (sim, reference, start state, wheel speed, command)."""
    sim = Simulator(params)
    circle = Circle((0.0, 0.0), 1.0, "ccw")
    ctl = SustainedDriftController(params, circle, 1.0, sim.wheel_radius)
    psi = math.pi / 2 + 1.0
    omega0 = ctl.feedforward_omega(1.9)
    sim.reset((1.0, 0.0, psi), (0.0, 1.9, 1.9), wheel_speed=omega0, command=(0.1, omega0))
    for _ in range(100):
        sim.step(*ctl(sim.measured))
    start = sim.full_state()
    wheel = float(np.mean(sim.physics.wheel_speeds()))
    command = tuple(float(c) for c in sim.command)
    rows = []
    ctl.set_target(circle, 0.75)
    for k in range(150):
        if k == 80:
            ctl.set_target(circle, 1.15)
        state = sim.measured
        sim.step(*ctl(state))
        rows.append([*reduced_from_full(state), sim.command[1], sim.command[0]])
    rows.append([*reduced_from_full(sim.measured), *sim.command[::-1]])
    return sim, _primitive(rows), start, wheel, command


def _tracking_error(recorded, params, gains, dbeta, dv) -> float:
    """Scaled RMS error over the last 0.5 s, re-tracking from a start with the sideslip
    magnitude changed by ``dbeta`` (rad) and the speed by ``dv`` (m/s)."""
    sim, ref, start, wheel, command = recorded
    x, y, psi, xdot, ydot, r = start
    v, heading = math.hypot(xdot, ydot), math.atan2(ydot, xdot)
    beta = math.remainder(heading - psi, 2 * math.pi) - dbeta  # ccw: more slip is more negative
    sim.reset((x, y, heading - beta),
              ((v + dv) * math.cos(heading), (v + dv) * math.sin(heading), r),
              wheel_speed=wheel, command=command)
    tracker = PrimitiveTracker(params, gains, ref)
    errors = []
    for k in range(tracker.steps):
        errors.append((reduced_from_full(sim.measured) - ref.tau[k, :3]) / SCALE)
        sim.step(*tracker(sim.measured, k))
    errors.append((reduced_from_full(sim.measured) - ref.tau[-1, :3]) / SCALE)
    tail = np.array(errors)[-50:]
    return float(np.sqrt(np.mean(np.sum(tail ** 2, axis=1))))


# Start perturbations (|beta| change in rad, speed change in m/s) of the re-tracking runs.
PERTURBATIONS = [(0.12, -0.15), (-0.1, 0.15), (0.2, 0.0), (-0.2, 0.0), (0.0, 0.3), (0.0, -0.3)]


def _mean_error(recorded, params, gains) -> tuple[float, list[float]]:
    errors = [_tracking_error(recorded, params, gains, db, dv) for db, dv in PERTURBATIONS]
    return float(np.mean(errors)), errors


def test_feedback_reduces_the_tracking_error(recorded, params, gains):
    mean_ff, e_ff = _mean_error(recorded, params, TrackingGains(0.0, 0.0, 0.0, 0.0))
    # The recorded commands already contain the actuator lag: no feedforward advance here.
    mean_fb, e_fb = _mean_error(recorded, params,
                                dataclasses.replace(gains, feedforward_advance=0.0))
    assert mean_fb < 0.75 * mean_ff, (e_fb, e_ff)
    assert all(b <= 1.05 * a for a, b in zip(e_ff, e_fb, strict=True)), (e_fb, e_ff)
    assert mean_fb < 0.6  # about half a grid step, in the scaled metric


def test_gain_signs_in_mujoco(recorded, params):
    """Too much |beta| -> less wheel speed, too much yaw rate -> steer less, too fast -> less
    wheel speed: the opposite signs make tracking worse (k_beta < 0 diverges)."""
    def err(k_v, k_beta, k_r):
        return _mean_error(recorded, params, TrackingGains(k_v, k_beta, k_r, 0.0))[0]

    assert err(0.0, 0.0, 0.3) < err(0.0, 0.0, -0.3)
    assert err(0.0, 100.0, 0.0) < 0.5 * err(0.0, -100.0, 0.0)
    assert err(40.0, 150.0, 0.5) < err(-40.0, 150.0, 0.5)
