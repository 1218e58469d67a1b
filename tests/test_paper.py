"""The report's Algorithm 1: a line-by-line reference, and its loop instability at large k dT."""

import jax
import numpy as np
import pytest

from gen3jax import dynamics
from gen3jax.control import paper
from gen3jax.control.paper import PaperGains, default_paper_gains
from gen3jax.control.step import ControllerConfig, init_state, make_step
from gen3jax.model import pose
from gen3jax.types import Feedback

PAPER = ControllerConfig(mode="paper", dt=0.025)  # the arm's 40 Hz high-level rate


@jax.jit
def _mgc(model, q, qd):
    """Reference M(q), G(q), C(q, qd) qd from gen3jax.dynamics (jitted: eager autodiff is slow)."""
    return dynamics.mass_matrix(model, q), dynamics.gravity(model, q), dynamics.coriolis(model, q, qd)


@pytest.fixture(scope="module")
def step(model):
    return make_step(model, PAPER)


def _gains(model, k, threshold):
    g = default_paper_gains(model)
    return PaperGains(k=g.k * 0 + k, threshold=g.threshold * 0 + threshold)


def test_hard_threshold():
    tau = np.array([-2.0, -1.0, -0.999, 0.0, 0.5, 1.0, 3.0])
    np.testing.assert_array_equal(paper.hard_threshold(tau, 1.0), [-2.0, -1.0, 0.0, 0.0, 0.0, 1.0, 3.0])


def test_step_matches_line_by_line_reference(model, step):
    # The algorithm written out in numpy from gen3jax.dynamics (a different autodiff path, and
    # numpy's solve). M has a condition number ~1e3 here, so qdd agrees to ~1e-13 relative;
    # 1e-9 rad/s absolute on qd_u leaves ample margin.
    rng = np.random.default_rng(2)
    dT = PAPER.dt
    g = _gains(model, 7.0, 1.0)
    for _ in range(3):
        q, qd = rng.uniform(-2.0, 2.0, 7), rng.uniform(-1.0, 1.0, 7)
        M, G, Cqd = (np.asarray(x) for x in _mgc(model, q, qd))
        tau = G + rng.uniform(-2.0, 2.0, 7)
        tau[rng.integers(7)] = 0.3  # one entry surely below the threshold
        fb = Feedback(0.0, q, qd, tau)
        state, qd_u = step(g, init_state(model, PAPER, g, fb), fb)

        tau_th = np.where(np.abs(tau) < 1.0, 0.0, tau)
        qdd = np.linalg.solve(M, G + Cqd - tau_th)  # the report's M^-1 (tau - G - C qd), Kortex sign
        qd_d = qd + qdd * dT
        q_d = q + qd_d * dT + 0.5 * qdd * dT**2
        expected = -7.0 * (q - q_d)
        np.testing.assert_allclose(qd_u, expected, rtol=0, atol=1e-9)
        np.testing.assert_array_equal(state.qd_cmd, qd_u)
        np.testing.assert_allclose(state.tau_ext, G + Cqd - tau_th, rtol=0, atol=1e-10)


def _closed_loop(model, step, a, delay, inertial, n=30, seed=4):
    """Algorithm 1 on a speed-servoed arm: qd_{n+1} = u_{n - delay} (the servo reaches the command
    within one period), q_{n+1} = q_n + dT qd_{n+1}. The servo's torque is measured: with
    ``inertial`` it is M qdd + C qd + G (qdd the last speed change over dT), without it C qd + G
    (a sensor that sees only the hand). No hand torque, threshold 0.

    Returns the speeds qd_1 .. qd_n, shape (n, 7).
    """
    dT = PAPER.dt
    g = _gains(model, a / dT, 0.0)
    rng = np.random.default_rng(seed)
    q = pose("home")
    qd_prev, qd = np.zeros(7), 1e-3 * rng.uniform(-1.0, 1.0, 7)  # a small kick
    pending = [np.zeros(7)] * delay
    state = None
    out = []
    for _ in range(n):
        out.append(qd)
        qdd = (qd - qd_prev) / dT if inertial else np.zeros(7)
        M, G, Cqd = (np.asarray(x) for x in _mgc(model, q, qd))
        tau = M @ qdd + Cqd + G  # inverse dynamics
        fb = Feedback(0.0, q, qd, tau)
        state = init_state(model, PAPER, g, fb) if state is None else state
        state, u = step(g, state, fb)
        pending.append(np.asarray(u))
        qd_prev, qd = qd, pending.pop(0)
        q = q + dT * qd
    return np.array(out)


