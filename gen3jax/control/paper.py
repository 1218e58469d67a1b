r"""The report's Algorithm 1 (drag by threshold-filtered torques), kept faithful for comparison.

Run it through the common step with ``ControllerConfig(mode="paper")`` and :class:`PaperGains`.
Per sample, with the loop period :math:`\Delta T`:

.. math::

   \tau_{th} &= \begin{cases} 0 & |\tau| < \tau_{thr} \\ \tau & \text{otherwise} \end{cases}
       && \text{hard threshold on the raw measured torque} \\
   \ddot q &= M(q)^{-1}\,\big(G(q) + C(q,\dot q)\dot q - \tau_{th}\big) \\
   \dot q_d &= \dot q + \ddot q\, \Delta T \\
   q_d &= q + \dot q_d\, \Delta T + \tfrac12 \ddot q\, \Delta T^2 \\
   \dot q_u &= -k\,(q - q_d)

The report writes the second line as :math:`M^{-1}(\tau - G - C\dot q)` with every torque in the
sign of the Kortex measured torque, which is minus the joint-axis torque that gen3jax uses
(:mod:`gen3jax.units`); flipping all three torques gives the line above, the estimate of the
hand's torque (:func:`gen3jax.control.observer.direct_estimate` of the thresholded torque).

Kept as in the report, on purpose:

- The threshold acts on the raw torque, gravity included. On a joint whose holding torque exceeds
  the threshold it never acts (no deadband at all); on a joint whose holding torque is below it the
  zeroed torque leaves :math:`G + C\dot q` as a phantom push, and the joint drifts.
- The command feeds the measured speed back with gain :math:`k\Delta T`
  (:math:`\dot q_u = k\Delta T\,\dot q + \tfrac32 k \Delta T^2 \ddot q`): with the one-sample delay
  of a speed servo that loop oscillates once :math:`k \Delta T` is large (``tests/test_paper.py``
  derives the bound), and no speed or position limit is applied.

The hard threshold has zero derivative almost everywhere: gradients w.r.t. ``threshold`` are 0.
"""

from __future__ import annotations

import jax.numpy as jnp
import jax.scipy.linalg as jsl

from gen3jax.control.gains import PaperGains
from gen3jax.control.observer import DynamicsTerms


def hard_threshold(tau, threshold):
    """tau with the entries of |tau| < threshold set to 0 [N m], shape (7,)."""
    return jnp.where(jnp.abs(tau) < threshold, 0.0, tau)


def torque_estimate(gains: PaperGains, tau, terms: DynamicsTerms):
    """The algorithm's hand torque G + C qd - tau_th [N m], shape (7,)."""
    return terms.bias - hard_threshold(tau, gains.threshold)


def paper_command(gains: PaperGains, q, qd, tau, terms: DynamicsTerms, dt):
    """Algorithm 1's joint-speed command qd_u [rad/s], shape (7,) (module docstring, line by line).

    Args:
      gains: :class:`PaperGains` (k [1/s], threshold [N m]).
      q, qd, tau: measured positions [rad], speeds [rad/s], torques [N m], shape (7,).
      terms: :func:`gen3jax.control.observer.dynamics_terms` at (q, qd) with ``bias`` and ``M``.
      dt: the loop period Delta T [s].
    """
    qdd = jsl.cho_solve(jsl.cho_factor(terms.M, lower=True), torque_estimate(gains, tau, terms))
    qd_d = qd + qdd * dt
    q_d = q + qd_d * dt + 0.5 * qdd * dt * dt
    return -gains.k * (q - q_d)
