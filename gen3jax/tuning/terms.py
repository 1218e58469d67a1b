r"""The smooth loss terms of one scenario's rollout record, which tuning differentiates.

Smooth surrogates for gradients (:class:`LossTerms`, normalised by :class:`LossScales`): the
recovery time becomes the time spent outside the :math:`\varepsilon` ball after the push,
:math:`\sum_{t_k \ge t_e} \sigma((e_k - \varepsilon)/w)\,\Delta t` (equal to the recovery time when
the tool leaves the ball once), the motion after the release and the drift at rest the mean
squared distance from :math:`p_{rel}` (resp. :math:`p_0`) over those rows (cut at a push that
follows), and the limit penalty the mean of :math:`(\max(0, |q - q_{mid}| -
(h - m)) / m)^2` with a margin :math:`m` inside each limit; the peak hand force becomes the
:math:`p`-norm mean :math:`P = (\frac{1}{n_g}\sum_{grip} (\lVert F_k \rVert / F_0)^p)^{1/p}\, F_0`
(:data:`PEAK_FORCE_P`; :math:`F_0` = ``LossScales.peak_n``, its term :math:`(P / F_0)^2`), a soft
maximum that stays differentiable; the force ripple once held (bench feel's ``ripple_N``: the largest departure
of the hand force from its straight-line trend over the hold) the same soft maximum of
:math:`\lVert F_k - (a + b\, t_k) \rVert` over the gripped rows from :data:`HOLD_SETTLE_S` after the hand's
move ended (:math:`a, b` the masked least-squares line of each axis), normalised by ``LossScales.ripple_n``.

Terms per scenario kind, as bench feel judges them: the peak term :math:`T_{pk}` and the effort term
:math:`T_{ef}` (the mean squared hand force while gripped) count only in a *pull*, a scenario whose hand takes the
tool somewhere (:func:`is_pull`: its path ends at least :data:`PULL_MIN_M` from where it started), i.e.
:math:`T_{pk} = \pi\,(P/F_0)^2`, :math:`T_{ef} = \pi\,\overline{\lVert F\rVert^2}/F_{ef}^2` with
:math:`\pi \in \{0, 1\}`. A hand that goes out and comes back (a jerk of a braced hand, a reversal) or holds
still is judged by the bench on its growth, ripple and let-go, not on its force: that force is the braced
spring's (83 N for a 4600 N/m hand 3-5 cm out), and in the peak or effort term it would buy damping that the
pulls then feel. Ripple, release, rest, tracking, oscillation, recovery and the limits count in every kind.

The reference :math:`r_k`, the tracking error :math:`e_k` and the rows of each phase are those of the
figures (:mod:`gen3jax.tuning.figures`); :func:`gen3jax.tuning.loss.trajectory_loss` weights the terms.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from gen3jax.model.types import Model
from gen3jax.tuning.figures import RECOVERY_EPS_M, guidance_squares, rest_windows, tracking_error

RECOVERY_SIGMOID_WIDTH_M = 0.002
"""Width of the smooth step of the recovery-time surrogate [m] (:func:`rollout_loss_terms`)."""
LIMIT_PENALTY_MARGIN_RAD = 0.1
"""Distance inside the position limits where the limit penalty starts [rad] (:func:`rollout_loss_terms`)."""
HOLD_SETTLE_S = 0.2
"""Time after the hand's move ends before its hold is judged for ripple [s] (:func:`soft_ripple_n`): the
minimum-jerk move's tail and the admittance's catching up are the pull's, not ripple."""
PULL_MIN_M = 0.01
"""Least distance between the start and the end of a hand's path for its scenario to be a pull [m]
(:func:`is_pull`): the tuning configs' pulls are 2-30 cm, a jerk's path ends where it started (0)."""
PEAK_FORCE_P = 8
"""Exponent of the soft peak of the hand force (:func:`soft_peak_force_n`): a minimum-jerk pull's
p-norm mean is 0.85-0.9 of its maximum at p = 8 (larger p: closer to the maximum, a spikier gradient)."""


