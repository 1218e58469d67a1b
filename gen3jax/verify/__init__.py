"""Verification of the autodiff dynamics (``gen3jax verify``).

- :mod:`~gen3jax.verify.reference`: the report's finite-difference method as an independent NumPy
  reference (M from link Jacobians, C qd and G by central differences, the full control cycle).
- :mod:`~gen3jax.verify.compare`: checks against it, MuJoCo, Pinocchio, pyKinovaGen3 and physics.
- :mod:`~gen3jax.verify.run`: :func:`~gen3jax.verify.run.collect` (every check, a JSON-ready report),
  :func:`~gen3jax.verify.run.format_report`, :func:`~gen3jax.verify.run.run_verify`.

Nothing is imported here, so that ``gen3jax --help`` stays quick.
"""
