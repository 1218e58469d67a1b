r"""Lagrangian dynamics of the Gen3 by JAX autodiff: M, C qd, C, G, forward and inverse dynamics.

The Lagrangian is written out once,

.. math::

   K(q, \dot q) = \sum_i \tfrac12 m_i \lVert \dot c_i \rVert^2 + \tfrac12 \omega_i^\top I_i \omega_i,
   \qquad U(q) = -\sum_i m_i\, g^\top c_i, \qquad L = K - U,

with :math:`c_i` the world CoM of link i, :math:`\omega_i = \mathrm{vee}(R_i^\top \dot R_i)` its
body angular velocity and :math:`\dot c_i, \dot R_i` obtained by ``jax.jvp`` of the forward
kinematics along :math:`\dot q`. Everything else is a derivative of K and U:

.. math::

   M = \frac{\partial^2 K}{\partial \dot q^2}, \qquad
   C(q,\dot q)\,\dot q = \frac{\partial^2 K}{\partial \dot q\, \partial q}\,\dot q
       - \frac{\partial K}{\partial q}, \qquad
   G = \frac{\partial U}{\partial q},

   M \ddot q + C \dot q + G = \tau .

(The Euler-Lagrange form with L: :math:`\partial^2 L/\partial\dot q\partial q = \partial^2 K/\partial\dot q\partial q`
and :math:`-\partial L/\partial q = -\partial K/\partial q + G`.) The C matrix is the Christoffel
form :math:`C_{kj} = \sum_i \Gamma_{kji} \dot q_i`,
:math:`\Gamma_{kji} = \tfrac12(\partial_i M_{kj} + \partial_j M_{ki} - \partial_k M_{ij})`, for which
:math:`\dot M - 2C` is skew-symmetric.

Inputs are arrays of shape (7,) (numpy or jax; vmap for batches); dtype follows the model.
A payload in the model is merged into the last link's inertial (parallel-axis theorem).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl

from gen3jax import kinematics as kin
from gen3jax.model.types import Model


def link_inertials(model: Model):
    """Link inertials with the payload merged into the last link (parallel-axis theorem).

    Written with a one-hot mask instead of indexed updates, so XLA fuses it into its consumers.

    Returns:
      mass: (7,) [kg]; L_c: (7, 3) CoMs in link frames [m]; L_I: (7, 3, 3) inertias about the CoMs.
    """
    dtype = model.mass.dtype
    last = jnp.zeros(model.mass.shape, dtype).at[-1].set(1.0)  # constant one-hot of the last link
    mp = model.payload_mass
    B_c_p = model.B_p_T + kin._matvec3(model.B_R_T, model.T_c_payload)  # payload CoM, bracelet frame
    B_I_p = kin._matmul33(kin._matmul33(model.B_R_T, model.T_I_payload), model.B_R_T.T)
    mass = model.mass + mp * last
    # New CoM of every link: unchanged except the last, (m7 c7 + mp cp) / (m7 + mp).
    L_c = (model.mass[:, None] * model.L_c + (mp * last)[:, None] * B_c_p) / mass[:, None]
    eye = jnp.eye(3, dtype=dtype)

    def point_inertia(m, d):  # (..., ) masses at offsets d (..., 3): m (|d|^2 E - d d^T)
        return m[..., None, None] * (jnp.sum(d * d, -1)[..., None, None] * eye - d[..., :, None] * d[..., None, :])

    d_link = model.L_c - L_c  # zero for all but the last link
    d_payload = B_c_p - L_c[-1]
    L_I = model.L_I + point_inertia(model.mass, d_link) + last[:, None, None] * (
        B_I_p + point_inertia(mp, d_payload)
    )
    return mass, L_c, L_I


def _com_poses(model: Model, L_c, q):
    W_R_L, W_p_L = kin.link_poses(model, q)
    return W_R_L, W_p_L + kin._matvec3(W_R_L, L_c)


def kinetic_energy(model: Model, q, qd):
    """K(q, qd) [J]: translational plus rotational energy of all links, shape ()."""
    q, qd = jnp.asarray(q), jnp.asarray(qd)
    mass, L_c, L_I = link_inertials(model)
    (W_R_L, _), (dR, W_v_C) = jax.jvp(lambda x: _com_poses(model, L_c, x), (q,), (qd,))
    L_w = kin._vee(kin._matmul33(jnp.swapaxes(W_R_L, -1, -2), dR))  # body angular velocities (7, 3)
    k_lin = 0.5 * jnp.sum(mass * jnp.sum(W_v_C * W_v_C, axis=-1))
    k_rot = 0.5 * jnp.sum(L_w * kin._matvec3(L_I, L_w))
    return k_lin + k_rot


def potential_energy(model: Model, q):
    """U(q) = -sum_i m_i g . c_i [J], shape ()."""
    mass, L_c, _ = link_inertials(model)
    _, W_p_C = _com_poses(model, L_c, jnp.asarray(q))
    return -jnp.sum(mass * (W_p_C @ model.W_g))


def total_energy(model: Model, q, qd):
    """K + U [J], shape ()."""
    return kinetic_energy(model, q, qd) + potential_energy(model, q)


# All derivatives below are forward mode (jacfwd / jvp). Reverse mode through the chain doubles
# the number of XLA ops (measured with the 3-level scan FK: 332 against 74 for forward_dynamics)
# and the compile time.


def mass_matrix(model: Model, q):
    """M(q) = d^2 K / d qd^2, shape (7, 7) [kg m^2]; K is quadratic in qd, so qd = 0 is exact."""
    q = jnp.asarray(q)
    qd0 = jnp.zeros_like(q)
    return jax.jacfwd(jax.jacfwd(kinetic_energy, argnums=2), argnums=2)(model, q, qd0)


def _euler_lagrange_terms(energy, q, qd):
    """For a Lagrangian-like ``energy(q, qd)``: the Hessian in qd and (d^2 E/dqd dq) qd - dE/dq.

    One forward-mode pass over q carries both the momentum p = dE/dqd and E itself, so the
    q-derivatives of both come from the same 7 tangents (half the XLA ops of two passes).
    Returns (d^2 E / d qd^2 (7, 7), (dp/dq) qd - dE/dq (7,)).
    """

    def momentum_and_energy(x):
        p = lambda v: jax.jacfwd(energy, argnums=1)(x, v)  # noqa: E731  p(v) = dE/dqd
        return (p(qd), energy(x, qd)), jax.jacfwd(p)(qd)

    (dp_dq, dE_dq), hessian_qd = jax.jacfwd(momentum_and_energy, has_aux=True)(q)
    return hessian_qd, dp_dq @ qd - dE_dq


def coriolis(model: Model, q, qd):
    """C(q, qd) qd = (d^2 K / d qd d q) qd - dK/dq, shape (7,) [N m]."""
    q, qd = jnp.asarray(q), jnp.asarray(qd)
    return _euler_lagrange_terms(lambda x, v: kinetic_energy(model, x, v), q, qd)[1]


def gravity(model: Model, q):
    """G(q) = dU/dq, the holding torque, shape (7,) [N m]."""
    return jax.jacfwd(potential_energy, argnums=1)(model, jnp.asarray(q))


def mass_matrix_derivative(model: Model, q):
    """dM/dq with ``out[k, j, i] = d M_kj / d q_i``, shape (7, 7, 7)."""
    return jax.jacfwd(mass_matrix, argnums=1)(model, jnp.asarray(q))


def coriolis_matrix(model: Model, q, qd):
    """Christoffel-form C(q, qd), shape (7, 7); C(q, qd) @ qd equals :func:`coriolis`."""
    qd = jnp.asarray(qd)
    dM = mass_matrix_derivative(model, q)  # dM[k, j, i] = d_i M_kj
    t1 = dM @ qd  # sum_i d_i M_kj qd_i
    t2 = jnp.einsum("kij,i->kj", dM, qd)  # sum_i d_j M_ki qd_i
    t3 = jnp.einsum("ijk,i->kj", dM, qd)  # sum_i d_k M_ij qd_i
    return 0.5 * (t1 + t2 - t3)


def mass_matrix_and_bias(model: Model, q, qd):
    """M(q) and C(q, qd) qd + G(q) from one autodiff pass over L = K - U.

    M = d^2 L / d qd^2 and bias = (d^2 L / d qd d q) qd - dL/dq, shapes (7, 7) and (7,).
    """
    q, qd = jnp.asarray(q), jnp.asarray(qd)

    def lagrangian(x, v):
        return kinetic_energy(model, x, v) - potential_energy(model, x)

    return _euler_lagrange_terms(lagrangian, q, qd)


def bias(model: Model, q, qd):
    """C(q, qd) qd + G(q) = (d^2 L / d qd d q) qd - dL/dq, shape (7,) [N m]: holds qdd = 0."""
    return mass_matrix_and_bias(model, q, qd)[1]


def forward_dynamics(model: Model, q, qd, tau):
    """qdd = M^-1 (tau - C qd - G) by a Cholesky solve, shape (7,) [rad/s^2]."""
    M, b = mass_matrix_and_bias(model, q, qd)
    rhs = jnp.asarray(tau, dtype=M.dtype) - b
    return jsl.cho_solve(jsl.cho_factor(M, lower=True), rhs)


def inverse_dynamics(model: Model, q, qd, qdd):
    """tau = M qdd + C qd + G, shape (7,) [N m]."""
    M, b = mass_matrix_and_bias(model, q, qd)
    return M @ jnp.asarray(qdd, dtype=M.dtype) + b
