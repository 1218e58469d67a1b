r"""Per-scenario metrics of a rollout and their smooth surrogates (the tuning loss terms).

Everything is computed from a :class:`gen3jax.sim.mjx_rollout.Record` of one scenario (leading
axis: time, record k at :math:`t_k = (k+1)\Delta t`), so MJX and CPU SimArm rollouts are scored by
the same code. The reference the tool should be at is the hand point while the hand grips and the
start position :math:`p_0` otherwise:

.. math::

   e_k = \lVert p_{T,k} - r_k \rVert, \qquad r_k = \begin{cases} p_{H,k} & \text{grip} \\ p_0 & \text{else} \end{cases}

Recovery, after a push that ends at :math:`t_e`:

- ``max_deviation_m``: :math:`\max_{t_k \ge t_{on}} e_k`;
- ``recovery_time_s``: :math:`t_{last} - t_e` (0 if never out), with :math:`t_{last}` the last time
  with :math:`e_k > \varepsilon`; ``inf`` if the tool is still out at the end (not recovered);
- ``overshoot_m``: how far the tool goes past the reference on the other side after the largest
  deviation, :math:`\max(0, \max_{k > k^*} -(p_{T,k} - r_k)\cdot u)`, :math:`u` the direction of
  the largest deviation (at :math:`k^*`);
- ``peak_speed_rad_s``: :math:`\max_{k,j} |\dot q_{j,k}|`; ``limit_violations``: periods with a joint
  beyond its position limits; ``success``: recovered, no violation, finite.

Guidance (while gripped): ``tracking_rms_m`` (RMS of e), ``effort_rms_n`` (RMS hand force), and
``oscillation_m_s``, the RMS speed of the tool relative to the reference over the last
:data:`OSC_WINDOW_S` of the rollout, when nothing drives the arm any more (the scenario
distributions end hand motion and pushes before it): zero for a loop that settles, about the
amplitude times the frequency of a limit cycle (the coupled hand-arm instability) otherwise.

Smooth surrogates for gradients: the recovery time becomes the time spent outside the
:math:`\varepsilon` ball after the push, :math:`\sum_{t_k \ge t_e} \sigma((e_k - \varepsilon)/w)\,\Delta t`
(equal to the recovery time when the tool leaves the ball once), and the limit penalty the mean
of :math:`(\max(0, |q - q_{mid}| - (h - m)) / m)^2` with a margin :math:`m` inside each limit.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from gen3jax.model.types import Model
from gen3jax.sim.scenarios import QUIET_S

EPS_M = 0.01
"""Recovery ball radius [m]."""
SIGMOID_WIDTH_M = 0.002
"""Width of the smooth step of the recovery-time surrogate [m]."""
OSC_WINDOW_S = QUIET_S
"""Final window of the oscillation measure [s] (:data:`gen3jax.sim.scenarios.QUIET_S`)."""
LIMIT_MARGIN = 0.1
"""Distance inside the position limits where the limit penalty starts [rad]."""


class Metrics(NamedTuple):
    """Per-scenario figures (shapes () per scenario; a batch axis under vmap)."""

    max_deviation_m: jnp.ndarray
    recovery_time_s: jnp.ndarray
    overshoot_m: jnp.ndarray
    peak_speed_rad_s: jnp.ndarray
    limit_violations: jnp.ndarray
    success: jnp.ndarray
    tracking_rms_m: jnp.ndarray
    effort_rms_n: jnp.ndarray
    oscillation_m_s: jnp.ndarray


class Terms(NamedTuple):
    """Smooth loss terms of one scenario, each shape () and normalised by :class:`Scales`."""

    tracking: jnp.ndarray
    effort: jnp.ndarray
    oscillation: jnp.ndarray
    recovery: jnp.ndarray
    limits: jnp.ndarray


class Scales(NamedTuple):
    """Normalisers of the loss terms (a term equals 1 at these values)."""

    tracking_m: float = 0.01
    effort_n: float = 10.0
    oscillation_m_s: float = 0.02
    recovery_s: float = 0.2


def limit_violation(model: Model, q):
    """How far each joint is beyond its position limits [rad], shape of q (0 inside; continuous joints: 0)."""
    return jnp.maximum(model.q_lower - q, 0.0) + jnp.maximum(q - model.q_upper, 0.0)


def _error(rec, p0):
    grip = rec.grip[:, None] > 0.5
    ref = jnp.where(grip, rec.W_p_H, p0)
    return rec.W_p_T - ref


def _guidance(rec, err, dt):
    """Mean squares of the tracking error and hand force while gripped, and of the final-window speed."""
    grip = (rec.grip > 0.5).astype(err.dtype)
    n_grip = jnp.maximum(jnp.sum(grip), 1.0)
    e2 = jnp.sum(err * err, axis=-1)
    f2 = jnp.sum(rec.W_F * rec.W_F, axis=-1)
    n_win = max(2, round(OSC_WINDOW_S / dt))
    v = jnp.diff(err[-n_win:], axis=0) / dt
    return jnp.sum(grip * e2) / n_grip, jnp.sum(grip * f2) / n_grip, jnp.mean(jnp.sum(v * v, axis=-1))


def metrics(model: Model, rec, p0, push, dt: float, eps: float = EPS_M) -> Metrics:
    """The :class:`Metrics` of one scenario (module docstring); ``p0`` (3,) the tool's start position."""
    err = _error(rec, p0)
    e = jnp.linalg.norm(err, axis=-1)
    n = e.shape[0]
    t = (jnp.arange(n) + 1) * dt
    t_end = push.onset_s + push.duration_s
    after_on = t >= push.onset_s
    e_on = jnp.where(after_on, e, 0.0)
    k_star = jnp.argmax(e_on)
    u = err[k_star] / jnp.maximum(e_on[k_star], 1e-12)
    past = jnp.where(jnp.arange(n) > k_star, -(err @ u), 0.0)
    out = (e > eps) & (t >= t_end)
    t_last = jnp.max(jnp.where(out, t, t_end))
    recovered = ~out[-1]
    rec_time = jnp.where(recovered, t_last - t_end, jnp.inf)
    viol = jnp.sum(jnp.any(limit_violation(model, rec.q) > 0, axis=-1))
    e2, f2, v2 = _guidance(rec, err, dt)
    finite = jnp.all(jnp.isfinite(rec.q)) & jnp.all(jnp.isfinite(rec.W_p_T))
    return Metrics(
        max_deviation_m=jnp.max(e_on),
        recovery_time_s=rec_time,
        overshoot_m=jnp.maximum(jnp.max(past), 0.0),
        peak_speed_rad_s=jnp.max(jnp.abs(rec.qd)),
        limit_violations=viol,
        success=recovered & (viol == 0) & finite,
        tracking_rms_m=jnp.sqrt(e2),
        effort_rms_n=jnp.sqrt(f2),
        oscillation_m_s=jnp.sqrt(v2),
    )


