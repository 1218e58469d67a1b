"""Forward kinematics of the Gen3 link frames, CoMs and tool frame; Jacobians by autodiff.

All functions are pure, jit- and vmap-able, and take joint angles ``q`` of shape (7,) [rad].
World frame W is the base frame. Link frame i is joint i's frame (z along the joint axis).

Formulation: on XLA CPU each top-level op of a compiled program costs about 1-2 us, far more
than the arithmetic of a 7-link chain, so the chain is a 3-level scan (see :func:`link_poses`)
and every 3x3 product a broadcast multiply and sum that XLA fuses (a ``dot`` would be an op of
its own).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from gen3jax.model.types import Model


def _matmul33(A, B):
    """A @ B for (..., 3, 3) arrays as a broadcast product and a sum (a fusible reduce, no ``dot``)."""
    return jnp.sum(A[..., :, :, None] * B[..., None, :, :], axis=-2)


def _matvec3(A, x):
    """A @ x for (..., 3, 3) and (..., 3) as a broadcast product and a sum."""
    return jnp.sum(A * x[..., None, :], axis=-1)


def local_rotations(model: Model, q):
    """P_R_L(q_i) = P_R_J Rz(q_i) for every joint, shape (7, 3, 3)."""
    c = jnp.cos(q)[:, None]
    s = jnp.sin(q)[:, None]
    x, y, z = model.P_R_J[:, :, 0], model.P_R_J[:, :, 1], model.P_R_J[:, :, 2]
    return jnp.stack([c * x + s * y, c * y - s * x, z], axis=-1)


def _compose(X_a, X_b):
    """[R_a | p_a] [R_b | p_b] = [R_a R_b | R_a p_b + p_a] for (..., 3, 4) affine blocks."""
    e_p = jnp.eye(4, dtype=X_a.dtype)[3]  # selects the translation column
    return jnp.sum(X_a[..., :, :3, None] * X_b[..., None, :, :], axis=-2) + X_a[..., :, 3:4] * e_p


def link_frames(model: Model, q):
    """World poses of the 7 link frames as affine blocks W_X_L = [W_R_L | W_p_L], shape (7, 3, 4).

    W_T_i = A_1 A_2 ... A_i with A_i = (P_R_J_i Rz(q_i), P_p_J_i).

    Each transform is one affine (3, 4) block [R | p]. The prefix products are a shrinking
    Hillis-Steele scan over Y = [I, ..., I, A_1, ..., A_7] (7 leading identities): each level
    s = 1, 2, 4 replaces Y by Y[:-s] Y[s:], a product of two static slices, and after the three
    levels Y holds W_T_1 ... W_T_7. Every level is a single fused reduce (no concatenation), so
    under nested forward-mode autodiff the XLA program stays small.

    """
    q = jnp.asarray(q)
    R = local_rotations(model, q)
    dtype = R.dtype
    n = R.shape[0]
    A = jnp.concatenate([R, model.P_p_J.astype(dtype)[:, :, None]], axis=-1)  # (7, 3, 4)
    Y = jnp.concatenate([jnp.broadcast_to(jnp.eye(3, 4, dtype=dtype), (n, 3, 4)), A], axis=0)
    s = 1
    while s < n:
        Y = _compose(Y[:-s], Y[s:])
        s *= 2
    return Y[-n:]


def link_poses(model: Model, q):
    """World poses of the 7 link frames (see :func:`link_frames`).

    Returns:
      W_R_L: rotations, shape (7, 3, 3).
      W_p_L: origins [m], shape (7, 3).
    """
    X = link_frames(model, q)
    return X[..., :3], X[..., 3]


def com_positions(model: Model, q):
    """World positions of the link CoMs [m], shape (7, 3)."""
    W_R_L, W_p_L = link_poses(model, q)
    return W_p_L + _matvec3(W_R_L, model.L_c)


def tool_pose(model: Model, q):
    """World pose of the tool flange (``end_effector_link``).

    Returns:
      W_R_T: rotation, shape (3, 3).
      W_p_T: origin [m], shape (3,).
    """
    W_R_L, W_p_L = link_poses(model, q)
    W_R_B, W_p_B = W_R_L[-1], W_p_L[-1]
    return _matmul33(W_R_B, model.B_R_T), W_p_B + _matvec3(W_R_B, model.B_p_T)


def _vee(S):
    """The vector of a skew-symmetric (..., 3, 3) matrix, shape (..., 3)."""
    return jnp.stack([S[..., 2, 1] - S[..., 1, 2], S[..., 0, 2] - S[..., 2, 0], S[..., 1, 0] - S[..., 0, 1]], -1) / 2


def frame_jacobian(pose_fn, q):
    """Geometric Jacobian of a frame given by ``pose_fn(q) -> (W_R_F, W_p_F)``, by forward autodiff.

    Column j holds the frame's linear velocity W_v_F and angular velocity W_w_F for qd = e_j:
    the linear part is dp/dq, the angular part vee(dR/dq_j R^T).

    Returns:
      W_J_F: shape (..., 6, 7); rows 0-2 linear [m/rad], rows 3-5 angular [1].
    """
    def pose_and_tangent(dq):
        (R, p), (dR, dp) = jax.jvp(pose_fn, (q,), (dq,))
        w = _vee(_matmul33(dR, jnp.swapaxes(R, -1, -2)))
        return jnp.concatenate([dp, w], axis=-1)

    eye = jnp.eye(q.shape[-1], dtype=q.dtype)
    cols = jax.vmap(pose_and_tangent)(eye)  # (7, ..., 6)
    return jnp.moveaxis(cols, 0, -1)


def tool_jacobian(model: Model, q):
    """Geometric Jacobian of the tool flange in the world frame, shape (6, 7) [linear; angular]."""
    q = jnp.asarray(q)
    return frame_jacobian(lambda x: tool_pose(model, x), q)


def com_jacobians(model: Model, q):
    """Geometric Jacobians of the link CoM frames in the world frame, shape (7, 6, 7)."""
    q = jnp.asarray(q)

    def poses(x):
        W_R_L, W_p_L = link_poses(model, x)
        return W_R_L, W_p_L + _matvec3(W_R_L, model.L_c)

    return frame_jacobian(poses, q)
