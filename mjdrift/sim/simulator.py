"""The drift environment driven one call at a time, for offline tools (calibration rollouts,
identification, evaluation, benchmarks): ``reset(pose, velocity)``, ``step(delta, omega)``,
read state; a failure raises instead of ending an episode.

Every step goes through the environment of :func:`mjdrift.sim.env.make_environment` (the
same saturation, checks and sensing as a closed-loop run), without a recorder (no log) or a
target schedule. Frames and units: :mod:`mjdrift.sim.physics`.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from mjdrift.params import Params, load_params
from mjdrift.run_settings import load_metrics_config
from mjdrift.sim.car import StartState
from mjdrift.sim.env import NOMINAL, make_environment
from mjdrift.sim.estimation import EstimatorFactory
from mjdrift.sim.physics import (  # noqa: F401  (the platform's names, for the offline tools)
    CAR_FILE,
    CHASSIS,
    SCENE_FILE,
    CarPhysics,
    Perturbation,
    SimulationError,
    reduced_from_full,
)
from mjdrift.tasks import load_task


@dataclass
class StepResult:
    """What one control step returns: the true state and what the controller may see."""

    state: np.ndarray  # true full state
    measured: np.ndarray  # full state the controller sees (estimate under noise)


@dataclass(frozen=True)
class SimSnapshot:
    """A :class:`Simulator`'s whole state at one control step, for :meth:`Simulator.restore`
    on the simulator it was taken from: ``data`` a copy of every mjData field (state, actuator
    activations and delay histories, warm start, warning counts, time), ``episode`` the
    Python side of the episode (the environment's, task's, car's and sensor's attributes)
    and ``shared`` what ``episode`` refers to without owning it (the simulator's own objects
    and the views into its mjData)."""

    owner: Simulator
    data: mujoco.MjData
    episode: tuple[dict[str, Any], ...]
    shared: tuple[Any, ...]


def _backed_by_mujoco(value: Any) -> bool:
    """A numpy array whose memory is not numpy's (a view into mjData or mjModel): restoring
    the mjData copy restores it, and it must stay the same view."""
    base = value
    while isinstance(base, np.ndarray):
        base = base.base
    return base is not None and isinstance(value, np.ndarray)


def _copied(episode: tuple[dict[str, Any], ...], shared: tuple[Any, ...]
            ) -> tuple[dict[str, Any], ...]:
    """A deep copy of ``episode`` that refers to ``shared``'s objects themselves."""
    return copy.deepcopy(episode, {id(v): v for v in shared})


