"""Real MuJoCo closed loop: entry from rest, then sustained drift for 3 laps, counter-clockwise,
clockwise and on a moved (rotated + translated) circle.

Bounds on the settled window (after the entry settled): |e_pos| <= 0.05 m, |e_slip| <= 0.05
rad, |e_dir| <= 0.10 rad; the entry settles within 15 s; no lap-to-lap growth: the summary's
trend of each error's per-lap p90 (metrics.toml [growth]) ends at most 1.2 x where it starts
plus an absolute slack (5 mm, 0.01 rad, 0.01 rad) - a ratio alone is meaningless when the
first lap's level is only a few millimetres (noise-level wobble doubles it without any growth).
"""

import math

import numpy as np
import pytest

from mjdrift.analysis.runner import run_episode
from mjdrift.sim.recorder import LapCounter
from mjdrift.tasks import load_task

LAPS = 3
MAX_SETTLED = {"e_pos": 0.05, "e_slip": 0.05, "e_dir": 0.10}  # m, rad, rad
GROWTH_RATIO = 1.2
GROWTH_SLACK = {"e_pos": 0.005, "e_slip": 0.01, "e_dir": 0.01}  # m, rad, rad
MAX_ENTRY_TIME = 15.0  # s


def circle_task(variant):
    task = load_task("circle")
    if variant == "cw":
        return task.mirrored()
    if variant == "moved":
        return task.transform(math.radians(40.0), (5.0, -3.0))
    return task


@pytest.fixture(scope="module", params=["ccw", "cw", "moved"])
def episode(request):
    task = circle_task(request.param)
    return task, run_episode(task, LAPS, progress=False)


def test_completes_the_laps(episode):
    task, result = episode
    s = result.summary
    assert s["failure"] is None, s["failure"]
    assert s["laps_completed"] == LAPS
    assert s["bounded"] is True
    assert set(result.log["mode"]) == {"entry", "sustained"}
    assert (result.log["target"] == 0).all()


def test_entry_settles_in_time(episode):
    _, result = episode
    assert result.summary["entry_time_s"] is not None
    assert result.summary["entry_time_s"] <= MAX_ENTRY_TIME


def test_settled_errors(episode):
    task, result = episode
    settled = result.summary["settled"]
    for name, bound in MAX_SETTLED.items():
        value = settled[f"max_abs_{name}"]
        assert value <= bound, f"{task.name} {task.circles[0]}: max |{name}| {value:.4f} > {bound}"


def test_no_lap_to_lap_growth(episode):
    task, result = episode
    g = result.summary["growth"]
    assert g is not None and g["last_lap"] == LAPS
    for name, slack in GROWTH_SLACK.items():
        # The summary's growth is the fitted trend of the laps' p90 (it was the first and last
        # laps' maxima): its start and end take the place of those two maxima.
        first, last = g[name]["start"], g[name]["end"]
        assert last <= GROWTH_RATIO * first + slack, (
            f"{task.name}: {name} grew from {first:.4f} (lap {g['first_lap']}) to {last:.4f}")


def test_direction_of_travel(episode):
    task, result = episode
    # Sideslip sign follows the circle's direction (ccw beta < 0) once the drift settled.
    sustained = result.log["mode"] == "sustained"
    beta = result.log["beta"][sustained]
    assert (beta * task.circles[0].beta_sign > 0).all()


@pytest.mark.parametrize("variant", ["ccw", "cw", "moved"])
def test_lap_counter_counts_revolutions_in_the_circle_direction(variant):
    task = circle_task(variant)
    c = task.circles[0]
    counter = LapCounter(task)
    # 2.5 revolutions the right way, with a wobble; then half a turn backwards.
    bearings = np.r_[np.linspace(0.0, 5.0 * np.pi, 800), np.linspace(5.0 * np.pi, 4.0 * np.pi,
                                                                     100)]
    bearings = c.yaw_rate_sign * bearings + 0.05 * np.sin(np.arange(bearings.size))
    done = [counter.update(*c.point_at(b), 0) for b in bearings[:800]]
    assert counter.completed == 2 and sum(done) == 2
    for b in bearings[800:]:
        counter.update(*c.point_at(b), 0)
    assert counter.completed == 2  # backwards travel is not a lap
    assert counter.angle == pytest.approx(4.0 * np.pi, abs=0.1)
