"""The Kortex-like joint servo (gen3jax.sim.servo): lag, limits, torque mode, gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from gen3jax.model import gen3, pose
from gen3jax.sim import servo

DT = 1e-3


@pytest.fixture(scope="module")
def params(model):
    return servo.servo_params(model)


def _law(params, state, cmd, qd, G):
    """servo_law on a shaped command with gravity G given and no link-inertia term."""
    qd_ref = servo.shape_reference(params, state.qd_ref, cmd, DT)
    return servo.servo_law(params, state, qd_ref, qd, G, jnp.zeros_like(qd_ref), DT)


def _reference_run(params, cmds):
    """qd_ref over a command sequence (N, 7), measured speed held at the reference (no plant)."""

    def body(state, cmd):
        state, _ = _law(params, state, cmd, state.qd_ref, jnp.zeros(7))
        return state, state.qd_ref

    state0 = servo.servo_init(params, jnp.zeros(7))
    return jax.lax.scan(body, state0, cmds)[1]


@pytest.mark.parametrize("tau_lag", [0.02, 0.03])
def test_small_step_follows_the_first_order_lag(model, tau_lag):
    """A step small enough never to hit the rate limit gives u (1 - exp(-t / T)) at the samples."""
    p = servo.servo_params(model, tau_lag=tau_lag)
    u = np.array([0.05, -0.05, 0.03, 0.0, 0.02, -0.04, 0.05])  # rad/s; u / T < qdd_max = 5 rad/s^2
    n = 200
    ref = np.asarray(jax.jit(_reference_run)(p, jnp.tile(u, (n, 1))))
    t = DT * np.arange(1, n + 1)[:, None]
    expected = u * (1.0 - np.exp(-t / tau_lag))
    # exact discretisation: only float64 rounding over 200 recursive steps separates them
    np.testing.assert_allclose(ref, expected, rtol=0, atol=1e-14)
    assert abs(ref[int(tau_lag / DT) - 1, 0] / u[0] - (1 - np.exp(-1))) < 1e-12  # 63 % at t = T


def test_large_step_is_rate_limited(params):
    """A 1 rad/s step rises at exactly qdd_max until the lag takes over."""
    ref = np.asarray(jax.jit(_reference_run)(params, jnp.ones((400, 7))))
    rate = np.diff(np.vstack([np.zeros(7), ref]), axis=0) / DT
    np.testing.assert_allclose(rate[:50], float(params.qdd_max[0]), rtol=1e-9)  # 5 rad/s^2 for 50 ms
    assert np.all(rate <= float(params.qdd_max[0]) * (1 + 1e-9))
    assert np.all(ref <= 1.0 + 1e-12) and ref[-1, 0] > 0.99


def test_never_exceeds_speed_acceleration_or_torque_limits(params):
    """Random wild commands, speeds and gravity loads (seeded): reference and torque stay within limits."""
    rng = np.random.default_rng(0)
    n = 300
    cmds = np.repeat(rng.normal(scale=3.0, size=(n // 20, 7)), 20, axis=0)  # steps of up to ~9 rad/s
    qds = rng.normal(scale=2.0, size=(n, 7))
    Gs = rng.normal(scale=20.0, size=(n, 7))  # N m, beyond the small joints' 9 N m at times

    def body(state, inp):
        cmd, qd, G = inp
        new, tau = _law(params, state, cmd, qd, G)
        return new, (new.qd_ref, (new.qd_ref - state.qd_ref) / DT, tau)

    state0 = servo.servo_init(params, jnp.zeros(7))
    ref, qdd, tau = (np.asarray(a) for a in jax.jit(lambda s, x: jax.lax.scan(body, s, x)[1])(state0, (cmds, qds, Gs)))
    qd_max, qdd_max, tau_max = (np.asarray(a) for a in (params.qd_max, params.qdd_max, params.tau_max))
    assert np.all(np.abs(ref) <= qd_max * (1 + 1e-12))
    assert np.all(np.abs(qdd) <= qdd_max * (1 + 1e-9))  # 1e-9: rounding of a difference over dt
    assert np.all(np.abs(tau) <= tau_max)
    assert np.any(np.abs(tau) == tau_max)  # the wild speeds did saturate some joint: the clip was exercised


def test_holding_torque_is_gravity(model, params):
    """At rest with zero command the servo applies exactly G(q) (gravity feed-forward)."""
    q = pose("home")
    state = servo.servo_init(params, np.zeros(7))
    step = jax.jit(servo.servo_step)
    _, tau = step(params, state, np.zeros(7), q, np.zeros(7), DT)
    np.testing.assert_allclose(tau, _mujoco_terms(model, q)[1], rtol=0, atol=1e-10)  # ~1e-12 apart
    p0 = servo.servo_params(model, gravity_ff=False)  # a traced weight: same compiled function
    _, tau0 = step(p0, state, np.zeros(7), q, np.zeros(7), DT)
    np.testing.assert_array_equal(tau0, np.zeros(7))
    assert step._cache_size() == 1


def _mujoco_terms(model, q):
    """M(q) (mj_fullM) and G(q) (qfrc_bias at rest) of the exported link model: an independent
    reference, equal to gen3jax.dynamics to ~1e-12 in float64."""
    import mujoco

    from gen3jax.model.mjcf import to_mjmodel

    m = to_mjmodel(model, actuators=None)
    d = mujoco.MjData(m)
    d.qpos[:] = q
    mujoco.mj_forward(m, d)
    M = np.zeros((7, 7))
    mujoco.mj_fullM(m, d, M)  # MuJoCo 4 signature
    return M, d.qfrc_bias.copy()


def test_feedforward_matches_mujoco(model, params):
    """From rest, a step command: tau = Kv e + Ki e dt + (M(q) + J_ff) a + G(q), with M and G from MuJoCo."""
    q = pose("home") + np.array([0.3, -0.2, 0.1, 0.4, -0.3, 0.2, 0.1])
    M, G = _mujoco_terms(model, q)
    cmd = np.array([0.05, -0.05, 0.03, 0.0, 0.02, -0.04, 0.05])
    state = servo.servo_init(params, np.zeros(7))
    new, tau = jax.jit(servo.servo_step)(params, state, cmd, q, np.zeros(7), DT)
    qd_ref = cmd * (1 - np.exp(-DT / servo.TAU_LAG))
    a = qd_ref / DT
    Kv, Ki, J_ff = (np.asarray(x) for x in (params.Kv, params.Ki, params.J_ff))
    expected = Kv * qd_ref + Ki * qd_ref * DT + M @ a + J_ff * a + G
    np.testing.assert_allclose(new.qd_ref, qd_ref, rtol=1e-12)
    np.testing.assert_allclose(tau, expected, rtol=0, atol=1e-9)


def test_torque_mode_passes_through_clipped_and_is_bumpless(params):
    params = params._replace(model=None)  # no gravity term: the torque path does not use it
    state = servo.ServoState(qd_ref=jnp.full(7, 0.3), e_int=jnp.full(7, 0.01))
    cmd = np.array([10.0, -50.0, 0.0, 45.0, -3.0, 20.0, 1.0])
    qd = np.full(7, 0.1)
    step = jax.jit(servo.actuate)
    new, tau = step(params, state, True, cmd, np.zeros(7), qd, DT)
    np.testing.assert_array_equal(tau, np.clip(cmd, -params.tau_max, params.tau_max))
    np.testing.assert_array_equal(new.qd_ref, qd)  # speed loop follows the motion
    np.testing.assert_array_equal(new.e_int, np.zeros(7))
    # the same compiled function in speed mode: a flag, not a Python branch
    _, tau_v = step(params, state, False, np.zeros(7), np.zeros(7), qd, DT)
    _, tau_ref = servo.servo_step(params, state, np.zeros(7), np.zeros(7), qd, DT)
    np.testing.assert_allclose(tau_v, tau_ref, rtol=0, atol=1e-12)
    assert step._cache_size() == 1


def test_params_validation(model):
    with pytest.raises(ValueError, match="tau_lag"):
        servo.servo_params(model, tau_lag=0.0)
    with pytest.raises(ValueError, match="Kv"):
        servo.servo_params(model, Kv=-1.0)
    with pytest.raises(ValueError, match="qdd_max"):
        servo.servo_params(model, qdd_max=np.ones(6))
    with pytest.raises(ValueError, match="gravity_ff"):
        servo.servo_params(model, gravity_ff=1.5)
    with pytest.raises(ValueError, match="Ki"):
        servo.servo_params(model, Ki=np.nan)


def test_gradients_through_a_closed_loop_wrt_gains(params):
    """d(tracking loss)/d(Kv, Ki, tau_lag) through 100 periods on a unit-inertia plant, checked
    against finite differences (jax.test_util.check_grads, fwd and rev, float64)."""
    u = jnp.array([0.2, -0.1, 0.05, 0.1, -0.2, 0.1, 0.05])
    inertia = jnp.array([0.5, 0.8, 0.2, 0.3, 0.04, 0.05, 0.03])

    def loss(Kv, Ki, tau_lag):
        p = params._replace(model=None, Kv=Kv, Ki=Ki, tau_lag=tau_lag)

        def body(carry, _):
            state, qd = carry
            state, tau = _law(p, state, u, qd, jnp.zeros(7))
            qd = qd + DT * tau / inertia
            return (state, qd), jnp.sum((qd - u) ** 2)

        _, err = jax.lax.scan(body, (servo.servo_init(p, jnp.zeros(7)), jnp.zeros(7)), None, length=100)
        return jnp.sum(err)

    args = (params.Kv, params.Ki, params.tau_lag)
    loss = jax.jit(loss)
    check_grads(loss, args, order=1, modes=["fwd", "rev"], eps=1e-6, atol=1e-6, rtol=1e-5)
    g = jax.jit(jax.grad(loss, argnums=(0, 1, 2)))(*args)
    assert all(np.all(np.isfinite(x)) for x in g)
    assert float(g[2]) > 0  # a slower reference tracks the step worse


def test_float32_survives_jit():
    """A float32 servo stays float32 under jit (the model terms are given: their dtype is dynamics')."""
    p = servo.servo_params(gen3(dtype=jnp.float32))
    state = servo.servo_init(p, np.zeros(7, np.float32))
    z = jnp.zeros(7, jnp.float32)
    new, tau = jax.jit(_law)(p._replace(model=None), state, jnp.ones(7, jnp.float32), z, z)
    assert tau.dtype == jnp.float32 and new.qd_ref.dtype == jnp.float32 and new.e_int.dtype == jnp.float32
    # the reference obeys the rate limit in float32 too (relative rounding ~1e-7)
    np.testing.assert_allclose(new.qd_ref, np.full(7, servo.QDD_MAX * DT), rtol=1e-6)


def test_vmap_over_gains(params):
    """A batch of servos with different gains (scenarios) in one call equals the single calls."""
    Kvs = jnp.stack([params.Kv, 2 * params.Kv, 0.5 * params.Kv])
    state = servo.servo_init(params, jnp.zeros(7))
    qd = jnp.full(7, 0.01)

    def one(Kv):
        return _law(params._replace(model=None, Kv=Kv), state, jnp.full(7, 0.1), qd, jnp.zeros(7))[1]

    batched = jax.jit(jax.vmap(one))(Kvs)
    single = jax.jit(one)
    for i in range(3):
        np.testing.assert_allclose(batched[i], single(Kvs[i]), rtol=0, atol=1e-12)