class Simulator:
    """The car at the control rate: reset, step(delta, omega), read state; fails loudly.

    ``noise`` adds motion-capture pose noise and makes ``measured`` an estimate (as on the
    paper's real car; ``estimator`` the sensor's estimator factory, default the pose filter of
    :mod:`mjdrift.sim.estimation`); otherwise the controller sees the true state.
    Deterministic for a given seed. :meth:`snapshot` and :meth:`restore` return it to an
    earlier step (without noise), bit for bit as if it had been run there again.
    """

    def __init__(self, params: Params | None = None, perturbation: Perturbation = NOMINAL, *,
                 noise: bool = False, seed: int = 0, scene: Path = SCENE_FILE,
                 estimator: EstimatorFactory | None = None):
        self.params = params if params is not None else load_params()
        self.perturbation = perturbation
        self.env = make_environment(load_task("circle"), perturbation, noise=noise, seed=seed,
                                    start=StartState((0.0, 0.0, 0.0)), params=self.params,
                                    settings=load_metrics_config(), scene=scene,
                                    estimator=estimator)
        self.physics: CarPhysics = self.env.physics
        self.model = self.physics.raw_model
        self.data = self.physics.raw_data
        self.task = self.env.task
        self.substeps = self.params.sim.substeps
        self.control_dt = self.params.sim.control_dt
        self.noise, self.seed = noise, seed
        self.reset()

    @property
    def time(self) -> float:
        return self.physics.time_s

    @property
    def measured(self) -> np.ndarray:
        """The full state the controller sees (true, or the Kalman estimate under noise)."""
        return self.task.sensor.measured

    @property
    def command(self) -> np.ndarray:
        """The command held now, (delta, omega) after saturation."""
        return np.array(self.task.car.command)

    @property
    def wheel_radius(self) -> float:
        return self.physics.wheel_radius

    def reset(self, pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
              velocity: tuple[float, float, float] = (0.0, 0.0, 0.0), *,
              wheel_speed: float | None = None,
              command: tuple[float, float] | None = None) -> np.ndarray:
        """Start at CoM pose (x, y, psi) with world velocity (xdot, ydot, psidot).

        ``wheel_speed`` defaults to rolling without slip; ``command`` (delta, omega) defaults
        to (0, wheel_speed) and pre-fills the actuator filters and delay buffers with it, so a
        run can start in steady motion without a start-up transient. Returns the full state.
        """
        self.task.start = StartState(tuple(pose), tuple(velocity), wheel_speed, command)
        self.env.reset()
        return self.task.sensor.true

    def _check_command(self, delta: float, omega: float) -> tuple[float, float]:
        return self.task.car.saturate(delta, omega)

    def step(self, delta: float, omega: float) -> StepResult:
        """Hold (delta, omega) for one control period; return the new states."""
        return StepResult(self.advance(delta, omega), self.measured)

    def advance(self, delta: float, omega: float) -> np.ndarray:
        """:meth:`step` without the :class:`StepResult`: the new true full state (the
        controller's view is ``measured``). Raises ValueError for a non-finite command and
        :class:`SimulationError` when the simulation fails."""
        self.task.car.saturate(delta, omega)  # ValueError naming a non-finite command
        if self.task.error is not None:  # failed before: the state is not to be stepped on
            raise self.task.error
        self.env.step((delta, omega))
        if self.task.error is not None:
            raise self.task.error
        return self.task.sensor.true

    # --- snapshots -----------------------------------------------------------------------
    def _holders(self) -> tuple[Any, ...]:
        """The objects whose attributes carry the episode's Python-side state."""
        task = self.task
        return (self.env, task, task.car, task.sensor)

    def _shared(self) -> tuple[Any, ...]:
        """What the episode's state refers to but a snapshot must not copy: the holders, the
        physics, MuJoCo's structs and the views into them."""
        holders = self._holders()
        keep = [*holders, self, self.physics, self.physics.model, self.physics.data,
                self.model, self.data]
        for holder in holders:
            keep += [v for v in vars(holder).values() if _backed_by_mujoco(v)]
        return tuple(keep)

    def snapshot(self) -> SimSnapshot:
        """The simulator as it is now, for :meth:`restore`: every later step from the restored
        snapshot gives the same bits as the run that reached it (the same calls again from
        :meth:`reset`), at the cost of one mjData copy.

        Not under ``noise``: the estimator's state is not captured (ValueError)."""
        if self.task.sensor.noise:
            raise ValueError("a simulator with pose noise cannot be snapshot: its estimator's "
                             "state is not captured (replay the run instead)")
        shared = self._shared()
        episode = tuple(dict(vars(h)) for h in self._holders())
        return SimSnapshot(self, copy.copy(self.data), _copied(episode, shared), shared)

    def restore(self, snapshot: SimSnapshot) -> np.ndarray:
        """Return to ``snapshot`` (taken from this simulator; it stays usable for more
        restores). Returns the full state."""
        if snapshot.owner is not self:
            raise ValueError("a snapshot restores only the simulator it was taken from")
        mujoco.mj_copyData(self.data, self.model, snapshot.data)
        # A copy each time: the run from here changes the mutable parts (lists, generators).
        episode = _copied(snapshot.episode, snapshot.shared)
        for holder, attributes in zip(self._holders(), episode, strict=True):
            vars(holder).clear()
            vars(holder).update(attributes)
        return self.task.sensor.true

    # --- convenience reads ---------------------------------------------------------------
    def full_state(self) -> np.ndarray:
        return self.physics.full_state()

    def reduced_state(self) -> np.ndarray:
        return self.physics.reduced_state()

    def measured_reduced_state(self) -> np.ndarray:
        return reduced_from_full(self.measured)
