r"""Lagrangian dynamics of the Gen3 by JAX autodiff: M, C qd, C, G, forward and inverse dynamics.

The Lagrangian is written out once,

.. math::

   K(q, \dot q) = \sum_i \tfrac12 m_i \lVert \dot c_i \rVert^2 + \tfrac12 \omega_i^\top I_i \omega_i
       = \sum_i \tfrac12 \mathrm{tr}(\dot X_i \Phi_i \dot X_i^\top),
   \qquad U(q) = -\sum_i m_i\, g^\top c_i, \qquad L = K - U,

with :math:`c_i` the world CoM of link i, :math:`\omega_i` its angular velocity,
:math:`X_i = [R_i \mid p_i]` its world pose, :math:`\Phi_i` its pseudo-inertia
(:func:`pseudo_inertias`) and :math:`\dot X_i` obtained by ``jax.jvp`` of the forward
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
A payload in the model adds its pseudo-inertia to the last link's.

Two formulations of the same derivatives (``form``; equal to rounding, tested):

- ``"ops"`` (default): forward mode throughout, the fewest top-level XLA operations; for single
  calls on the CPU, where each operation costs microseconds whatever its size (a control loop).
- ``"flops"``: the fewest floating-point operations, for batches (vmap) and GPUs, where
  arithmetic decides. G is a reverse-mode gradient of U; the bias is one forward-over-reverse
  pass, :math:`\tfrac{d}{d\epsilon}\,\partial L/\partial\dot q\,(q + \epsilon\dot q, \dot q)
  - \partial L/\partial q`; M is :math:`M_{jk} = \sum_i \mathrm{tr}(D_{ij} \Phi_i D_{ik}^\top)`
  with :math:`D_{ij} = \partial X_i / \partial q_j` the forward-mode Jacobian of the kinematics
  (the Hessian of K in closed form: K is quadratic in :math:`\dot q`). ``gen3jax bench throughput``
  prints XLA's cost and memory analysis; float32 on the CPU: forward_dynamics 333k against 127k
  flops and 52 against 25 kB of temporaries per state.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl

from gen3jax import kinematics
from gen3jax.model.types import Model


def _cast(model: Model, x):
    """x as an array of the model's dtype (numpy float64 in, float32 model: float32 out)."""
    return jnp.asarray(x, model.mass.dtype)


def pseudo_inertias(model: Model):
    r"""Pseudo-inertia matrices of the links about their frame origins, payload included, (7, 4, 4).

    For a body of mass m, CoM c and inertia I_c about the CoM (link frame L),

    .. math::

       \Phi = \begin{bmatrix} \Sigma_c + m c c^\top & m c \\ m c^\top & m \end{bmatrix},
       \qquad \Sigma_c = \tfrac12 \mathrm{tr}(I_c) E - I_c,

    the second moments of the mass distribution in homogeneous coordinates. Pseudo-inertias of
    rigidly joined bodies add after moving them into one frame, Phi_L = T Phi_T T^T with T the
    (4, 4) transform of the payload's tool frame in the bracelet frame.
    """
    dtype = model.mass.dtype
    eye = jnp.eye(3, dtype=dtype)

    def phi(m, c, I):
        sigma = 0.5 * jnp.trace(I, axis1=-2, axis2=-1)[..., None, None] * eye - I
        sigma = sigma + m[..., None, None] * c[..., :, None] * c[..., None, :]
        mc = m[..., None] * c
        top = jnp.concatenate([sigma, mc[..., :, None]], axis=-1)
        bottom = jnp.concatenate([mc, m[..., None]], axis=-1)[..., None, :]
        return jnp.concatenate([top, bottom], axis=-2)

    phi_links = phi(model.mass, model.L_c, model.L_I)
    phi_payload = phi(model.payload_mass, model.T_c_payload, model.T_I_payload)
    B_T_T = jnp.concatenate(
        [jnp.concatenate([model.B_R_T, model.B_p_T[:, None]], axis=-1), jnp.eye(4, dtype=dtype)[3:]], axis=0
    )
    phi_payload_B = B_T_T @ phi_payload @ B_T_T.T
    last = jnp.zeros(model.mass.shape, dtype).at[-1].set(1.0)  # one-hot of the last link
    return phi_links + last[:, None, None] * phi_payload_B


