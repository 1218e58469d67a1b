"""Tuning the drag gains (joint-space or Cartesian admittance) through batched, differentiable MJX rollouts,
and recovery studies.

- ``gen3jax tune``: :mod:`~gen3jax.tuning.config` (:class:`~gen3jax.tuning.config.TuneConfig`, nested records
  checked when loaded, the flat form converted), :mod:`~gen3jax.tuning.run` (:func:`~gen3jax.tuning.run.run`:
  the gradient against CMA-ES and a (1+1)-ES at equal env-steps, resumable), :mod:`~gen3jax.tuning.validate`
  (the validation stage, ``--validate-only``), :mod:`~gen3jax.tuning.heldout` (the held-out scenarios and their
  figures, batched in MJX with joint limits or on the CPU SimArm), :mod:`~gen3jax.tuning.curves` (convergence
  curves, ``--curves-only``), :mod:`~gen3jax.tuning.results` (``results.json`` and the text report).
- The problem: :mod:`~gen3jax.tuning.params` (the tuned parameters in log space, bounds that keep a gains file
  valid), :mod:`~gen3jax.tuning.figures` (the per-scenario figures of a rollout that ``tune`` and ``recover``
  print), :mod:`~gen3jax.tuning.terms` (their smooth loss terms), :mod:`~gen3jax.tuning.loss` (the weighted
  loss), :mod:`~gen3jax.tuning.margin` (the linearised stability margins).
- The optimisers: :mod:`~gen3jax.tuning.optimize` (the problem, its loss and gradient, the history),
  :mod:`~gen3jax.tuning.gradient` (Adam with a schedule, L-BFGS, the selection of the returned iterate),
  :mod:`~gen3jax.tuning.baselines` (CMA-ES, the (1+1)-ES), :mod:`~gen3jax.tuning.checkpoint`.
- :mod:`~gen3jax.tuning.evaluate`: the CPU SimArm reference of a rollout.
- :mod:`~gen3jax.tuning.recovery`: ``gen3jax recover``, disturbance-recovery studies.

Nothing is imported here: each module imports JAX and MJX.
"""

__all__ = ["baselines", "checkpoint", "config", "curves", "evaluate", "figures", "gradient", "heldout", "loss",
           "margin", "optimize", "params", "recovery", "results", "run", "terms", "validate"]
