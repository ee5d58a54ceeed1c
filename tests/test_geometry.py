"""Hand-checked cases for mjdrift.geometry (angles, drift errors, placement, mirroring)."""

import math

import numpy as np
import pytest

from mjdrift.geometry import (
    Circle,
    body_to_world,
    drift_errors,
    drift_errors_many,
    drift_errors_on,
    mirror_displacement,
    mirror_inputs,
    mirror_pose,
    mirror_reduced_state,
    transform_pose,
    world_to_body,
    wrap_angle,
)

PI = math.pi
CCW = Circle((0.0, 0.0), 1.0, "ccw")
CW = Circle((0.0, 0.0), 1.0, "cw")


# --- wrap_angle ---------------------------------------------------------------------------

@pytest.mark.parametrize(
    ("a", "expected"),
    [(0.0, 0.0), (PI, PI), (-PI, PI), (3 * PI, PI), (-3 * PI, PI), (2 * PI, 0.0),
     (PI + 0.1, -PI + 0.1), (-PI + 0.1, -PI + 0.1), (7.0, 7.0 - 2 * PI), (-0.5, -0.5)],
)
def test_wrap_angle_scalar(a, expected):
    w = wrap_angle(a)
    assert isinstance(w, float)
    assert w == pytest.approx(expected, abs=1e-12)
    assert -PI < w <= PI


def test_wrap_angle_array_half_open():
    a = np.array([-PI, PI, -PI - 1e-15, np.nextafter(-PI, 0.0), 100.0, -100.0])
    w = wrap_angle(a)
    assert isinstance(w, np.ndarray) and w.shape == a.shape
    assert np.all(w > -PI) and np.all(w <= PI)
    assert w[0] == PI and w[1] == PI
    assert np.allclose(np.cos(w), np.cos(a)) and np.allclose(np.sin(w), np.sin(a))


def test_wrap_angle_no_negative_zero():
    assert math.copysign(1.0, wrap_angle(0.0)) == 1.0


# --- Circle ---------------------------------------------------------------------------------

def test_circle_signs():
    assert CCW.beta_sign == -1 and CW.beta_sign == 1
    assert CCW.beta_ref() == -1.0 and CW.beta_ref(0.8) == 0.8
    assert CCW.beta_ref(-0.8) == -0.8  # the magnitude's sign is ignored
    assert CCW.tangent_heading(1.0, 0.0) == pytest.approx(PI / 2)
    assert CW.tangent_heading(1.0, 0.0) == pytest.approx(-PI / 2)


@pytest.mark.parametrize(
    "args", [((0.0,), 1.0, "ccw"), ((0.0, 0.0), 0.0, "ccw"), ((0.0, 0.0), 1.0, "left"),
             ((math.nan, 0.0), 1.0, "cw")],
)
def test_circle_rejects_bad_values(args):
    with pytest.raises(ValueError):
        Circle(*args)


def test_circle_mirrored_flips_direction():
    m = Circle((1.0, 2.0), 1.0, "ccw").mirrored()
    assert m.center == (1.0, -2.0) and m.direction == "cw"


# --- drift errors: velocity direction psi + beta, hand-computed --------------------------------

@pytest.mark.parametrize(
    ("circle", "x", "y", "velocity_dir"),
    [
        (CCW, 1.0, 0.0, PI / 2),    # ccw at (1, 0): moving +y
        (CCW, 0.0, 1.0, PI),        # ccw at (0, 1): moving -x
        (CCW, -1.0, 0.0, -PI / 2),  # ccw at (-1, 0): moving -y
        (CW, 1.0, 0.0, -PI / 2),    # cw at (1, 0): moving -y
        (CW, 0.0, 1.0, 0.0),        # cw at (0, 1): moving +x
        (CW, 0.0, -1.0, PI),        # cw at (0, -1): moving -x
    ],
)
def test_drift_errors_zero_on_circle(circle, x, y, velocity_dir):
    beta = circle.beta_ref()
    psi = velocity_dir - beta  # body turned so that psi + beta is the velocity direction
    e_slip, e_pos, e_dir = drift_errors(x, y, psi, beta, circle, beta)
    assert e_slip == pytest.approx(0.0)
    assert e_pos == pytest.approx(0.0, abs=1e-12)
    assert e_dir == pytest.approx(0.0, abs=1e-12)


