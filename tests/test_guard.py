"""The oscillation guard's switch: the value bit for bit the hard switch's, the gradient a smooth switch's.

The reference below is the guard step as it was written with a hard ``jnp.where`` (kept here, independent of
gen3jax.control.guard's straight-through form), and its smooth surrogate with ``jax.nn.sigmoid``.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gen3jax.control import guard

DT = 0.001
BAND_HZ = jnp.asarray([3.0, 20.0])
POWER_HZ, RATIO, RATE, RELAX_S, LEVEL_MAX = 3.0, 0.3, 8.0, 0.5, 20.0


def reference_step(state, signal, threshold, smooth=False):
    """(fast, slow1, slow2, power, log_level) of the guard written out; ``smooth``: the logistic switch instead."""
    a = lambda f: 1.0 - jnp.exp(-2.0 * jnp.pi * f * DT)  # noqa: E731
    band_hz = BAND_HZ.astype(signal.dtype)
    f2 = jnp.minimum(band_hz[1], 0.25 / DT)
    fast = state.fast + a(f2) * (signal - state.fast)
    slow1 = state.slow1 + a(band_hz[0]) * (fast - state.slow1)
    slow2 = state.slow2 + a(band_hz[0]) * (slow1 - state.slow2)
    band = fast - 2.0 * slow1 + slow2
    power = state.power + a(POWER_HZ) * (jnp.sum(band * band) - state.power)
    rms = jnp.sqrt(power)
    r_on = threshold + RATIO * jnp.sqrt(jnp.sum(slow2 * slow2) + 1e-12)
    up = jnp.minimum(state.log_level + RATE * DT, jnp.log(LEVEL_MAX))
    relax = state.log_level * jnp.exp(-DT / RELAX_S)
    if not smooth:
        log_level = jnp.where(rms > r_on, up, jnp.where(rms > 0.5 * r_on, state.log_level, relax))
    else:
        def switch(r):
            return jax.nn.sigmoid((rms - r) / jnp.maximum(guard.SWITCH_WIDTH_FRACTION * r, guard.SWITCH_WIDTH_FLOOR_N))
        on, hold = switch(r_on), switch(0.5 * r_on)
        log_level = on * up + (1.0 - on) * (hold * state.log_level + (1.0 - hold) * relax)
    return fast, slow1, slow2, power, log_level


def step(state, signal, threshold):
    return guard.guard_step(state, signal, DT, BAND_HZ.astype(signal.dtype), POWER_HZ, threshold, RATIO, RATE,
                            RELAX_S, LEVEL_MAX)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_guard_value_is_bit_identical_to_the_hard_switch(dtype):
    """2000 periods of a random force whose oscillating part grows and dies (every branch taken), jitted scan:
    each state bit for bit the hard switch's, in float32 and float64."""
    rng = np.random.default_rng(3)
    n = 2000
    t = np.arange(n) * DT
    envelope = np.clip(np.sin(np.pi * t / (n * DT)) * 3.0 - 0.5, 0.0, None)  # off, growing, dying, off
    signal = (envelope[:, None] * np.sin(2 * np.pi * 8.0 * t)[:, None] * rng.normal(size=(1, 6))
              + 0.3 * rng.normal(size=(n, 6)) + 5.0 * rng.normal(size=(1, 6)))
    signal = jnp.asarray(signal, dtype)
    threshold = jnp.asarray(1.5, dtype)

    def run(one):
        def body(s, x):
            s = one(s, x)
            return s, s
        return jax.jit(lambda xs: jax.lax.scan(body, guard.guard_init(xs[0]), xs)[1])(signal)

    new = run(lambda s, x: step(s, x, threshold))
    old = run(lambda s, x: guard.GuardState(*reference_step(s, x, threshold)))
    for name, a, b in zip(guard.GuardState._fields, new, old, strict=True):
        assert a.dtype == b.dtype == dtype
        np.testing.assert_array_equal(np.asarray(a).view(np.uint8), np.asarray(b).view(np.uint8), err_msg=name)
    level = np.asarray(new.log_level)
    rises, holds, falls = np.sum(np.diff(level) > 0), np.sum(np.diff(level) == 0), np.sum(np.diff(level) < 0)
    assert rises > 10 and falls > 10 and holds > 10 and level.max() > 0.1, (rises, holds, falls, level.max())


def test_a_nan_signal_gives_the_hard_switchs_level():
    """A NaN force (which the sensor checks stop on) leaves the level the hard switch's: relaxing, finite."""
    state = guard.GuardState(*(jnp.ones(6),) * 3, jnp.asarray(4.0), jnp.asarray(1.0))
    for bad in (np.nan, np.inf):
        signal = jnp.asarray([1.0, bad, 0.0, 0.0, 0.0, 0.0])
        new, old = step(state, signal, jnp.asarray(1.5)).log_level, reference_step(state, signal, 1.5)[4]
        assert np.isfinite(float(old)) and float(new) == float(old), (bad, float(new), float(old))


