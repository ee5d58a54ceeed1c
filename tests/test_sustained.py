"""The sustained-drift controller's per-step helpers: the clip is min(max(.)) exactly, and the
feedforward follows the reference set by set_target."""

import math
import random

import pytest

from mjdrift.control.sustained import SustainedDriftController, _clip
from mjdrift.geometry import Circle


def _same(a, b):
    return (a != a and b != b) or (a == b and math.copysign(1.0, a) == math.copysign(1.0, b))


def test_clip_is_min_of_max_including_zeros_infinities_and_nan():
    rng = random.Random(0)
    special = [0.0, -0.0, 1.0, -1.0, 0.5, math.inf, -math.inf, math.nan]
    for _ in range(20000):
        x, lo, hi = (rng.choice(special + [rng.uniform(-2, 2)]) for _ in range(3))
        assert _same(_clip(x, lo, hi), min(max(x, lo), hi)), (x, lo, hi)


def test_feedforward_follows_the_reference(params):
    ctl = SustainedDriftController(params, Circle((0.0, 0.0), 1.0, "ccw"), 1.0, 0.05)
    g = params.sustained
    for circle, beta in ((Circle((0.0, 0.0), 1.0, "ccw"), 1.0), (Circle((1.0, 0.0), 1.5, "cw"),
                                                                  1.2)):
        ctl.set_target(circle, beta)
        ratio = g.slip_ratio + g.slip_ratio_slope * (abs(ctl.beta_ref) - 1.0)
        assert ctl.feedforward_omega(1.9) == 1.9 * ratio / 0.05
        assert ctl.beta_ref == pytest.approx(circle.beta_sign * beta)
