"""A stand-in for Kinova's ``kortex_api``, for tests only (never installed).

It has exactly the module paths, classes, call signatures and message fields that
``gen3jax.robot.kortex`` uses, and the arm behind it is gen3jax's simulated arm
(:mod:`kortex_api._device`). Tests put ``tests/kortex_standin`` on ``sys.path``.
"""