def terms(model: Model, rec, p0, push, dt: float, scales: Scales = Scales(), eps: float = EPS_M) -> Terms:  # noqa: B008
    """Smooth, normalised loss terms of one scenario (module docstring)."""
    err = _error(rec, p0)
    e = jnp.sqrt(jnp.sum(err * err, axis=-1) + 1e-12)
    n = e.shape[0]
    t = (jnp.arange(n) + 1) * dt
    after = (t >= push.onset_s + push.duration_s).astype(e.dtype)
    outside = jax.nn.sigmoid((e - eps) / SIGMOID_WIDTH_M)
    e2, f2, v2 = _guidance(rec, err, dt)
    mid = jnp.where(jnp.isfinite(model.q_upper), 0.5 * (model.q_upper + model.q_lower), 0.0)
    half = jnp.where(jnp.isfinite(model.q_upper), 0.5 * (model.q_upper - model.q_lower), jnp.inf)
    over = jnp.maximum(jnp.abs(rec.q - mid) - (half - LIMIT_MARGIN), 0.0) / LIMIT_MARGIN
    return Terms(
        tracking=e2 / scales.tracking_m**2,
        effort=f2 / scales.effort_n**2,
        oscillation=v2 / scales.oscillation_m_s**2,
        recovery=jnp.sum(after * outside) * dt / scales.recovery_s,
        limits=jnp.mean(jnp.sum(over * over, axis=-1)),
    )
