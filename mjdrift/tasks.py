"""Drift tasks: cyclic sequences of touching target circles, built-in or from TOML files.

A task file (TOML)::

    name = "figure8"            # required, non-empty string (at most 100 characters, no
                                # control characters; a run folder uses it sanitised)
    description = "..."         # optional string
    radius = 1.0                # optional, m, in (0, 20], the same for all circles (default 1.0)
    beta_ref = 1.0              # optional, rad, sideslip magnitude in (0, pi/2) (default 1.0)
    [start]                     # optional: where the car starts at rest (world frame)
    x = 1.5                     # m
    y = 2.0                     # m
    psi = 3.141593              # rad, heading
    [[circles]]                 # required, at least one (at most 100)
    center = [0.0, 1.0]         # m, world frame (|x|, |y| <= 1000, as the start)
    direction = "ccw"           # "ccw" (beta < 0) or "cw" (beta > 0)
    [[circles]]
    center = [0.0, -1.0]
    direction = "cw"

Circles are driven in list order, cyclically; one lap is one pass through the list (a single
circle: one revolution). Consecutive circles, last to first included, must touch externally
(centre distance 2R within 2 %) and have opposite directions; a circle may appear more than
once (an odd ring of circles is listed twice so that directions alternate around the list).

Default start (no ``[start]`` table): the car waits at rest on a straight run-up of
:data:`DEFAULT_RUNUP` m that meets the first circle tangentially, heading along the circle's
direction, so it can accelerate and enter the drift at the tangent point. The tangent point is
on the outer side of the first circle (away from the other circles' centroid; below the centre
for a lone circle), turned just as far as needed to keep the run-up at least
:data:`START_CLEARANCE` m clear of the other circles.

Every problem raises :class:`TaskError` naming the file and the fault (also a file the OS
refuses to read, one that is not UTF-8 TOML or nests too deeply, a directory or a symlink
loop given as the task).
"""

from __future__ import annotations

import math
import os
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mjdrift.geometry import DIRECTIONS, Circle, Pose, mirror_pose, transform_pose, wrap_angle

TASK_DIR = Path(__file__).resolve().parent / "config" / "tasks"
DEFAULT_RADIUS = 1.0  # m
DEFAULT_BETA_REF = 1.0  # rad
TANGENCY_TOL = 0.02  # relative tolerance on the centre distance 2R of neighbours
DEFAULT_RUNUP = 1.5  # m, straight run-up before the first circle (start ~0.8 m off a 1 m circle)
START_CLEARANCE = 0.5  # m, wanted clearance between the run-up and the other circles
MAX_RADIUS = 20.0  # m: twenty times the circles the primitives are calibrated for
MAX_COORDINATE = 1000.0  # m, |x| and |y| of circle centres and the start
MAX_CIRCLES = 100
MAX_NAME = 100  # characters

_TOP_KEYS = ("name", "description", "radius", "beta_ref", "start", "circles")
_CIRCLE_KEYS = ("center", "direction")
_START_KEYS = ("x", "y", "psi")


class TaskError(ValueError):
    """A task file or name is missing, malformed or describes an invalid circle sequence."""


