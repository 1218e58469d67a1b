r"""The report's method as a NumPy reference: M from link Jacobians, C qd and G by finite differences.

This module is deliberately independent of the JAX code: its forward kinematics is written again
with NumPy from the model's arrays, it has no autodiff, and the payload is handled as an eighth
rigid body fixed to the last link (not merged into the bracelet's inertial as ``dynamics`` does),
so an agreement between the two is evidence, not an identity.

The method (all quantities in the base frame W, bodies b = 7 links plus the payload):

.. math::

   M(q) = \sum_b m_b J_{v,b}^\top J_{v,b} + J_{\omega,b}^\top R_b I_b R_b^\top J_{\omega,b},
   \qquad U(q) = -\sum_b m_b\, g^\top c_b(q),

   C(q,\dot q)\,\dot q \approx \frac{M(q + \delta\dot q) - M(q - \delta\dot q)}{2\delta}\,\dot q
       - \frac12 \Big[\frac{\dot q^\top M(q + \delta e_k)\dot q - \dot q^\top M(q - \delta e_k)\dot q}{2\delta}\Big]_k,

   G_k(q) \approx \frac{U(q + \delta e_k) - U(q - \delta e_k)}{2\delta},
   \qquad \ddot q = M^{-1}(\tau - C\dot q - G).

:math:`J_{v,b}` column j is :math:`z_j \times (c_b - p_j)` and :math:`J_{\omega,b}` column j is
:math:`z_j` for the joints j that carry body b (:math:`z_j, p_j` axis and origin of joint j).
The first term of C qd is :math:`\dot M \dot q` with :math:`\dot M` differenced along the motion
(a time step :math:`\delta` [s] along :math:`\dot q`); the second is :math:`\tfrac12 \partial(\dot q^\top M
\dot q)/\partial q`. Central differences have truncation error :math:`O(\delta^2)` and round-off
:math:`O(\epsilon/\delta)`, hence the V-shaped error against :math:`\delta` that ``gen3jax verify``
prints; the optimum is near :math:`\delta \approx \epsilon^{1/3} \approx 6\cdot10^{-6}` in float64.

Typo fixed here: the report prints the gravity difference as
:math:`(U(\Theta_{\max}) - U(\Theta_{\max}))/2\delta`, a quantity subtracted from itself, so its G
came out identically zero; the intended (and implemented) formula is the central difference of U
along :math:`e_k` above.

All functions accept joint arrays with any leading batch shape, ``q`` of shape (..., 7), and
compute in float64 whatever the model's dtype.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

DEFAULT_DELTA = 1e-5
"""Default finite-difference step (a time step [s] for dM/dt, an angle [rad] for d/dq)."""


class Bodies(NamedTuple):
    """The rigid bodies of the arm as float64 NumPy arrays (links, then the payload if any)."""

    parent: np.ndarray
    """Index of the link (0..6) each body is fixed to, shape (nb,)."""
    mass: np.ndarray
    """Body masses [kg], shape (nb,)."""
    P_R_C: np.ndarray
    """Body axes in its parent link frame, shape (nb, 3, 3) (identity for links, B_R_T for the payload)."""
    P_p_C: np.ndarray
    """Body CoM in its parent link frame [m], shape (nb, 3)."""
    C_I: np.ndarray
    """Body inertia about its CoM, in body axes [kg m^2], shape (nb, 3, 3)."""


def _f64(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float64)


def bodies(model) -> Bodies:
    """The 7 links plus the payload (when its mass is positive) as :class:`Bodies`."""
    n = np.asarray(model.mass).shape[0]
    parent = list(range(n))
    mass = list(_f64(model.mass))
    P_R_C = [np.eye(3)] * n
    P_p_C = list(_f64(model.L_c))
    C_I = list(_f64(model.L_I))
    mp = float(np.asarray(model.payload_mass))
    if mp > 0.0:
        B_R_T, B_p_T = _f64(model.B_R_T), _f64(model.B_p_T)
        parent.append(n - 1)
        mass.append(mp)
        P_R_C.append(B_R_T)
        P_p_C.append(B_p_T + B_R_T @ _f64(model.T_c_payload))
        C_I.append(_f64(model.T_I_payload))
    return Bodies(np.array(parent), np.array(mass), np.array(P_R_C), np.array(P_p_C), np.array(C_I))


def link_frames(model, q):
    """Forward kinematics of the link (joint) frames.

    Args:
      q: joint angles [rad], shape (..., 7).

    Returns:
      W_R_L: link rotations in the base frame, shape (..., 7, 3, 3).
      W_p_L: link origins in the base frame [m], shape (..., 7, 3).
    """
    q = _f64(q)
    P_R_J, P_p_J = _f64(model.P_R_J), _f64(model.P_p_J)
    c, s = np.cos(q), np.sin(q)
    batch = q.shape[:-1]
    R = np.broadcast_to(np.eye(3), batch + (3, 3))
    p = np.zeros(batch + (3,))
    Rs, ps = [], []
    for i in range(q.shape[-1]):
        Rz = np.zeros(batch + (3, 3))
        Rz[..., 0, 0] = c[..., i]
        Rz[..., 0, 1] = -s[..., i]
        Rz[..., 1, 0] = s[..., i]
        Rz[..., 1, 1] = c[..., i]
        Rz[..., 2, 2] = 1.0
        p = p + R @ P_p_J[i]
        R = R @ P_R_J[i] @ Rz
        Rs.append(R)
        ps.append(p)
    return np.stack(Rs, axis=-3), np.stack(ps, axis=-2)


def body_frames(model, q, body: Bodies | None = None):
    """World CoMs and world inertia tensors of every body.

    Returns:
      W_c: CoMs [m], shape (..., nb, 3).
      W_I: inertias about the CoMs in world axes [kg m^2], shape (..., nb, 3, 3).
    """
    body = bodies(model) if body is None else body
    return _body_frames(link_frames(model, q), body)


def _body_frames(frames, body: Bodies):
    W_R_L, W_p_L = frames
    R_par = W_R_L[..., body.parent, :, :]
    W_c = W_p_L[..., body.parent, :] + np.einsum("...bij,bj->...bi", R_par, body.P_p_C)
    W_R_C = R_par @ body.P_R_C
    W_I = W_R_C @ body.C_I @ np.swapaxes(W_R_C, -1, -2)
    return W_c, W_I


def _jacobians(frames, W_c, body: Bodies):
    W_R_L, W_p_L = frames
    n = W_R_L.shape[-3]
    z = W_R_L[..., :, :, 2]  # joint axes (..., 7, 3)
    carries = (np.arange(n)[None, :] <= body.parent[:, None]).astype(float)  # (nb, 7)
    lever = W_c[..., :, None, :] - W_p_L[..., None, :, :]  # (..., nb, 7, 3)
    J_v = np.cross(z[..., None, :, :], lever) * carries[..., None]
    J_w = np.broadcast_to(z[..., None, :, :], J_v.shape) * carries[..., None]
    return np.swapaxes(J_v, -1, -2), np.swapaxes(J_w, -1, -2)


def com_jacobians(model, q, body: Bodies | None = None):
    """Linear and angular Jacobians of every body's CoM in the base frame.

    Returns:
      J_v: shape (..., nb, 3, 7) [m/rad]; J_w: shape (..., nb, 3, 7) [1].
    """
    body = bodies(model) if body is None else body
    frames = link_frames(model, q)
    W_c, _ = _body_frames(frames, body)
    return _jacobians(frames, W_c, body)


def _mass_and_potential(model, q, body: Bodies):
    """M(q) and U(q) from one forward-kinematics pass, shapes (..., 7, 7) and (...)."""
    frames = link_frames(model, q)
    W_c, W_I = _body_frames(frames, body)
    J_v, J_w = _jacobians(frames, W_c, body)
    lin = np.einsum("b,...bik,...bil->...kl", body.mass, J_v, J_v)
    IJ = W_I @ J_w  # (..., nb, 3, 7)
    rot = np.einsum("...bik,...bil->...kl", J_w, IJ)
    U = -np.einsum("b,...bi,i->...", body.mass, W_c, _f64(model.W_g))
    return lin + rot, U


def mass_matrix(model, q, body: Bodies | None = None) -> np.ndarray:
    """M(q) = sum_b m_b J_v^T J_v + J_w^T (R I R^T) J_w, shape (..., 7, 7) [kg m^2]."""
    body = bodies(model) if body is None else body
    return _mass_and_potential(model, q, body)[0]


def potential_energy(model, q, body: Bodies | None = None) -> np.ndarray:
    """U(q) = -sum_b m_b g . c_b [J], shape (...)."""
    body = bodies(model) if body is None else body
    W_c, _ = body_frames(model, q, body)
    return -np.einsum("b,...bi,i->...", body.mass, W_c, _f64(model.W_g))


def gravity_jacobian(model, q, body: Bodies | None = None) -> np.ndarray:
    """G(q) = -sum_b m_b J_v,b^T g without differencing (a check on :func:`gravity_fd`), shape (..., 7)."""
    body = bodies(model) if body is None else body
    J_v, _ = com_jacobians(model, q, body)
    return -np.einsum("b,...bik,i->...k", body.mass, J_v, _f64(model.W_g))


def _stencil(q, qd, delta):
    """The 16 evaluation points of one cycle, shape (..., 16, 7): q +- delta qd, then q +- delta e_k."""
    n = q.shape[-1]
    step = delta * np.eye(n)
    return np.concatenate(
        [
            (q + delta * qd)[..., None, :],
            (q - delta * qd)[..., None, :],
            q[..., None, :] + step,
            q[..., None, :] - step,
        ],
        axis=-2,
    )


def _differences(M_s, U_s, qd, delta):
    """C qd and G from M and U on the stencil of :func:`_stencil`."""
    n = qd.shape[-1]
    Mdot = (M_s[..., 0, :, :] - M_s[..., 1, :, :]) / (2.0 * delta)
    quad = np.einsum("...i,...sij,...j->...s", qd, M_s[..., 2:, :, :], qd)  # (..., 14)
    dquad = (quad[..., :n] - quad[..., n:]) / (2.0 * delta)
    Cqd = np.einsum("...ij,...j->...i", Mdot, qd) - 0.5 * dquad
    G = (U_s[..., 2 : 2 + n] - U_s[..., 2 + n :]) / (2.0 * delta)
    return Cqd, G


def coriolis_fd(model, q, qd, delta: float = DEFAULT_DELTA, body: Bodies | None = None) -> np.ndarray:
    """C(q, qd) qd by central differences of M (the report's method), shape (..., 7) [N m]."""
    body = bodies(model) if body is None else body
    q, qd = _f64(q), _f64(qd)
    M_s, U_s = _mass_and_potential(model, _stencil(q, qd, delta), body)
    return _differences(M_s, U_s, qd, delta)[0]


def gravity_fd(model, q, delta: float = DEFAULT_DELTA, body: Bodies | None = None) -> np.ndarray:
    """G_k(q) = (U(q + delta e_k) - U(q - delta e_k)) / 2 delta, shape (..., 7) [N m]."""
    body = bodies(model) if body is None else body
    q = _f64(q)
    n = q.shape[-1]
    step = delta * np.eye(n)
    U = potential_energy(model, np.concatenate([q[..., None, :] + step, q[..., None, :] - step], axis=-2), body)
    return (U[..., :n] - U[..., n:]) / (2.0 * delta)


class Cycle(NamedTuple):
    """One finite-difference control cycle (the report's loop body)."""

    M: np.ndarray
    """Mass matrix, shape (..., 7, 7) [kg m^2]."""
    Cqd: np.ndarray
    """Coriolis and centrifugal torque C(q, qd) qd, shape (..., 7) [N m]."""
    G: np.ndarray
    """Gravity torque, shape (..., 7) [N m]."""
    qdd: np.ndarray
    """Joint accelerations M^-1 (tau - C qd - G), shape (..., 7) [rad/s^2]."""


def fd_control_cycle(model, q, qd, tau, delta: float = DEFAULT_DELTA, body: Bodies | None = None) -> Cycle:
    """The report's full cycle: M from Jacobians, C qd and G by finite differences, then qdd.

    Args:
      q: joint angles [rad], qd: joint speeds [rad/s], tau: joint torques [N m], each shape (..., 7).
      delta: finite-difference step.
      body: precomputed :func:`bodies` (saves rebuilding them on every call in a loop).
    """
    body = bodies(model) if body is None else body
    q, qd = _f64(q), _f64(qd)
    points = np.concatenate([q[..., None, :], _stencil(q, qd, delta)], axis=-2)  # (..., 17, 7)
    M_s, U_s = _mass_and_potential(model, points, body)  # one forward-kinematics pass for all 17
    M = M_s[..., 0, :, :]
    Cqd, G = _differences(M_s[..., 1:, :, :], U_s[..., 1:], qd, delta)
    qdd = np.linalg.solve(M, (_f64(tau) - Cqd - G)[..., None])[..., 0]
    return Cycle(M, Cqd, G, qdd)
