r"""A linearised stability margin of hand guiding: the phase margin of each joint's loop.

With the hand gripping the tool, each joint closes a loop: joint motion :math:`x` stretches the
hand spring, the sensors and the observer see its torque, the deadband (slope at most 1 beyond
its band, taken as 1: the worst case) and the low-pass pass it to the admittance, whose speed
reaches the joint after the feedback delay, half a control period (zero-order hold), one period
of transport and the servo's reference lag. Per joint, with everything else held still,

.. math::

   L_j(s) = (k_j + c_j s)\, \frac{K_O}{s + K_O}\, \frac{\omega_c}{s + \omega_c}\,
            \frac{e^{-s T_d}}{\tau_s s + 1}\, \frac{1}{m_j s^2 + d_j s + k_{v,j}},
   \qquad k_j = K_h \lVert J_{T,j} \rVert^2, \; c_j = D_h \lVert J_{T,j} \rVert^2,

(:math:`J_{T,j}` column j of the tool's linear Jacobian at the start pose, :math:`K_h, D_h` the
hand's spring and damper, :math:`m_j, d_j, k_{v,j}` the virtual inertia, damping and stiffness,
:math:`\omega_c = 2\pi f_c`, :math:`K_O` the observer gain, :math:`T_d = (\text{delay} +
\text{divisor}/2 + 1)\,\Delta t`). Its phase is a sum of closed-form terms (no unwrapping),

.. math::

   \varphi(\omega) = \operatorname{atan2}(c\omega, k) - \arctan\frac{\omega}{K_O} - \arctan\frac{\omega}{\omega_c}
      - \omega T_d - \arctan(\tau_s \omega) - \operatorname{atan2}(d\omega, k_v - m\omega^2),

and the phase margin is :math:`\pi + \varphi(\omega_x)` at the highest gain crossover
:math:`|L(j\omega_x)| = 1`, found on the grid :data:`OMEGA` and interpolated linearly in
:math:`\log|L|` (so it is differentiable w.r.t. the gains). A negative margin means an unstable
loop (the phase of L falls monotonically here, so the Nyquist criterion reduces to this); no
crossover (a loop gain below 1 everywhere, or no hand) counts as :math:`\pi`. The estimate ignores
the coupling between joints and the servo's own speed loop: a guide and a penalty, not a proof;
the rollouts are the judge.

Mode ``"cartesian"`` (:func:`cartesian_phase_margins`): per translational axis of the tool, the
hand (:math:`K_h, D_h` directly, no Jacobian), the observer, the wrench filter, the same delays and
the servo lag, and the virtual mass-damper :math:`1/(s (M s + D))` from force to position (no
virtual spring): the loop above with :math:`k = K_h, c = D_h, m = M, d = D, k_v = 0`. The guard
(which only raises damping and mass) is left out: the margin is that of the gains as set.
"""

from __future__ import annotations

import jax.numpy as jnp

from gen3jax import kinematics
from gen3jax.control.observer import dynamics_terms
from gen3jax.control.step import ControllerConfig
from gen3jax.model.types import Model

OMEGA = jnp.logspace(-1.0, 4.0, 400)
"""Frequency grid [rad/s]."""
TARGET_RAD = jnp.pi / 4
"""Phase margin below which the penalty acts (45 degrees)."""


def phase_margins(model: Model, config: ControllerConfig, gains, q0, hand_k, hand_d, delay, divisor,
                  tau_servo, dt: float = 1e-3):
    """Phase margin [rad] of every joint's loop (module docstring), shape (7,).

    Args:
      gains: AdmittanceGains; q0: start pose [rad] (7,); hand_k [N/m], hand_d [N s/m]: shape ()
      (hand_k = 0: no hand); delay, divisor: feedback delay and control period [physics periods];
      tau_servo: the servo's reference lag [s]; dt: physics period [s].
    """
    J = kinematics.tool_jacobian(model, q0)[:3]
    r2 = jnp.sum(J * J, axis=0)
    if config.inertia == "diagonal":
        m = gains.inertia
    else:
        M = dynamics_terms(model, q0, jnp.zeros_like(q0), need_bias=False, need_mass=True).M
        m = gains.inertia_scale * jnp.diagonal(M)
    observer_gain = gains.observer_gain if config.observer == "momentum" else None
    return loop_margins(hand_k * r2, hand_d * r2, m, gains.damping, gains.stiffness, gains.cutoff_hz, observer_gain,
                        (delay + 0.5 * divisor + 1.0) * dt, tau_servo, q0.dtype)


