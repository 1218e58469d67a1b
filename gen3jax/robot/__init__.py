"""Robot backends behind one protocol (:class:`gen3jax.robot.base.Robot`; a simulation is a
:class:`gen3jax.robot.base.SimulatedRobot`).

- :mod:`~gen3jax.robot.sim_arm`: :class:`~gen3jax.robot.sim_arm.SimArm`, the simulated Gen3 (the default).
- :mod:`~gen3jax.robot.kortex`: :class:`~gen3jax.robot.kortex.KortexArm`, a real Gen3 through Kinova's
  ``kortex_api``, with :mod:`~gen3jax.robot.kortex_session` (the connection), :mod:`~gen3jax.robot.kortex_cyclic`
  (the messages), :mod:`~gen3jax.robot.kortex_limits` (the command limits) and :mod:`~gen3jax.robot.kortex_stop`
  (the stop sequence).

Nothing is imported here: ``kortex_api`` is imported only when a real arm is opened.
"""

__all__ = ["base", "kortex", "kortex_cyclic", "kortex_limits", "kortex_session", "kortex_stop", "sim_arm"]
