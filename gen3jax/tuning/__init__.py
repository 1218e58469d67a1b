"""Tuning the drag gains (joint-space or Cartesian admittance) through batched, differentiable MJX rollouts,
and recovery studies.

- :mod:`~gen3jax.tuning.run`: ``gen3jax tune``: :class:`~gen3jax.tuning.run.TuneConfig` (checked when
  loaded), :func:`~gen3jax.tuning.run.run` (Adam against CMA-ES and a (1+1)-ES at equal env-steps,
  validation batched in MJX with joint limits or on the CPU SimArm), :func:`~gen3jax.tuning.run.validate_on_simarm`.
- :mod:`~gen3jax.tuning.params`: the tuned parameters (log space, bounds that keep a gains file valid);
  :mod:`~gen3jax.tuning.loss`, :mod:`~gen3jax.tuning.margin` (the linearised stability margins),
  :mod:`~gen3jax.tuning.optimize` (Adam with a schedule, CMA-ES, the (1+1)-ES, checkpoints). The
  per-scenario figures of a rollout and the loss terms are
  in :mod:`gen3jax.runtime.metrics`, with every other figure a command prints.
- :mod:`~gen3jax.tuning.evaluate`: the CPU SimArm reference of a rollout.
- :mod:`~gen3jax.tuning.recovery`: ``gen3jax recover``, disturbance-recovery studies.

Nothing is imported here: each module imports JAX and MJX.
"""

__all__ = ["evaluate", "loss", "margin", "optimize", "params", "recovery", "run"]