class LossTerms(NamedTuple):
    """Smooth loss terms of one scenario (module docstring), each shape () and normalised by :class:`LossScales`."""

    tracking: jnp.ndarray
    effort: jnp.ndarray
    """Mean squared hand force while gripped / effort_n^2, in a pull only (module docstring)."""
    oscillation: jnp.ndarray
    recovery: jnp.ndarray
    limits: jnp.ndarray
    release: jnp.ndarray = 0.0
    """Mean squared tool distance from its release position after the release / release_m^2."""
    rest: jnp.ndarray = 0.0
    """Mean squared tool distance from the start of an untouched arm / rest_m^2."""
    peak: jnp.ndarray = 0.0
    """(soft peak of the hand force while gripped / peak_n)^2 (:func:`soft_peak_force_n`) in a pull (:func:`is_pull`),
    0 in another kind of scenario and where nobody grips."""
    ripple: jnp.ndarray = 0.0
    """(soft ripple of the hand force once held / ripple_n)^2 (:func:`soft_ripple_n`; 0 without a hold)."""


class LossScales(NamedTuple):
    """Normalisers of the loss terms (a term equals 1 at these values)."""

    tracking_m: float = 0.01
    effort_n: float = 10.0
    oscillation_m_s: float = 0.02
    recovery_s: float = 0.2
    release_m: float = 0.002
    rest_m: float = 0.001
    peak_n: float = 15.0
    """The feel benchmark's peak-force target (a 20 cm pull in 1 s takes at most 15 N) [N]."""
    ripple_n: float = 2.0
    """The feel benchmark's ripple target once held [N]."""


def soft_peak_force_n(W_F, grip, f0: float = 15.0, p: int = PEAK_FORCE_P):
    r"""Soft maximum of the hand force [N] over the gripped rows: :math:`f_0 (\frac{1}{n_g}\sum_k g_k
    (\lVert F_k\rVert / f_0)^p)^{1/p}`, differentiable (0 where nobody grips).

    Args:
      W_F: hand force on the tool, base frame [N], (n, 3); grip: grip flag (n,) (> 0.5: gripped).
      f0: normaliser [N] (numerics only: the value does not depend on it); p: the exponent.
    """
    g = (grip > 0.5).astype(W_F.dtype)
    f = jnp.sqrt(jnp.sum(W_F * W_F, axis=-1) + 1e-12) / f0
    m = jnp.sum(g * f**p) / jnp.maximum(jnp.sum(g), 1.0)
    return jnp.where(m > 0, f0 * jnp.where(m > 0, m, 1.0) ** (1.0 / p), 0.0)  # no 0^(1/p): a finite gradient


def hold_start_s(t_knots, W_p_knots):
    """When the hand's path last stops [s]: the time of the last knot whose position differs from the knot
    before it (the end of a pull, of a jerk's way back), 0 for a hand that never moves. ``t_knots`` (K,) [s],
    ``W_p_knots`` (K, 3) [m] (:class:`gen3jax.sim.hand.HandParams`)."""
    moved = jnp.any(W_p_knots[1:] != W_p_knots[:-1], axis=-1)
    return jnp.max(jnp.where(moved, t_knots[1:], 0.0))


def is_pull(W_p_knots, grip_knots, min_m: float = PULL_MIN_M):
    """1.0 where a hand grips and its path ends at least ``min_m`` [m] from its start (a pull: bench feel's
    peak-force rows), else 0.0 (a jerk out and back, a still hold, nobody), dtype of ``W_p_knots``.

    Args:
      W_p_knots: the hand's knot positions, world frame [m], (K, 3); grip_knots: its grip flags (K,)
        (:class:`gen3jax.sim.hand.HandParams`); min_m: the least net displacement [m].
    """
    moved = jnp.sum(jnp.square(W_p_knots[-1] - W_p_knots[0])) >= min_m * min_m
    return (moved & jnp.any(grip_knots > 0.5)).astype(W_p_knots.dtype)


