"""Running and judging: the run API (:mod:`.runner`), the episode metrics (:mod:`.metrics`),
figures (:mod:`.plots`), Monte-Carlo sweeps (:mod:`.sweep`, :mod:`.sweep_config`), throughput
benchmarks (:mod:`.benchmark`) and single inertia-drift evaluation (:mod:`.evaluation`)."""
