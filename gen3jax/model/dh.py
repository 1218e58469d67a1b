r"""Forward kinematics from the classic Denavit-Hartenberg table of the Gen3 user guide.

An independent check of the URDF joint chain (``params.DH_BASE``, ``params.DH_TABLE``):

.. math::

   {}^{W}T_0 = R_x(\alpha_0), \qquad
   {}^{i-1}T_i = R_z(\theta_i)\, T_z(d_i)\, T_x(a_i)\, R_x(\alpha_i), \quad \theta_i = q_i + \text{offset}_i,
   \qquad {}^{W}T_7 = {}^{W}T_0\, {}^{0}T_1 \cdots {}^{6}T_7 .

Frame conventions, checked by ``tests/test_dh.py``:

- the world frame W is the URDF base frame, and DH frame 7 *is* the URDF tool frame
  (``end_effector_link``): no fixed transform is needed between ``dh_tool_pose`` and
  ``kinematics.tool_pose``; the rotations agree to rounding, because every alpha and offset is a
  multiple of pi/2, exactly as in the URDF.
- DH frame i (i = 1..6) is fixed to URDF link i with the constant rotation
  ``L_R_D = Rx(pi/2)`` for odd i and ``Rz(pi) Rx(pi/2)`` for even i (so its z axis is joint
  i+1's axis, the classic-DH rule, and its x axis the link's +-x); its origin lies on joint
  i+1's axis where the common normal meets it, not at the URDF joint origin.
- the positions differ by up to ~0.5 mm: the table's lengths are the URDF ones summed in pairs
  and rounded to 0.1 mm (together up to 0.27 mm), and it drops the two 0.17505 mm lateral
  offsets of the URDF's joints 6 and 7 (up to 0.35 mm when they add up).
"""

from __future__ import annotations

import math

import jax.numpy as jnp

from gen3jax.model import params


def _dh_step(alpha, a, d, theta):
    """Rotation (3, 3) and translation (3,) [m] of Rz(theta) Tz(d) Tx(a) Rx(alpha)."""
    ct, st = jnp.cos(theta), jnp.sin(theta)
    ca, sa = jnp.full_like(ct, math.cos(alpha)), jnp.full_like(ct, math.sin(alpha))
    zero = jnp.zeros_like(ct)
    R = jnp.stack(
        [
            jnp.stack([ct, -st * ca, st * sa]),
            jnp.stack([st, ct * ca, -ct * sa]),
            jnp.stack([zero, sa, ca]),
        ]
    )
    p = jnp.stack([a * ct, a * st, jnp.full_like(ct, d)])
    return R, p


def dh_transforms(q):
    """World poses of the DH frames 0..7 for joint angles ``q`` [rad], shape (7,).

    Returns:
      W_R_D: rotations, shape (8, 3, 3) (frame 0 is the rotated base, frame 7 the tool).
      W_p_D: origins [m], shape (8, 3).
    """
    q = jnp.asarray(q)
    q = q.astype(jnp.result_type(q.dtype, jnp.float32))
    alpha0, a0, d0, theta0 = params.DH_BASE
    R, p = _dh_step(alpha0, a0, d0, jnp.asarray(theta0, q.dtype))
    Rs, ps = [R], [p]
    for i, (alpha, a, d, offset) in enumerate(params.DH_TABLE):
        R_i, p_i = _dh_step(alpha, a, d, q[i] + offset)
        p = p + R @ p_i
        R = R @ R_i
        Rs.append(R)
        ps.append(p)
    return jnp.stack(Rs), jnp.stack(ps)


def dh_tool_pose(q):
    """World pose of DH frame 7, the tool flange, for ``q`` [rad] of shape (7,).

    Returns:
      W_R_T: rotation, shape (3, 3).
      W_p_T: origin [m], shape (3,).
    """
    W_R_D, W_p_D = dh_transforms(q)
    return W_R_D[-1], W_p_D[-1]