def cartesian_phase_margins(config: ControllerConfig, gains, hand_k, hand_d, delay, divisor, tau_servo,
                            dt: float = 1e-3):
    """Phase margin [rad] of each translational axis of mode ``"cartesian"`` (module docstring), shape (3,).

    Args: as :func:`phase_margins`, with ``gains`` a :class:`gen3jax.control.cartesian.CartesianGains`
    (the smallest observer gain of its joints is used).
    """
    dtype = jnp.result_type(gains.mass)
    observer_gain = jnp.min(gains.observer_gain) if config.observer == "momentum" else None
    zero = jnp.zeros(3, dtype)
    return loop_margins(hand_k + zero, hand_d + zero, gains.mass[:3], gains.damping[:3], zero, gains.cutoff_hz,
                        observer_gain, (delay + 0.5 * divisor + 1.0) * dt, tau_servo, dtype)


def loop_margins(k, c, m, d, kv, cutoff_hz, observer_gain, T_d, tau_servo, dtype):
    """Phase margins [rad] of the loops (module docstring) of hand spring k and damper c, virtual inertia m,
    damping d and stiffness kv (each shape (n,) or ()), filter cut-off [Hz], observer gain [1/s] (None: no
    observer), delay T_d [s] and servo lag [s]: shape (n,)."""
    w = OMEGA.astype(dtype)[:, None]
    wc = 2.0 * jnp.pi * cutoff_hz
    re, im = kv - m * w * w, d * w
    log_mag = (0.5 * jnp.log(k * k + (c * w) ** 2 + 1e-30) - 0.5 * jnp.log1p((w / wc) ** 2)
               - 0.5 * jnp.log1p((tau_servo * w) ** 2) - 0.5 * jnp.log(re * re + im * im))
    phase = (jnp.arctan2(c * w, k) - jnp.arctan(w / wc) - w * T_d - jnp.arctan(tau_servo * w)
             - jnp.arctan2(im, re))
    if observer_gain is not None:
        log_mag = log_mag - 0.5 * jnp.log1p((w / observer_gain) ** 2)
        phase = phase - jnp.arctan(w / observer_gain)
    down = (log_mag[:-1] >= 0.0) & (log_mag[1:] < 0.0)  # gain crossovers, (n - 1, 7)
    n = down.shape[0]
    i = jnp.max(jnp.where(down, jnp.arange(n)[:, None], -1), axis=0)  # the highest one, -1: none
    j = jnp.clip(i, 0, n - 1)
    a, b = jnp.take_along_axis(log_mag, j[None], 0)[0], jnp.take_along_axis(log_mag, j[None] + 1, 0)[0]
    frac = a / jnp.where(a - b > 0, a - b, 1.0)
    pa, pb = jnp.take_along_axis(phase, j[None], 0)[0], jnp.take_along_axis(phase, j[None] + 1, 0)[0]
    pm = jnp.pi + pa + frac * (pb - pa)
    none = jnp.where(log_mag[-1] >= 0.0, -jnp.pi, jnp.pi)  # above 1 at the top of the grid: unstable
    return jnp.where(i >= 0, pm, none)


def margin_penalty(margins, target=TARGET_RAD):
    """Mean of :math:`(\\max(0, \\text{target} - \\mathrm{PM}) / \\text{target})^2` over the joints."""
    return jnp.mean(jnp.square(jnp.maximum(target - margins, 0.0) / target))
