r"""The shaping primitives every law shares: dead zones, the low-pass, a smooth saturation, limit brakes and bounds.

All are plain ``jnp``, elementwise or per joint, jit-able, vmappable and differentiable. The limit
primitives act on the joints with position limits (2, 4 and 6 of the Gen3, 0-based
:data:`LIMITED_JOINTS`); the others are continuous.

Smoothness: :func:`smooth_deadband` and :func:`limit_repulsion` (a C1 potential) are C1,
:func:`soft_clip` C2, :func:`speed_bounds` C1 in q.
"""

from __future__ import annotations

import jax.numpy as jnp

from gen3jax.model.types import Model

LIMITED_JOINTS = (1, 3, 5)
"""0-based indices of the Gen3 joints with position limits (joints 2, 4, 6); the others are continuous."""
SOFT_KNEE = 0.8
"""Fraction of a limit up to which :func:`soft_clip` is the identity."""


def smooth_deadband(x, band, width):
    r"""C1 deadband: exactly 0 for :math:`|x| \le d - w` (if w <= d), :math:`x \mp d` for :math:`|x| \ge d + w`.

    .. math::

       \mathrm{db}(x) = g(x - d) - g(-x - d), \qquad
       g(y) = \frac{(\mathrm{clip}(y, -w, w) + w)^2}{4 w} + \max(y - w, 0)

    ``g`` is a ramp whose corner is rounded by a parabola over :math:`[-w, w]`. Odd and monotone;
    for :math:`w > d` the band shrinks to a slope :math:`1 - d/w` around 0. ``band`` d >= 0 and
    ``width`` w > 0 [N m], broadcast against ``x``.
    """

    def g(y):
        return (jnp.clip(y, -width, width) + width) ** 2 / (4.0 * width) + jnp.maximum(y - width, 0.0)

    return g(x - band) - g(-x - band)


def low_pass_alpha(cutoff_hz, dt):
    r"""Smoothing factor :math:`\alpha = 1 - e^{-2\pi f_c \Delta t}` of a first-order low-pass.

    ``y_k = y_{k-1} + alpha (x_k - y_{k-1})``: a unit step gives :math:`y_n = 1 - e^{-2\pi f_c n \Delta t}`.
    """
    return 1.0 - jnp.exp(-2.0 * jnp.pi * cutoff_hz * dt)


def soft_clip(x, limit, knee: float = SOFT_KNEE):
    r"""Smooth saturation to :math:`[-l, l]`: the identity for :math:`|x| \le b = \kappa l`, then a tanh.

    .. math::

       \mathrm{sat}(x) = \begin{cases} x & |x| \le b \\
           \mathrm{sign}(x)\,\big(l - c\,(1 - \tanh\tfrac{|x| - b}{c})\big) & |x| > b \end{cases},
       \qquad c = l - b

    C2 at the knee; written as :math:`l` minus a non-negative term, so :math:`|\mathrm{sat}(x)| \le l`
    holds exactly in floating point.
    """
    c = (1.0 - knee) * limit
    b = knee * limit

    def tail(e):  # e = |x| - b >= 0 where used; clamped so the unused branch stays finite
        return limit - c * (1.0 - jnp.tanh(jnp.maximum(e, 0.0) / c))

    return jnp.where(x > b, tail(x - b), jnp.where(x < -b, -tail(-x - b), x))


def limit_distances(model: Model, q):
    """(q - q_lower, q_upper - q) on the limited joints [rad], shape (3,) each."""
    idx = jnp.array(LIMITED_JOINTS)
    q_l = q[idx]
    return q_l - model.q_lower[idx], model.q_upper[idx] - q_l


def limit_repulsion(model: Model, q, gain, zone):
    r"""Torque of the limit potential :math:`U = \tfrac{k}{2}\sum (z - \delta)_+^2` on joints 2, 4, 6 [N m], shape (7,).

    .. math::

       \tau_{rep} = -\partial U/\partial q = k\,\big((z - \delta_{lo})_+ - (z - \delta_{up})_+\big),
       \quad \delta_{lo} = q - q_{lower}, \ \delta_{up} = q_{upper} - q

    ``gain`` k [N m/rad] and ``zone`` z [rad] have shape (3,); zero outside the zones.
    """
    d_lo, d_up = limit_distances(model, q)
    tau = gain * (jnp.maximum(zone - d_lo, 0.0) - jnp.maximum(zone - d_up, 0.0))
    return jnp.zeros_like(q).at[jnp.array(LIMITED_JOINTS)].set(tau)


def speed_bounds(model: Model, q, qd_max, zone):
    r"""Lower and upper speed bounds [rad/s], shape (7,) each: :math:`\mp\dot q_{max}`, shrunk near a limit.

    .. math::

       \underline v = -\dot q_{max}\, s(\delta_{lo}/z), \qquad \overline v = \dot q_{max}\, s(\delta_{up}/z),
       \qquad s(u) = 3u^2 - 2u^3 \text{ on } [0, 1]

    on joints 2, 4, 6 (:math:`s = 1` on the others): the full bound outside the zone, shrinking
    smoothly (C1 in q) inside it, exactly 0 toward a limit at (and beyond) it. ``qd_max`` has
    shape (7,), ``zone`` z [rad] shape (3,).
    """
    d_lo, d_up = limit_distances(model, q)

    def s(u):
        u = jnp.clip(u, 0.0, 1.0)
        return u * u * (3.0 - 2.0 * u)

    idx = jnp.array(LIMITED_JOINTS)
    ones = jnp.ones_like(qd_max)
    return -qd_max * ones.at[idx].set(s(d_lo / zone)), qd_max * ones.at[idx].set(s(d_up / zone))


def anchor_offset(model: Model, q, q_anchor):
    """q - q_anchor [rad], shape (7,), wrapped to (-pi, pi] on the continuous joints (infinite limits)."""
    dq = q - q_anchor
    wrapped = jnp.arctan2(jnp.sin(dq), jnp.cos(dq))
    return jnp.where(jnp.isinf(model.q_upper), wrapped, dq)
