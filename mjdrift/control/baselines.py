"""Baselines for consecutive drift without the primitive planner (issue 7, paper section V).

Two drivers (:class:`mjdrift.control.controllers.Driver`: ``__call__(state, t) -> (delta,
omega)``, ``mode``, ``target_index``, ``events``, ``transitions``, ``busy``):

- ``no_planner`` (:class:`NoPlannerDriver`): the entry manoeuvre, then the sustained-drift
  controller alone; its target circle is switched to the next circle when the car passes the
  two circles' tangency point (:class:`Crossing`). No primitives, no data-driven control.
- ``model_inversion`` (:class:`ModelInversionDriver`): the same entry, then the bicycle-model
  inversion controller (:mod:`mjdrift.control.model_inversion`) on every circle, its target
  (and the sign of its sideslip reference) switched at the same crossing points.

Both drive every circle with one feedback law; the sideslip flip at a crossing is left to that
law. For the log and the metrics the flip is labelled like the planner's inertia drift: mode
``inertia`` from the switch until |e_slip| against the new circle is below the planner's
eps_slip (params.toml [planner] handover_e_slip) or for at most ``flip_timeout`` s, then
``sustained`` again. So the settled window excludes the same kind of transient for every
method. A transition *succeeded* when the drift on the new circle then settles (the planner's
eps_init thresholds, held for [settle] hold s; :class:`~mjdrift.control.settle.SettleMonitor`)
within the planner's settle_timeout and before the next switch - the planner's judgement.

Settings: ``config/baselines.toml`` (:func:`load_baselines_config`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mjdrift.control.controllers import ModeEvent
from mjdrift.control.entry import EntryManoeuvre
from mjdrift.control.model_inversion import InversionGains, ModelInversionController
from mjdrift.control.settle import SettleMonitor
from mjdrift.design.bicycle import load_bicycle
from mjdrift.geometry import Circle, drift_errors, lateral_acceleration, wrap_angle
from mjdrift.params import (
    CONFIG_DIR,
    ParameterError,
    Params,
    SettleParams,
    build_section,
    check_schema,
    read_toml,
)
from mjdrift.tasks import Task, task_crossings

BASELINES_FILE = CONFIG_DIR / "baselines.toml"
BASELINES = ("no_planner", "model_inversion")


# --- settings --------------------------------------------------------------------------------

@dataclass(frozen=True)
class CrossingParams:
    """When a baseline switches to the next circle, and how its flip is labelled
    (``baselines.toml`` [crossing])."""

    dwell: float  # revolutions on a circle before its crossing point may switch the target
    gate: float  # m, the car must pass within this distance of the tangency point
    flip_timeout: float  # s, longest time after a switch that is labelled "inertia"

    def validate(self, where: str) -> None:
        for name in ("gate", "flip_timeout"):
            if getattr(self, name) <= 0:
                raise ParameterError(f"{where}.{name}: must be > 0, got {getattr(self, name)}")
        if self.dwell < 0:
            raise ParameterError(f"{where}.dwell: must be >= 0, got {self.dwell}")


@dataclass(frozen=True)
class BaselinesConfig:
    """All baseline settings (``baselines.toml``)."""

    crossing: CrossingParams
    model_inversion: InversionGains
    source: str = "<memory>"


_SECTIONS = {"crossing": CrossingParams, "model_inversion": InversionGains}


def load_baselines_config(path: str | Path | None = None) -> BaselinesConfig:
    """Load and validate the baseline settings (default: the packaged ``baselines.toml``);
    every problem raises :class:`~mjdrift.params.ParameterError` naming file and key."""
    path = Path(path) if path is not None else BASELINES_FILE
    data = read_toml(path)
    check_schema(data, path)
    unknown = sorted(set(data) - set(_SECTIONS) - {"schema_version"})
    if unknown:
        raise ParameterError(f"{path}: unknown section(s) {', '.join(unknown)} "
                             f"(known: {', '.join(_SECTIONS)})")
    built = {}
    for name, cls in _SECTIONS.items():
        if name not in data:
            raise ParameterError(f"{path}: missing section [{name}]")
        built[name] = build_section(cls, data[name], f"{path}[{name}]")
    return BaselinesConfig(**built, source=str(path))


# --- the drivers -----------------------------------------------------------------------------

class CrossingDriver:
    """Entry, then one drift controller on every circle, retargeted at the crossing points.

    Subclasses provide :meth:`_drift` (the command on the current target) and
    :meth:`_retarget` (point the controller at a new circle). ``state`` arguments are the full
    state (x, y, psi, xdot, ydot, psidot) the driver sees, world frame, SI units; ``t`` in s.
    """

    name = "crossing"

    def __init__(self, task: Task, params: Params, wheel_radius: float,
                 config: BaselinesConfig, settle_filter: float = 0.0):
        self.task = task
        self.params = params
        self.config = config
        self.c = config.crossing
        self.dt = params.sim.control_dt
        self.settle_filter = settle_filter
        self.entry = EntryManoeuvre.for_task(task, params, wheel_radius)
        self.sustained = self.entry.sustained
        self.crossings = task_crossings(task)
        self.mode = "entry"
        self.target_index = 0
        self.events: list[ModeEvent] = [ModeEvent(0.0, "entry", 0, "start: run-up")]
        self.transitions: list[dict] = []
        self.monitor = self._monitor(0, params.settle)
        self._pending: dict | None = None  # the last hand-over, until its drift settles
        self._pending_monitor: SettleMonitor | None = None
        self._switch_due = False
        self._revolutions = 0.0
        self._bearing: float | None = None
        self._prev_xy: np.ndarray | None = None
        self._last_command = (0.0, 0.0)

    @property
    def busy(self) -> bool:
        """A flip is under way or its hand-over has not been judged yet."""
        return self.mode == "inertia" or self._pending is not None

    def begin_in_drift(self, state: np.ndarray, t: float, command: tuple[float, float]) -> None:
        """Start in the sustained drift on circle 0 the car is already in (no entry)."""
        self.sustained.reset(alat=lateral_acceleration(state))
        self.mode = "sustained"
        self._revolutions, self._bearing = 0.0, None
        self._last_command = command
        self._entry_settled(state)
        self.events.append(ModeEvent(t, "sustained", 0, "drift start"))

    # --- subclass hooks ----------------------------------------------------------------------
    def _drift(self, state: np.ndarray) -> tuple[float, float]:
        raise NotImplementedError

    def _retarget(self, circle: Circle) -> None:
        raise NotImplementedError

    def _entry_settled(self, state: np.ndarray) -> None:
        """Called once when the entry has settled (the drift controller takes over)."""

    # --- helpers -----------------------------------------------------------------------------
    def _monitor(self, index: int, thresholds: SettleParams) -> SettleMonitor:
        return SettleMonitor(self.task.circles[index], self.task.beta_ref_of(index), thresholds,
                             self.dt, self.settle_filter)

    def _init_thresholds(self) -> SettleParams:
        p = self.params.planner
        return SettleParams(p.init_e_pos, p.init_e_slip, p.init_e_dir, self.params.settle.hold)

    def _advance_revolutions(self, state: np.ndarray) -> None:
        circle = self.task.circles[self.target_index]
        bearing = math.atan2(state[1] - circle.center[1], state[0] - circle.center[0])
        if self._bearing is not None:
            self._revolutions += circle.yaw_rate_sign * wrap_angle(bearing - self._bearing) \
                / (2.0 * math.pi)
        self._bearing = bearing

    def _errors(self, state: np.ndarray) -> tuple[float, float, float]:
        x, y, psi, xdot, ydot, _ = state
        beta = wrap_angle(math.atan2(ydot, xdot) - psi)
        k = self.target_index
        return drift_errors(x, y, psi, beta, self.task.circles[k], self.task.beta_ref_of(k))

    # --- the loop ----------------------------------------------------------------------------
    def __call__(self, state: np.ndarray, t: float) -> tuple[float, float]:
        xy = np.array(state[:2], dtype=float)
        if self.mode == "entry":
            command = self.entry(state, t)
            if self.entry.phase == "drift" and self.monitor.update(state, t):
                self.mode = "sustained"
                self._revolutions, self._bearing = 0.0, None
                self._entry_settled(state)
                self.events.append(ModeEvent(t, "sustained", 0, "entry settled"))
            self._prev_xy = xy
            self._last_command = command
            return command
        if self._switch_due:
            self._switch(state, t)
        elif self._crossed(xy):
            if self._pending is not None or self.mode == "inertia":
                # Judge the previous hand-over now and switch on the next step: the runner
                # may end the episode in between (every transition then has an outcome).
                self._close_open_transition(t)
                self._switch_due = True
            else:
                self._switch(state, t)
        self._prev_xy = xy
        self._advance_revolutions(state)
        command = self._drift(state)
        self._judge(state, t)
        self._last_command = command
        return command

    def _crossed(self, xy: np.ndarray) -> bool:
        if not self.crossings or self._prev_xy is None or self._revolutions < self.c.dwell:
            return False
        return self.crossings[self.target_index].passed(self._prev_xy, xy, self.c.gate)

    def _close_open_transition(self, t: float) -> None:
        record = self.transitions[-1]
        if self.mode == "inertia":
            record["failure"] = "next crossing reached before the sideslip flipped"
        else:
            record["failure"] = "not settled before the next crossing"
        self._pending = None
        self._pending_monitor = None
        if self.mode == "inertia":
            self.mode = "sustained"
            self.events.append(ModeEvent(t, "sustained", self.target_index,
                                             "flip unfinished at the next crossing"))

    def _switch(self, state: np.ndarray, t: float) -> None:
        self._switch_due = False
        x, y, psi, xdot, ydot, psidot = state
        reduced = [float(psidot), float(wrap_angle(math.atan2(ydot, xdot) - psi)),
                   float(math.hypot(xdot, ydot))]
        origin = self.target_index
        self.target_index = self.task.next_index(origin)
        circle = self.task.circles[self.target_index]
        self._retarget(circle)
        self._revolutions, self._bearing = 0.0, None
        direction = "ccw_to_cw" if circle.direction == "cw" else "cw_to_ccw"
        record = {"t_switch": t, "from": origin, "to": self.target_index,
                  "direction": direction, "state": reduced,
                  "position": [float(x), float(y)], "settled": False}
        self.transitions.append(record)
        self.mode = "inertia"
        self.events.append(ModeEvent(t, "inertia", self.target_index,
                                         f"crossing point passed: switch {direction}"))

    def _judge(self, state: np.ndarray, t: float) -> None:
        """End the flip label, then judge the pending hand-over."""
        p = self.params.planner
        if self.mode == "inertia":
            record = self.transitions[-1]
            e_slip, e_pos, e_dir = self._errors(state)
            reached = abs(e_slip) <= p.handover_e_slip
            if reached or t - record["t_switch"] >= self.c.flip_timeout - 1e-9:
                record.update({"t_handover": t,
                               "actual": {"e_slip": e_slip, "e_pos": e_pos, "e_dir": e_dir},
                               "ended_by": "sideslip reached" if reached else "flip timeout"})
                self.mode = "sustained"
                self._pending = record
                self._pending_monitor = self._monitor(self.target_index,
                                                      self._init_thresholds())
                self.events.append(ModeEvent(t, "sustained", self.target_index,
                                                 f"flip ended ({record['ended_by']})",
                                                 dict(record["actual"])))
            return
        if self._pending is not None:
            waited = t - self._pending["t_handover"]
            if self._pending_monitor.update(state, t):
                self._pending["settled"] = True
                self._pending["settled_after_s"] = waited
                self._pending = None
            elif waited > p.settle_timeout:
                self._pending["failure"] = f"did not settle within {p.settle_timeout:g} s"
                self._pending = None


class NoPlannerDriver(CrossingDriver):
    """``no_planner``: the sustained-drift controller alone, retargeted at each crossing
    (``set_target`` to the next circle and its sideslip sign, integrators cleared as the
    planner does at its hand-overs)."""

    name = "no_planner"

    def _drift(self, state: np.ndarray) -> tuple[float, float]:
        return self.sustained(state)

    def _retarget(self, circle: Circle) -> None:
        self.sustained.set_target(circle, self.task.beta_ref)
        self.sustained.reset()


class ModelInversionDriver(CrossingDriver):
    """``model_inversion``: the bicycle-model inversion controller on every circle after the
    entry (which still uses the sustained-drift controller, as for every method)."""

    name = "model_inversion"

    def __init__(self, task: Task, params: Params, wheel_radius: float,
                 config: BaselinesConfig, settle_filter: float = 0.0, bike=None):
        super().__init__(task, params, wheel_radius, config, settle_filter)
        self.bike = bike if bike is not None else load_bicycle()
        self.inversion = ModelInversionController(params, self.bike, config.model_inversion,
                                                  task.circles[0], task.beta_ref)

    def _entry_settled(self, state: np.ndarray) -> None:
        self.inversion.start(*self._last_command)

    def _drift(self, state: np.ndarray) -> tuple[float, float]:
        return self.inversion(state)

    def _retarget(self, circle: Circle) -> None:
        self.inversion.set_target(circle, self.task.beta_ref)


def make_baseline_driver(name: str, task: Task, params: Params, wheel_radius: float,
                         settle_filter: float = 0.0,
                         config: BaselinesConfig | None = None) -> CrossingDriver:
    """The baseline driver ``name`` (one of :data:`BASELINES`) for ``task``."""
    config = config if config is not None else load_baselines_config()
    if name == "no_planner":
        return NoPlannerDriver(task, params, wheel_radius, config, settle_filter)
    if name == "model_inversion":
        return ModelInversionDriver(task, params, wheel_radius, config, settle_filter)
    raise ValueError(f"unknown baseline {name!r} (known: {', '.join(BASELINES)})")