@dataclass(frozen=True)
class Task:
    """A validated drift task.

    ``radius`` (m) is shared by all ``circles`` (world frame, driven cyclically in order);
    ``beta_ref`` (rad, > 0) is the sideslip magnitude, negative on ccw circles; ``start`` is the
    rest pose (x, y, psi) in m, m, rad; ``source`` the file it came from (or ``"<memory>"``).
    Construction validates (raises :class:`TaskError`).
    """

    name: str
    radius: float
    circles: tuple[Circle, ...]
    beta_ref: float = DEFAULT_BETA_REF
    start: Pose | None = None
    source: str = "<memory>"
    description: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "circles", tuple(self.circles))
        _check_circles(self.circles, self.radius, self.source)
        if not (math.isfinite(self.beta_ref) and 0.0 < self.beta_ref < math.pi / 2):
            raise TaskError(f"{self.source}: beta_ref must be in (0, pi/2) rad, "
                            f"got {self.beta_ref!r}")
        start = self.start if self.start is not None else default_start(self.circles)
        start = tuple(float(v) for v in start)
        if len(start) != 3 or not all(math.isfinite(v) for v in start):
            raise TaskError(f"{self.source}: start must be three finite numbers (x, y, psi), "
                            f"got {self.start!r}")
        if max(abs(start[0]), abs(start[1])) > MAX_COORDINATE or abs(start[2]) > 1e3:
            raise TaskError(f"{self.source}: start ({start[0]:g}, {start[1]:g}) m must have "
                            f"|x| and |y| at most {MAX_COORDINATE:g} m (and |psi| <= 1000 rad)")
        # Heading stored in (-pi, pi] so rotated/mirrored copies compare cleanly.
        object.__setattr__(self, "start", (start[0], start[1], wrap_angle(start[2])))

    # --- sequence helpers -------------------------------------------------------------------

    @property
    def segments_per_lap(self) -> int:
        """Number of sustained-drift segments in one lap (the length of the circle list)."""
        return len(self.circles)

    def next_index(self, k: int) -> int:
        """Index of the circle after circle ``k`` (cyclic)."""
        return (k + 1) % len(self.circles)

    def beta_ref_of(self, k: int) -> float:
        """Signed reference sideslip (rad) on circle ``k``."""
        return self.circles[k].beta_ref(self.beta_ref)

    def bounding_box(self, margin: float = 0.0) -> tuple[float, float, float, float]:
        """World box ``(xmin, ymin, xmax, ymax)`` (m) holding all circles and the start
        position, grown by ``margin`` (m) on every side."""
        xs = [c.center[0] + s * self.radius for c in self.circles for s in (-1, 1)]
        ys = [c.center[1] + s * self.radius for c in self.circles for s in (-1, 1)]
        xs.append(self.start[0])
        ys.append(self.start[1])
        return (min(xs) - margin, min(ys) - margin, max(xs) + margin, max(ys) + margin)

    # --- rigid motions ----------------------------------------------------------------------

    def transform(self, rotation_rad: float, translation: Sequence[float]) -> Task:
        """The same task rotated by ``rotation_rad`` about the world origin, then translated by
        ``translation`` (m); circles and start pose move together, directions are kept."""
        t = (float(translation[0]), float(translation[1]))
        start = transform_pose(self.start, rotation_rad, t)
        return Task(self.name, self.radius,
                    tuple(c.transformed(rotation_rad, t) for c in self.circles),
                    self.beta_ref, start, self.source, self.description)

    def mirrored(self) -> Task:
        """The task reflected about the world x axis: every direction flips (ccw <-> cw), so a
        task that starts counter-clockwise gets a clockwise-starting twin. Name gets
        ``-mirrored``."""
        return Task(f"{self.name}-mirrored", self.radius,
                    tuple(c.mirrored() for c in self.circles), self.beta_ref,
                    mirror_pose(self.start), self.source, self.description)

    # --- serialisation ----------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """Plain (JSON/TOML-friendly) dict in the task-file layout, plus ``source``.

        ``task_from_dict`` reads it back once ``source`` is removed.
        """
        return {
            "name": self.name,
            "description": self.description,
            "radius": self.radius,
            "beta_ref": self.beta_ref,
            "start": dict(zip(_START_KEYS, self.start, strict=True)),
            "circles": [{"center": list(c.center), "direction": c.direction}
                        for c in self.circles],
            "source": self.source,
        }


# --- validation -------------------------------------------------------------------------------

def _check_circles(circles: tuple[Circle, ...], radius: float, where: str) -> None:
    """Chain rules: non-empty, same radius, neighbours (cyclic) touch externally and alternate."""
    if not (isinstance(radius, int | float) and not isinstance(radius, bool)
            and math.isfinite(radius) and 0 < radius <= MAX_RADIUS):
        raise TaskError(f"{where}: radius must be a number in (0, {MAX_RADIUS:g}] m, "
                        f"got {radius!r}")
    if not circles:
        raise TaskError(f"{where}: circles is empty; give at least one [[circles]] table")
    if len(circles) > MAX_CIRCLES:
        raise TaskError(f"{where}: {len(circles)} circles, at most {MAX_CIRCLES}")
    for i, c in enumerate(circles):
        if not isinstance(c, Circle):
            raise TaskError(f"{where}: circles[{i}] is not a Circle: {c!r}")
        if not all(math.isfinite(v) and abs(v) <= MAX_COORDINATE for v in c.center):
            raise TaskError(f"{where}: circles[{i}].center {list(c.center)} must be finite, "
                            f"|x| and |y| at most {MAX_COORDINATE:g} m")
        if abs(c.radius - radius) > 1e-9 * radius:
            raise TaskError(f"{where}: circles[{i}] has radius {c.radius} m, the task's "
                            f"radius is {radius} m (all circles share it)")
    n = len(circles)
    if n == 1:
        return
    expected = 2.0 * radius
    for i in range(n):
        j = (i + 1) % n
        a, b = circles[i], circles[j]
        pair = f"circles[{i}] and circles[{j}]" + (" (last to first: the path is cyclic)"
                                                    if j == 0 else "")
        d = a.distance_to(b)
        if d < 1e-9 + TANGENCY_TOL * expected:
            raise TaskError(
                f"{where}: {pair} are the same circle (centre distance {d:.2f} m); consecutive "
                f"circles must be different circles touching externally"
            )
        if abs(d - expected) > TANGENCY_TOL * expected:
            raise TaskError(
                f"{where}: {pair} do not touch: centre distance {d:.2f} m, expected "
                f"{expected:.2f} m ± {TANGENCY_TOL * 100:.0f} %"
            )
        if a.direction == b.direction:
            hint = (" (an odd number of circles cannot alternate around a closed list: list "
                    "the ring twice, as three_circle.toml does)" if n % 2 else "")
            raise TaskError(
                f"{where}: {pair} are both '{a.direction}'; neighbouring circles must have "
                f"opposite directions{hint}"
            )


def default_start(circles: Sequence[Circle], runup: float = DEFAULT_RUNUP,
                  clearance: float = START_CLEARANCE) -> Pose:
    """Default rest pose (x, y, psi) in m, m, rad: ``runup`` m before a tangent point of the
    first circle, heading along the tangent in the circle's direction.

    The tangent point's bearing starts on the side away from the centroid of the other
    circles (``-pi/2`` for a lone circle) and turns in 5 degree steps, alternately either way,
    until the run-up segment is at least ``clearance`` m from every other circle (or the best
    clearance found, if none reaches it).
    """
    first = circles[0]
    others = [c for c in circles if first.distance_to(c) > 1e-9]
    phi0 = -math.pi / 2
    if others:
        gx = sum(c.center[0] for c in others) / len(others)
        gy = sum(c.center[1] for c in others) / len(others)
        if math.hypot(first.center[0] - gx, first.center[1] - gy) > 1e-9:
            phi0 = math.atan2(first.center[1] - gy, first.center[0] - gx)
    step = math.radians(5.0)
    order = [0] + [s * k for k in range(1, 37) for s in (1, -1)]
    candidates = []
    for k in order:
        phi = phi0 + k * step
        tx, ty = first.point_at(phi)
        heading = phi - first.beta_sign * math.pi / 2  # tangent in the circle's sense
        sx, sy = tx - runup * math.cos(heading), ty - runup * math.sin(heading)
        gap = min((_segment_distance((sx, sy), (tx, ty), c.center) - c.radius for c in others),
                  default=math.inf)
        candidates.append((gap, (sx, sy, wrap_angle(heading))))
    best = max(gap for gap, _ in candidates)
    wanted = min(best, clearance)
    return next(pose for gap, pose in candidates if gap >= wanted - 1e-9)


def _segment_distance(p: tuple[float, float], q: tuple[float, float],
                      c: tuple[float, float]) -> float:
    """Distance (m) from point ``c`` to the segment ``p``-``q``."""
    dx, dy = q[0] - p[0], q[1] - p[1]
    length2 = dx * dx + dy * dy
    t = 0.0 if length2 == 0 else max(0.0, min(1.0, ((c[0] - p[0]) * dx
                                                    + (c[1] - p[1]) * dy) / length2))
    return math.hypot(p[0] + t * dx - c[0], p[1] + t * dy - c[1])


# --- parsing ----------------------------------------------------------------------------------

def _short(value: Any, limit: int = 60) -> str:
    """``repr(value)`` cut to ``limit`` characters (a message stays one readable line)."""
    try:
        text = repr(value)
    except RecursionError:
        text = f"<a deeply nested {type(value).__name__}>"
    return text if len(text) <= limit else text[:limit] + "..."


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise TaskError(f"{where}: expected a number, got {_short(value)}")
    if not math.isfinite(value):
        raise TaskError(f"{where}: must be finite, got {value!r}")
    return float(value)


def _check_keys(table: Any, allowed: Sequence[str], where: str) -> None:
    if not isinstance(table, dict):
        raise TaskError(f"{where}: expected a table, got {_short(table)}")
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        names = ", ".join(map(str, unknown))
        names = names if len(names) <= 60 else names[:60] + "..."
        raise TaskError(f"{where}: unknown key(s) {names} (known: {', '.join(allowed)})")


def task_from_dict(data: dict[str, Any], source: str = "<memory>") -> Task:
    """Build and validate a :class:`Task` from a parsed task-file dict; ``source`` names the
    file in error messages."""
    _check_keys(data, _TOP_KEYS, source)
    for key in ("name", "circles"):
        if key not in data:
            raise TaskError(f"{source}: missing key '{key}'")
    name = data["name"]
    if not isinstance(name, str) or not name.strip():
        raise TaskError(f"{source}: name must be a non-empty string, got {name!r}")
    if len(name) > MAX_NAME or not name.isprintable():
        raise TaskError(f"{source}: name must be at most {MAX_NAME} printable characters "
                        f"(no control characters), got {name[:MAX_NAME]!r}"
                        + ("..." if len(name) > MAX_NAME else ""))
    description = data.get("description", "")
    if not isinstance(description, str):
        raise TaskError(f"{source}: description must be a string, got {_short(description)}")
    radius = _number(data.get("radius", DEFAULT_RADIUS), f"{source}: radius")
    if not 0 < radius <= MAX_RADIUS:
        raise TaskError(f"{source}: radius must be in (0, {MAX_RADIUS:g}] m, got {radius!r}")
    beta_ref = _number(data.get("beta_ref", DEFAULT_BETA_REF), f"{source}: beta_ref")
    if not 0.0 < beta_ref < math.pi / 2:
        raise TaskError(f"{source}: beta_ref is the sideslip magnitude and must be in "
                        f"(0, pi/2) rad, got {beta_ref!r}")

    raw = data["circles"]
    if not isinstance(raw, list):
        raise TaskError(f"{source}: circles must be an array of tables ([[circles]]), "
                        f"got {_short(raw)}")
    if len(raw) > MAX_CIRCLES:
        raise TaskError(f"{source}: {len(raw)} circles, at most {MAX_CIRCLES}")
    circles = []
    for i, table in enumerate(raw):
        where = f"{source}: circles[{i}]"
        _check_keys(table, _CIRCLE_KEYS, where)
        for key in _CIRCLE_KEYS:
            if key not in table:
                raise TaskError(f"{where}: missing key '{key}'")
        center = table["center"]
        if not isinstance(center, list) or len(center) != 2:
            raise TaskError(f"{where}.center: expected two numbers [x, y] in m, "
                            f"got {_short(center)}")
        cx, cy = (_number(v, f"{where}.center") for v in center)
        if max(abs(cx), abs(cy)) > MAX_COORDINATE:
            raise TaskError(f"{where}.center: |x| and |y| must be at most {MAX_COORDINATE:g} m, "
                            f"got [{cx:g}, {cy:g}]")
        direction = table["direction"]
        if not isinstance(direction, str) or direction not in DIRECTIONS:
            raise TaskError(f"{where}.direction: expected \"ccw\" or \"cw\", "
                            f"got {_short(direction)}")
        circles.append(Circle((cx, cy), radius, direction))

    start = None
    if "start" in data:
        _check_keys(data["start"], _START_KEYS, f"{source}: start")
        missing = [k for k in _START_KEYS if k not in data["start"]]
        if missing:
            raise TaskError(f"{source}: start: missing key(s) {', '.join(missing)} "
                            f"(give x, y in m and psi in rad)")
        start = tuple(_number(data["start"][k], f"{source}: start.{k}") for k in _START_KEYS)

    return Task(name.strip(), radius, tuple(circles), beta_ref, start, source, description)


# The gymnasium id of each built-in task (registered by ``import mjdrift``).
GYM_IDS = {"mjdrift/Circle-v0": "circle", "mjdrift/Figure8-v0": "figure8",
           "mjdrift/ThreeCircle-v0": "three_circle", "mjdrift/OlympicRings-v0": "olympic_rings"}


def builtin_names() -> list[str]:
    """Names of the built-in tasks (files in ``mjdrift/config/tasks``)."""
    return sorted(p.stem for p in TASK_DIR.glob("*.toml"))


def load_task(name_or_path: str | Path) -> Task:
    """Load a built-in task by name (see :func:`builtin_names`) or a task file by path."""
    text = str(name_or_path)
    builtins = builtin_names()
    if isinstance(name_or_path, str) and text in builtins:
        # A built-in name wins over a same-named file in the working directory.
        path = TASK_DIR / f"{text}.toml"
        source = str(path)
    else:
        path = Path(name_or_path)
        source = text  # name the file the way the user wrote it
        if os.path.lexists(path) and not path.exists():
            raise TaskError(f"{source}: cannot read task file (a broken symbolic link or a "
                            f"symlink loop)")
        if path.is_dir():
            raise TaskError(f"{source}: is a directory, not a task file")
        if not path.is_file() and not path.exists():
            looks_like_path = (isinstance(name_or_path, Path) or path.suffix == ".toml"
                               or "/" in text or "\\" in text)
            if looks_like_path:
                raise TaskError(f"task file not found: {text}")
            raise TaskError(f"unknown task {text!r}: not a built-in ({', '.join(builtins)}) "
                            f"and no such file")
    try:
        with path.open("rb") as fh:
            data = tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise TaskError(f"{source}: not valid TOML ({exc})") from None
    except UnicodeDecodeError as exc:
        raise TaskError(f"{source}: not UTF-8 text ({exc.reason} at byte {exc.start}); save "
                        f"it as UTF-8 TOML") from None
    except RecursionError:
        raise TaskError(f"{source}: nested too deeply to be a task file") from None
    except OSError as exc:
        raise TaskError(f"{source}: cannot read task file ({exc.strerror or exc})") from None
    try:
        return task_from_dict(data, source)
    except RecursionError:
        raise TaskError(f"{source}: nested too deeply to be a task file") from None


def describe(task: Task) -> str:
    """One paragraph for the CLI: the circle sequence, references, start pose and extent."""
    dirs = " -> ".join(f"({c.center[0]:.2f}, {c.center[1]:.2f}) {c.direction}"
                       for c in task.circles)
    n = len(task.circles)
    if n == 1:
        lap = ("one lap = one revolution of sustained drift, no inertia drift")
    else:
        distinct = len({(round(c.center[0], 6), round(c.center[1], 6)) for c in task.circles})
        lap = (f"{distinct} distinct circles; one lap = {n} segments (sustained drift, then an "
               f"inertia drift onto the next circle), back to the first")
    x, y, psi = task.start
    xmin, ymin, xmax, ymax = task.bounding_box()
    head = f"{task.name}: " + (f"{task.description.strip()} " if task.description else "")
    return (
        f"{head}{'Circle' if n == 1 else 'Circles'} of radius {task.radius:.2f} m driven "
        f"cyclically: {dirs}; {lap}. "
        f"Reference sideslip {task.beta_ref:.2f} rad in magnitude (negative counter-clockwise, "
        f"positive clockwise). Start at rest at ({x:.2f}, {y:.2f}) m heading "
        f"{math.degrees(psi):.0f} deg; the task spans x {xmin:.2f}..{xmax:.2f} m, "
        f"y {ymin:.2f}..{ymax:.2f} m. Source: {task.source}."
    )


@dataclass(frozen=True)
class Crossing:
    """Where a drift on circle ``a`` hands over to the touching circle ``b``.

    ``point`` (m, world) is the tangency point on the centre line, splitting the centre
    distance in the ratio of the radii (the exact contact point of touching circles, and the
    natural choice when the task's 2 % tangency tolerance leaves a small gap or overlap);
    ``tangent`` the unit direction of travel there on ``a`` (for touching circles of opposite
    senses it is also ``b``'s direction of travel, so the car can go straight on).
    """

    point: np.ndarray
    tangent: np.ndarray

    @classmethod
    def between(cls, a: Circle, b: Circle) -> Crossing:
        ca, cb = np.asarray(a.center, float), np.asarray(b.center, float)
        d = float(np.linalg.norm(cb - ca))
        if d <= 0:
            raise ValueError(f"circles {a} and {b} share a centre: no crossing point")
        u = (cb - ca) / d
        point = ca + u * d * a.radius / (a.radius + b.radius)
        # Travel direction on a at bearing u: u turned +90 deg counter-clockwise, -90 cw.
        tangent = a.yaw_rate_sign * np.array([-u[1], u[0]])
        return cls(point, tangent)

    def along(self, xy) -> float:
        """Signed distance (m) of world point ``xy`` past the crossing along the tangent."""
        return float((np.asarray(xy, float) - self.point) @ self.tangent)

    def passed(self, prev_xy, xy, gate: float) -> bool:
        """True when the step from ``prev_xy`` to ``xy`` (world, m) goes through the line
        through ``point`` normal to ``tangent`` in the direction of travel, within ``gate`` m
        of the point."""
        near = float(np.linalg.norm(np.asarray(xy, float) - self.point)) <= gate
        return near and self.along(prev_xy) < 0.0 <= self.along(xy)


def task_crossings(task: Task) -> list[Crossing]:
    """Crossing ``k``: from circle ``k`` to circle ``k + 1`` (cyclic); empty for one circle."""
    n = len(task.circles)
    if n < 2:
        return []
    return [Crossing.between(task.circles[k], task.circles[task.next_index(k)])
            for k in range(n)]
