"""Task files: built-ins load and are valid; every malformed file gets a precise TaskError."""

import json
import math

import pytest

from mjdrift.geometry import Circle, drift_errors, wrap_angle
from mjdrift.tasks import (
    TANGENCY_TOL,
    Task,
    TaskError,
    builtin_names,
    describe,
    load_task,
    task_from_dict,
)

BUILTINS = ["circle", "figure8", "olympic_rings", "three_circle"]


def assert_valid_chain(task: Task) -> None:
    n = len(task.circles)
    for i in range(n if n > 1 else 0):
        a, b = task.circles[i], task.circles[task.next_index(i)]
        assert abs(a.distance_to(b) - 2 * task.radius) <= TANGENCY_TOL * 2 * task.radius
        assert a.direction != b.direction


def test_builtin_names():
    assert builtin_names() == BUILTINS


@pytest.mark.parametrize("name", BUILTINS)
def test_builtin_loads_and_is_valid(name):
    task = load_task(name)
    assert task.name == name and task.radius == 1.0 and task.beta_ref == 1.0
    assert_valid_chain(task)
    assert task.source.endswith(f"{name}.toml")
    # Start at rest outside every circle, 0.5-1 m from the first, heading along its tangent.
    x, y, psi = task.start
    for c in task.circles:
        assert math.hypot(x - c.center[0], y - c.center[1]) > c.radius + 0.1
    first = task.circles[0]
    gap = math.hypot(x - first.center[0], y - first.center[1]) - first.radius
    assert 0.5 <= gap <= 1.0
    # Heading points along the circle: drive 1.5 m straight and you are on it, tangent.
    ex, ey = x + 1.5 * math.cos(psi), y + 1.5 * math.sin(psi)
    # Body yaw psi - beta_ref makes the velocity direction psi + beta equal to the heading.
    _, e_pos, e_dir = drift_errors(ex, ey, psi - first.beta_ref(), first.beta_ref(), first)
    assert e_pos == pytest.approx(0.0, abs=1e-6) and e_dir == pytest.approx(0.0, abs=1e-6)
    text = describe(task)
    assert name in text and "\n" not in text
    json.dumps(task.to_dict())  # serialisable for run summaries


def test_builtin_geometry():
    f8 = load_task("figure8")
    assert [(c.center, c.direction) for c in f8.circles] == [((0.0, 1.0), "ccw"),
                                                             ((0.0, -1.0), "cw")]
    three = load_task("three_circle")
    assert len(three.circles) == 6
    assert {(c.center, c.direction) for c in three.circles} == {
        (center, d) for center in [(0.0, 1.0), (1.0, -0.732051), (-1.0, -0.732051)]
        for d in ("ccw", "cw")
    }
    rings = load_task("olympic_rings")
    centres = {c.center for c in rings.circles}
    assert centres == {(-2.0, 1.0), (0.0, 1.0), (2.0, 1.0), (-1.0, -0.732051),
                       (1.0, -0.732051)}
    # Every ring is driven once in each direction per lap.
    assert sorted((c.center, c.direction) for c in rings.circles) == sorted(
        (center, d) for center in centres for d in ("ccw", "cw"))
    assert load_task("circle").circles == (Circle((0.0, 0.0), 1.0, "ccw"),)


def test_sequence_helpers():
    task = load_task("three_circle")
    assert [task.next_index(k) for k in range(6)] == [1, 2, 3, 4, 5, 0]
    assert task.segments_per_lap == 6
    assert task.beta_ref_of(0) == -1.0 and task.beta_ref_of(1) == 1.0
    assert load_task("circle").next_index(0) == 0
    xmin, ymin, xmax, ymax = load_task("figure8").bounding_box(margin=0.5)
    assert (xmin, ymin, ymax) == pytest.approx((-1.5, -2.5, 2.5))
    assert xmax >= 1.5  # the start pose lies inside the box as well


def test_to_dict_round_trip():
    task = load_task("olympic_rings")
    data = task.to_dict()
    source = data.pop("source")
    assert task_from_dict(data, source) == task


