"""The simulation: the MuJoCo car (:mod:`.physics`), the drift task as a dm_control
environment (:mod:`.env`), the gymnasium view (:mod:`.gym`), sensing and estimation
(:mod:`.estimation`), offscreen rendering (:mod:`.render`) and the step-at-a-time simulator
the offline tools drive (:mod:`.simulator`). Imports only the core modules of ``mjdrift``."""
