r"""External joint torque estimates: the direct (quasi-static) one and a generalized momentum observer.

Sign convention (that of :class:`gen3jax.types.Feedback`): the measured torque
:math:`\tau` acts along the joint axes and a positive torque accelerates a joint positively, so the
arm obeys

.. math::

   M(q)\,\ddot q + C(q,\dot q)\,\dot q + G(q) = \tau + \tau_{ext},

and :math:`\tau_{ext}` is the torque the hand applies (positive: it pushes the joint in its
positive direction). At rest under the speed servo the servo holds :math:`\tau = G - \tau_{ext}`.

Direct estimate (neglects :math:`M \ddot q`; exact only at constant speed):

.. math::

   \hat\tau_{ext} = G(q) + C(q,\dot q)\,\dot q - \tau .

Momentum observer (De Luca's residual), with :math:`p = M \dot q` and
:math:`\dot M = C + C^\top`, so that :math:`\dot p = \tau + C^\top\dot q - G + \tau_{ext}`:

.. math::

   r = K_O \Big(p - p_0 - \int_0^t (\tau + C^\top \dot q - G + r)\,ds\Big),
   \qquad \dot r = K_O(\tau_{ext} - r).

No :math:`C^\top` matrix is formed: from :math:`C\dot q = \dot M \dot q - \partial K/\partial q`
and :math:`\dot M = C + C^\top` follows :math:`C^\top \dot q = \partial K / \partial q`, hence
:math:`\tau + C^\top\dot q - G = \tau + \partial L/\partial q` with :math:`L = K - U`; one
reverse-mode gradient of :math:`L` gives both :math:`p = \partial L/\partial \dot q` and
:math:`\partial L/\partial q`. Over one period :math:`\Delta t` with :math:`\dot p - u`,
:math:`u = \tau + \partial L/\partial q`, taken constant (:math:`u` by the trapezoid rule), the
residual ODE is integrated exactly:

.. math::

   a &= e^{-K_O \Delta t} \\
   r_k &= a\, r_{k-1} + (1 - a)\Big(\frac{p_k - p_{k-1}}{\Delta t} - \tfrac12 (u_k + u_{k-1})\Big)

which is stable for any :math:`K_O \Delta t` (forward Euler of the integral form needs
:math:`K_O \Delta t < 2`).

Start-up zeroing (:func:`zeroing_step`): a constant error :math:`b` of the estimate (torque-sensor
offsets, the weight of a tool the model does not know) is measured while the arm is at rest and
untouched, and removed. With :math:`\bar r_n = \tfrac1n \sum_{i \le n} r_i` the mean of the current
window,

.. math::

   \text{steady}_k &= \big(\max_j |\dot q_{j,k}| \le \dot q_{tol}\big) \wedge
       \big(|r_k - \bar r_{n}| \le r_{tol} \text{ elementwise}\big) \\
   (S, n) &\leftarrow \begin{cases} (S + r_k,\, n + 1) & \text{steady} \\ (r_k,\, 1) & \text{else} \end{cases}
       \qquad b = S / n \text{ and guiding on once } n \ge N

(:math:`N` samples: the window). Until then the controller commands zero; after it,
:math:`r - b` is the estimate.

All quantities a control step needs come from :func:`dynamics_terms`, one forward-over-reverse
pass through the Lagrangian that shares the forward kinematics. Measured in the whole jitted step
(interleaved runs on the 2-core development machine), it is faster than composing the same terms
from :func:`gen3jax.dynamics.mass_matrix_and_bias` and a forward-mode gradient: 0.89x the time
with neither M nor C qd needed, 0.87x with M and C qd, 0.65x for the torque output.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from gen3jax import dynamics
from gen3jax.model.types import Model


class DynamicsTerms(NamedTuple):
    """Rigid-body terms at (q, qd), shapes (7,) or (7, 7); None where not requested."""

    dL_dq: Any
    """dL/dq = C(q, qd)^T qd - G(q) [N m], shape (7,)."""
    p: Any
    """Generalized momentum M(q) qd = dL/dqd [kg m^2/s], shape (7,)."""
    bias: Any
    """C(q, qd) qd + G(q) [N m], shape (7,) (``need_bias``)."""
    M: Any
    """Mass matrix M(q) [kg m^2], shape (7, 7) (``need_mass``)."""


def _lagrangian(model: Model, q, qd):
    return dynamics.kinetic_energy(model, q, qd) - dynamics.potential_energy(model, q)


def dynamics_terms(model: Model, q, qd, need_bias: bool = True, need_mass: bool = True) -> DynamicsTerms:
    r"""dL/dq, p, and optionally C qd + G and M, from one pass through L = K - U.

    The gradient :math:`g(q,\dot q) = (\partial L/\partial q, \partial L/\partial \dot q)` is pushed
    forward along the tangents :math:`(\dot q, 0)` and :math:`(0, e_j)`:

    .. math::

       \partial_{\dot q}\,p\;[e_j] = M e_j, \qquad
       \partial_q\, p\;[\dot q] = \dot M \dot q, \qquad
       C\dot q + G = \dot M \dot q - \partial L/\partial q .

    ``need_bias`` and ``need_mass`` are static (Python bools); without either the pass is a plain
    reverse-mode gradient.
    """
    grad_L = jax.grad(lambda x, v: _lagrangian(model, x, v), argnums=(0, 1))
    if not (need_bias or need_mass):
        dL_dq, p = grad_L(q, qd)
        return DynamicsTerms(dL_dq, p, None, None)
    n = q.shape[-1]
    tq, tv = [], []
    if need_bias:
        tq.append(qd[None])
        tv.append(jnp.zeros((1, n), qd.dtype))
    if need_mass:
        tq.append(jnp.zeros((n, n), q.dtype))
        tv.append(jnp.eye(n, dtype=qd.dtype))
    (dL_dq, p), (_, dp) = jax.vmap(lambda a, b: jax.jvp(grad_L, (q, qd), (a, b)))(
        jnp.concatenate(tq), jnp.concatenate(tv)
    )
    dL_dq, p = dL_dq[0], p[0]
    bias = dp[0] - dL_dq if need_bias else None
    M = dp[int(need_bias) :] if need_mass else None  # column j of M is row j (M is symmetric)
    return DynamicsTerms(dL_dq, p, bias, M)


def direct_estimate(terms: DynamicsTerms, tau):
    """tau_ext = C qd + G - tau [N m], shape (7,) (quasi-static: the arm's M qdd is neglected)."""
    return terms.bias - tau


class ObserverState(NamedTuple):
    """State of the momentum observer (shapes (7,), dtype of the model)."""

    p: Any
    """Momentum M(q) qd at the previous sample [kg m^2/s]."""
    u: Any
    """tau + C^T qd - G at the previous sample [N m]."""
    r: Any
    """Residual: the external-torque estimate [N m]."""


def observer_init(terms: DynamicsTerms, tau) -> ObserverState:
    """Observer state at the first sample, its residual started at the direct estimate.

    ``terms`` must hold ``bias`` (``need_bias=True``).
    """
    return ObserverState(p=terms.p, u=tau + terms.dL_dq, r=direct_estimate(terms, tau))


def momentum_observer_step(terms: DynamicsTerms, state: ObserverState, tau, gain, dt) -> ObserverState:
    """One sample of the momentum observer (module docstring); returns the new state, ``.r`` the estimate.

    Args:
      terms: :func:`dynamics_terms` at the new sample (``dL_dq`` and ``p`` are used).
      state: the previous :class:`ObserverState`.
      tau: measured joint torques [N m], shape (7,).
      gain: K_O [1/s], shape (7,) or ().
      dt: sample period [s].
    """
    u = tau + terms.dL_dq
    a = jnp.exp(-gain * dt)
    r = a * state.r + (1.0 - a) * ((terms.p - state.p) / dt - 0.5 * (u + state.u))
    return ObserverState(p=terms.p, u=u, r=r)


class ZeroState(NamedTuple):
    """Start-up zeroing of the estimate (shapes (7,) or (), dtype of the model)."""

    offset: Any
    """The constant error of the estimate, removed from it [N m], shape (7,) (0 until measured)."""
    total: Any
    """Sum of the estimates over the current steady window [N m], shape (7,)."""
    count: Any
    """Samples in the current steady window, shape () (a float)."""
    guiding: Any
    """1.0 once the offset is measured (guiding on), 0.0 while zeroing, shape ()."""


def zeroing_init(tau_ext, on: bool) -> ZeroState:
    """Zeroing state at the first sample: ``on`` (static) starts a window at ``tau_ext`` [N m], shape (7,),
    with guiding off; otherwise guiding is on at once with a zero offset."""
    tau_ext = jnp.asarray(tau_ext)
    one = jnp.ones((), tau_ext.dtype)
    zero = jnp.zeros_like(tau_ext)
    if on:
        return ZeroState(offset=zero, total=tau_ext, count=one, guiding=0.0 * one)
    return ZeroState(offset=zero, total=zero, count=0.0 * one, guiding=one)


def zeroing_step(state: ZeroState, tau_ext, qd, n_window: int, tol, speed_tol) -> ZeroState:
    """One sample of the start-up zeroing (module docstring); a no-op once guiding is on.

    Args:
      state: the previous :class:`ZeroState`.
      tau_ext: the raw estimate [N m], shape (7,).
      qd: measured joint speeds [rad/s], shape (7,).
      n_window: samples of steady estimate needed (static int, >= 1).
      tol: largest departure of the estimate from the window's mean [N m], shape (7,) or ().
      speed_tol: largest joint speed of an arm at rest [rad/s], shape ().
    """
    mean = state.total / jnp.maximum(state.count, 1.0)
    steady = (state.count > 0) & jnp.all(jnp.abs(qd) <= speed_tol) & jnp.all(jnp.abs(tau_ext - mean) <= tol)
    total = jnp.where(steady, state.total + tau_ext, tau_ext)
    count = jnp.where(steady, state.count + 1.0, 1.0)
    done = count >= n_window
    zeroing = state.guiding < 0.5
    new = ZeroState(
        offset=jnp.where(done, total / count, state.offset),
        total=total,
        count=count,
        guiding=jnp.where(done, 1.0, 0.0).astype(state.guiding.dtype),
    )
    return jax.tree.map(lambda a, b: jnp.where(zeroing, a, b), new, state)


def request_zeroing(state: ZeroState) -> ZeroState:
    """Zero again ("on request"): guiding off until a new steady window has been measured."""
    zero = jnp.zeros_like(state.count)
    return state._replace(total=jnp.zeros_like(state.total), count=zero, guiding=zero)


def estimate(kind: str, dt: float, n_window: int, gain, zero_tol, zero_speed, observer_state: ObserverState,
             zero: ZeroState, qd, tau, terms: DynamicsTerms):
    """The hand's torque of one sample: the estimate of ``kind``, then the start-up zeroing.

    Args:
      kind: ``"momentum"`` (:func:`momentum_observer_step`) or ``"direct"`` (:func:`direct_estimate`), static.
      dt: sample period [s]; n_window: samples of the zeroing window (static, 0: no zeroing).
      gain: K_O [1/s], shape (7,); zero_tol [N m], shape (7,); zero_speed [rad/s], shape (): of :func:`zeroing_step`.
      observer_state, zero: the previous :class:`ObserverState` and :class:`ZeroState`.
      qd: measured joint speeds [rad/s]; tau: measured joint torques [N m], shape (7,).
      terms: :func:`dynamics_terms` at the sample.

    Returns:
      (observer state, raw estimate [N m], zeroing state, zeroed estimate [N m]).
    """
    if kind == "momentum":
        observer_state = momentum_observer_step(terms, observer_state, tau, gain, dt)
        tau_ext = observer_state.r
    else:
        tau_ext = direct_estimate(terms, tau)
    if n_window:
        zero = zeroing_step(zero, tau_ext, qd, n_window, zero_tol, zero_speed)
    return observer_state, tau_ext, zero, tau_ext - zero.offset