@pytest.mark.parametrize("name", BUILTINS)
def test_transform_preserves_validity_and_relative_geometry(name):
    task = load_task(name)
    rot, t = 0.9, (3.0, -4.0)
    moved = task.transform(rot, t)
    assert_valid_chain(moved)
    assert [c.direction for c in moved.circles] == [c.direction for c in task.circles]
    for i in range(len(task.circles)):
        for j in range(len(task.circles)):
            assert moved.circles[i].distance_to(moved.circles[j]) == pytest.approx(
                task.circles[i].distance_to(task.circles[j]))
    # The start keeps its place relative to the first circle, and the same drift errors.
    s, c = task.start, task.circles[0]
    ms, mc = moved.start, moved.circles[0]
    assert math.hypot(s[0] - c.center[0], s[1] - c.center[1]) == pytest.approx(
        math.hypot(ms[0] - mc.center[0], ms[1] - mc.center[1]))
    assert drift_errors(*s, -0.3, c, -1.0 if c.direction == "ccw" else 1.0) == pytest.approx(
        drift_errors(*ms, -0.3, mc, -1.0 if mc.direction == "ccw" else 1.0))


@pytest.mark.parametrize("name", BUILTINS)
def test_mirrored(name):
    task = load_task(name)
    m = task.mirrored()
    assert_valid_chain(m)
    assert m.name == f"{name}-mirrored"
    for a, b in zip(task.circles, m.circles, strict=True):
        assert b.center == (a.center[0], -a.center[1]) and b.direction != a.direction
    assert m.start[:2] == pytest.approx((task.start[0], -task.start[1]))
    assert wrap_angle(m.start[2] + task.start[2]) == pytest.approx(0.0, abs=1e-12)
    assert m.mirrored().circles == task.circles


def test_user_file_far_away(tmp_path):
    path = tmp_path / "far.toml"
    path.write_text('name = "far"\nradius = 0.8\nbeta_ref = 0.9\n'
                    'description = "one circle"\n'
                    '[[circles]]\ncenter = [5.0, -3.0]\ndirection = "cw"\n')
    task = load_task(path)
    assert task.circles == (Circle((5.0, -3.0), 0.8, "cw"),)
    assert task.beta_ref_of(0) == 0.9 and task.source == str(path)
    assert load_task(str(path)) == task
    gap = math.hypot(task.start[0] - 5.0, task.start[1] + 3.0) - 0.8
    assert 0.5 <= gap <= 1.5


