"""The controller contract, and the project's controllers as plug-ins.

A controller (:class:`Controller`) is any callable ``controller(timestep) -> (delta, omega)``:
front wheel angle (rad, + left) and wheel speed (rad/s) from a dm_env ``TimeStep`` whose
observation is :class:`mjdrift.sim.env.DriftTask`'s (``state``, ``reduced``, ``errors``,
``target``, ...), with an optional ``reset(env)`` called at the start of each episode.

A controller that plans its own switches (:class:`SwitchingController`) also exposes ``mode``
("entry", "sustained", "inertia"), ``target_index`` (its target circle), ``busy`` (a transition
still being judged) and ``events`` (:class:`ModeEvent`); :func:`mjdrift.analysis.runner.run`
passes them to the task, so the log, laps and metrics follow them. The project's controllers
are built by :func:`make`::

    controller = mjdrift.controllers.make("planner", reference="table")

Inside, most of them are *drivers* (:class:`Driver`, ``driver(measured_state, t)``) behind the
:class:`DriverController` adapter; that interface is the project's own, not the contract.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from mjdrift.params import Params
from mjdrift.tasks import Task

# name: what it is (the command line's --controller choices)
CONTROLLERS = {
    "planner": "the primitive planner (entry + sustained drift on a single circle)",
    "sustained": "entry, then sustained drift on the first circle only",
    "no_planner": "sustained-drift controller, target switched at the tangency points",
    "model_inversion": "bicycle-model inversion, sideslip flipped at the tangency points",
    "rl": "deep-RL baseline: a PPO policy (numpy) from a settled drift, mjdrift/rl/",
}
# What drives several circles: the primitive planner or a baseline (mjdrift.control.baselines).
DRIVERS = ("planner", "no_planner", "model_inversion")


@dataclass(frozen=True)
class ModeEvent:
    """A switch of a controller: at time ``t`` (s) it entered ``mode`` on circle ``target``,
    for ``reason``; ``data`` holds what it predicted or measured there (JSON-ready)."""

    t: float
    mode: str
    target: int
    reason: str
    data: dict = field(default_factory=dict)


class Controller(Protocol):
    """What :func:`mjdrift.analysis.runner.run` drives the environment with: ``(delta,
    omega)`` (rad, rad/s) for a ``TimeStep``; ``reset(env)``, if it has one, is called at
    each episode's start (after ``env.reset()``)."""

    def __call__(self, timestep) -> Sequence[float]: ...


class SwitchingController(Controller, Protocol):
    """A controller that plans its own switches: the run passes its mode, target and whether
    a transition is still being judged to the task before every step."""

    mode: str  # "entry", "sustained" or "inertia"
    target_index: int  # index into task.circles of the circle it targets
    busy: bool
    events: list[ModeEvent]


class Driver(Protocol):
    """The project's controllers inside :class:`DriverController` (internal):
    ``driver(measured_state, t) -> (delta, omega)`` on the world-frame full state (x, y, psi,
    xdot, ydot, psidot) it sees, SI units, t in s, with the attributes of
    :class:`SwitchingController` (``busy`` optional)."""

    mode: str
    target_index: int
    events: list[ModeEvent]

    def __call__(self, state: np.ndarray, t: float) -> tuple[float, float]: ...

    def begin_in_drift(self, state: np.ndarray, t: float,
                       command: tuple[float, float]) -> None:
        """Start in the settled sustained drift on circle 0 the car is in (the environment's
        ``start="drift"``), holding ``command``, instead of with the entry from rest."""


class DriverController:
    """A :class:`Driver` as a :class:`SwitchingController`; the driver is built for the
    environment's task at :meth:`reset` by ``build(task, params, wheel_radius,
    settle_filter)``. With ``params.toml [delay_compensation] enabled`` the driver is handed
    the measured state predicted over the environment's actuator delay
    (:class:`mjdrift.control.delay.DelayPredictor`) instead of the measured state."""

    def __init__(self, name: str, build: Callable[..., Driver], config: dict | None = None):
        self.name = name
        self._build = build
        self.config = dict(config or {})  # recorded in the run's summary
        self.driver: Driver | None = None
        # params.toml [delay_compensation]: the driver sees the state predicted over the
        # actuators' delay (mjdrift.control.delay), None when it is off.
        self.predictor = None

    def reset(self, env) -> None:
        task = env.task
        self.driver = self._build(task.task, task.params, env.physics.wheel_radius,
                                  task.settings.window.settle_filter)
        self.predictor = None
        if task.params.delay_compensation.enabled:
            from mjdrift.control.delay import DelayPredictor

            predictor = DelayPredictor.for_environment(env, task.params, task.car.command)
            # A zero horizon (the delay the drivers were tuned at) predicts the identity: keep
            # the 100 Hz step free of it.
            self.predictor = predictor if predictor.steps else None
        if task.start == "drift":  # already drifting on circle 0: no entry
            self.driver.begin_in_drift(task.sensor.measured, env.physics.time_s,
                                       task.car.command)

    def __call__(self, timestep) -> tuple[float, float]:
        obs = timestep.observation
        if self.predictor is None:
            return self.driver(obs["state"], float(obs["time"]))
        command = self.driver(self.predictor.predict(obs["state"]), float(obs["time"]))
        self.predictor.push(command)
        return command

    # What the driver reports (mode, target, events, its transitions and references).
    @property
    def mode(self) -> str:
        return self.driver.mode

    @property
    def target_index(self) -> int:
        return self.driver.target_index

    @property
    def busy(self) -> bool:
        return bool(getattr(self.driver, "busy", False))

    @property
    def events(self) -> list[ModeEvent]:
        return list(self.driver.events) if self.driver is not None else []

    @property
    def transitions(self) -> list[dict] | None:
        return getattr(self.driver, "transitions", None)

    @property
    def references(self) -> list:
        return list(getattr(self.driver, "references", []))


