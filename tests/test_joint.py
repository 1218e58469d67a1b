"""The joint-space admittance law through the dispatcher: closed-form steady states, limits, faults, retracing,
gradients against finite differences, and float32.

Feedback here is synthetic and open loop (the arm is held still or follows a fixed path), so every
expected value is a closed form of the virtual dynamics, independent of the code under test.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gen3jax import dynamics
from gen3jax.control import joint, shaping
from gen3jax.control import step as control_step
from gen3jax.control.joint import default_gains
from gen3jax.control.step import ControllerConfig, controller_step, init_state, make_step
from gen3jax.model import gen3, pose
from gen3jax.types import FAULT_LIMIT, FAULT_STALE, Feedback

# The law's mechanics from the first sample: zeroing (on by default, tested below) off.
DEFAULT = ControllerConfig(zero_s=0.0)  # diagonal inertia, momentum observer, velocity output
COUPLED = ControllerConfig(inertia="scaled_m", observer="direct", zero_s=0.0)
TORQUE = ControllerConfig(output="torque", zero_s=0.0)


@jax.jit
def _mass_and_gravity(model, q):
    """Reference M(q), G(q) from gen3jax.dynamics (jitted: eager autodiff is slow)."""
    return dynamics.mass_matrix(model, q), dynamics.gravity(model, q)


def _gravity(model, q):
    return np.asarray(_mass_and_gravity(model, q)[1])


@pytest.fixture(scope="module")
def gains(model):
    return default_gains(model)


@pytest.fixture(scope="module")
def steps(model):
    """Compiled steps, one per config, shared by the tests of this module (compiling is the slow part)."""
    cache = {}

    def get(config):
        if config not in cache:
            cache[config] = make_step(model, config)
        return cache[config]

    return get


@pytest.fixture(scope="module")
def home(model):
    q = pose("home")
    return q, _gravity(model, q)


def _run(step, gains, state, feedback, n):
    """n steps on a constant feedback; returns the final state and every command, shape (n, 7)."""
    commands = []
    for _ in range(n):
        state, command = step(gains, state, feedback)
        commands.append(np.asarray(command))
    return state, np.array(commands)


# --- the smooth pieces -------------------------------------------------------------------------


def test_low_pass_step_response_through_the_controller(model, gains, steps, home):
    # The hand torque steps from 0 to 2 N m at the first sample; with no deadband the filtered
    # torque must be 2 (1 - exp(-2 pi fc n dt)) after n samples (the observer's residual starts
    # at, and stays on, the step: the arm is at rest).
    q, G = home
    g = gains._replace(deadband=jnp.zeros(7), cutoff_hz=jnp.full(7, 4.0))
    tau_ext = np.array([0.0, 2.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    fb = Feedback(0.0, q, np.zeros(7), G - tau_ext)
    state = init_state(model, DEFAULT, g, fb)
    step = steps(DEFAULT)
    n = np.arange(1, 101)
    tau_f = []
    for _ in n:
        state, _ = step(g, state, fb)
        tau_f.append(float(state.tau_f[1]))
    expected = 2.0 * (1 - np.exp(-2 * np.pi * 4.0 * n * DEFAULT.dt))
    np.testing.assert_allclose(tau_f, expected, rtol=1e-10)


@pytest.mark.parametrize("config", [DEFAULT, COUPLED], ids=["diagonal-momentum", "scaled_m-direct"])
def test_no_drift_without_external_torque(model, gains, steps, home, config):
    # Sensor offsets and model error below the inner edge of the deadband (d - w) must give a
    # command of exactly zero forever: the controller itself adds no motion.
    q, G = home
    rng = np.random.default_rng(3)
    offset = rng.uniform(-1.0, 1.0, 7) * 0.9 * np.asarray(gains.deadband - gains.deadband_width)
    fb = Feedback(0.0, q, np.zeros(7), G + offset)
    state = init_state(model, config, gains, fb)
    state, commands = _run(steps(config), gains, state, fb, 500)
    assert np.all(commands == 0.0)
    assert np.all(np.asarray(state.qd_cmd) == 0.0) and np.all(np.asarray(state.tau_f) == 0.0)


@pytest.mark.parametrize("config", [DEFAULT, COUPLED], ids=["diagonal-momentum", "scaled_m-direct"])
def test_constant_torque_converges_to_deadbanded_torque_over_damping(model, gains, steps, home, config):
    # Held still with a constant hand torque, M_v qdd + D qd = tau_f has the steady state
    # qd = (|tau| - d) / D on the pushed joints and 0 elsewhere, whatever M_v (diagonal or the
    # coupled S M S). 3 s is > 30 time constants (m/D <= 0.1 s, filter 32 ms), so the transient
    # is below 1e-12 and float64 rounding sets the tolerance.
    q, G = home
    tau_ext = np.array([0.0, 4.0, 0.0, 0.0, 0.0, 0.0, -0.8])
    fb = Feedback(0.0, q, np.zeros(7), G - tau_ext)
    state = init_state(model, config, gains, fb)
    _, commands = _run(steps(config), gains, state, fb, 3000)
    d, D = np.asarray(gains.deadband), np.asarray(gains.damping)
    expected = np.sign(tau_ext) * np.maximum(np.abs(tau_ext) - d, 0.0) / D
    assert expected[1] == pytest.approx(0.3) and expected[6] == pytest.approx(-1 / 3)
    np.testing.assert_allclose(commands[-1], expected, rtol=0, atol=1e-10)


def test_speed_limit_holds_under_huge_torques(model, gains, steps, home):
    q, G = home
    rng = np.random.default_rng(11)
    tau_ext = rng.choice([-1.0, 1.0], 7) * 1e4
    fb = Feedback(0.0, q, np.zeros(7), G - tau_ext)
    state = init_state(model, DEFAULT, gains, fb)
    _, commands = _run(steps(DEFAULT), gains, state, fb, 400)
    v_max = np.asarray(gains.speed_fraction * model.qd_max)
    assert np.all(np.abs(commands) <= v_max)
    np.testing.assert_array_equal(np.abs(commands[-1]), v_max)  # it saturates at the limit itself
    np.testing.assert_array_equal(np.sign(commands[-1]), np.sign(tau_ext))


def test_limit_repulsion_and_zero_speed_into_the_limit(model, gains, steps, home):
    q_home, _ = home
    step = steps(DEFAULT)
    k, z = float(gains.repulsion_gain[0]), float(gains.repulsion_zone[0])
    D = float(gains.damping[1])
    upper = float(model.q_upper[1])

    def run(q1, push):
        q = q_home.copy()
        q[1] = q1
        G = _gravity(model, q)
        fb = Feedback(0.0, q, np.zeros(7), G - np.eye(7)[1] * push)
        state = init_state(model, DEFAULT, gains, fb)
        return _run(step, gains, state, fb, 2000)[1][:, 1]

    # Pushing into the limit while standing on it (10 N m, more than the repulsion k z = 4 N m):
    # never a speed toward it, and none away from it either: the repulsion brakes motion into the
    # limit and never pushes back (the arm stands still, exactly, at every sample).
    at_limit = run(upper, 10.0)
    assert np.all(at_limit == 0.0)
    assert run(upper, -5.0)[-1] < -0.1  # pulling away is free
    # Inside the zone with no push nothing moves: the repulsion is no spring (it used to drive the
    # joint away at -k (z - delta) / D = -0.2 rad/s here and so moved an arm that was left alone).
    delta = 0.1
    assert np.all(run(upper - delta, 0.0) == 0.0)
    # A push that is weaker than the repulsion there (2 N m < k (z - delta) + deadband) is braked to
    # rest, not reversed.
    assert np.all(run(upper - delta, 2.0) == 0.0)
    # Toward the limit inside the zone the speed is bounded by v_max s(delta/z), s(u) = 3u^2 - 2u^3:
    # at delta = 0.04 the bound (0.073 rad/s) is below the free steady state (5 - d - k (z - delta)) / D.
    for delta, bounded in ((0.04, True), (0.1, False)):
        u = delta / z
        free = (5.0 - float(gains.deadband[1]) - k * (z - delta)) / D
        bound = float(gains.speed_fraction[1] * model.qd_max[1]) * (3 * u**2 - 2 * u**3)
        assert (bound < free) == bounded
        np.testing.assert_allclose(run(upper - delta, 5.0)[-1], min(free, bound), rtol=1e-9)


def test_torque_output_is_inertia_shaping_law(model, gains, steps, home):
    # tau = G + C qd + M (v - qd) / dt - tau_f with, at rest and a push small enough to stay below
    # the acceleration knee, v / dt = tau_f / (m_v + dt D) on the pushed joint (diagonal M_v).
    q, G = home
    tau_ext = np.eye(7)[1] * 2.0
    fb = Feedback(0.0, q, np.zeros(7), G - tau_ext)
    state = init_state(model, TORQUE, gains, fb)
    step = steps(TORQUE)
    state, _ = _run(step, gains, state, fb, 1500)  # the filtered torque settles (> 40 filter time constants)
    _, tau = step(gains, state, fb)
    dt, m_v, D = TORQUE.dt, float(gains.inertia[1]), float(gains.damping[1])
    tau_f = 2.0 - float(gains.deadband[1])
    qdd = tau_f / (m_v + dt * D)
    assert qdd < shaping.SOFT_KNEE * float(gains.accel_max[1])
    expected = G + np.asarray(_mass_and_gravity(model, q)[0])[:, 1] * qdd - np.eye(7)[1] * tau_f
    np.testing.assert_allclose(tau, expected, rtol=0, atol=1e-9)


def test_faults_stop_and_hold_state(model, gains, steps, home):
    q, G = home
    step = steps(DEFAULT)
    good = Feedback(0.0, q, np.zeros(7), G - np.eye(7)[1] * 4.0)
    state = init_state(model, DEFAULT, gains, good)
    state, commands = _run(step, gains, state, good, 200)
    assert commands[-1, 1] > 0.05
    for bad in (
        good._replace(fault=FAULT_STALE),
        good._replace(q=np.where(np.arange(7) == 2, np.nan, q)),
        good._replace(tau=np.full(7, np.inf)),
    ):
        held, command = step(gains, state, bad)
        assert np.all(np.asarray(command) == 0.0)
        assert np.all(np.asarray(held.qd_cmd) == 0.0)
        for a, b in zip(jax.tree_util.tree_leaves(held._replace(qd_cmd=state.qd_cmd)),
                        jax.tree_util.tree_leaves(state), strict=True):
            np.testing.assert_array_equal(a, b)
    # FAULT_LIMIT alone (a joint beyond its limit) must not freeze the arm: it has to be dragged back.
    _, command = step(gains, state, good._replace(fault=FAULT_LIMIT))
    assert np.asarray(command)[1] > 0.05


def test_no_retrace_across_calls(model, gains, home, monkeypatch):
    # Count traces of the step's body: new values of the same shapes and dtypes must reuse the
    # first trace, for numpy and jax arrays alike (the real-time loop sends numpy arrays, a
    # Python float t and a Python int fault).
    traces = []
    original = control_step.controller_step

    def counting(*args):
        traces.append(1)
        return original(*args)

    monkeypatch.setattr(control_step, "controller_step", counting)
    q, G = home
    step = make_step(model, DEFAULT)
    rng = np.random.default_rng(5)
    state = init_state(model, DEFAULT, gains, Feedback(0.0, q, np.zeros(7), G))
    for i in range(5):
        fb = Feedback(1.0 + 1e-3 * i, q + 0.01 * rng.normal(size=7), 0.1 * rng.normal(size=7), G, i % 2)
        g = gains._replace(damping=gains.damping * (1 + 0.1 * i))
        state, _ = step(g, state, fb)
    step(gains, state, Feedback(2.0, jnp.asarray(q), jnp.zeros(7), jnp.asarray(G), 0))
    assert len(traces) == 1


# --- gradients ---------------------------------------------------------------------------------


def _synthetic_feedback(model, n, dt):
    """A fixed open-loop path through the deadband edge, the acceleration knee and the joint-2
    limit zone; returns Feedback with leading axis n (and a batch of 2 scenarios)."""
    t = jnp.arange(n) * dt
    q_home = jnp.asarray(pose("home"))
    amp = jnp.array([0.05, 0.02, 0.05, 0.05, 0.1, 0.1, 0.1])
    omega = 2 * jnp.pi * 3.0
    q = q_home + amp * jnp.sin(omega * t)[:, None]
    q = q.at[:, 1].set(model.q_upper[1] - 0.1 + 0.02 * jnp.sin(omega * t))  # inside joint 2's zone
    qd = amp * omega * jnp.cos(omega * t)[:, None]
    qd = qd.at[:, 1].set(0.02 * omega * jnp.cos(omega * t))
    push = jnp.array([4.0, 3.0, -2.0, 1.5, 0.6, -0.5, 0.4]) * jnp.clip(t / (n * dt) * 2, 0, 1)[:, None]
    G = jax.vmap(lambda x: dynamics.gravity(model, x))(q)
    tau = G - push
    fb = Feedback(t, q, qd, tau, jnp.zeros(n, jnp.int32))
    batch = jax.tree_util.tree_map(lambda a: jnp.stack([a, a]), fb)
    return batch._replace(tau=jnp.stack([tau, G - 0.5 * push]))  # scenario 2: a softer push


@pytest.mark.slow
@pytest.mark.parametrize(
    "config",
    [ControllerConfig(inertia="scaled_m", zero_s=0.0),
     ControllerConfig(observer="direct", output="torque", zero_s=0.0)],
    ids=["scaled_m-momentum-velocity", "diagonal-direct-torque"],
)
def test_gradient_of_rollout_matches_finite_differences(model, gains, config):
    # Batched (vmap over 2 scenarios) and scanned over 60 samples, as in an MJX tuning rollout.
    n = 60
    fbs = _synthetic_feedback(model, n, config.dt)
    g0 = gains._replace(stiffness=jnp.full(7, 2.0), inertia_scale=jnp.full(7, 0.8))

    def rollout_loss(g):
        def one(fb_seq):
            first = jax.tree_util.tree_map(lambda a: a[0], fb_seq)
            state = init_state(model, config, g, first)
            state = state._replace(qd_cmd=state.qd_cmd.at[0].set(0.5))  # start near the speed limit (0.70 rad/s)

            def body(s, fb):
                s, cmd = controller_step(model, config, g, s, fb)
                return s, cmd

            s, cmds = jax.lax.scan(body, state, fb_seq)
            ref = fb_seq.tau if config.output == "torque" else 0.0  # torques: what the hand changes
            return jnp.sum((cmds - ref) ** 2) + jnp.sum(s.tau_f**2)

        return jnp.sum(jax.vmap(one)(fbs))

    grad = jax.jit(jax.grad(rollout_loss))(g0)
    rng = np.random.default_rng(0)
    # One random direction per field; central differences with a step 1e-5 of the field's size.
    # Truncation error ~h^2 L''' (1e-10 relative), or O(h) = 1e-5 relative where a sample sits
    # within h of a C1 joint (deadband, repulsion); rounding error ~1e2 eps |L| / h (L is a sum of
    # ~2000 rounded terms), which dominates for fields the loss hardly depends on.
    directions, steps_h = [], []
    for field in g0._fields:
        value = np.asarray(getattr(g0, field))
        directions.append(rng.normal(size=value.shape))
        steps_h.append(1e-5 * max(np.abs(value).max(), 1e-3))
    perturbed = []
    for i, field in enumerate(g0._fields):
        for sign in (1.0, -1.0):
            perturbed.append(g0._replace(**{field: getattr(g0, field) + sign * steps_h[i] * directions[i]}))
    batch = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *perturbed)
    losses = np.asarray(jax.jit(jax.vmap(rollout_loss))(batch)).reshape(-1, 2)
    loss0 = float(np.abs(losses).max())
    nonzero = 0
    for i, field in enumerate(g0._fields):
        fd = (losses[i, 0] - losses[i, 1]) / (2 * steps_h[i])
        ad = float(np.sum(np.asarray(getattr(grad, field)) * directions[i]))
        assert np.isfinite(ad), field
        rounding = 1e2 * np.finfo(float).eps * loss0 / steps_h[i]
        assert ad == pytest.approx(fd, rel=1e-5, abs=rounding), field
        nonzero += abs(ad) > 1e3 * rounding
    assert nonzero >= 7  # most gains do shape this rollout (not a comparison of zeros)


# --- float32 -----------------------------------------------------------------------------------


def test_float32(gains):
    # Float32 model and gains, numpy float64 feedback (as the real-time loop sends): everything is
    # computed and returned in float32 and the steady state matches (|tau| - d) / D to float32
    # precision (rel 1e-5: ~100 roundings of 6e-8 through the filter and the integrator).
    model32 = gen3(dtype=jnp.float32)
    g32 = default_gains(model32)
    q = pose("home")
    G = _gravity(gen3(), q)
    tau_ext = np.eye(7)[1] * 4.0
    fb = Feedback(0.0, q, np.zeros(7), G - tau_ext)
    state = init_state(model32, DEFAULT, g32, fb)
    step = make_step(model32, DEFAULT)
    state, commands = _run(step, g32, state, fb, 2000)
    assert all(leaf.dtype == jnp.float32 for leaf in jax.tree_util.tree_leaves(state))
    assert step(g32, state, fb)[1].dtype == jnp.float32
    np.testing.assert_allclose(commands[-1, 1], 0.3, rtol=1e-5)
    assert np.abs(np.delete(commands[-1], 1)).max() == 0.0


def test_joint_mode_zeroing_removes_an_offset_by_default(model, gains, steps, home):
    # On by default in mode "admittance" (0.4 s, as the Cartesian law); zero_s=0 runs the law from the first
    # sample (the interrupt machine, tuning, the Pinocchio mirror). With zero_s the first 0.2 s command zero and
    # the measured offset (3 N m on joint 2, far beyond the deadband) is removed; with zeroing off it drives joint 2.
    q, G = home
    config = ControllerConfig(zero_s=0.2)
    assert joint.LAW.zero_s == joint.ZERO_S == 0.4
    assert ControllerConfig().zero_samples == 400 and ControllerConfig(dt=0.025).zero_samples == 16
    assert DEFAULT.zero_samples == 0 and config.zero_samples == 200
    fb = Feedback(0.0, q, np.zeros(7), G - np.eye(7)[1] * 3.0)
    state = init_state(model, config, gains, fb)
    state, commands = _run(steps(config), gains, state, fb, 600)
    assert float(state.zero.guiding) == 1.0 and np.all(commands == 0.0)
    _, moved = _run(steps(DEFAULT), gains, init_state(model, DEFAULT, gains, fb), fb, 600)
    assert moved[-1, 1] > 0.1


def _untouched_with_offset(model, rate_hz, zero_s):
    """10 s of the untouched SimArm (its default sensor noise and slow offset drift) with an undeclared constant
    1 N m offset on joint 2, the joint law at ``rate_hz`` with its default gains: (result, summary)."""
    from gen3jax.robot.sim_arm import SimArm
    from gen3jax.runtime import metrics
    from gen3jax.runtime.controller import make_controller
    from gen3jax.runtime.loop import LoopConfig, run_loop
    from gen3jax.sim.sensors import SensorParams

    ctrl = make_controller(model, ControllerConfig(dt=1.0 / rate_hz, zero_s=zero_s), "xla")
    arm = SimArm(model, hand="none", sensor=SensorParams(offset0=np.eye(7)[1] * 1.0), seed=3)
    res = run_loop(arm, ctrl, default_gains(model, 1.0 / rate_hz), LoopConfig(rate_hz=rate_hz, duration_s=10.0))
    return res, metrics.summarize(res.log, model)


@pytest.mark.parametrize("rate_hz", [1000.0, 40.0])  # 6 s and 1 s measured
def test_default_zeroing_holds_the_untouched_arm_against_an_offset(model, rate_hz):
    # Measured 0.000 mm at 1 kHz, 0.009 mm at 40 Hz (seed 3); the target is 1 mm in 10 s. Zeroing must
    # have completed (guiding on, no sensor-check fault or refused tool), else a zero command would pass trivially.
    res, s = _untouched_with_offset(model, rate_hz, None)
    assert res.stop_reason is None, res.stop_reason
    assert float(res.state.zero.guiding) == 1.0 and float(res.state.zero.fault) == 0.0
    assert s["drift_m"] <= 1e-3, s["drift_m"]
    # the offset zeroing measured is the one put in (the estimate is model less measured torque: -1 N m), within
    # the SimArm's own slow offset (std 0.1 N m) and the noise averaged over 0.4 s; measured -1.055 at 1 kHz
    np.testing.assert_allclose(np.asarray(res.state.zero.offset0)[1], -1.0, atol=0.15)


def test_without_zeroing_the_offset_moves_the_untouched_arm(model):
    # The negative control of the test above: the same run with zero_s=0 drifts 45 mm at 40 Hz (measured; 52 mm
    # at 1 kHz), so the offset is one that matters.
    res, s = _untouched_with_offset(model, 40.0, 0.0)
    assert s["drift_m"] > 0.01, s["drift_m"]


def test_config_is_static_and_validated():
    assert hash(ControllerConfig()) == hash(ControllerConfig())
    with pytest.raises(ValueError, match="observer"):
        ControllerConfig(observer="kalman")
    with pytest.raises(ValueError, match="dt"):
        ControllerConfig(dt=0.0)
    with pytest.raises(ValueError, match="paper"):
        ControllerConfig(mode="paper", output="torque")
    with pytest.raises(TypeError, match="AdmittanceGains"):
        controller_step(None, ControllerConfig(), object(), None, None)



def test_sampled_inertia_is_taken_out_up_to_the_servos_lag(model, steps, home):
    # Up to the servo's lag (40 Hz here) the law carries the arm's own acceleration as the sampled momentum
    # observer reads it: iota = (1 - a) c (p_1 - p_0) / dt after one sample from rest, a = exp(-K_O dt),
    # c = 1 - x / (e^x - 1), x = dt / T_s, p = M(q) qd from gen3jax.dynamics (independent of the observer's
    # Lagrangian pass; float64 so within 1e-9). At 20 Hz (beyond the lag) and with the direct observer it is 0.
    q, G = home
    qd = np.array([0.0, 0.1, 0.0, -0.05, 0.0, 0.0, 0.0])
    for rate, observer, share in ((40.0, "momentum", True), (20.0, "momentum", False), (40.0, "direct", False)):
        dt = 1.0 / rate
        config = ControllerConfig(dt=dt, observer=observer, zero_s=0.0)
        g = default_gains(model, dt)
        state = init_state(model, config, g, Feedback(0.0, q, np.zeros(7), G))
        np.testing.assert_array_equal(np.asarray(state.law_state.inertial), np.zeros(7))
        state, _ = steps(config)(g, state, Feedback(dt, q, qd, G))
        x = dt / 0.025
        c = 1.0 - x / np.expm1(x) if share else 0.0
        a = np.exp(-joint.OBSERVER_GAIN * dt)
        expected = (1.0 - a) * c * (np.asarray(_mass_and_gravity(model, q)[0]) @ qd) / dt
        np.testing.assert_allclose(np.asarray(state.law_state.inertial), expected, rtol=1e-9, atol=1e-12,
                                   err_msg=f"{rate} Hz, {observer}")
        assert (np.abs(expected).max() > 1e-3) == share  # a push that matters where it is taken out
