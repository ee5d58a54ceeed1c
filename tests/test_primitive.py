"""The primitive data type: shape checks, mirroring, body-frame displacement."""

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