def load_primitive_set(library: Path | None = None, reference: str = "table",
                       rebuild_table: bool = False):
    """The calibrated (real) primitives of ``library`` (default: the shipped ``primitives/``)
    for the planner, averaged by ``reference``; for ``"table"`` the library's lookup table,
    else its cached one, built at first use (minutes, announced:
    :func:`~mjdrift.datadriven.table_cache.table_for`; a damaged table of the library is
    refused unless ``rebuild_table``). Raises
    :class:`~mjdrift.primitives.library.LibraryError` naming the fix."""
    from mjdrift.datadriven.reference import PrimitiveSet
    from mjdrift.primitives.library import DEFAULT_DIR, load_library

    library = Path(library) if library is not None else DEFAULT_DIR
    primitives = load_library(library, kind="real")  # a bad library: its own error first
    table = None
    if reference == "table":
        from mjdrift.datadriven.table_cache import table_for

        table = table_for(library, rebuild=rebuild_table)
    return PrimitiveSet.from_library(primitives, reference, table=table)


def make_driver(task: Task, params: Params, wheel_radius: float,
                library: Path | None = None, settle_filter: float = 0.0,
                reference: str = "table", controller: str = "planner",
                primitives=None) -> Driver:
    """The driver for ``task``: entry + sustained drift for one circle, the primitive planner
    (with the real primitives of ``library``, averaged by ``reference``) for several.

    ``controller`` (one of :data:`CONTROLLERS`) other than "planner" picks a baseline of
    :mod:`mjdrift.control.baselines` instead, for any number of circles. ``settle_filter`` (s)
    is the time constant of the errors judged by the settle tests.
    """
    if controller not in DRIVERS:
        raise ValueError(f"unknown controller {controller!r} (known: {', '.join(DRIVERS)})")
    if controller != "planner":
        from mjdrift.control.baselines import make_baseline_driver

        return make_baseline_driver(controller, task, params, wheel_radius, settle_filter)
    if len(task.circles) == 1:
        from mjdrift.control.single_circle import SingleCircleDriver

        return SingleCircleDriver(task, params, wheel_radius, settle_filter)
    from mjdrift.control.planner import PlannerDriver
    from mjdrift.control.tracking import load_tracking_gains

    if primitives is None:
        primitives = load_primitive_set(library, reference)
    return PlannerDriver(task, params, wheel_radius, primitives, load_tracking_gains(),
                         settle_filter)


def make(name: str = "planner", *, library: str | Path | None = None,
         reference: str = "table", preload: bool = False,
         policy: str | Path | None = None, rebuild_table: bool = False,
         on_driver: Callable[[Driver], None] | None = None) -> DriverController:
    """The project's controller ``name`` (one of :data:`CONTROLLERS`).

    ``planner``: the primitive planner with the real primitives of ``library`` (default: the
    shipped library) averaged by ``reference`` (see ``mjdrift.datadriven.REFERENCE_METHODS``);
    on a one-circle task it is the entry and sustained drift. The library is loaded at the
    first multi-circle episode, or now with ``preload``. Raises ValueError for an unknown
    name and :class:`~mjdrift.primitives.library.LibraryError` for an unusable library (a
    damaged lookup table too, unless ``rebuild_table``: then one is built into the user cache).

    ``on_driver`` (planner only): called with every multi-circle planner built, before its
    episode (``mjdrift run --adapt`` attaches its adapter so).

    ``rl``: the trained PPO policy of ``policy`` (a ``.npz`` file; default the shipped policy
    trained for the episode's task, :func:`mjdrift.rl.policy.policy_for_task`) run with
    numpy (:class:`mjdrift.rl.controller.RLController`); for ``start="drift"`` environments
    (it has no entry from rest). Raises :class:`~mjdrift.rl.policy.PolicyError` (a
    ValueError) naming an unusable policy file.
    """
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r} (known: {', '.join(CONTROLLERS)})")
    if name == "rl":
        from mjdrift.rl.controller import RLController

        return RLController(policy)
    library = Path(library) if library is not None else None
    if name == "sustained":
        def build(task, params, wheel_radius, settle_filter):
            from mjdrift.control.single_circle import SingleCircleDriver

            single = Task(f"{task.name}[0]", task.radius, task.circles[:1], task.beta_ref,
                          task.start)
            return SingleCircleDriver(single, params, wheel_radius, settle_filter)

        return DriverController(name, build, {"controller": name})
    if name == "planner":
        primitives: dict[str, Any] = {}
        if preload:
            primitives["set"] = load_primitive_set(library, reference, rebuild_table)

        def build(task, params, wheel_radius, settle_filter):
            if len(task.circles) > 1 and "set" not in primitives:
                primitives["set"] = load_primitive_set(library, reference, rebuild_table)
            driver = make_driver(task, params, wheel_radius, library, settle_filter,
                                 reference, "planner", primitives=primitives.get("set"))
            if on_driver is not None and len(task.circles) > 1:
                on_driver(driver)
            return driver

        return DriverController(name, build, {"controller": name, "reference": reference,
                                              "library": None if library is None
                                              else str(library)})
    from mjdrift.control.baselines import load_baselines_config, make_baseline_driver

    config = load_baselines_config()  # fail now on a bad baselines.toml

    def build(task, params, wheel_radius, settle_filter):
        return make_baseline_driver(name, task, params, wheel_radius, settle_filter, config)

    return DriverController(name, build, {"controller": name})


def as_action(command) -> np.ndarray:
    """``(delta, omega)`` as the environment's action array."""
    return np.asarray(command, dtype=np.float64).reshape(2)
