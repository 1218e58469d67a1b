r"""The Kortex-like joint servo as pure JAX: speed reference shaping, a PI speed loop, torque mode.

In joint-speed mode the arm does not apply the commanded speed at once. The command is clipped to
the speed limit, passes a first-order lag of time constant :math:`T` whose rate is limited to the
joint acceleration limit, and the resulting reference is tracked by a PI loop on speed with
model feed-forward (gravity and the reference acceleration), clipped to the torque limit:

.. math::

   u_k &= \mathrm{clip}(\dot q_{cmd}, \pm \dot q_{max}) \\
   \dot q_{ref,k} &= \dot q_{ref,k-1} + \mathrm{clip}\big(\alpha (u_k - \dot q_{ref,k-1}),
       \pm \ddot q_{max} \Delta t\big), \qquad \alpha = 1 - e^{-\Delta t / T} \\
   a_k &= (\dot q_{ref,k} - \dot q_{ref,k-1}) / \Delta t, \qquad
   e_k = \dot q_{ref,k} - \dot q_k, \qquad
   s_k = \mathrm{clip}(s_{k-1} + e_k \Delta t, \pm \tau_{max} / K_i) \\
   \tau_k &= \mathrm{clip}\big(K_v e_k + K_i s_k + (w_M M(q_k) + J_{ff})\, a_k + w_g\, G(q_k),
       \pm \tau_{max}\big)

:math:`\alpha` is the exact zero-order-hold discretisation of the lag, so a small step in the
command (one that never reaches the rate limit) gives :math:`\dot q_{ref}(t) = u (1 - e^{-t/T})` at
the sample times. The integral :math:`s` (a position error [rad]) is clamped so that its torque
never exceeds the limit on its own (anti-windup). :math:`M(q)` and :math:`G(q)` come from
:mod:`gen3jax.dynamics` (the arm's own model, as the Kortex firmware has one), :math:`J_{ff}` is the
rotor inertia, which the link model does not contain; Coriolis terms are left to the PI loop. In
torque mode the command passes through, clipped, and the speed loop follows the measured motion
(:math:`\dot q_{ref} = \dot q`, :math:`s = 0`) so that switching back to speed mode is bumpless.

The steps are separate pure functions (:func:`shape_reference`, :func:`model_feedforward`,
:func:`servo_law`), composed by :func:`servo_step`; the simulated arm's cycle composes the same
functions (model terms may also come from elsewhere, e.g. a test's reference). Everything works
on NamedTuples and arrays: jit, vmap (over scenarios) and grad (w.r.t. ``Kv``, ``Ki``,
``tau_lag``, ...) apply, and no Python branch depends on a traced value.

Example::

    params = servo_params(gen3())
    state = servo_init(params, qd)
    state, tau = servo_step(params, state, qd_cmd, q, qd, 1e-3)
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from gen3jax import dynamics
from gen3jax.model.types import N_JOINTS, Model

# Defaults. The lag and the acceleration limit are those of a Kortex arm in joint-speed mode as we
# model it (configurable). The gains assume the plant of gen3jax.robot.sim_arm, whose rotor inertia is
# ROTOR_INERTIA: joint inertias then span 0.10-1.6 kg m^2 (large joints) and 0.03-0.05 (small)
# over the workspace, so Kv / inertia runs from ~40 to ~600 rad/s, and the largest eigenvalue of
# dt (M + B)^-1 Kv stays below 0.6 (sampled over 500 random poses): the explicit 1 kHz loop is
# well damped.
TAU_LAG = 0.025  # s
QDD_MAX = 5.0  # rad/s^2
KV = (60.0, 60.0, 60.0, 60.0, 6.0, 6.0, 6.0)  # N m s/rad
KI = (900.0, 900.0, 900.0, 900.0, 90.0, 90.0, 90.0)  # N m/rad (integral of the speed error)
# Reflected rotor inertia [kg m^2] of the large (joints 1-4) and small (5-7) actuators: an assumed
# order of magnitude for 100:1 harmonic drives, not a published Kinova figure. The simulated arm's
# plant has it as MuJoCo armature; the servo feeds it forward.
ROTOR_INERTIA = (0.1, 0.1, 0.1, 0.1, 0.03, 0.03, 0.03)


class ServoParams(NamedTuple):
    """Servo gains and limits (a pytree: every field may be traced, batched or differentiated)."""

    model: Model | None
    """The arm, for G(q) and M(q) in :func:`servo_step` (None: those terms are zero)."""
    Kv: Any
    """Proportional speed gain [N m s/rad], shape (7,)."""
    Ki: Any
    """Integral speed gain [N m/rad], shape (7,) (0 turns the integral off)."""
    tau_lag: Any
    """Time constant of the speed-reference lag [s], shape ()."""
    qdd_max: Any
    """Joint acceleration limit of the reference [rad/s^2], shape (7,)."""
    qd_max: Any
    """Joint speed limit [rad/s], shape (7,)."""
    tau_max: Any
    """Joint torque limit [N m], shape (7,)."""
    gravity_ff: Any
    """Weight of the gravity feed-forward, shape () (1: full model gravity, 0: none)."""
    J_ff: Any
    """Rotor inertia fed forward with the reference acceleration [kg m^2], shape (7,)."""
    inertia_ff: Any
    """Weight of the link-inertia feed-forward M(q) a, shape () (1: the model's, 0: none)."""


class ServoState(NamedTuple):
    """Servo state (shapes (7,), dtype of the model)."""

    qd_ref: Any
    """Shaped speed reference [rad/s], shape (7,)."""
    e_int: Any
    """Integral of the speed error [rad], shape (7,)."""


def _per_joint(value, name: str, *, positive: bool = False) -> np.ndarray:
    v = np.asarray(value, dtype=float)
    if v.ndim == 0:
        v = np.full(N_JOINTS, float(v))
    if v.shape != (N_JOINTS,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{name}: must be a finite scalar or shape ({N_JOINTS},), got {value!r}")
    if np.any(v < 0) or (positive and np.any(v == 0)):
        raise ValueError(f"{name}: must be {'positive' if positive else 'non-negative'}, got {value!r}")
    return v


def _weight(value, name: str) -> float:
    w = float(value)
    if not 0.0 <= w <= 1.0:
        raise ValueError(f"{name}: must be a weight in [0, 1], got {value!r}")
    return w


def servo_params(
    model: Model,
    *,
    Kv=KV,
    Ki=KI,
    tau_lag: float = TAU_LAG,
    qdd_max=QDD_MAX,
    qd_max=None,
    tau_max=None,
    gravity_ff: bool | float = True,
    J_ff=ROTOR_INERTIA,
    inertia_ff: bool | float = True,
) -> ServoParams:
    """Validated :class:`ServoParams` in the model's dtype.

    Args:
      model: the arm; ``qd_max`` and ``tau_max`` default to its limits.
      Kv: speed gain [N m s/rad], scalar or (7,), positive.
      Ki: integral gain [N m/rad], scalar or (7,), non-negative.
      tau_lag: lag time constant [s], positive.
      qdd_max: acceleration limit [rad/s^2], scalar or (7,), positive.
      qd_max, tau_max: speed [rad/s] and torque [N m] limits, scalar or (7,), positive.
      gravity_ff: True/False or a weight in [0, 1] of G(q).
      J_ff: rotor inertia fed forward [kg m^2], scalar or (7,), non-negative.
      inertia_ff: True/False or a weight in [0, 1] of M(q) a.

    Raises:
      ValueError: naming the argument, for a wrong shape, a non-finite or out-of-range value.
    """
    if not (np.isfinite(tau_lag) and tau_lag > 0):
        raise ValueError(f"tau_lag: must be a positive time constant [s], got {tau_lag!r}")
    dtype = model.dtype

    def arr(x):
        return jnp.asarray(x, dtype=dtype)

    return ServoParams(
        model=model,
        Kv=arr(_per_joint(Kv, "Kv", positive=True)),
        Ki=arr(_per_joint(Ki, "Ki")),
        tau_lag=arr(tau_lag),
        qdd_max=arr(_per_joint(qdd_max, "qdd_max", positive=True)),
        qd_max=arr(_per_joint(model.qd_max if qd_max is None else qd_max, "qd_max", positive=True)),
        tau_max=arr(_per_joint(model.tau_max if tau_max is None else tau_max, "tau_max", positive=True)),
        gravity_ff=arr(_weight(gravity_ff, "gravity_ff")),
        J_ff=arr(_per_joint(J_ff, "J_ff")),
        inertia_ff=arr(_weight(inertia_ff, "inertia_ff")),
    )


def servo_init(params: ServoParams, qd) -> ServoState:
    """The state of a servo holding the current speed ``qd`` [rad/s], shape (7,) (bumpless start)."""
    qd = jnp.asarray(qd, dtype=params.Kv.dtype)
    return ServoState(qd_ref=jnp.clip(qd, -params.qd_max, params.qd_max), e_int=jnp.zeros_like(qd))


def shape_reference(params: ServoParams, qd_ref, qd_cmd, dt):
    """One step of the speed-reference shaping: clip to qd_max, lag, rate limit; shape (7,) [rad/s]."""
    u = jnp.clip(jnp.asarray(qd_cmd, dtype=params.Kv.dtype), -params.qd_max, params.qd_max)
    alpha = -jnp.expm1(-dt / params.tau_lag)
    dv = params.qdd_max * dt
    return qd_ref + jnp.clip(alpha * (u - qd_ref), -dv, dv)


def model_feedforward(model: Model | None, q, qdd):
    """G(q) and M(q) qdd from gen3jax.dynamics [N m], shapes (7,) and (7,).

    Both are reverse-mode gradients (batched rollouts run this every physics period, so flops
    count): G = dU/dq, and M(q) qdd = dK/dqd at qd = qdd (K is quadratic in qd), not the Hessian.
    Measured with XLA's cost analysis: 25k flops per state against 69k for forward mode.
    Zeros when ``model`` is None.
    """
    if model is None:
        zero = jnp.zeros_like(jnp.asarray(qdd))
        return zero, zero
    q = jnp.asarray(q)
    G = dynamics.gravity(model, q, form="flops")
    M_qdd = jax.grad(dynamics.kinetic_energy, argnums=2)(model, q, jnp.asarray(qdd, G.dtype))
    return G, M_qdd


def servo_law(params: ServoParams, state: ServoState, qd_ref, qd, G, M_qdd, dt):
    """The PI speed loop with feed-forward, given the shaped reference and the model terms.

    Args:
      params: :class:`ServoParams`; state: :class:`ServoState` of the previous period.
      qd_ref: this period's reference, ``shape_reference(params, state.qd_ref, qd_cmd, dt)`` [rad/s].
      qd: measured joint speeds [rad/s], shape (7,).
      G: gravity torque G(q) [N m], shape (7,).
      M_qdd: M(q) a with a = (qd_ref - state.qd_ref) / dt [N m], shape (7,).
      dt: servo period [s].

    Returns ``(state, tau_joint)`` as :func:`servo_step`.
    """
    e = qd_ref - qd
    has_i = params.Ki > 0
    s_max = jnp.where(has_i, params.tau_max / jnp.where(has_i, params.Ki, 1.0), jnp.inf)
    e_int = jnp.clip(state.e_int + e * dt, -s_max, s_max)
    qdd_ref = (qd_ref - state.qd_ref) / dt
    tau_ff = params.inertia_ff * M_qdd + params.J_ff * qdd_ref + params.gravity_ff * G
    tau = jnp.clip(params.Kv * e + params.Ki * e_int + tau_ff, -params.tau_max, params.tau_max)
    return ServoState(qd_ref=qd_ref, e_int=e_int), tau


def servo_step(params: ServoParams, state: ServoState, qd_cmd, q, qd, dt):
    """One servo period in joint-speed mode.

    Args:
      params: :class:`ServoParams`.
      state: :class:`ServoState` of the previous period.
      qd_cmd: commanded joint speeds [rad/s], shape (7,).
      q, qd: measured joint positions [rad] and speeds [rad/s], shape (7,).
      dt: servo period [s] (1e-3 for Kortex), shape ().

    Returns:
      state: the new :class:`ServoState`.
      tau_joint: the actuator torque along the joint axes [N m], shape (7,), within +-tau_max.
    """
    qd_ref = shape_reference(params, state.qd_ref, qd_cmd, dt)
    G, M_qdd = model_feedforward(params.model, q, (qd_ref - state.qd_ref) / dt)
    return servo_law(params, state, qd_ref, qd, G, M_qdd, dt)


def torque_step(params: ServoParams, state: ServoState, tau_cmd, q, qd, dt):
    """One servo period in torque mode: the command passes through, clipped to +-tau_max.

    The speed loop is kept ready for a bumpless return to speed mode (``qd_ref = qd``, no integral).
    Arguments and returns as :func:`servo_step` with ``tau_cmd`` [N m], shape (7,).
    """
    del q, dt  # same signature as servo_step
    tau = jnp.clip(jnp.asarray(tau_cmd, dtype=params.Kv.dtype), -params.tau_max, params.tau_max)
    return ServoState(jnp.clip(qd, -params.qd_max, params.qd_max), jnp.zeros_like(state.e_int)), tau


def select_mode(torque_mode, speed_mode_result, torque_mode_result):
    """Pick ``(state, tau)`` of the torque-mode result where the (traceable) flag is true, elementwise."""
    m = jnp.asarray(torque_mode, dtype=bool)
    return jax.tree.map(lambda a, b: jnp.where(m, a, b), torque_mode_result, speed_mode_result)


def actuate(params: ServoParams, state: ServoState, torque_mode, cmd, q, qd, dt):
    """Speed or torque mode selected by a (traceable) flag: ``torque_mode`` true uses :func:`torque_step`.

    ``cmd`` is a joint-speed command [rad/s] in speed mode and a torque [N m] in torque mode,
    shape (7,). Returns ``(state, tau_joint)`` as :func:`servo_step`. Both branches are evaluated
    and selected elementwise (no Python branch on the traced flag).
    """
    return select_mode(
        torque_mode,
        servo_step(params, state, cmd, q, qd, dt),
        torque_step(params, state, cmd, q, qd, dt),
    )
