r"""The report's Algorithm 1 (drag by threshold-filtered torques), kept faithful for comparison.

Run it through :func:`gen3jax.control.step.controller_step` with ``ControllerConfig(mode="paper")`` and
:class:`PaperGains`.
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

from typing import Any, NamedTuple

import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np

from gen3jax.control.law import FASTEST_RATE_HZ, Bound, ControlLaw, ControllerState, Sample, check_fields
from gen3jax.control.observer import DynamicsTerms
from gen3jax.model.types import N_JOINTS, Model


class PaperGains(NamedTuple):
    """Gains of the report's Algorithm 1."""

    k: Any
    """Position gain of the speed command qd_u = -k (q - q_d) [1/s], shape ()."""
    threshold: Any
    """Torque threshold: measured torques with |tau| below it are zeroed [N m], shape (7,)."""


SHAPES = {"k": (), "threshold": (N_JOINTS,)}
SIGNS = {"k": "pos", "threshold": "nonneg"}
BOUNDS = {
    "k": Bound(0.1, FASTEST_RATE_HZ, "1/s", "k dT < 1 at the 1 kHz control rate", hi_open=True),
    "threshold": Bound(0.0, 50.0, "N m", "above the joints' torques nothing would move"),
}
"""Plausible range per field, checked after the sign."""


def default_paper_gains(model: Model, dt: float | None = None) -> PaperGains:
    """Gains for Algorithm 1 that stay stable at 1 kHz (k dT = 0.01); not the report's own numbers. The same at
    every control period ``dt`` [s]."""
    del dt
    return PaperGains(k=jnp.asarray(10.0, model.dtype), threshold=jnp.asarray(np.ones(N_JOINTS), model.dtype))


def validate_paper_gains(gains: PaperGains) -> None:
    """Raise ValueError naming the field with a wrong shape, NaN/inf, a bad sign or an implausible value."""
    if not isinstance(gains, PaperGains):
        raise TypeError(f"gains: expected PaperGains, got {type(gains).__name__}")
    check_fields(gains, SHAPES, BOUNDS, SIGNS)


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


def paper_step(model: Model, config, gains: PaperGains, state: ControllerState, sample: Sample):
    """The law's sample for the dispatcher: the command, and the algorithm's torque estimate kept in the state."""
    del model
    command = paper_command(gains, sample.q, sample.qd, sample.tau, sample.terms, config.dt)
    return state._replace(tau_ext=torque_estimate(gains, sample.tau, sample.terms), qd_cmd=command), command


def _check_config(config) -> None:
    if config.zero_s:
        raise ValueError("ControllerConfig: mode 'paper' is the report's algorithm as written: no zeroing")


LAW = ControlLaw(
    name="paper",
    summary="the report's P-law (Algorithm 1), kept faithful for comparison",
    gains_type=PaperGains,
    default_gains=default_paper_gains,
    validate=validate_paper_gains,
    command=paper_step,
    bounds=BOUNDS,
    shapes=SHAPES,
    outputs=("velocity",),
    zero_s=None,
    needs_bias=lambda config: True,
    needs_mass=lambda config: True,
    check_config=_check_config,
    rates_hz=(20.0, 10.0),
    plausibility=False,
)
"""The report's P-law, run at the report's 10-20 Hz by ``gen3jax bench feel``."""