def kinetic_energy(model: Model, q, qd):
    """K(q, qd) = 1/2 sum_i tr(dX_i Phi_i dX_i^T) [J], shape ().

    X_i = [R_i | p_i] is link i's world pose (3, 4), dX_i its time derivative (a jvp of the
    kinematics along qd) and Phi_i its pseudo-inertia: this is the sum of 1/2 m |v_c|^2 and
    1/2 w^T I w over the links, written without CoM velocities or angular-velocity vectors.
    """
    q, qd = _cast(model, q), _cast(model, qd)
    phi = pseudo_inertias(model)
    _, dX = jax.jvp(lambda x: kinematics.link_frames(model, x), (q,), (qd,))
    return 0.5 * jnp.sum(dX[..., :, :, None] * phi[:, None, :, :] * dX[..., :, None, :])


def potential_energy(model: Model, q):
    """U(q) = -sum_i m_i g . c_i = -sum_i g . (X_i Phi_i[:, 3]) [J], shape ()."""
    X = kinematics.link_frames(model, _cast(model, q))
    phi = pseudo_inertias(model)
    W_mc = jnp.sum(X * phi[:, None, :, 3], axis=-1)  # m_i times the world CoM, (7, 3)
    return -jnp.sum(W_mc * model.W_g)


def total_energy(model: Model, q, qd):
    """K + U [J], shape ()."""
    return kinetic_energy(model, q, qd) + potential_energy(model, q)


# Form "ops" is forward mode (jacfwd / jvp): reverse mode through the chain doubles the number of
# XLA ops (measured with the 3-level scan FK: 332 against 74 for forward_dynamics) and the compile
# time. Form "flops" trades ops for arithmetic (module docstring).
FORMS = ("ops", "flops")


def _check_form(form: str) -> None:
    if form not in FORMS:
        raise ValueError(f"form must be one of {FORMS}, got {form!r}")


def _mass_matrix_flops(model: Model, q):
    """M_jk = sum_i tr(D_ij Phi_i D_ik^T), D_ij = dX_i/dq_j by forward mode, (7, 7)."""
    phi = pseudo_inertias(model)
    D = jax.jacfwd(lambda x: kinematics.link_frames(model, x))(q)  # (link i, 3, 4, joint j)
    return jnp.einsum("iabj,ibc,iack->jk", D, phi, D)


def _bias_flops(model: Model, q, qd):
    """(d/de) dL/dqd (q + e qd, qd) - dL/dq: one forward-over-reverse pass, (7,)."""
    grad_L = jax.grad(lambda x, v: kinetic_energy(model, x, v) - potential_energy(model, x), argnums=(0, 1))
    (dL_dq, _), (_, dp) = jax.jvp(lambda x: grad_L(x, qd), (q,), (qd,))
    return dp - dL_dq


def mass_matrix(model: Model, q, *, form: str = "ops"):
    """M(q) = d^2 K / d qd^2, shape (7, 7) [kg m^2]; K is quadratic in qd, so qd = 0 is exact."""
    _check_form(form)
    q = _cast(model, q)
    if form == "flops":
        return _mass_matrix_flops(model, q)
    qd0 = jnp.zeros_like(q)
    return jax.jacfwd(jax.jacfwd(kinetic_energy, argnums=2), argnums=2)(model, q, qd0)