def test_user_file_with_start(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text('name = "s"\n[start]\nx = 2.0\ny = -1.5\npsi = 0.25\n'
                    '[[circles]]\ncenter = [0, 0]\ndirection = "ccw"\n')
    assert load_task(path).start == (2.0, -1.5, 0.25)


def test_task_constructor_validates():
    with pytest.raises(TaskError, match="do not touch"):
        Task("x", 1.0, (Circle((0, 0), 1.0, "ccw"), Circle((3, 0), 1.0, "cw")))


GOOD = '[[circles]]\ncenter = [0.0, 1.0]\ndirection = "ccw"\n' \
       '[[circles]]\ncenter = [0.0, -1.0]\ndirection = "cw"\n'


def circles(*specs):
    return "".join(f'[[circles]]\ncenter = {list(c)}\ndirection = "{d}"\n' for c, d in specs)


BAD = {
    "unknown_key": ('name = "t"\ncolour = "red"\n' + GOOD, r"unknown key\(s\) colour"),
    "unknown_circle_key": ('name = "t"\n[[circles]]\ncenter = [0, 0]\ndirection = "ccw"\n'
                           'speed = 2\n', r"circles\[0\]: unknown key\(s\) speed"),
    "string_radius": ('name = "t"\nradius = "1.0"\n' + GOOD, r"radius: expected a number"),
    "zero_radius": ('name = "t"\nradius = 0\n' + GOOD, r"radius must be in \(0, 20\] m"),
    "nan_radius": ('name = "t"\nradius = nan\n' + GOOD, r"radius: must be finite"),
    "missing_name": (GOOD, r"missing key 'name'"),
    "missing_circles": ('name = "t"\n', r"missing key 'circles'"),
    "missing_center": ('name = "t"\n[[circles]]\ndirection = "ccw"\n',
                       r"circles\[0\]: missing key 'center'"),
    "missing_direction": ('name = "t"\n[[circles]]\ncenter = [0, 0]\n',
                          r"circles\[0\]: missing key 'direction'"),
    "center_3": ('name = "t"\n' + circles(((0, 0, 0), "ccw")),
                 r"circles\[0\]\.center: expected two numbers"),
    "center_string": ('name = "t"\n[[circles]]\ncenter = ["a", 0]\ndirection = "ccw"\n',
                      r"circles\[0\]\.center: expected a number"),
    "bad_direction": ('name = "t"\n' + circles(((0, 0), "left")),
                      r"circles\[0\]\.direction: expected \"ccw\" or \"cw\", got 'left'"),
    "not_tangent": ('name = "t"\n' + circles(((0, 0), "ccw"), ((2.5, 0), "cw")),
                    r"circles\[0\] and circles\[1\] do not touch: centre distance 2\.50 m, "
                    r"expected 2\.00 m ± 2 %"),
    "same_direction": ('name = "t"\n' + circles(((0, 0), "ccw"), ((2, 0), "ccw")),
                       r"circles\[0\] and circles\[1\] are both 'ccw'"),
    "last_to_first": ('name = "t"\n' + circles(((0, 0), "ccw"), ((2, 0), "cw"),
                                               ((4, 0), "ccw"), ((6, 0), "cw")),
                      r"circles\[3\] and circles\[0\] \(last to first.*do not touch: "
                      r"centre distance 6\.00 m"),
    "odd_ring": ('name = "t"\n' + circles(((0, 1), "ccw"), ((1, -0.732051), "cw"),
                                          ((-1, -0.732051), "ccw")),
                 r"circles\[2\] and circles\[0\] \(last to first.*both 'ccw'.*list the ring "
                 r"twice"),
    "same_circle": ('name = "t"\n' + circles(((0, 0), "ccw"), ((2, 0), "cw"), ((0, 0), "ccw"),
                                             ((0, 0), "cw")),
                    r"circles\[2\] and circles\[3\] are the same circle"),
    "empty_circles": ('name = "t"\ncircles = []\n', r"circles is empty"),
    "circles_not_array": ('name = "t"\ncircles = 3\n', r"circles must be an array of tables"),
    "bad_beta_ref": ('name = "t"\nbeta_ref = -1.0\n' + GOOD, r"beta_ref .*\(0, pi/2\)"),
    "bad_start": ('name = "t"\n[start]\nx = 1.0\ny = 2.0\n' + GOOD,
                  r"start: missing key\(s\) psi"),
    "empty_name": ('name = ""\n' + GOOD, r"name must be a non-empty string"),
    "bad_syntax": ('name = "t"\nradius = = 1\n' + GOOD, r"not valid TOML"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_task_files(tmp_path, case):
    text, pattern = BAD[case]
    path = tmp_path / f"{case}.toml"
    path.write_text(text)
    with pytest.raises(TaskError, match=pattern) as info:
        load_task(str(path))
    assert str(info.value).startswith(f"{path}: "), "the message must name the file"
    assert isinstance(info.value, ValueError)


def test_missing_file(tmp_path):
    missing = tmp_path / "nope.toml"
    with pytest.raises(TaskError, match=r"task file not found: .*nope\.toml"):
        load_task(missing)
    with pytest.raises(TaskError, match="task file not found"):
        load_task(str(missing))


def test_unknown_builtin_name_lists_builtins():
    with pytest.raises(TaskError) as info:
        load_task("figure9")
    msg = str(info.value)
    assert "figure9" in msg and all(name in msg for name in BUILTINS)
