r"""The tuning loss over a batch of scenarios: hand-path tracking, human effort, oscillation, recovery
time (smooth), joint limits, and a stability-margin penalty.

Per scenario, with the normalised terms of :func:`gen3jax.runtime.metrics.rollout_loss_terms` and the phase
margins :math:`\mathrm{PM}_j` of :func:`gen3jax.tuning.margin.phase_margins`,

.. math::

   \ell = w_{tr}\, T_{tr} + w_{ef}\, T_{ef} + w_{osc}\, T_{osc} + w_{rec}\, T_{rec} + w_{lim}\, T_{lim}
      \;+\; w_{pm}\, \frac{1}{7}\sum_j \Big(\frac{\max(0, \mathrm{PM}^* - \mathrm{PM}_j)}{\mathrm{PM}^*}\Big)^2,

and the batch loss is the mean of :math:`\ell`. The first five terms, the *trajectory loss*, are
what validation compares on the CPU SimArm (the margin is a property of the gains, defined for the
admittance law only).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from gen3jax.runtime import metrics
from gen3jax.sim import mjx_rollout
from gen3jax.sim.scenarios import Scenarios
from gen3jax.tuning import margin as stability_margin


@dataclasses.dataclass(frozen=True)
class Weights:
    """Weights of the loss terms (all >= 0)."""

    tracking: float = 1.0
    effort: float = 0.5
    oscillation: float = 1.0
    recovery: float = 1.0
    limits: float = 10.0
    margin: float = 1.0

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not (isinstance(v, int | float) and 0 <= v < float("inf")):
                raise ValueError(f"Weights: {f.name} must be a finite number >= 0, got {v!r}")


class LossAux(NamedTuple):
    """Batch means of the terms (for progress and logs) and the smallest phase margin [rad]."""

    terms: metrics.LossTerms
    trajectory: jnp.ndarray
    margin_penalty: jnp.ndarray
    min_margin_rad: jnp.ndarray


def trajectory_loss(terms: metrics.LossTerms, w: Weights):
    """The weighted sum of the trajectory terms (any batch shape)."""
    return (w.tracking * terms.tracking + w.effort * terms.effort + w.oscillation * terms.oscillation
            + w.recovery * terms.recovery + w.limits * terms.limits)


def scenario_terms(plant: mjx_rollout.Plant, rec, scn: Scenarios, scales: metrics.LossScales) -> metrics.LossTerms:
    """:func:`gen3jax.runtime.metrics.rollout_loss_terms` of every scenario of a batch, shape (B,) each."""
    def one(r, s):
        return metrics.rollout_loss_terms(plant.model, r, s.hand.W_p_knots[0], s.push, plant.dt, scales)

    return jax.vmap(one)(rec, scn)


def margins(plant: mjx_rollout.Plant, cfg: mjx_rollout.RolloutConfig, gains, scn: Scenarios):
    """Phase margins of every scenario's joints [rad], shape (B, 7) (pi where nobody grips)."""
    def one(s):
        k = s.hand.stiffness * jnp.max(s.hand.grip_knots)
        return stability_margin.phase_margins(plant.model, cfg.controller, gains, s.q0, k, s.hand.damping, s.delay,
                                cfg.divisor, plant.servo.tau_lag, plant.dt)

    return jax.vmap(one)(scn)


def batch_loss(plant: mjx_rollout.Plant, cfg: mjx_rollout.RolloutConfig, gains, scn: Scenarios, w: Weights,
               scales: metrics.LossScales = metrics.LossScales(), carry_grad=1.0):  # noqa: B008 (frozen)
    """``(loss, LossAux)`` of one batch (module docstring); differentiable w.r.t. ``gains``.

    ``carry_grad``: 1 full back-propagation through time, 0 truncated at every ``cfg.chunk``
    (:func:`gen3jax.sim.mjx_rollout.rollout`).
    """
    _, rec = mjx_rollout.rollout_batch(plant, cfg, gains, scn, carry_grad=carry_grad)
    terms = scenario_terms(plant, rec, scn, scales)
    traj = trajectory_loss(terms, w)
    pm = margins(plant, cfg, gains, scn)
    pen = jax.vmap(stability_margin.margin_penalty)(pm)
    loss = jnp.mean(traj + w.margin * pen)
    aux = LossAux(terms=jax.tree.map(jnp.mean, terms), trajectory=jnp.mean(traj), margin_penalty=jnp.mean(pen),
                  min_margin_rad=jnp.min(pm))
    return loss, aux
