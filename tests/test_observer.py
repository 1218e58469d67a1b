"""External-torque estimates: the one-pass dynamics terms against gen3jax.dynamics, the direct
estimate at rest, and the momentum observer converging on an arm simulated with forward dynamics."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gen3jax import dynamics
from gen3jax.control import observer
from gen3jax.model import pose

TAU_EXT = np.array([0.0, 1.5, 0.0, -0.8, 0.0, 0.05, 0.0])  # constant hand torque [N m]


@jax.jit
def _reference(model, q, qd):
    """M, C qd + G, C^T qd (Christoffel C) and G from gen3jax.dynamics."""
    return (
        dynamics.mass_matrix(model, q),
        dynamics.bias(model, q, qd),
        dynamics.coriolis_matrix(model, q, qd).T @ qd,
        dynamics.gravity(model, q),
    )


def test_terms_match_dynamics_module(model):
    # Same Lagrangian, different autodiff paths (forward-over-reverse here, jacfwd chains in
    # gen3jax.dynamics): agreement to float64 rounding. Values are O(1-10) N m / kg m^2 and pass
    # through ~100 operations, so 1e-10 absolute leaves 4 orders of margin over the ~1e-14 seen.
    rng = np.random.default_rng(7)
    terms = jax.jit(functools.partial(observer.dynamics_terms, model))
    for _ in range(3):
        q, qd = rng.uniform(-2.0, 2.0, 7), rng.uniform(-1.5, 1.5, 7)
        t = terms(q, qd)
        M, bias, ct_qd, G = _reference(model, q, qd)
        ct_qd_minus_g = ct_qd - G
        np.testing.assert_allclose(t.M, M, rtol=0, atol=1e-10)
        np.testing.assert_allclose(t.bias, bias, rtol=0, atol=1e-10)
        np.testing.assert_allclose(t.dL_dq, ct_qd_minus_g, rtol=0, atol=1e-10)  # C^T qd - G = dL/dq
        np.testing.assert_allclose(t.p, M @ qd, rtol=0, atol=1e-10)
    q, qd = rng.uniform(-2.0, 2.0, 7), rng.uniform(-1.5, 1.5, 7)
    lean = observer.dynamics_terms(model, q, qd, need_bias=False, need_mass=False)
    assert lean.bias is None and lean.M is None
    np.testing.assert_allclose(lean.p, terms(q, qd).p, rtol=0, atol=1e-12)


def test_direct_estimate_at_rest(model):
    # The servo holds the arm still: tau = G - tau_ext, so the estimate is tau_ext up to rounding.
    q = pose("home")
    terms = jax.jit(observer.dynamics_terms, static_argnums=(3, 4))(model, q, np.zeros(7), True, False)
    tau = np.asarray(_reference(model, q, np.zeros(7))[3]) - TAU_EXT
    np.testing.assert_allclose(observer.direct_estimate(terms, tau), TAU_EXT, rtol=0, atol=1e-12)


def _simulate(model, gain, n_steps=500, dt=1e-3):
    """Arm under tau = G - D qd + A sin(2 pi t) plus a constant TAU_EXT, integrated by RK4 at dt.

    Returns the observer residual and the direct estimate at every sample, shape (n_steps, 7).
    """
    # Damping per joint keeps D dt / inertia well inside RK4's stability bound (2.8) on the light
    # wrist (bracelet inertia ~6e-4 kg m^2) and bounds the speeds (terminal ~0.5-2 rad/s).
    D = jnp.array([2.0, 2.0, 1.0, 1.0, 0.1, 0.1, 0.05])
    A = jnp.array([3.0, 5.0, 2.0, 2.0, 0.05, 0.05, 0.01])
    tau_ext = jnp.asarray(TAU_EXT)

    def tau_meas(t, q, qd):
        return dynamics.gravity(model, q) - D * qd + A * jnp.sin(2.0 * jnp.pi * t)

    def deriv(t, y):
        q, qd = y
        return qd, dynamics.forward_dynamics(model, q, qd, tau_meas(t, q, qd) + tau_ext)

    def rk4(t, y):  # stages as a scan, so forward dynamics is compiled once
        def stage(carry, coef):
            k_prev, acc = carry
            a, b = coef[0], coef[1]
            yi = jax.tree_util.tree_map(lambda y0, k: y0 + a * dt * k, y, k_prev)
            k = deriv(t + a * dt, yi)
            return (k, jax.tree_util.tree_map(lambda s, kk: s + b * kk, acc, k)), None

        zero = jax.tree_util.tree_map(jnp.zeros_like, y)
        coefs = jnp.array([[0.0, 1 / 6], [0.5, 2 / 6], [0.5, 2 / 6], [1.0, 1 / 6]])
        (_, acc), _ = jax.lax.scan(stage, (zero, zero), coefs)
        return jax.tree_util.tree_map(lambda y0, s: y0 + dt * s, y, acc)

    def sample(carry, k):
        y, state = carry
        t = k * dt
        y = rk4(t - dt, y)
        q, qd = y
        tau = tau_meas(t, q, qd)
        terms = observer.dynamics_terms(model, q, qd, need_bias=True, need_mass=False)
        state = observer.momentum_observer_step(terms, state, tau, gain, dt)
        return (y, state), (state.r, observer.direct_estimate(terms, tau))

    q0 = jnp.asarray(pose("home"))
    qd0 = jnp.zeros(7)
    terms0 = observer.dynamics_terms(model, q0, qd0, need_mass=False)
    state0 = observer.observer_init(terms0, tau_meas(0.0, q0, qd0))
    _, (r, direct) = jax.lax.scan(sample, ((q0, qd0), state0), jnp.arange(1, n_steps + 1))
    return r, direct


_simulate_jit = jax.jit(_simulate, static_argnums=(2, 3))  # one compile for both gains


@pytest.mark.parametrize("gain", [50.0, 5000.0])
def test_momentum_observer_converges_to_constant_external_torque(model, gain):
    # The arm accelerates (sinusoidal drive, ~1-5 rad/s^2), so the direct estimate is off by M qdd
    # while the observer, started at the (wrong) direct estimate, converges as exp(-K_O t): after
    # 0.3 s the start error has decayed by e^-15 or more. What remains is the trapezoid rule's
    # O(dt^2 u'') error on u = tau + dL/dq, ~1e-6 N m seen; 1e-4 N m keeps two orders of margin
    # and is still 1000x below the direct estimate's error. K_O dt = 5 checks the exact-exponential
    # update (forward Euler of the integral form diverges for K_O dt > 2).
    r, direct = (np.asarray(x) for x in _simulate_jit(model, gain, 500, 1e-3))
    tail = slice(300, None)
    err_observer = np.abs(r[tail] - TAU_EXT).max()
    err_direct = np.abs(direct[tail] - TAU_EXT).max()
    assert np.all(np.isfinite(r))
    assert err_observer < 1e-4, err_observer
    assert err_direct > 1e3 * err_observer, (err_direct, err_observer)


def test_zeroing_measures_a_steady_offset_and_restarts_on_a_change():
    # Steady estimate (noise 0.05 N m, within the tolerance): after n samples the offset is their mean
    # and guiding is on; a jump beyond the tolerance restarts the window; once on, nothing changes.
    rng = np.random.default_rng(2)
    offset = np.array([0.0, 2.0, 0.0, -1.5, 0.3, 0.3, -0.2])
    tol, speed, n = 0.5, 0.02, 50
    state = observer.zeroing_init(jnp.asarray(offset), on=True)
    samples = [offset]
    for k in range(n - 1):
        if k == 20:  # a hand touches: the window starts again from here
            state = observer.zeroing_step(state, jnp.asarray(offset + 1.0), jnp.zeros(7), n, tol, speed)
            assert float(state.count) == 1.0
            samples = [offset + 1.0]
            offset = offset + 1.0
            continue
        x = offset + 0.05 * rng.normal(size=7)
        state = observer.zeroing_step(state, jnp.asarray(x), jnp.zeros(7), n, tol, speed)
        samples.append(x)
    assert float(state.guiding) == 0.0  # the restart cost 21 samples
    while float(state.guiding) == 0.0:
        x = offset + 0.05 * rng.normal(size=7)
        state = observer.zeroing_step(state, jnp.asarray(x), jnp.zeros(7), n, tol, speed)
        samples.append(x)
    assert len(samples) == n
    np.testing.assert_allclose(state.offset, np.mean(samples, axis=0), rtol=0, atol=1e-12)
    moving = observer.zeroing_step(state, jnp.asarray(offset + 5.0), jnp.full(7, 1.0), n, tol, speed)
    for a, b in zip(moving, state, strict=True):
        np.testing.assert_array_equal(a, b)  # guiding on: zeroing no longer acts
    again = observer.request_zeroing(state)
    assert float(again.guiding) == 0.0
    assert float(observer.zeroing_step(again, jnp.asarray(offset), jnp.full(7, 0.5), n, tol, speed).count) == 1.0


def test_zeroing_off_guides_at_once():
    state = observer.zeroing_init(jnp.ones(7), on=False)
    assert float(state.guiding) == 1.0 and np.all(np.asarray(state.offset) == 0.0)