def _euler_lagrange_terms(energy, q, qd):
    """For a Lagrangian-like ``energy(q, qd)``: the Hessian in qd and (d^2 E/dqd dq) qd - dE/dq.

    The momentum term is one jvp along qd of p = dE/dqd (7 inner tangents); dE/dq is one
    forward pass with 7 tangents. This needs 14 second-order kinematic tangents; taking the
    q-derivatives of p and E in one 7-tangent pass instead would save 3 XLA ops but compute all
    49 of them (measured: 2.7x the flops and the temporary memory per state).
    Returns (d^2 E / d qd^2 (7, 7), (dp/dq) qd - dE/dq (7,)).
    """
    momentum = lambda x: jax.jacfwd(energy, argnums=1)(x, qd)  # noqa: E731  p = dE/dqd
    _, dp = jax.jvp(momentum, (q,), (qd,))
    hessian_qd = jax.jacfwd(jax.jacfwd(energy, argnums=1), argnums=1)(q, jnp.zeros_like(qd))
    return hessian_qd, dp - jax.jacfwd(energy, argnums=0)(q, qd)


def coriolis(model: Model, q, qd):
    """C(q, qd) qd = (d^2 K / d qd d q) qd - dK/dq, shape (7,) [N m]."""
    q, qd = _cast(model, q), _cast(model, qd)
    return _euler_lagrange_terms(lambda x, v: kinetic_energy(model, x, v), q, qd)[1]


def gravity(model: Model, q, *, form: str = "ops"):
    """G(q) = dU/dq, the holding torque, shape (7,) [N m]."""
    _check_form(form)
    derivative = jax.grad if form == "flops" else jax.jacfwd
    return derivative(potential_energy, argnums=1)(model, _cast(model, q))


def mass_matrix_derivative(model: Model, q):
    """dM/dq with ``out[k, j, i] = d M_kj / d q_i``, shape (7, 7, 7)."""
    return jax.jacfwd(mass_matrix, argnums=1)(model, _cast(model, q))


def coriolis_matrix(model: Model, q, qd):
    """Christoffel-form C(q, qd), shape (7, 7); C(q, qd) @ qd equals :func:`coriolis`."""
    qd = _cast(model, qd)
    dM = mass_matrix_derivative(model, q)  # dM[k, j, i] = d_i M_kj
    t1 = dM @ qd  # sum_i d_i M_kj qd_i
    t2 = jnp.einsum("kij,i->kj", dM, qd)  # sum_i d_j M_ki qd_i
    t3 = jnp.einsum("ijk,i->kj", dM, qd)  # sum_i d_k M_ij qd_i
    return 0.5 * (t1 + t2 - t3)


def mass_matrix_and_bias(model: Model, q, qd, *, form: str = "ops"):
    """M(q) and C(q, qd) qd + G(q) from one autodiff pass over L = K - U.

    M = d^2 L / d qd^2 and bias = (d^2 L / d qd d q) qd - dL/dq, shapes (7, 7) and (7,).
    """
    _check_form(form)
    q, qd = _cast(model, q), _cast(model, qd)
    if form == "flops":
        return _mass_matrix_flops(model, q), _bias_flops(model, q, qd)

    def lagrangian(x, v):
        return kinetic_energy(model, x, v) - potential_energy(model, x)

    return _euler_lagrange_terms(lagrangian, q, qd)


def bias(model: Model, q, qd, *, form: str = "ops"):
    """C(q, qd) qd + G(q) = (d^2 L / d qd d q) qd - dL/dq, shape (7,) [N m]: holds qdd = 0."""
    _check_form(form)
    if form == "flops":
        return _bias_flops(model, _cast(model, q), _cast(model, qd))
    return mass_matrix_and_bias(model, q, qd)[1]


def forward_dynamics(model: Model, q, qd, tau, *, form: str = "ops"):
    """qdd = M^-1 (tau - C qd - G) by a Cholesky solve, shape (7,) [rad/s^2]."""
    M, b = mass_matrix_and_bias(model, q, qd, form=form)
    rhs = jnp.asarray(tau, dtype=M.dtype) - b
    return jsl.cho_solve(jsl.cho_factor(M, lower=True), rhs)


def inverse_dynamics(model: Model, q, qd, qdd, *, form: str = "ops"):
    """tau = M qdd + C qd + G, shape (7,) [N m]."""
    M, b = mass_matrix_and_bias(model, q, qd, form=form)
    return M @ jnp.asarray(qdd, dtype=M.dtype) + b