def test_e_dir_sign_outward():
    # ccw at (1, 0): tangent +y; outward is +x, i.e. a clockwise rotation -> e_dir = -0.1.
    _, _, e = drift_errors(1.0, 0.0, PI / 2 - 0.1 + 1.0, -1.0, CCW, -1.0)
    assert e == pytest.approx(-0.1)
    # cw at (1, 0): tangent -y; outward (+x) is a ccw rotation -> e_dir = +0.1.
    _, _, e = drift_errors(1.0, 0.0, -PI / 2 + 0.1 - 1.0, 1.0, CW, 1.0)
    assert e == pytest.approx(0.1)
    # Documented rule: sgn(beta_ref) * e_dir > 0 <=> pointing outward, both directions.
    _, _, e_in = drift_errors(1.0, 0.0, PI / 2 + 0.1 + 1.0, -1.0, CCW, -1.0)
    assert e_in == pytest.approx(0.1)


def test_e_pos_signed_and_slip():
    e_slip, e_pos, _ = drift_errors(1.5, 0.0, 0.0, -0.8, CCW, -1.0)
    assert e_pos == pytest.approx(0.5) and e_slip == pytest.approx(0.2)
    _, e_pos, _ = drift_errors(0.0, -0.75, 0.0, -1.0, CCW)  # inside: negative
    assert e_pos == pytest.approx(-0.25)
    off = Circle((2.0, -1.0), 1.5, "cw")
    _, e_pos, _ = drift_errors(2.0 + 3.0, -1.0 + 4.0, 0.0, 1.0, off)  # 5 m from the centre
    assert e_pos == pytest.approx(3.5)


def test_e_dir_wrong_way_and_wrap():
    # Driving ccw on a cw circle: +-pi, reported as +pi (half-open interval).
    _, _, e = drift_errors(1.0, 0.0, PI / 2 - 1.0, 1.0, CW, 1.0)
    assert e == pytest.approx(PI)
    # Large raw angle (several turns of psi) still wraps to the small error.
    _, _, e = drift_errors(1.0, 0.0, PI / 2 + 1.0 + 0.2 + 6 * PI, -1.0, CCW, -1.0)
    assert e == pytest.approx(0.2)


def test_e_dir_uses_reference_sign_not_measured_beta():
    # Mid inertia drift, beta has crossed zero: e_dir must not jump by pi.
    psi_plus_beta = PI / 2 + 0.05
    errs = [drift_errors(1.0, 0.0, psi_plus_beta - b, b, CCW, -1.0)[2] for b in (-0.01, 0.01)]
    assert errs[0] == pytest.approx(errs[1]) == pytest.approx(0.05)


def test_beta_ref_sign_must_match_circle():
    with pytest.raises(ValueError):
        drift_errors(1.0, 0.0, 0.0, 0.0, CCW, 1.0)


def test_drift_errors_vectorised_matches_scalar():
    rng = np.random.default_rng(0)
    n = 50
    x, y = rng.normal(size=n), rng.normal(size=n)
    psi, beta = rng.uniform(-4, 4, n), rng.uniform(-1.3, 1.3, n)
    xc = np.where(np.arange(n) < 25, 0.0, 0.0)
    yc = np.where(np.arange(n) < 25, 1.0, -1.0)
    bref = np.where(np.arange(n) < 25, -1.0, 1.0)
    e_slip, e_pos, e_dir = drift_errors_many(x, y, psi, beta, xc, yc, 1.0, bref)
    assert e_dir.shape == (n,)
    for i in range(n):
        c = Circle((xc[i], yc[i]), 1.0, "ccw" if bref[i] < 0 else "cw")
        ref = drift_errors(x[i], y[i], psi[i], beta[i], c, bref[i])
        assert (e_slip[i], e_pos[i], e_dir[i]) == pytest.approx(ref)
    # drift_errors itself broadcasts over arrays for one circle.
    _, _, e = drift_errors(x, y, psi, beta, CCW)
    assert isinstance(e, np.ndarray) and e.shape == (n,)


