"""Compensation of the actuators' transport delay: the state predicted over the delay.

A command sent at control step k reaches the actuators ``delay`` seconds later (then passes
their first-order lags), so a controller acting on the measured state acts on a state that
is ``delay`` old by the time its command bites. :class:`DelayPredictor` (Smith-predictor
style) keeps the commands sent over the last ``delay`` seconds and predicts the state at the
end of the horizon from the measured one; :class:`mjdrift.control.controllers.
DriverController` hands that prediction to its driver when ``params.toml
[delay_compensation] enabled`` is set.

The horizon is the environment's delay minus ``tuned_delay``, the delay the controllers and
the primitive library were tuned with (10 ms): at it the prediction is the identity, so the
drivers see the world they were tuned in, and beyond it the excess is predicted away.

Two models (``bicycle``):

- kinematic: the body-frame velocity (u, v) and the yaw rate r held over the horizon; the yaw
  advances by r h and the position by the exact integral of the turning velocity. It needs no
  command;
- bicycle: the design model (:func:`mjdrift.design.bicycle.full_dynamics`) integrated (RK4)
  over the horizon with the commands already in the pipe, passed through the actuators'
  lags (``[steering]`` / ``[drive]`` time constants); the actuators' present values are the
  predictor's own estimate, the same delay and lag run on every command sent.

Units SI; states are the world-frame full state (x, y, psi, xdot, ydot, psidot).
"""

from __future__ import annotations

import functools
import math
from collections import deque
from collections.abc import Sequence

import numpy as np

from mjdrift.params import Params


def kinematic_advance(state: Sequence[float], h: float) -> np.ndarray:
    """``state`` advanced by ``h`` seconds at constant body-frame velocity and yaw rate."""
    x, y, psi, xd, yd, r = (float(v) for v in state)
    if h <= 0:
        return np.array([x, y, psi, xd, yd, r])
    c0, s0 = math.cos(psi), math.sin(psi)
    u, v = c0 * xd + s0 * yd, -s0 * xd + c0 * yd  # body frame
    psi1 = psi + r * h
    c1, s1 = math.cos(psi1), math.sin(psi1)
    if abs(r * h) > 1e-9:
        # integral over the horizon of R(psi + r s) ds = [[S, -C], [C, S]] / r
        sa, ca = (s1 - s0) / r, (c0 - c1) / r
    else:
        sa, ca = h * c0, h * s0
    dx, dy = sa * u - ca * v, ca * u + sa * v
    return np.array([x + dx, y + dy, psi1, c1 * u - s1 * v, s1 * u + c1 * v, r])


