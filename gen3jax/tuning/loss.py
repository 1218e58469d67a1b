r"""The tuning loss over a batch of scenarios: hand-path tracking, human effort and peak force, oscillation,
recovery time (smooth), joint limits, motion after the release and at rest, and a stability-margin penalty.

Per scenario, with the normalised terms of :func:`gen3jax.tuning.terms.rollout_loss_terms` and the phase
margins :math:`\mathrm{PM}_j` of :func:`gen3jax.tuning.margin.phase_margins`,

.. math::

   \ell = w_{tr}\, T_{tr} + w_{ef}\, T_{ef} + w_{osc}\, T_{osc} + w_{rec}\, T_{rec} + w_{lim}\, T_{lim}
      + w_{rel}\, T_{rel} + w_{rest}\, T_{rest} + w_{pk}\, T_{pk} + w_{rip}\, T_{rip}
      \;+\; w_{pm}\, \frac{1}{n}\sum_j \Big(\frac{\max(0, \mathrm{PM}^* - \mathrm{PM}_j)}{\mathrm{PM}^*}\Big)^2,

   T_{pk} = \pi\,\Big(\frac{P}{F_0}\Big)^2, \qquad
   P = F_0 \Big(\frac{1}{n_g}\sum_{k\,\in\,\mathrm{grip}} \big(\lVert F_k \rVert / F_0\big)^p\Big)^{1/p}

(:math:`T_{rel}`: motion after the release, :math:`T_{rest}`: drift of an untouched arm, :math:`T_{rip}`: the
force ripple once held, :func:`gen3jax.tuning.terms.soft_ripple_n` over ``LossScales.ripple_n``, 2 N),
:math:`T_{pk}`: the peak hand force while gripped, a soft maximum, :math:`p` =
:data:`gen3jax.tuning.terms.PEAK_FORCE_P`, :math:`F_0` = ``LossScales.peak_n``, 15 N, the feel
benchmark's target; :math:`\pi` = 1 in a pull, 0 in a jerk, a still hold or an untouched arm,
:func:`gen3jax.tuning.terms.is_pull`, which weights :math:`T_{ef}` too) and the batch loss is the mean of
:math:`\ell`. Why the peak term: the release and
rest terms (normalised by 2 mm and 1 mm) are bought most cheaply with virtual damping, which the mean
squared effort :math:`T_{ef}` (10 N, weight 0.5) barely charges; :math:`T_{pk}` charges the heaviness
a person feels at the pull's fastest instant (a 4x damping turns a 10 N peak into ~40 N: about +5
at :math:`w_{pk}` = 1). It is 0 for a scenario nobody grips and for one that is no pull: a braced hand's jerk out and
back is judged by bench feel on its growth and ripple, and its spring's force (tens of N) would buy
damping that every pull then feels. It ranks the virtual damping only where the
peak is :math:`D v`, in pulls as slow as the feel benchmark's; in short fast ones the hand's spring and
the guard set it (measured: results/tuning/README.md). The terms but the margin, the *trajectory
loss*, are what validation compares (the margin is a property of the gains: of each joint's loop in mode
``"admittance"``, :func:`gen3jax.tuning.margin.phase_margins`, of each translational axis in mode
``"cartesian"``, :func:`gen3jax.tuning.margin.cartesian_phase_margins`).

Smoothness: the loss is differentiable almost everywhere; it has kinks and steps where the
controller switches (dead zones with a smooth edge, the guard's thresholds, the Cartesian hold that
engages inside the dead zone, the servo's torque clip, the hand's grip and release, the margin's
crossover index). Gradients are those of the branch taken (``jnp.where``); the hold's switch
carries none across the switch, so the optimiser sees its effect only through the branch it is on
(the derivative-free baselines see it fully); the guard's threshold is hard in value and carries a
logistic gradient across it (straight-through, :mod:`gen3jax.control.guard`).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from gen3jax.control import cartesian
from gen3jax.sim import mjx_rollout
from gen3jax.sim.scenarios import Scenarios
from gen3jax.tuning import margin as stability_margin
from gen3jax.tuning.terms import LossScales, LossTerms, hold_start_s, is_pull, rollout_loss_terms


@dataclasses.dataclass(frozen=True)
class Weights:
    """Weights of the loss terms (all >= 0)."""

    tracking: float = 1.0
    effort: float = 0.5
    oscillation: float = 1.0
    recovery: float = 1.0
    limits: float = 10.0
    margin: float = 1.0
    release: float = 1.0
    """Motion after the release (:attr:`gen3jax.tuning.terms.LossTerms.release`)."""
    rest: float = 1.0
    """Drift of an untouched arm (:attr:`gen3jax.tuning.terms.LossTerms.rest`)."""
    peak: float = 1.0
    """Peak hand force while gripped (:attr:`gen3jax.tuning.terms.LossTerms.peak`)."""
    ripple: float = 0.0
    """Force ripple once held (:attr:`gen3jax.tuning.terms.LossTerms.ripple`; 0, the runs before it)."""

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not (isinstance(v, int | float) and 0 <= v < float("inf")):
                raise ValueError(f"Weights: {f.name} must be a finite number >= 0, got {v!r}")


class LossAux(NamedTuple):
    """Batch means of the terms (for progress and logs) and the smallest phase margin [rad]."""

    terms: LossTerms
    trajectory: jnp.ndarray
    margin_penalty: jnp.ndarray
    min_margin_rad: jnp.ndarray


TRAJECTORY_TERMS = ("tracking", "effort", "oscillation", "recovery", "limits", "release", "rest", "peak", "ripple")
"""The terms of the trajectory loss (:class:`gen3jax.tuning.terms.LossTerms`' fields), in its order."""


def term_contributions(terms: LossTerms, w: Weights) -> dict:
    """Each trajectory term times its weight, ``{term: array}`` of the terms' batch shape: what each adds to
    :func:`trajectory_loss`."""
    return {name: getattr(w, name) * getattr(terms, name) for name in TRAJECTORY_TERMS}


def trajectory_loss(terms: LossTerms, w: Weights):
    """The weighted sum of the trajectory terms (any batch shape)."""
    parts = list(term_contributions(terms, w).values())
    return sum(parts[1:], parts[0])


def scenario_terms(model, dt: float, rec, scn: Scenarios, scales: LossScales) -> LossTerms:
    """:func:`gen3jax.tuning.terms.rollout_loss_terms` of every scenario of a batch, shape (B,) each: records
    ``rec`` of either backend, sampled every physics period ``dt`` [s]; the peak and effort terms in the pulls
    only (:func:`gen3jax.tuning.terms.is_pull`)."""
    def one(r, s):
        return rollout_loss_terms(model, r, s.hand.W_p_knots[0], s.push, dt, scales,
                                  hold_start_s=hold_start_s(s.hand.t_knots, s.hand.W_p_knots),
                                  pull=is_pull(s.hand.W_p_knots, s.hand.grip_knots))

    return jax.vmap(one)(rec, scn)


def margins(plant: mjx_rollout.Plant, cfg: mjx_rollout.RolloutConfig, gains, scn: Scenarios):
    """Phase margins of every scenario's loops [rad]: joints (B, 7), or translational axes (B, 3) in mode
    ``"cartesian"`` (pi where nobody grips)."""
    def one(s):
        k = s.hand.stiffness * jnp.max(s.hand.grip_knots)
        lag = plant.servo.tau_lag if s.servo_lag is None else s.servo_lag
        if cfg.controller.law is cartesian.LAW:  # the translational axes of the tool
            return stability_margin.cartesian_phase_margins(cfg.controller, gains, k, s.hand.damping,
                                                            s.delay + plant.latency,
                                                            cfg.divisor, lag, plant.dt)
        return stability_margin.phase_margins(plant.model, cfg.controller, gains, s.q0, k, s.hand.damping,
                                              s.delay + plant.latency,
                                              cfg.divisor, lag, plant.dt)

    return jax.vmap(one)(scn)


def batch_loss(plant: mjx_rollout.Plant, cfg: mjx_rollout.RolloutConfig, gains, scn: Scenarios, w: Weights,
               scales: LossScales = LossScales(), carry_grad=1.0):  # noqa: B008 (frozen)
    """``(loss, LossAux)`` of one batch (module docstring); differentiable w.r.t. ``gains``.

    ``carry_grad``: 1 full back-propagation through time, 0 truncated at every ``cfg.chunk``
    (:func:`gen3jax.sim.mjx_rollout.rollout`).
    """
    _, rec = mjx_rollout.rollout_batch(plant, cfg, gains, scn, carry_grad=carry_grad)
    terms = scenario_terms(plant.model, plant.dt, rec, scn, scales)
    traj = trajectory_loss(terms, w)
    pm = margins(plant, cfg, gains, scn)
    pen = jax.vmap(stability_margin.margin_penalty)(pm)
    loss = jnp.mean(traj + w.margin * pen)
    aux = LossAux(terms=jax.tree.map(jnp.mean, terms), trajectory=jnp.mean(traj), margin_penalty=jnp.mean(pen),
                  min_margin_rad=jnp.min(pm))
    return loss, aux
