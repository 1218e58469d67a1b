"""Verification of the autodiff dynamics: ``gen3jax verify``.

- :mod:`~gen3jax.verify.reference`: the report's finite-difference method as an independent NumPy
  reference (M from link Jacobians, C qd and G by central differences, the full control cycle).
- :mod:`~gen3jax.verify.compare`: checks against it, MuJoCo, Pinocchio, pyKinovaGen3 and physics.
- :mod:`~gen3jax.verify.cli`: the command, and :func:`~gen3jax.verify.cli.run_verify` for callers.
"""
