"""mjdrift: consecutive inertia drift of a 1/10-scale RC car in MuJoCo.

The public API (imported on first use, so that ``import mjdrift`` stays light and the
offscreen GL backend can still be chosen before MuJoCo loads)::

    env = mjdrift.load("figure8")                 # a dm_control environment
    episode = mjdrift.run(env, controller, laps=3) # any controller(timestep) -> action
    mjdrift.controllers.make("planner")             # the project's controllers

``import mjdrift`` also registers the gymnasium ids ``mjdrift/Circle-v0``,
``mjdrift/Figure8-v0``, ``mjdrift/ThreeCircle-v0`` and ``mjdrift/OlympicRings-v0``.
"""

from __future__ import annotations

import importlib

from mjdrift.tasks import GYM_IDS

__all__ = ["load", "run", "controllers", "Episode", "Summary", "StartState"]

_LAZY = {"load": ("mjdrift.control.environment", "load"),
         "StartState": ("mjdrift.sim.car", "StartState"),
         "run": ("mjdrift.analysis.runner", "run"),
         "Episode": ("mjdrift.analysis.runner", "Episode"),
         "Summary": ("mjdrift.analysis.runner", "Summary")}


def __getattr__(name: str):
    if name in _LAZY:
        module, attr = _LAZY[name]
        return getattr(importlib.import_module(module), attr)
    if name == "controllers":
        return importlib.import_module("mjdrift.control.controllers")
    raise AttributeError(f"module 'mjdrift' has no attribute {name!r}")


def _register_gymnasium() -> None:
    try:
        import gymnasium
    except ImportError:  # gymnasium is a dependency; a broken install just lacks the ids
        return
    for env_id, task in GYM_IDS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(env_id,
                               entry_point="mjdrift.control.environment:gym_environment",
                               kwargs={"task": task})


_register_gymnasium()
