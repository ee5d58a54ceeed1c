"""The inertia-drift primitive P = (T, tau, dx_b, dy_b, dpsi) of the paper (Definition 1).

``tau`` holds T samples, one per control period ``dt``, of the columns
(r, beta, V, omega, delta): yaw rate (rad/s), sideslip (rad), speed (m/s), wheel speed (rad/s),
front wheel angle (rad). (dx_b, dy_b) is the end-minus-start CoM position in the *initial body
frame* (m; x_b forward, y_b left), dpsi the yaw change (rad, unwrapped).

Directions: ``"ccw_to_cw"`` starts in a counter-clockwise drift (beta < 0) and ends in a
clockwise one (beta > 0, the paper's target (-1.9, 1.0, 1.9)); ``"cw_to_ccw"`` is its mirror.
``kind`` is ``"ideal"`` (trajectory optimisation on the bicycle model) or ``"real"`` (recorded
on the MuJoCo car during calibration).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

COLUMNS = ("r", "beta", "V", "omega", "delta")
DIRECTIONS = ("ccw_to_cw", "cw_to_ccw")
KINDS = ("ideal", "real")


def mirror_direction(direction: str) -> str:
    return DIRECTIONS[1 - DIRECTIONS.index(direction)]


@dataclass(frozen=True)
class Primitive:
    """One inertia-drift primitive. ``tau`` has shape (T, 5), columns :data:`COLUMNS`."""

    direction: str
    kind: str
    dt: float  # s, sample period of tau (the control period)
    tau: np.ndarray
    dx_b: float  # m
    dy_b: float  # m
    dpsi: float  # rad
    grid_point: tuple[float, float, float]  # nominal initial (r0, beta0, V0) it was built for
    info: dict = field(default_factory=dict)  # solver/calibration diagnostics (JSON-ready)

    def __post_init__(self):
        tau = np.asarray(self.tau, dtype=float)
        object.__setattr__(self, "tau", tau)
        if self.direction not in DIRECTIONS:
            raise ValueError(f"direction must be one of {DIRECTIONS}, got {self.direction!r}")
        if self.kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {self.kind!r}")
        if tau.ndim != 2 or tau.shape[1] != len(COLUMNS) or tau.shape[0] < 2:
            raise ValueError(f"tau must have shape (T >= 2, {len(COLUMNS)}), got {tau.shape}")
        if not np.all(np.isfinite(tau)):
            raise ValueError("tau contains NaN or inf")
        values = (self.dt, self.dx_b, self.dy_b, self.dpsi, *self.grid_point)
        if not all(math.isfinite(v) for v in values) or self.dt <= 0:
            raise ValueError("dt, displacements and grid point must be finite (dt > 0)")
        object.__setattr__(self, "grid_point", tuple(float(v) for v in self.grid_point))

    @property
    def T(self) -> int:
        """Number of samples."""
        return int(self.tau.shape[0])

    @property
    def duration(self) -> float:
        """(T - 1) * dt, seconds from the first to the last sample."""
        return (self.T - 1) * self.dt

    @property
    def initial_state(self) -> np.ndarray:
        """(r, beta, V) at the first sample."""
        return self.tau[0, :3].copy()

    @property
    def terminal_state(self) -> np.ndarray:
        """(r, beta, V) at the last sample."""
        return self.tau[-1, :3].copy()

    @property
    def displacement(self) -> tuple[float, float, float]:
        return (self.dx_b, self.dy_b, self.dpsi)

    def landing_gap(self, radius: float) -> float:
        """How far the flip lands from a circle touching the one it leaves (m).

        The tasks chain touching circles of one ``radius`` driven in opposite senses.  The
        flip leaves its first circle tangentially (centre ``radius`` to the inside of the
        start velocity) and ends in a drift the other way round (centre ``radius`` to the
        other side of the end velocity); the planner chooses where on the first circle to
        leave, so the flip can land on the next circle exactly when the two centres are
        2 ``radius`` apart.  Returns that distance minus 2 ``radius``: 0 for a flip that fits,
        > 0 for one that ends outside the next circle, < 0 inside.  From the stored
        displacement (initial body frame) and the first and last sideslip."""
        if not (math.isfinite(radius) and radius > 0):
            raise ValueError(f"radius must be a positive number of metres, got {radius!r}")
        # Which side the first circle's centre lies on: left of the velocity for ccw.
        side = 1.0 if self.direction == "ccw_to_cw" else -1.0
        chi0 = float(self.tau[0, 1])  # start velocity direction in the start body frame
        chi1 = self.dpsi + float(self.tau[-1, 1])
        ax, ay = -side * radius * math.sin(chi0), side * radius * math.cos(chi0)
        bx = self.dx_b + side * radius * math.sin(chi1)
        by = self.dy_b - side * radius * math.cos(chi1)
        return math.hypot(bx - ax, by - ay) - 2.0 * radius

    def mirrored(self) -> Primitive:
        """The same manoeuvre reflected left-right: r, beta, delta, dy_b, dpsi change sign."""
        tau = self.tau * np.array([-1.0, -1.0, 1.0, 1.0, -1.0])
        r0, b0, v0 = self.grid_point
        return replace(
            self,
            direction=mirror_direction(self.direction),
            tau=tau,
            dy_b=-self.dy_b,
            dpsi=-self.dpsi,
            grid_point=(-r0, -b0, v0),
            info={**self.info, "mirrored_from": self.direction},
        )


def path_deviation(flip: Primitive, optimum: Primitive) -> float:
    """Largest distance (m) between two flips' CoM paths, sample by sample from the switch
    (each in its own start body frame, integrated from its samples by eq. xypsi) over the
    shorter one: how far a real flip strays from the optimum it was tracked from."""
    if abs(flip.dt - optimum.dt) > 1e-12:
        raise ValueError(f"the flips have different sample periods ({flip.dt} s, {optimum.dt} s)")
    n = min(flip.T, optimum.T)
    a = integrate_poses(flip.tau[:n], flip.dt)
    b = integrate_poses(optimum.tau[:n], optimum.dt)
    return float(np.max(np.hypot(a[:, 0] - b[:, 0], a[:, 1] - b[:, 1])))


def displacement_from_poses(poses: np.ndarray) -> tuple[float, float, float]:
    """(dx_b, dy_b, dpsi) of a pose sequence (N, 3) of (x, y, psi), psi continuous."""
    poses = np.asarray(poses, dtype=float)
    x0, y0, psi0 = poses[0]
    dx, dy = poses[-1, 0] - x0, poses[-1, 1] - y0
    c, s = math.cos(psi0), math.sin(psi0)
    dpsi = float(np.sum(np.diff(np.unwrap(poses[:, 2]))))
    return (c * dx + s * dy, -s * dx + c * dy, dpsi)


def integrate_poses(tau: np.ndarray, dt: float, pose0=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Poses (T, 3) from the reduced-state samples by eq. xypsi (trapezoidal rule)."""
    tau = np.asarray(tau, dtype=float)
    r, beta, v = tau[:, 0], tau[:, 1], tau[:, 2]
    psi = pose0[2] + np.concatenate([[0.0], np.cumsum(0.5 * (r[1:] + r[:-1]) * dt)])
    vx, vy = v * np.cos(psi + beta), v * np.sin(psi + beta)
    x = pose0[0] + np.concatenate([[0.0], np.cumsum(0.5 * (vx[1:] + vx[:-1]) * dt)])
    y = pose0[1] + np.concatenate([[0.0], np.cumsum(0.5 * (vy[1:] + vy[:-1]) * dt)])
    return np.stack([x, y, psi], axis=1)
