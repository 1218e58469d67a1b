r"""A link's inertial parameters three ways: (mass, CoM, inertia), pseudo-inertia, log-Cholesky.

The pseudo-inertia of a body about its link frame's origin (the (4, 4) matrix of
:func:`gen3jax.dynamics.pseudo_inertias`) is

.. math::

   J = \begin{bmatrix} \Sigma & h \\ h^\top & m \end{bmatrix}, \qquad h = m c, \qquad
   \Sigma = \tfrac12 \mathrm{tr}(I_o) E - I_o ,

with :math:`I_o` the rotational inertia about the link origin. A body is physically consistent
(positive mass, triangle inequality of the principal moments, a density that could realise it)
exactly when :math:`J \succ 0` (Wensing et al. 2017). Rucker & Wensing 2022 write every such J as
:math:`J = U U^\top` with

.. math::

   U = e^{\alpha} \begin{bmatrix} e^{d_1} & s_{12} & s_{13} & t_1 \\ 0 & e^{d_2} & s_{23} & t_2 \\
       0 & 0 & e^{d_3} & t_3 \\ 0 & 0 & 0 & 1 \end{bmatrix},

so the ten unconstrained numbers :math:`\theta = (\alpha, d_1, d_2, d_3, s_{12}, s_{23}, s_{13},
t_1, t_2, t_3)` give a consistent body for every value (:math:`m = e^{2\alpha}`), and back.
The torque of the arm is linear in J, so the "standard" parameters
(:func:`standard_from_pseudo`: m, h, the six entries of :math:`I_o`) are the linear coordinates
in which the regressor and the identifiable combinations are written.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

__all__ = [
    "N_LOG_CHOLESKY",
    "STANDARD_NAMES",
    "inertials_from_pseudo",
    "log_cholesky_from_pseudo",
    "pseudo_from_inertials",
    "pseudo_from_log_cholesky",
    "pseudo_from_standard",
    "standard_from_pseudo",
]

N_LOG_CHOLESKY = 10
STANDARD_NAMES = ("m", "mc_x", "mc_y", "mc_z", "Ixx", "Iyy", "Izz", "Ixy", "Ixz", "Iyz")
"""The ten standard parameters of a link (mass [kg], first moment [kg m], inertia about the link origin [kg m^2])."""


def pseudo_from_inertials(mass, c, I_c, xp=jnp):
    """Pseudo-inertia about the link origin from mass [kg] (...,), CoM [m] (..., 3), inertia about the CoM (..., 3, 3).

    Returns (..., 4, 4) [kg m^2 / kg m / kg blocks].
    """
    mass, c, I_c = xp.asarray(mass), xp.asarray(c), xp.asarray(I_c)
    eye = xp.eye(3, dtype=I_c.dtype)
    sigma = 0.5 * xp.trace(I_c, axis1=-2, axis2=-1)[..., None, None] * eye - I_c
    sigma = sigma + mass[..., None, None] * c[..., :, None] * c[..., None, :]
    h = mass[..., None] * c
    top = xp.concatenate([sigma, h[..., :, None]], axis=-1)
    bottom = xp.concatenate([h, mass[..., None]], axis=-1)[..., None, :]
    return xp.concatenate([top, bottom], axis=-2)


def inertials_from_pseudo(J, xp=jnp):
    """Mass (...,) [kg], CoM (..., 3) [m], inertia about the CoM (..., 3, 3) [kg m^2] of pseudo-inertias (..., 4, 4)."""
    J = xp.asarray(J)
    mass = J[..., 3, 3]
    c = J[..., :3, 3] / mass[..., None]
    sigma_c = J[..., :3, :3] - mass[..., None, None] * c[..., :, None] * c[..., None, :]
    eye = xp.eye(3, dtype=J.dtype)
    I_c = xp.trace(sigma_c, axis1=-2, axis2=-1)[..., None, None] * eye - sigma_c
    return mass, c, I_c


def pseudo_from_log_cholesky(theta):
    """J = U U^T of the log-Cholesky parameters (..., 10) (module docstring), shape (..., 4, 4); jit- and grad-able."""
    theta = jnp.asarray(theta)
    alpha, d1, d2, d3, s12, s23, s13, t1, t2, t3 = (theta[..., k] for k in range(N_LOG_CHOLESKY))
    zero, one = jnp.zeros_like(alpha), jnp.ones_like(alpha)
    rows = [
        jnp.stack([jnp.exp(d1), s12, s13, t1], axis=-1),
        jnp.stack([zero, jnp.exp(d2), s23, t2], axis=-1),
        jnp.stack([zero, zero, jnp.exp(d3), t3], axis=-1),
        jnp.stack([zero, zero, zero, one], axis=-1),
    ]
    U = jnp.exp(alpha)[..., None, None] * jnp.stack(rows, axis=-2)
    return U @ jnp.swapaxes(U, -1, -2)


def log_cholesky_from_pseudo(J) -> np.ndarray:
    """The log-Cholesky parameters (..., 10) of positive-definite pseudo-inertias (..., 4, 4) (numpy).

    With P the exchange matrix, P J P = L L^T (lower Cholesky) gives J = U U^T for U = P L P, upper
    triangular. Raises ValueError for a J that is not positive definite (an inconsistent body).
    """
    J = np.asarray(J, dtype=float)
    P = np.eye(4)[::-1]
    try:
        L = np.linalg.cholesky(P @ J @ P)
    except np.linalg.LinAlgError as e:
        raise ValueError("pseudo-inertia is not positive definite (not a physical body)") from e
    U = P @ L @ P
    scale = U[..., 3, 3]
    V = U / scale[..., None, None]
    return np.stack([
        np.log(scale), np.log(V[..., 0, 0]), np.log(V[..., 1, 1]), np.log(V[..., 2, 2]),
        V[..., 0, 1], V[..., 1, 2], V[..., 0, 2], V[..., 0, 3], V[..., 1, 3], V[..., 2, 3],
    ], axis=-1)


def standard_from_pseudo(J, xp=jnp):
    """The standard parameters (..., 10) in :data:`STANDARD_NAMES` order of pseudo-inertias (..., 4, 4)."""
    J = xp.asarray(J)
    sigma = J[..., :3, :3]
    I_o = xp.trace(sigma, axis1=-2, axis2=-1)[..., None, None] * xp.eye(3, dtype=J.dtype) - sigma
    return xp.stack([
        J[..., 3, 3], J[..., 0, 3], J[..., 1, 3], J[..., 2, 3],
        I_o[..., 0, 0], I_o[..., 1, 1], I_o[..., 2, 2], I_o[..., 0, 1], I_o[..., 0, 2], I_o[..., 1, 2],
    ], axis=-1)


def pseudo_from_standard(p, xp=jnp):
    """Pseudo-inertias (..., 4, 4) of standard parameters (..., 10) (:data:`STANDARD_NAMES`); linear."""
    p = xp.asarray(p)
    m, h = p[..., 0], p[..., 1:4]
    I_o = xp.stack([
        xp.stack([p[..., 4], p[..., 7], p[..., 8]], axis=-1),
        xp.stack([p[..., 7], p[..., 5], p[..., 9]], axis=-1),
        xp.stack([p[..., 8], p[..., 9], p[..., 6]], axis=-1),
    ], axis=-2)
    sigma = 0.5 * xp.trace(I_o, axis1=-2, axis2=-1)[..., None, None] * xp.eye(3, dtype=p.dtype) - I_o
    top = xp.concatenate([sigma, h[..., :, None]], axis=-1)
    bottom = xp.concatenate([h, m[..., None]], axis=-1)[..., None, :]
    return xp.concatenate([top, bottom], axis=-2)