class DelayPredictor:
    """Predicts the state ``horizon`` ahead from the measured one and the commands sent.

    ``delay`` (s): the actuators' transport delay (steering, drive); ``dt`` the control
    period; ``horizon`` (s, at most the delay) how far ahead to predict. :meth:`predict`
    before the controller, :meth:`push` with the command it sent after.
    """

    def __init__(self, delay: tuple[float, float], dt: float, horizon: float,
                 command: Sequence[float] = (0.0, 0.0), *, bicycle=None,
                 time_constants: tuple[float, float] = (0.0, 0.0), substeps: int = 1):
        if dt <= 0:
            raise ValueError(f"control period must be positive, got {dt}")
        self.dt = dt
        self.delay_steps = tuple(int(round(d / dt)) for d in delay)
        self.steps = max(0, int(round(horizon / dt)))
        self.horizon = self.steps * dt
        self.bicycle = bicycle
        self.substeps = max(1, int(substeps))
        self._advance = None  # the compiled bicycle integrator, built at first use
        self._decay = tuple(math.exp(-dt / tau) if tau > 0 else 0.0 for tau in time_constants)
        n = max(self.delay_steps) + 1
        command = (float(command[0]), float(command[1]))
        # the commands sent, oldest first; the last n steps are still in the pipe
        self.sent: deque[tuple[float, float]] = deque([command] * n, maxlen=n)
        self.actuators = list(command)  # estimated (delta, omega) at the actuators now

    @classmethod
    def for_environment(cls, env, params: Params, command: Sequence[float] = (0.0, 0.0)
                        ) -> DelayPredictor:
        """The predictor for the environment ``env`` runs in: its physics' delay (the
        perturbation's, else ``params.toml``'s) and ``params``' [delay_compensation]."""
        # the platform the physics was built from (a real car: its identified delay)
        platform = getattr(env.physics, "params", None) or params
        perturbation = getattr(env.physics, "perturbation", None)
        override = None if perturbation is None else perturbation.delay
        delay = ((platform.steering.delay, platform.drive.delay) if override is None
                 else (override, override))
        dc = params.delay_compensation
        horizon = max(0.0, max(delay) - dc.tuned_delay)
        bicycle = None
        if dc.bicycle:
            from mjdrift.design.bicycle import load_bicycle

            bicycle = load_bicycle()
        return cls(delay, params.sim.control_dt, horizon, command, bicycle=bicycle,
                   time_constants=(platform.steering.time_constant,
                                   platform.drive.time_constant))

    def pending(self, actuator: int) -> list[float]:
        """The commands of one actuator (0 steering, 1 drive) that reach it over the next
        steps of the horizon, in order (the oldest sent first)."""
        n = self.delay_steps[actuator]
        sent = list(self.sent)
        if n == 0:
            return [sent[-1][actuator]] * self.steps
        queue = [c[actuator] for c in sent[len(sent) - n:]]
        return (queue + [queue[-1]] * self.steps)[:self.steps]

    def predict(self, state: Sequence[float]) -> np.ndarray:
        """The state ``horizon`` ahead of the measured ``state``."""
        if self.steps == 0:
            return np.asarray(state, dtype=np.float64)
        if self.bicycle is None:
            return kinematic_advance(state, self.horizon)
        return self._bicycle_advance(np.asarray(state, dtype=np.float64))

    def _bicycle_advance(self, X: np.ndarray) -> np.ndarray:
        if self._advance is None:
            self._advance = _bicycle_integrator(self.bicycle, self.steps, self.substeps,
                                                self.dt, self._decay)
        # one flat input: a CasADi call costs mostly its argument conversion
        out = self._advance(X.tolist() + self.actuators + self.pending(0) + self.pending(1))
        out = np.asarray(out, dtype=np.float64).reshape(6)
        if not np.all(np.isfinite(out)):  # outside the model's reach: the kinematic advance
            return kinematic_advance(X, self.horizon)
        return out

    def push(self, command: Sequence[float]) -> None:
        """Record the command sent this step; the actuator estimate moves one step on with
        the command that reaches them now."""
        command = (float(command[0]), float(command[1]))
        self.sent.append(command)
        for i in (0, 1):
            n = self.delay_steps[i]
            arriving = self.sent[len(self.sent) - 1 - n][i]
            self.actuators[i] = arriving + (self.actuators[i] - arriving) * self._decay[i]


@functools.lru_cache(maxsize=8)
def _bicycle_integrator(p, steps: int, substeps: int, dt: float, decay: tuple[float, float]):
    """A CasADi function ``[X, actuators, steer[steps], drive[steps]] -> X`` (one flat
    input vector) that integrates
    :func:`~mjdrift.design.bicycle.full_dynamics` (RK4, ``substeps`` per control step) while
    the actuators (delta, omega) follow the commands through their first-order lags (exact
    per sub-step, ``decay`` per control step)."""
    import casadi as ca

    from mjdrift.design.bicycle import full_dynamics

    z = ca.SX.sym("z", 8 + 2 * steps)
    X0, a0, steer, drive = z[:6], z[6:8], z[8:8 + steps], z[8 + steps:]
    h = dt / substeps
    d = [di ** (1.0 / substeps) for di in decay]
    dm = [di ** (0.5 / substeps) for di in decay]  # the lag's value half a sub-step on
    X, a = X0, [a0[0], a0[1]]
    for k in range(steps):
        target = (steer[k], drive[k])
        for _ in range(substeps):
            mid = [t + (ai - t) * m for ai, t, m in zip(a, target, dm, strict=True)]
            nxt = [t + (ai - t) * di for ai, t, di in zip(a, target, d, strict=True)]
            u0, um, u1 = ca.vertcat(*a), ca.vertcat(*mid), ca.vertcat(*nxt)
            k1 = full_dynamics(X, u0, p)
            k2 = full_dynamics(X + 0.5 * h * k1, um, p)
            k3 = full_dynamics(X + 0.5 * h * k2, um, p)
            k4 = full_dynamics(X + h * k3, u1, p)
            X = X + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
            a = nxt
    return ca.Function("delay_advance", [z], [X])