def test_gradient_is_finite_at_zero_band_power():
    """A still hand (the guard at its first sample, a constant force: band power exactly 0) gives a finite gradient
    for the threshold and the signal (the square root's slope at 0 would make it NaN)."""
    signal = jnp.asarray(np.random.default_rng(4).normal(size=6))
    state = guard.guard_init(signal)
    g_thr, g_sig = jax.grad(lambda r, x: step(state, x, r).log_level, argnums=(0, 1))(jnp.asarray(1.5), signal)
    assert float(step(state, signal, 1.5).power) == 0.0
    assert np.isfinite(float(g_thr)) and np.all(np.isfinite(np.asarray(g_sig))), (g_thr, g_sig)


def _state_and_margin(seed, power=4.0):
    """A guard state with a raised level, a signal, and the (rms, |slow2|) that its next step gives."""
    rng = np.random.default_rng(seed)
    state = guard.GuardState(fast=jnp.asarray(rng.normal(size=6)), slow1=jnp.asarray(rng.normal(size=6)),
                             slow2=jnp.asarray(rng.normal(size=6)), power=jnp.asarray(power),
                             log_level=jnp.asarray(1.0))
    signal = jnp.asarray(rng.normal(size=6) * 3.0)
    nxt = step(state, signal, 1.0)
    return state, signal, float(guard.band_rms(nxt)), float(jnp.linalg.norm(nxt.slow2))


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("where", ["on", "relax"])
def test_threshold_gradient_near_the_switch_is_the_smooth_switchs(seed, where):
    """Near each of the two switches (band RMS 3% of a width past it) d log L / d r_0 and the derivative along a
    random direction of the signal are non-zero and match central differences of the logistic surrogate.

    float64, h = 1e-6 [N]: the surrogate is smooth (curvature ~ 1/width^2 ~ 1e2 /N^2 here), so the difference's
    error ~ h^2 * 1e2 ~ 1e-10 relative; rtol 1e-6 is far above that and rounding, far below a wrong width
    or a missing factor (tens of percent)."""
    state, signal, rms, slow = _state_and_margin(seed)
    fraction = 1.0 if where == "on" else guard.RELAX_FRACTION
    # r_on = r_0 + rho |slow2| so that rms - fraction * r_on = 3% of that switch's width
    r_on = rms / (1.0 + 0.03 * guard.SWITCH_WIDTH_FRACTION) / fraction
    r0 = r_on - RATIO * np.sqrt(slow ** 2 + 1e-12)
    assert r0 > 0.0
    grad = float(jax.grad(lambda r: step(state, signal, r).log_level)(jnp.asarray(r0)))
    h = 1e-6
    smooth = lambda r, x=signal: reference_step(state, x, r, smooth=True)[4]  # noqa: E731
    fd = float((smooth(r0 + h) - smooth(r0 - h)) / (2 * h))
    assert grad != 0.0 and grad == pytest.approx(fd, rel=1e-6), (grad, fd)
    assert grad < 0.0  # a higher threshold lowers the level
    v = jnp.asarray(np.random.default_rng(seed + 10).normal(size=6))
    _, along = jax.jvp(lambda x: step(state, x, jnp.asarray(r0)).log_level, (signal,), (v,))
    hx = 1e-4  # the signal reaches the level through small filter gains (d/dx ~ 1e-4): a larger step than h
    fd_x = float((smooth(r0, signal + hx * v) - smooth(r0, signal - hx * v)) / (2 * hx))
    assert float(along) != 0.0 and float(along) == pytest.approx(fd_x, rel=1e-6), (float(along), fd_x)
    # the value is still the hard switch's
    assert float(step(state, signal, r0).log_level) == float(reference_step(state, signal, r0)[4])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_threshold_gradient_far_from_the_switch_vanishes(seed):
    """Band RMS at 3 r_on (20 widths above the on-switch, 50 above the relax one): the gradient is that of
    the logistic's tail: 4 e^-20 of the peak slope, times 3 for the width that grows with r_on, ~3e-8 of the
    near one's scale, so below 1e-7 of it."""
    state, signal, rms, slow = _state_and_margin(seed, power=400.0)
    r_on = rms / 3.0
    r0 = r_on - RATIO * np.sqrt(slow ** 2 + 1e-12)
    assert r0 > 0.0
    grad = float(jax.grad(lambda r: step(state, signal, r).log_level)(jnp.asarray(r0)))
    near = RATE * DT / (4 * guard.SWITCH_WIDTH_FRACTION * r_on)  # (up - held) * the logistic's peak slope
    assert abs(grad) < 1e-7 * near, (grad, near)
