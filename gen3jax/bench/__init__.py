"""Benchmarks as library functions: each returns its report (a dict of figures and targets) and the
command ``gen3jax bench NAME`` (:mod:`gen3jax.cli.bench`) prints it.

- :mod:`~gen3jax.bench.dynamics`: latency, throughput, compile and start-up time of the dynamics (CPU).
- :mod:`~gen3jax.bench.throughput`: batched dynamics states/s on the default device.
- :mod:`~gen3jax.bench.dispatch`: asynchronous against synchronous CPU dispatch.
- :mod:`~gen3jax.bench.cycle`: the control cycle beside Pinocchio and the report's method
  (:mod:`~gen3jax.bench.reference_cycles`), the paced 1 kHz loop; :mod:`~gen3jax.bench.client_costs`: the
  costs of a cycle on a real arm.
- :mod:`~gen3jax.bench.scale`: batched closed-loop MJX rollouts at scale, 1..N devices.
- :mod:`~gen3jax.bench.feel`: the hand-guiding feel on the simulated arm, its scenario matrix
  (:mod:`~gen3jax.bench.feel_matrix`), one run (:mod:`~gen3jax.bench.feel_run`) and the linearised loop's
  margin (:mod:`~gen3jax.bench.loop_margin`); its judge of a tuned gains file against the defaults on one twin
  (:mod:`~gen3jax.bench.feel_judge`).
- What they share: :mod:`~gen3jax.bench.timing` (latency, throughput, target tables) and
  :mod:`~gen3jax.bench.hlo` (top-level XLA op counts).

Nothing is imported here.
"""

__all__ = ["client_costs", "cycle", "dispatch", "dynamics", "feel", "feel_judge", "feel_matrix", "feel_run", "hlo",
           "loop_margin", "reference_cycles", "scale", "throughput", "timing"]
