"""The shaping primitives every law shares: the smooth deadband, the soft clip and the low-pass factor against
their closed forms."""

import jax
import jax.numpy as jnp
import numpy as np

from gen3jax.control import shaping


def test_smooth_deadband():
    d, w = 1.0, 0.4
    x = np.linspace(0.0, 3.0, 3001)
    x = np.concatenate([-x[::-1], x[1:]])
    y = np.asarray(shaping.smooth_deadband(x, d, w))
    inner, outer = np.abs(x) <= d - w, np.abs(x) >= d + w
    assert np.all(y[inner] == 0.0)  # exactly zero, not merely small
    np.testing.assert_allclose(y[outer], x[outer] - np.sign(x[outer]) * d, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(y, -y[::-1])  # odd, exactly (x is symmetric by construction)
    assert np.all(np.diff(y) >= 0.0)  # monotone
    slope = jax.vmap(jax.grad(shaping.smooth_deadband), in_axes=(0, None, None))
    for edge in (d - w, d + w):  # C1: the slope is continuous across both joints of the parabola
        left, right = np.asarray(slope(jnp.array([edge - 1e-9, edge + 1e-9]), d, w))
        assert abs(left - right) < 1e-8
    # A width wider than the band leaves a leak of slope 1 - d/w around 0, still odd and continuous.
    np.testing.assert_allclose(shaping.smooth_deadband(0.01, 0.2, 0.5), 0.01 * (1 - 0.2 / 0.5), rtol=1e-12)


def test_soft_clip():
    limit = 2.0
    x = np.linspace(-50.0, 50.0, 20001)
    y = np.asarray(shaping.soft_clip(x, limit))
    knee = np.abs(x) <= shaping.SOFT_KNEE * limit
    np.testing.assert_array_equal(y[knee], x[knee])  # the identity below the knee, exactly
    assert np.all(np.abs(y) <= limit) and np.abs(y).max() > 0.999 * limit
    assert np.all(np.diff(y) >= 0.0)
    slope = jax.grad(shaping.soft_clip)
    b = shaping.SOFT_KNEE * limit
    assert abs(slope(b - 1e-9, limit) - slope(b + 1e-9, limit)) < 1e-8
    assert slope(0.0, limit) == 1.0


def test_low_pass_alpha():
    # y_n = 1 - (1 - alpha)^n must equal the continuous step response 1 - exp(-2 pi fc t) at t = n dt.
    fc, dt = 3.0, 1e-3
    alpha = float(shaping.low_pass_alpha(fc, dt))
    n = np.arange(200)
    np.testing.assert_allclose(1 - (1 - alpha) ** n, 1 - np.exp(-2 * np.pi * fc * n * dt), rtol=1e-12, atol=1e-15)


# --- closed-loop-free runs of the step ---------------------------------------------------------
