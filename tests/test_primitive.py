"""The primitive data type: shape checks, mirroring, body-frame displacement."""

import dataclasses
import math

import numpy as np
import pytest

from mjdrift.primitives.primitive import Primitive, displacement_from_poses, integrate_poses


def _primitive(**kw):
    tau = np.column_stack([
        np.linspace(1.9, -1.9, 50), np.linspace(-1.0, 1.0, 50), np.full(50, 1.9),
        np.full(50, 80.0), np.linspace(0.1, -0.1, 50),
    ])
    args = dict(direction="ccw_to_cw", kind="ideal", dt=0.01, tau=tau, dx_b=2.0, dy_b=0.5,
                dpsi=-0.4, grid_point=(1.9, -1.0, 1.9))
    args.update(kw)
    return Primitive(**args)


def test_mirror_is_an_involution_and_flips_signs():
    p = _primitive()
    m = p.mirrored()
    assert m.direction == "cw_to_ccw"
    assert m.initial_state == pytest.approx([-1.9, 1.0, 1.9])
    assert m.tau[:, 3] == pytest.approx(p.tau[:, 3])  # wheel speed unchanged
    assert (m.dx_b, m.dy_b, m.dpsi) == (2.0, -0.5, 0.4)
    assert np.array_equal(m.mirrored().tau, p.tau)


def test_displacement_in_the_initial_body_frame():
    # Start at (1, 2) heading +y; move to (0.5, 3): 1 m forward, 0.5 m to the left.
    poses = np.array([[1.0, 2.0, math.pi / 2], [0.7, 2.6, 2.0], [0.5, 3.0, math.pi / 2 + 0.3]])
    dx, dy, dpsi = displacement_from_poses(poses)
    assert (dx, dy, dpsi) == pytest.approx((1.0, 0.5, 0.3))


def test_integrated_straight_line():
    tau = np.column_stack([np.zeros(101), np.zeros(101), np.full(101, 2.0), np.zeros(101),
                           np.zeros(101)])
    poses = integrate_poses(tau, 0.01)
    assert poses[-1] == pytest.approx([2.0, 0.0, 0.0])


@pytest.mark.parametrize("bad", [
    dict(direction="left"), dict(kind="fake"), dict(tau=np.zeros((10, 4))),
    dict(tau=np.full((10, 5), np.nan)), dict(dt=0.0), dict(dx_b=math.inf),
])
def test_bad_primitives_are_refused(bad):
    with pytest.raises(ValueError):
        _primitive(**bad)


def _landing(phi: float, shift: float = 0.0, radius: float = 1.0) -> Primitive:
    """A flip that leaves its ccw circle at the touching point and then drives the touching
    cw circle for ``phi`` rad, its end moved ``shift`` m along the line of the two centres."""
    beta0, beta1 = -1.0, 1.0
    chi0 = beta0  # start velocity direction in the start body frame
    normal_right = np.array([math.sin(chi0), -math.cos(chi0)])
    centre_a, centre_b = -radius * normal_right, radius * normal_right
    # On the cw circle the car's bearing from its centre turns by -phi.
    bearing = math.atan2(-normal_right[1], -normal_right[0]) - phi
    end = centre_b + radius * np.array([math.cos(bearing), math.sin(bearing)])
    end += shift * (centre_b - centre_a) / np.linalg.norm(centre_b - centre_a)
    chi1 = chi0 - phi
    tau = _primitive().tau.copy()
    tau[0, 1], tau[-1, 1] = beta0, beta1
    return _primitive(tau=tau, dx_b=float(end[0]), dy_b=float(end[1]), dpsi=chi1 - beta1)


@pytest.mark.parametrize("phi", [0.0, 0.7, 2.0])
def test_a_flip_onto_the_touching_circle_has_no_landing_gap(phi):
    assert _landing(phi).landing_gap(1.0) == pytest.approx(0.0, abs=1e-12)
    assert _landing(phi, radius=1.5).landing_gap(1.5) == pytest.approx(0.0, abs=1e-12)


def test_the_landing_gap_is_the_miss_along_the_line_of_centres():
    for shift in (-0.3, 0.25):
        p = _landing(1.1, shift)
        assert p.landing_gap(1.0) == pytest.approx(shift, abs=1e-12)
        assert p.mirrored().landing_gap(1.0) == pytest.approx(shift, abs=1e-12)
    # The gap depends on the circles it is measured for.
    assert _landing(0.7).landing_gap(1.3) != pytest.approx(0.0, abs=1e-3)


@pytest.mark.parametrize("radius", [0.0, -1.0, math.nan, math.inf])
def test_the_landing_gap_needs_a_positive_radius(radius):
    with pytest.raises(ValueError, match="radius must be a positive number"):
        _primitive().landing_gap(radius)


def test_path_deviation_is_zero_on_itself_and_grows_with_a_faster_flip():
    from mjdrift.primitives.primitive import path_deviation

    p = _primitive()
    assert path_deviation(p, p) == 0.0
    tau = p.tau.copy()
    tau[:, 2] *= 1.1  # the same turn, 10 % faster: the path is 10 % longer
    faster = dataclasses.replace(p, tau=tau)
    straight = np.hypot(*integrate_poses(p.tau, p.dt)[-1, :2])
    assert path_deviation(faster, p) == pytest.approx(path_deviation(p, faster))
    assert 0.05 * straight < path_deviation(faster, p) <= 0.1 * p.tau[:, 2].sum() * p.dt * 1.01
