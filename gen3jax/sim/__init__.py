"""The simulated world, in pure JAX: the plant of both simulated arms, and batched MJX rollouts.

- :mod:`~gen3jax.sim.plant`: :func:`~gen3jax.sim.plant.sim_cycle`, the one plant period (servo,
  sensors, delay, hand, faults) that the CPU SimArm and the MJX rollout both run.
- :mod:`~gen3jax.sim.servo`, :mod:`~gen3jax.sim.sensors`, :mod:`~gen3jax.sim.hand`,
  :mod:`~gen3jax.sim.faults`: its parts.
- :mod:`~gen3jax.sim.scenarios`: batches of seeded scenarios (hand, push, delay, noise).
- :mod:`~gen3jax.sim.mjx_rollout`: the closed loop in MJX; :mod:`~gen3jax.sim.sharding`: over devices.
- :mod:`~gen3jax.sim.fused_rollout`: the same closed loop without contacts on gen3jax's own dynamics, as XLA
  or as one fused scalar program a control period (:mod:`gen3jax.native.lanes`).

Nothing is imported here: importing the CPU plant must not import MJX.
"""

__all__ = ["faults", "fused_rollout", "hand", "mjx_rollout", "plant", "scenarios", "sensors", "servo", "sharding"]
