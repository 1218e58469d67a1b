"""The user guide's classic DH table against the URDF chain (kinematics.tool_pose)."""

import jax
import jax.numpy as jnp
import numpy as np

from gen3jax import kinematics
from gen3jax.model import dh_tool_pose, dh_transforms, from_urdf, gen3, to_urdf

N = 100


def _configs(n=N, seed=0):
    return np.random.default_rng(seed).uniform(-np.pi, np.pi, (n, 7))


def _urdf_model():
    return from_urdf(to_urdf(gen3()))  # the chain as the URDF writes it


def test_dh_tool_pose_matches_urdf_chain():
    model = _urdf_model()
    q = _configs()
    R_dh, p_dh = jax.jit(jax.vmap(dh_tool_pose))(q)
    R_ur, p_ur = jax.jit(jax.vmap(lambda x: kinematics.tool_pose(model, x)))(q)
    # Position: the DH lengths are the URDF lengths summed in pairs and rounded to 0.1 mm
    # (|rounding| summed over the chain: 0.27 mm), and the table drops the two 0.17505 mm lateral
    # offsets of joints 6 and 7 (0.35 mm at most, when aligned). The worst case over 2,000
    # configurations is 0.47 mm; 0.5 mm is the bound the table can promise.
    err = np.linalg.norm(np.asarray(p_dh - p_ur), axis=-1)
    assert err.max() < 0.5e-3, err.max()
    assert err.max() > 0.05e-3  # the rounding is visible: this really compares two tables
    # Orientation: all alphas and offsets are multiples of pi/2, exactly as the URDF's rpy, so
    # the tool rotations agree to float64 round-off (8 products: ~1e-15); no fixed transform.
    np.testing.assert_allclose(np.asarray(R_dh), np.asarray(R_ur), atol=1e-12)


def test_intermediate_frames_are_fixed_to_the_links():
    model = _urdf_model()
    Rx = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # Rx(pi/2)
    Rz_pi = np.diag([-1.0, -1.0, 1.0])
    expected = [Rx if i % 2 == 0 else Rz_pi @ Rx for i in range(6)] + [np.asarray(model.B_R_T)]
    for q in _configs(5, seed=1):
        W_R_D, W_p_D = dh_transforms(q)
        W_R_L, W_p_L = kinematics.link_poses(model, q)
        for i in range(7):
            L_R_D = np.asarray(W_R_L[i]).T @ np.asarray(W_R_D[i + 1])
            np.testing.assert_allclose(L_R_D, expected[i], atol=1e-12)  # float64 round-off
        # DH frame 0 is the base rotated by Rx(pi), at the base origin.
        np.testing.assert_allclose(W_R_D[0], np.diag([1.0, -1.0, -1.0]), atol=1e-15)
        np.testing.assert_allclose(W_p_D[0], 0.0, atol=0)


def test_dh_jit_and_float32():
    q = _configs(1, seed=2)[0]
    R64, p64 = jax.jit(dh_tool_pose)(q)
    R32, p32 = jax.jit(dh_tool_pose)(jnp.asarray(q, jnp.float32))
    assert R64.dtype == jnp.float64 and R32.dtype == jnp.float32 and p32.shape == (3,)
    # float32 eps 1.2e-7 over 8 products of O(1) entries and ~1 m of lengths: 1e-5.
    np.testing.assert_allclose(R32, R64, atol=1e-5)
    np.testing.assert_allclose(p32, p64, atol=1e-5)
    # a proper rotation
    np.testing.assert_allclose(np.asarray(R64) @ np.asarray(R64).T, np.eye(3), atol=1e-14)
