r"""The identification regressor: the joint torque is linear in the links' standard parameters.

.. math::

   \tau(q, \dot q, \ddot q) = Y(q, \dot q, \ddot q)\, p + \tau_{tool}(q, \dot q, \ddot q),

with :math:`p` the (70,) standard parameters of the seven links (:data:`inertial.STANDARD_NAMES`
per link, link frames) and :math:`\tau_{tool}` the torque of the model's payload, which is known
and not fitted. :math:`Y` is the Lagrangian of :mod:`gen3jax.dynamics` differentiated once
for each link i with pseudo-inertia :math:`\Phi_i` and world pose :math:`X_i` (3, 4) (d'Alembert):

.. math::

   \tau_k = \sum_i \mathrm{tr}\big(D_{ik}\, \Phi_i\, (\ddot X_i - g\, e_4^\top)^\top\big), \qquad
   D_{ik} = \partial X_i / \partial q_k ,

(:math:`\ddot X_i` the second time derivative along the motion), both by forward-mode autodiff of
:func:`gen3jax.kinematics.link_frames`: 7 tangents and one second-order jvp per state, about 20x
cheaper than differentiating ``inverse_dynamics`` with respect to 70 parameters (the test checks
:math:`Y p + \tau_{tool}` against ``inverse_dynamics`` and MuJoCo).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from gen3jax import dynamics, kinematics
from gen3jax.calibration import inertial
from gen3jax.model.types import N_JOINTS, Model

__all__ = ["N_STANDARD", "model_with_standard", "regressor", "standard_parameters"]

N_STANDARD = N_JOINTS * inertial.N_LOG_CHOLESKY
"""Number of link standard parameters, 70."""


def standard_parameters(model: Model) -> np.ndarray:
    """The links' standard parameters of a model (payload excluded), shape (7, 10) (numpy float64)."""
    J = inertial.pseudo_from_inertials(np.asarray(model.mass, float), np.asarray(model.L_c, float),
                                       np.asarray(model.L_I, float), xp=np)
    return np.asarray(inertial.standard_from_pseudo(J, xp=np))


def model_with_standard(model: Model, p) -> Model:
    """``model`` with the links' inertials of standard parameters ``p`` (7, 10); traceable (no validation under jit)."""
    mass, c, I_c = inertial.inertials_from_pseudo(inertial.pseudo_from_standard(jnp.asarray(p, model.dtype)))
    return dataclasses.replace(model, mass=mass, L_c=c, L_I=I_c)


@jax.jit
def _regressor_batch(model: Model, q, qd, qdd):
    """(Y (T, 7, 70), payload torque (T, 7)) for a batch of states (T, 7) (module docstring)."""
    basis = inertial.pseudo_from_standard(jnp.eye(inertial.N_LOG_CHOLESKY, dtype=model.dtype))  # (10, 4, 4)
    phi_all = dynamics.pseudo_inertias(model)
    phi_links = inertial.pseudo_from_inertials(model.mass, model.L_c, model.L_I)
    phi_tool = phi_all[-1] - phi_links[-1]

    def one(x, v, a):
        frames = lambda y: kinematics.link_frames(model, y)  # noqa: E731
        D = jax.jacfwd(frames)(x)  # D[i, :, :, k] = dX_i / dq_k, (7, 3, 4, 7)
        path = lambda s: frames(x + s * v + 0.5 * s * s * a)  # noqa: E731
        X_dd = jax.jvp(lambda s: jax.jvp(path, (s,), (jnp.ones_like(s),))[1], (jnp.zeros((), x.dtype),),
                       (jnp.ones((), x.dtype),))[1]  # (7, 3, 4)
        A = X_dd - model.W_g[:, None] * jnp.eye(4, dtype=x.dtype)[3]  # X_dd - g e4^T, (7, 3, 4)
        B = jnp.einsum("iabk,iac->kibc", D, A)  # tau_k = sum_i <B[k, i], Phi_i>, (7 joints, 7 links, 4, 4)
        Y = jnp.einsum("kibc,rbc->kir", B, basis).reshape(N_JOINTS, N_STANDARD)
        return Y, jnp.einsum("kbc,bc->k", B[:, -1], phi_tool)

    return jax.vmap(one)(q, qd, qdd)


def regressor(model: Model, q, qd, qdd, *, chunk: int = 512):
    """The regressor Y (T, 7, 70) [N m per unit parameter] and the payload's torque (T, 7) [N m].

    ``q`` [rad], ``qd`` [rad/s], ``qdd`` [rad/s^2] of shape (T, 7). Computed in chunks of ``chunk``
    states (one compile per chunk size: the last chunk is padded; batches under ``chunk`` are padded to a
    power of two).
    """
    q, qd, qdd = (np.asarray(x, float).reshape(-1, N_JOINTS) for x in (q, qd, qdd))
    n = q.shape[0]
    chunk = min(chunk, 1 << max(n - 1, 1).bit_length())  # a power of two: few distinct compiles for small batches
    Y, tau = np.empty((n, N_JOINTS, N_STANDARD)), np.empty((n, N_JOINTS))
    for start in range(0, n, chunk):
        stop = min(start + chunk, n)
        pad = chunk - (stop - start)
        parts = [np.pad(x[start:stop], ((0, pad), (0, 0)), mode="edge") for x in (q, qd, qdd)]
        Yc, tc = _regressor_batch(model, *(jnp.asarray(x, model.dtype) for x in parts))
        Y[start:stop], tau[start:stop] = np.asarray(Yc)[: stop - start], np.asarray(tc)[: stop - start]
    return Y, tau
