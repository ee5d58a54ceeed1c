"""The drift start (``start="drift"``): the car put into a sustained drift on circle 0 and held
there by the sustained-drift controller until it has settled (``params.toml [settle]``, true
state); the state reached is cached and every later episode starts from it.
"""

from __future__ import annotations

import math

from mjdrift.control.settle import SettleMonitor
from mjdrift.control.sustained import SustainedDriftController
from mjdrift.params import Params
from mjdrift.run_settings import MetricsConfig
from mjdrift.sim.car import Car, Snapshot, StartState
from mjdrift.sim.physics import SimulationError
from mjdrift.tasks import Task


class SettledDriftStart:
    """``drift_start(car)`` (:data:`mjdrift.sim.env.DriftStart`) for ``task``: leaves ``car``
    in the settled drift; :class:`SimulationError` when it does not settle within
    ``metrics.toml [episode] max_time_base`` s."""

    def __init__(self, task: Task, params: Params, settings: MetricsConfig):
        self.task, self.params, self.settings = task, params, settings
        self.snapshot: Snapshot | None = None

    def __call__(self, car: Car) -> None:
        if self.snapshot is None:
            self.snapshot = self._settle(car)
        car.restore(self.snapshot)

    def _settle(self, car: Car) -> Snapshot:
        physics, circle, p = car.physics, self.task.circles[0], self.params
        # Speed from the point-mass rule of a sliding car, V^2 / R = mu g.
        mu_g = p.tyre.friction * physics.perturbation.friction_scale * p.sim.gravity
        controller = SustainedDriftController(p, circle, self.task.beta_ref,
                                              physics.wheel_radius)
        controller.reset(alat=mu_g)
        pose, velocity, wheel_speed, command = controller.steady_start(
            math.sqrt(mu_g * circle.radius))
        car.place(StartState(pose, velocity, wheel_speed, command))
        monitor = SettleMonitor(circle, self.task.beta_ref_of(0), p.settle, p.sim.control_dt)
        limit = int(round(self.settings.episode.max_time_base / p.sim.control_dt))
        for _ in range(limit):
            if monitor.update(car.state, physics.time_s):
                return car.snapshot()
            # The true state, no sensing: the noise stream is the episode's alone.
            car.hold(*car.saturate(*controller(car.state)))
            car.step()
        raise SimulationError(
            f"drift start: the sustained drift on circle 0 did not settle within "
            f"{limit * p.sim.control_dt:g} s", physics.time_s, "start")