def soft_ripple_n(W_F, held, dt: float, f0: float = 2.0, p: int = PEAK_FORCE_P):
    r"""Soft maximum [N] of the hand force's departure from its straight-line trend over the rows ``held``
    (bench feel's ripple, :func:`gen3jax.runtime.metrics.force_ripple_N`, made smooth): the :math:`p`-norm mean
    of :math:`\lVert F_k - (a + b\, t_k) \rVert`, :math:`a, b` (3,) the least-squares line of each axis over
    those rows; 0 with fewer than 3 held rows.

    Args:
      W_F: hand force on the tool, base frame [N], (n, 3); held: mask of the hold's rows (n,); dt: row period [s].
      f0: normaliser [N] (numerics only); p: the exponent.
    """
    m = held.astype(W_F.dtype)
    n = jnp.sum(m)
    t = jnp.arange(W_F.shape[0], dtype=W_F.dtype) * dt
    w = m / jnp.maximum(n, 1.0)
    t_mean = jnp.sum(w * t)
    f_mean = jnp.sum(w[:, None] * W_F, axis=0)
    tc = (t - t_mean) * m
    slope = jnp.sum(tc[:, None] * (W_F - f_mean), axis=0) / jnp.maximum(jnp.sum(tc * tc), 1e-12)
    resid = (W_F - f_mean - slope * (t - t_mean)[:, None]) * m[:, None]
    r = jnp.sqrt(jnp.sum(resid * resid, axis=-1) + 1e-12) / f0
    mean_p = jnp.sum(m * r**p) / jnp.maximum(n, 1.0)
    ok = (n >= 3) & (mean_p > 0)
    return jnp.where(ok, f0 * jnp.where(ok, mean_p, 1.0) ** (1.0 / p), 0.0)


def rollout_loss_terms(model: Model, rec, p0, push, dt: float, scales: LossScales = LossScales(),  # noqa: B008
                       eps: float = RECOVERY_EPS_M, hold_start_s=None, pull=None) -> LossTerms:
    """Smooth, normalised loss terms of one scenario (module docstring).

    Arguments as :func:`gen3jax.tuning.figures.rollout_metrics`; ``scales``: the normalisers; ``hold_start_s``:
    the end of the hand's move [s] (:func:`hold_start_s`), from which (plus :data:`HOLD_SETTLE_S`) the gripped
    rows are its hold (None: no ripple term); ``pull``: 1 for a pull, 0 for another kind (:func:`is_pull`; the
    peak and effort terms count only in a pull), None: every gripped scenario counts as one.
    """
    err = tracking_error(rec, p0)
    e = jnp.sqrt(jnp.sum(err * err, axis=-1) + 1e-12)
    n = e.shape[0]
    t = (jnp.arange(n) + 1) * dt
    after = (t >= push.onset_s + push.duration_s).astype(e.dtype)
    outside = jax.nn.sigmoid((e - eps) / RECOVERY_SIGMOID_WIDTH_M)
    e2, f2, v2 = guidance_squares(rec, err, dt)
    mid = jnp.where(jnp.isfinite(model.q_upper), 0.5 * (model.q_upper + model.q_lower), 0.0)
    half = jnp.where(jnp.isfinite(model.q_upper), 0.5 * (model.q_upper - model.q_lower), jnp.inf)
    over = jnp.maximum(jnp.abs(rec.q - mid) - (half - LIMIT_PENALTY_MARGIN_RAD), 0.0) / LIMIT_PENALTY_MARGIN_RAD
    released, untouched, p_rel = rest_windows(rec, p0, push, dt)
    n_rel, n_rest = jnp.maximum(jnp.sum(released), 1), jnp.maximum(jnp.sum(untouched), 1)
    d_rel2 = jnp.sum(jnp.square(rec.W_p_T - p_rel), axis=-1)
    d_rest2 = jnp.sum(jnp.square(rec.W_p_T - p0), axis=-1)
    kind = jnp.ones((), e.dtype) if pull is None else jnp.asarray(pull, e.dtype)  # 0: no force terms
    return LossTerms(
        tracking=e2 / scales.tracking_m**2,
        effort=kind * f2 / scales.effort_n**2,
        oscillation=v2 / scales.oscillation_m_s**2,
        recovery=jnp.sum(after * outside) * dt / scales.recovery_s,
        limits=jnp.mean(jnp.sum(over * over, axis=-1)),
        release=jnp.sum(jnp.where(released, d_rel2, 0.0)) / n_rel / scales.release_m**2,
        rest=jnp.sum(jnp.where(untouched, d_rest2, 0.0)) / n_rest / scales.rest_m**2,
        peak=kind * jnp.square(soft_peak_force_n(rec.W_F, rec.grip, scales.peak_n) / scales.peak_n),
        ripple=jnp.zeros((), e.dtype) if hold_start_s is None else jnp.square(
            soft_ripple_n(rec.W_F, (rec.grip > 0.5) & (t >= hold_start_s + HOLD_SETTLE_S), dt, scales.ripple_n)
            / scales.ripple_n),
    )