def test_drift_errors_on_a_fixed_circle_gives_the_same_bits():
    """The per-step form (circle and reference checked once) is drift_errors, bit for bit."""
    rng = np.random.default_rng(1)
    for circle, bref in ((Circle((0.3, -1.0), 1.2, "ccw"), -0.9), (CW, 1.1), (CCW, None)):
        errors = drift_errors_on(circle, bref)
        for x, y, psi, beta in rng.uniform(-4, 4, (200, 4)).tolist() + [[0.3, -1.0, PI, 0.0]]:
            assert errors(x, y, psi, beta) == drift_errors(x, y, psi, beta, circle, bref)
    with pytest.raises(ValueError, match="wrong sign"):
        drift_errors_on(CCW, 1.0)


# --- body-frame placement --------------------------------------------------------------------

def test_body_to_world_hand_case():
    # Facing +y at (1, 2): forward 1 m is +y, left 0.5 m is -x.
    x, y, psi = body_to_world((1.0, 2.0, PI / 2), 1.0, 0.5, -0.3)
    assert (x, y, psi) == pytest.approx((0.5, 3.0, PI / 2 - 0.3))
    assert world_to_body((1.0, 2.0, PI / 2), (x, y, psi)) == pytest.approx((1.0, 0.5, -0.3))


def test_body_to_world_keeps_yaw_unwrapped_world_to_body_wraps():
    _, _, psi = body_to_world((0.0, 0.0, 3.0), 0.0, 0.0, 4.0)
    assert psi == pytest.approx(7.0)  # not wrapped
    assert world_to_body((0.0, 0.0, 3.0), (0.0, 0.0, 7.0))[2] == pytest.approx(4.0 - 2 * PI)


def test_placement_round_trip_random_arrays():
    rng = np.random.default_rng(1)
    pose = (rng.normal(size=20), rng.normal(size=20), rng.uniform(-PI, PI, 20))
    d = (rng.uniform(1, 3, 20), rng.uniform(-2, 2, 20), rng.uniform(-3, 3, 20))
    end = body_to_world(pose, *d)
    back = world_to_body(pose, end)
    for got, want in zip(back, d, strict=True):
        assert np.allclose(got, want)


def test_placement_invariant_to_rigid_motion():
    start, d = (0.3, -0.7, 0.4), (2.2, 0.9, -0.6)
    end = body_to_world(start, *d)
    rot, t = 1.1, (5.0, -3.0)
    moved_end = body_to_world(transform_pose(start, rot, t), *d)
    assert moved_end == pytest.approx(transform_pose(end, rot, t))


# --- mirroring ---------------------------------------------------------------------------------

def test_mirroring_helpers():
    assert mirror_displacement(2.0, 0.5, -0.4) == (2.0, -0.5, 0.4)
    assert mirror_reduced_state(1.9, -1.0, 1.9) == (-1.9, 1.0, 1.9)
    assert mirror_inputs(0.2, 95.0) == (-0.2, 95.0)
    assert mirror_pose((1.0, 2.0, 0.5)) == (1.0, -2.0, -0.5)


def test_mirrored_primitive_matches_mirrored_world():
    # Placing a mirrored displacement at a mirrored pose gives the mirrored end pose.
    start, d = (0.4, 1.2, 0.7), (2.5, 1.1, -0.8)
    end = body_to_world(start, *d)
    end_m = body_to_world(mirror_pose(start), *mirror_displacement(*d))
    assert end_m == pytest.approx(mirror_pose(end))
