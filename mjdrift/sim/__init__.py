"""The simulation: the MuJoCo car (:mod:`.physics`) driven at the control period
(:mod:`.car`), the drift task as a dm_control environment (:mod:`.env`), the episode's log,
frames and laps (:mod:`.recorder`), the gymnasium view (:mod:`.gym`), sensing and estimation
(:mod:`.estimation`), offscreen rendering (:mod:`.render`) and the step-at-a-time simulator
the offline tools drive (:mod:`.simulator`). Imports only the core modules of ``mjdrift``:
the project's target schedule and drift start reach the task from :mod:`mjdrift.control`
(:mod:`mjdrift.control.environment`)."""
