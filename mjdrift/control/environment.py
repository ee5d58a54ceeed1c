"""The project's drift environment: :mod:`mjdrift.sim.env`'s task with the project's target
schedule (:mod:`mjdrift.control.schedule`), drift start (:mod:`mjdrift.control.drift_start`)
and state estimator (:mod:`mjdrift.control.estimator`, with ``[estimation] model_based``).

``mjdrift.load(task) -> control.Environment`` is :func:`load`; the gymnasium ids
(``mjdrift/Figure8-v0``, ...) are made by :func:`gym_environment`.
"""

from __future__ import annotations

from dm_control.rl import control

from mjdrift.control.drift_start import SettledDriftStart
from mjdrift.control.estimator import model_estimator_factory
from mjdrift.control.schedule import target_schedule
from mjdrift.params import Params, load_params
from mjdrift.run_settings import MetricsConfig, load_metrics_config
from mjdrift.sensing import SensingProfile
from mjdrift.sim import env as sim_env
from mjdrift.sim.car import StartState
from mjdrift.sim.estimation import EstimatorFactory
from mjdrift.sim.gym import DriftEnv
from mjdrift.sim.physics import Perturbation
from mjdrift.tasks import Task, load_task


def load(task: str | Task = "figure8", *, friction_scale: float = 1.0,
         delay_ms: float | None = None, noise: bool = False, seed: int | None = None,
         start: str | StartState = "rest", time_limit: float | None = None,
         laps: int | None = None, params: Params | None = None,
         settings: MetricsConfig | None = None, record_frames: bool = False,
         sensing: str | SensingProfile | None = None) -> control.Environment:
    """The drift environment of ``task`` (a built-in name, a task file or a
    :class:`~mjdrift.tasks.Task`) on the car of ``params`` (default: the packaged
    ``params.toml``).

    ``friction_scale`` multiplies the tyre friction; ``delay_ms`` replaces both actuators'
    transport delay; ``sensing`` names a profile of ``config/sensing.toml`` (ideal: the true
    state, the default; mocap, degraded: a Kalman estimate from noisy, late, dropped poses;
    ``seed``: the noise's generator, None = 0), ``noise=True`` is ``sensing="degraded"``;
    ``start`` "rest" or "drift" (see :class:`~mjdrift.sim.env.DriftTask`); ``time_limit``
    (s) ends an episode (None: unlimited); ``laps`` ends it when done. ``record_frames``
    records qpos at the video rate (``metrics.toml [video] fps``) when the environment is
    stepped directly (:func:`mjdrift.run` attaches its own recorder).
    """
    perturbation = Perturbation(friction_scale=friction_scale,
                                delay=None if delay_ms is None else delay_ms / 1000.0)
    return make_environment(task, perturbation, noise=noise, seed=seed, start=start,
                            time_limit=time_limit, laps=laps, params=params,
                            settings=settings, record_frames=record_frames, sensing=sensing)


def make_environment(task: str | Task, perturbation: Perturbation = sim_env.NOMINAL, *,
                     noise: bool = False, seed: int | None = None,
                     start: str | StartState = "rest", time_limit: float | None = None,
                     laps: int | None = None, params: Params | None = None,
                     settings: MetricsConfig | None = None, record_frames: bool = False,
                     sensing: str | SensingProfile | None = None,
                     estimator: EstimatorFactory | None = None) -> control.Environment:
    """:func:`load` with the platform perturbation given as a
    :class:`~mjdrift.sim.physics.Perturbation` (delay in s); ``estimator`` replaces the
    sensor's estimator factory (default: the model estimator, or with ``[estimation]
    model_based = false`` the pose filter)."""
    task = task if isinstance(task, Task) else load_task(task)
    params = params if params is not None else load_params()
    settings = settings if settings is not None else load_metrics_config()
    return sim_env.make_environment(
        task, perturbation, noise=noise, seed=seed, start=start, time_limit=time_limit,
        laps=laps, params=params, settings=settings, record_frames=record_frames,
        sensing=sensing, schedule=target_schedule(task, params, settings),
        drift_start=SettledDriftStart(task, params, settings),
        estimator=estimator if estimator is not None
        else model_estimator_factory(params) if params.estimation.model_based else None)


def gym_environment(task: str = "figure8", render_mode: str | None = None,
                    time_limit: float | None = 60.0, **kwargs):
    """The gymnasium environment of ``task`` (:class:`mjdrift.sim.gym.DriftEnv`); ``kwargs``
    as :func:`load` (``time_limit`` defaults to 60 s so an episode always ends)."""
    return DriftEnv(load(task, time_limit=time_limit, **kwargs), render_mode)


# gymnasium.make reads the creator's render modes before calling it.
gym_environment.metadata = DriftEnv.metadata