def _characteristic(a, delay, inertial):
    """Per joint the loop is linear (M and C qd + G cancel exactly): with the inertial sensor
    qdd_alg = -(qd_n - qd_{n-1}) / dT, so u_n = k dT qd_n + 1.5 k dT^2 qdd_alg = -a/2 qd_n + 3a/2 qd_{n-1};
    with the ideal one u_n = a qd_n. Returns the coefficients of the characteristic polynomial in z."""
    if inertial:
        return np.concatenate([[1.0], np.zeros(delay), [0.5 * a, -1.5 * a]])
    return np.concatenate([[1.0], np.zeros(delay), [-a]])


def _critical_gain(delay, inertial):
    lo, hi = 1e-3, 10.0
    for _ in range(60):  # bisection on the spectral radius crossing 1
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if np.abs(np.roots(_characteristic(mid, delay, inertial))).max() < 1 else (lo, mid)
    return 0.5 * (lo + hi)


@pytest.mark.parametrize("delay, inertial", [(0, True), (1, True), (0, False)])
def test_loop_oscillates_beyond_the_critical_gain(model, step, delay, inertial):
    a_crit = _critical_gain(delay, inertial)
    if inertial and delay == 0:
        assert a_crit == pytest.approx(0.5, rel=1e-9)  # z = -1 is a root of z^2 + a z / 2 - 3a/2 at a = 1/2
    if not inertial:
        assert a_crit == pytest.approx(1.0, rel=1e-9)  # the loop gain k dT itself
    for factor, grows in ((0.8, False), (1.25, True)):
        a = factor * a_crit
        qd = _closed_loop(model, step, a, delay, inertial)
        # The simulated arm follows the scalar recurrence of the characteristic polynomial
        # c_0 x_{n+1} + c_1 x_n + ... + c_m x_{n-m+1} = 0 (zero history before the kick) joint by
        # joint, to float64 rounding relative to the largest speed.
        coef = _characteristic(a, delay, inertial)
        m = len(coef) - 1
        history = [np.zeros(7)] * (m - 1) + [qd[0]]
        for _ in range(1, len(qd)):
            history.append(-sum(coef[j] * history[-j] for j in range(1, m + 1)))
        ref = np.array(history[m - 1 :])
        np.testing.assert_allclose(qd, ref, rtol=0, atol=1e-9 * np.abs(ref).max())
        roots = np.roots(coef)
        dominant = roots[np.argmax(np.abs(roots))]
        ratio = np.abs(qd[-1]).max() / np.abs(qd[0]).max()
        assert (ratio > 1.0) == grows, (a, ratio)
        if grows and inertial:
            assert dominant.imag != 0 or dominant.real < 0  # an oscillation, not a drift
            signs = np.sign(qd[-10:, 1])
            assert np.any(signs[1:] != signs[:-1])


def test_threshold_on_raw_torque_leaves_a_phantom_push(model, step):
    # Kept from the report: at rest with no hand, a joint whose holding torque is below the
    # threshold is zeroed, leaving G as a push (the joint drifts); one above it is left alone.
    q = pose("home")
    M, G, _ = (np.asarray(x) for x in _mgc(model, q, np.zeros(7)))
    fb = Feedback(0.0, q, np.zeros(7), G)
    g = _gains(model, 7.0, 1.0)
    _, qd_u = step(g, init_state(model, PAPER, g, fb), fb)
    small = np.abs(G) < 1.0
    assert small.any() and (~small).any()
    qdd = np.linalg.solve(M, np.where(small, G, 0.0))
    np.testing.assert_allclose(qd_u, 7.0 * 1.5 * qdd * PAPER.dt**2, rtol=1e-9, atol=1e-12)
    assert np.abs(np.asarray(qd_u)).max() > 1e-6  # it does move
