"""The simulated arm (gen3jax.robot.sim_arm.SimArm): servo behaviour in MuJoCo, sensors at the Kortex
boundary, safety, faults, pushes, the ground-truth trace, and the jitted cycle; the boundary functions
it shares with the MJX rollout (gen3jax.types) agree in NumPy and jnp."""

import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gen3jax import types, units
from gen3jax.model import gen3, pose
from gen3jax.model.mjcf import to_mjmodel
from gen3jax.robot.sim_arm import SimArm
from gen3jax.sim import faults, plant, scenarios, sensors, servo

QUIET = sensors.SensorParams(noise_std=0.0, offset_std=0.0)
# One fault shape (depth 1, active) for every fault test below: one compilation.
NAN_FAULTS = faults.FaultConfig(nan_prob=0.3)
DROP_FAULTS = faults.FaultConfig(drop_prob=1.0, stale_after=3)


@pytest.fixture(scope="module")
def gravity(model):
    """G(q) from MuJoCo (qfrc_bias at rest on the exported link model): an independent reference."""
    import mujoco

    m = to_mjmodel(model, actuators=None)
    d = mujoco.MjData(m)

    def G(q):
        d.qpos[:] = q
        d.qvel[:] = 0.0
        mujoco.mj_forward(m, d)
        return d.qfrc_bias.copy()

    return G


def _run(arm, n):
    for _ in range(n):
        arm.step()


def test_holds_still_with_nobody_touching(model):
    """Zero command, hand "none": the gravity-compensated servo holds the tool. Bound 1e-6 m over 2 s:
    the feed-forward G(q) equals MuJoCo's gravity to ~1e-12 N m and the PI integral removes any
    rest, so only rounding is left (measured ~1e-18 m); 1e-6 m would catch a sign or joint error."""
    arm = SimArm(model, hand="none")
    p0 = arm.tool_position()
    arm.command_velocity(np.zeros(7))
    _run(arm, 2000)
    assert arm.sim_time == pytest.approx(2.0)
    assert np.linalg.norm(arm.tool_position() - p0) < 1e-6
    assert np.max(np.abs(arm.read().qd)) < 1e-9
    np.testing.assert_array_equal(arm.hand_force, np.zeros(3))


def test_torque_sensor_reads_gravity_with_kortex_sign(model, gravity):
    """At rest the sensors read G(q): reversed in Kortex units, in the model's sign after read()."""
    G = gravity(pose("home"))
    quiet = SimArm(model, hand="none", sensor=QUIET)
    _run(quiet, 5)
    # noise off: the servo holds with exactly G (PI error ~0), the rotor sees qacc ~ 1e-14, and
    # gen3jax's G and MuJoCo's agree to ~1e-12
    np.testing.assert_allclose(quiet.read().tau, G, rtol=0, atol=1e-9)
    np.testing.assert_allclose(quiet.read_kortex().tau_kortex, -G, rtol=0, atol=1e-9)

    arm = SimArm(model, hand="none", seed=3)  # default noise 0.2 N m, drift 0.1 N m (60 s)
    n = 400
    tau, tau_k = np.zeros((n, 7)), np.zeros((n, 7))
    for i in range(n):
        arm.step()
        tau[i], tau_k[i] = arm.read().tau, arm.read_kortex().tau_kortex
    np.testing.assert_array_equal(tau, units.kortex_torque_to_joint(tau_k))
    # Tolerance from the noise model: the mean of 400 samples has std 0.2 / 20 = 0.01 N m and the
    # offset drifts from 0 by at most ~0.1 * sqrt(2 * 0.4 / 60) = 0.012 N m (1 sigma); 0.08 N m is
    # ~5 sigma of both together.
    np.testing.assert_allclose(tau.mean(0), G, rtol=0, atol=0.08)
    np.testing.assert_allclose(tau_k.mean(0), -G, rtol=0, atol=0.08)
    assert 0.15 < tau.std(0).mean() < 0.25  # the noise is there, at its configured level


def test_speed_step_follows_the_servo_lag(model):
    """A speed step on all joints: qd(t) ~ u (1 - exp(-(t - 1 ms) / T)), 1 ms being the command's
    transport delay. Tolerance 5 % of the step: one period of the reference's initial slope
    (alpha = 1 - exp(-1/25) = 3.9 %) plus the PI loop's residual (measured 2-4 % over 3 poses)."""
    arm = SimArm(model, hand="none", sensor=QUIET)
    u = np.array([0.05, -0.05, 0.05, 0.05, -0.05, 0.05, 0.05])
    arm.command_velocity(u)
    n = 250
    qd = np.zeros((n, 7))
    for i in range(n):
        arm.step()
        qd[i] = arm.read().qd
    t = 1e-3 * np.arange(1, n + 1)[:, None]
    expected = u * (1.0 - np.exp(-np.maximum(t - 1e-3, 0.0) / servo.TAU_LAG))
    assert np.max(np.abs(qd - expected)) < 0.05 * 0.05
    np.testing.assert_allclose(qd[-1], u, rtol=2e-3)


def test_never_exceeds_limits_in_simulation(model):
    """Commands far beyond qd_max: speeds stay near qd_max (2 % overshoot allowed: the servo tracks
    a rate-limited reference with a 1 ms delay; measured 0.2 % here at "home", 1.6 % at worst at
    the candle pose), accelerations of the reference within qdd_max, torques within tau_max."""
    arm = SimArm(model, hand="none", sensor=QUIET)
    arm.command_velocity(np.full(7, 10.0))
    qd, ref, tau = [], [], []
    for _ in range(400):
        arm.step()
        qd.append(arm.read().qd)
        ref.append(arm.servo_reference())
        tau.append(arm._out[plant.O_TAU].copy())
    qd_max, tau_max = np.asarray(model.qd_max), np.asarray(model.tau_max)
    assert np.all(np.abs(ref) <= qd_max * (1 + 1e-12))
    assert np.all(np.abs(np.diff(ref, axis=0)) <= servo.QDD_MAX * 1e-3 * (1 + 1e-9))
    assert np.all(np.abs(qd) <= qd_max * 1.02)
    assert np.all(np.abs(tau) <= tau_max)


def test_nan_command_raises_and_leaves_the_arm_stopped(model):
    arm = SimArm(model, hand="none", sensor=QUIET)
    arm.command_velocity(np.full(7, 0.3))
    _run(arm, 200)
    assert np.min(np.abs(arm.read().qd)) > 0.1
    bad = np.full(7, 0.3)
    bad[2] = np.nan
    with pytest.raises(types.SafetyError):
        arm.command_velocity(bad)
    np.testing.assert_array_equal(arm.held_command, np.zeros(7))
    assert not arm.torque_mode
    _run(arm, 500)  # 0.3 rad/s at 5 rad/s^2: stopped after 60 ms of rate-limited braking
    assert np.max(np.abs(arm.read().qd)) < 1e-3
    arm.command_torque(np.zeros(7))
    with pytest.raises(types.SafetyError):
        arm.command_torque(np.array([0.0, np.inf, 0, 0, 0, 0, 0]))
    assert not arm.torque_mode and not np.any(arm.held_command)  # stopped: zero speed in speed mode
    with pytest.raises(types.SafetyError):
        arm.command_velocity(np.zeros(6))  # wrong shape


def test_torque_mode_applies_the_command(model, gravity):
    """Torque mode without gravity compensation: commanding G(q) holds, zero torque lets it fall."""
    arm = SimArm(model, hand="none", sensor=QUIET)
    q0 = arm.true_state()[0]
    for _ in range(300):
        arm.command_torque(gravity(arm.true_state()[0]))
        arm.step()
    assert np.max(np.abs(arm.true_state()[0] - q0)) < 1e-6
    arm.command_torque(np.zeros(7))
    _run(arm, 100)
    assert np.max(np.abs(arm.true_state()[0] - q0)) > 1e-3
    arm.stop()
    assert not arm.torque_mode


def test_hand_force_in_the_loop(model):
    """The "push" hand: zero force at first contact, then the spring-damper force along +x (checked
    against MuJoCo's tool site and Jacobian) that bends the arm that way."""
    import mujoco

    arm = SimArm(model, hand="push", hand_stiffness=500.0, hand_damping=30.0, sensor=QUIET)
    p0 = arm.tool_position()
    np.testing.assert_allclose(arm.hand_force, np.zeros(3), atol=1e-9)
    assert arm.hand_attached
    _run(arm, 1600)  # the hand holds still at p0 + 10 cm x from t = 1.5 s
    F, p = arm.hand_force, arm.tool_position()
    np.testing.assert_allclose(arm.hand_target(), p0 + np.array([0.1, 0.0, 0.0]), atol=1e-12)
    d = mujoco.MjData(arm.mj_model)
    d.qpos[:], d.qvel[:] = arm.true_state()
    mujoco.mj_forward(arm.mj_model, d)
    site = mujoco.mj_name2id(arm.mj_model, mujoco.mjtObj.mjOBJ_SITE, "tool")
    J = np.zeros((3, 7))
    mujoco.mj_jacSite(arm.mj_model, d, J, None, site)
    np.testing.assert_allclose(p, d.site_xpos[site], rtol=0, atol=1e-12)
    F_ref = 500.0 * (arm.hand_target() - d.site_xpos[site]) + 30.0 * (0.0 - J @ d.qvel)
    np.testing.assert_allclose(F, F_ref, rtol=0, atol=1e-9)
    assert F[0] > 20.0 and abs(F[1]) < 0.2 * F[0] and abs(F[2]) < 0.2 * F[0]
    assert p[0] > p0[0]  # the stiff servo yields a little to a 500 N/m spring stretched ~10 cm
    with pytest.raises(ValueError, match="stiffness"):
        SimArm(model, hand="push", hand_stiffness=6000.0)


def test_positions_round_trip_through_kortex_degrees(model):
    q0 = np.array([-0.5, 0.3, -3.0, -1.2, 2.5, -0.7, 3.1])
    arm = SimArm(model, q0=q0, hand="none", sensor=QUIET)
    arm.command_velocity(np.array([-0.4, 0.0, -0.4, 0.0, 0.4, 0.0, 0.4]))  # j3 and j7 cross +-pi
    _run(arm, 600)
    k = arm.read_kortex()
    assert np.all((k.q_deg >= 0.0) & (k.q_deg < 360.0))
    q_true, qd_true = arm.true_state()
    assert q_true[2] < -np.pi and q_true[6] > np.pi  # unwrapped in MuJoCo
    fb = arm.read()
    wrapped = np.pi - np.mod(np.pi - q_true, 2 * np.pi)
    np.testing.assert_allclose(fb.q, wrapped, rtol=0, atol=1e-12)  # deg -> rad rounding ~1e-15
    assert np.all((fb.q > -np.pi) & (fb.q <= np.pi))
    np.testing.assert_allclose(k.q_deg, units.rad_to_kortex_deg(q_true), rtol=0, atol=1e-10)
    np.testing.assert_allclose(fb.qd, qd_true, rtol=0, atol=1e-12)
    np.testing.assert_allclose(k.qd_deg_s, np.rad2deg(qd_true), rtol=1e-12)
    assert fb.fault == types.FAULT_NONE


def test_arm_side_kortex_encoding_matches_units():
    """The cycle's JAX encoding equals gen3jax.units (which read() decodes with), edge cases included."""
    rng = np.random.default_rng(4)
    q = np.concatenate([rng.uniform(-10, 10, 7 * 40), [0.0, -0.0, np.pi, -np.pi, 2 * np.pi, -1e-17, 1e-17]])
    q = q[: 7 * (q.size // 7)].reshape(-1, 7)
    enc = np.asarray(jax.jit(jax.vmap(plant.kortex_encode))(q, 2 * q, 3 * q))
    np.testing.assert_array_equal(enc[:, :7], units.rad_to_kortex_deg(q))
    np.testing.assert_array_equal(enc[:, 7:14], units.rad_to_kortex_speed(2 * q))
    np.testing.assert_array_equal(enc[:, 14:], units.joint_torque_to_kortex(3 * q))
    assert np.all((enc[:, :7] >= 0.0) & (enc[:, :7] < 360.0))
    np.testing.assert_allclose(units.kortex_deg_to_rad(enc[:, :7]), np.pi - np.mod(np.pi - q, 2 * np.pi), atol=1e-13)


def test_nan_readings_are_flagged(model):
    arm = SimArm(model, hand="none", faults=NAN_FAULTS, seed=1)
    flags = []
    for _ in range(60):
        arm.step()
        fb = arm.read()
        flags.append(fb.fault)
        if fb.fault & types.FAULT_NAN:
            assert not (np.all(np.isfinite(fb.q)) and np.all(np.isfinite(fb.tau)))
        else:
            assert np.all(np.isfinite(fb.q)) and np.all(np.isfinite(fb.tau))
    n_nan = sum(bool(f & types.FAULT_NAN) for f in flags)
    assert 5 <= n_nan <= 40  # 0.3 x 60 = 18 expected (seeded)


def test_dropped_packets_repeat_and_turn_stale(model):
    arm = SimArm(model, hand="none", faults=DROP_FAULTS, seed=2)
    first = arm.read()
    seen = []
    for _ in range(5):
        arm.step()
        seen.append(arm.read())
    for i, fb in enumerate(seen, start=1):
        assert fb.t == first.t  # nothing new arrives: the last sample, with its old time stamp
        np.testing.assert_array_equal(fb.q, first.q)
        assert bool(fb.fault & types.FAULT_STALE) == (i >= 3)
    assert not first.fault & types.FAULT_STALE


def test_latency_delivers_old_samples():
    """The pure fault step with a 3-period latency and no other fault: sample k arrives at k + 3."""
    cfg = faults.FaultConfig(latency=3)
    fa = faults.fault_arrays(cfg)

    def sample(k):
        return types.Feedback(t=jnp.asarray(k * 1e-3), q=jnp.full(7, float(k)), qd=jnp.zeros(7),
                             tau=jnp.zeros(7), fault=jnp.asarray(0, jnp.int32))

    state = faults.fault_init(cfg, fa, sample(0), None)
    u = jnp.full(faults.N_UNIFORMS, 0.5)  # given draws, as the simulated arm passes them: no RNG compile
    step = jax.jit(lambda s, x: faults.fault_step(cfg.shape, fa, s, x, u))
    for k in range(1, 12):
        state, fb = step(state, sample(k))
        assert float(fb.q[0]) == max(k - 3, 0) and int(fb.fault) == 0


def test_context_manager_stops_and_realtime_stamps(model):
    before = time.monotonic()
    with SimArm(model, hand="none", realtime=True) as arm:
        arm.command_velocity(np.full(7, 0.1))
        _run(arm, 10)
        fb = arm.read()
    assert not np.any(arm.held_command)  # left the block: zero speed
    assert before <= fb.t - 0.010 <= time.monotonic()  # monotonic clock at start + sim time


def test_cycle_compiles_once_for_equal_models(model):
    """Arms with equal models and fault shapes share one jitted cycle; its executable is reused."""
    a = SimArm(model, hand="push", backend="xla")
    b = SimArm(gen3(), hand="circle", hand_stiffness=2500.0, seed=9, backend="xla")
    assert a._cycle is b._cycle
    _run(a, 3)
    _run(b, 3)
    assert a._cycle._cache_size() == 1


def test_boundary_is_the_same_in_numpy_and_jnp(model):
    """The delivery and safety functions SimArm runs in NumPy and the MJX rollout traces in jnp give
    the same result on random commands and samples, edge cases included (at a limit, beyond qd_max,
    NaN, inf, outside the limits, wrong shape). Equal to 1e-15: XLA's and NumPy's mod may round the
    wrapped angle differently in the last bit (pi ~ 3.1, one ulp 4e-16); flags and refusals exactly."""
    lo, hi, qd_max, tau_max = (np.asarray(a, float) for a in (model.q_lower, model.q_upper, model.qd_max,
                                                              model.tau_max))
    rng = np.random.default_rng(5)
    finite_lo, finite_hi = np.where(np.isfinite(lo), lo, -np.pi), np.where(np.isfinite(hi), hi, np.pi)
    n = 64
    q = rng.uniform(finite_lo - 0.2, finite_hi + 0.2, (n, 7))
    q[:8] = np.where(np.isfinite(lo), lo, q[:8])  # exactly at the lower limits
    cmd = rng.uniform(-2.0, 2.0, (n, 7)) * qd_max
    cmd[8, 3], cmd[9, 0], tau_cmd = np.nan, np.inf, 2.0 * rng.uniform(-1, 1, (n, 7)) * tau_max
    tau_cmd[10, 6] = -np.inf

    @jax.jit
    def jnp_side(cmd, q, tau_cmd, q_deg, qd_deg):
        v, v_refused = types.limit_velocity(cmd, q, lo, hi, qd_max, xp=jnp)
        t, t_refused = types.limit_torque(tau_cmd, tau_max, jnp)
        fb = types.kortex_feedback(0.5, q_deg, qd_deg, -tau_cmd, 1, lo, hi, jnp)
        return v, v_refused, t, t_refused, fb

    refusals = 0
    for i in range(n):
        v, v_refused = types.limit_velocity(cmd[i], q[i], lo, hi, qd_max)
        t, t_refused = types.limit_torque(tau_cmd[i], tau_max)
        q_deg, qd_deg = units.rad_to_kortex_deg(q[i]), units.rad_to_kortex_speed(cmd[i])
        fb = types.kortex_feedback(0.5, q_deg, qd_deg, -tau_cmd[i], 1, lo, hi)
        jv, jv_refused, jt, jt_refused, jfb = jnp_side(cmd[i], q[i], tau_cmd[i], q_deg, qd_deg)
        np.testing.assert_array_equal(np.asarray(jv), v)
        np.testing.assert_array_equal(np.asarray(jt), t)
        assert bool(jv_refused) == bool(v_refused) and bool(jt_refused) == bool(t_refused)
        np.testing.assert_allclose(np.asarray(jfb.q), fb.q, rtol=0, atol=1e-15)
        np.testing.assert_array_equal(np.asarray(jfb.qd), fb.qd)
        np.testing.assert_array_equal(np.asarray(jfb.tau), tau_cmd[i])
        assert int(jfb.fault) == int(fb.fault)
        refusals += bool(v_refused) + bool(t_refused)
        if v_refused:
            assert not np.any(v)
        else:
            assert np.all(np.abs(v) <= qd_max) and not np.any((q[i] <= lo) & (v < 0))
    assert refusals == 3
    flags = [types.feedback_fault(types.Feedback(0.0, q[i], cmd[i], tau_cmd[i], 0), lo, hi) for i in range(n)]
    assert {types.FAULT_NONE, types.FAULT_LIMIT, types.FAULT_NAN} <= set(flags)
    for xp in (np, jnp):  # a wrong shape is refused in both, and the command becomes zero
        v, refused = types.limit_velocity(np.zeros(6), q[0], lo, hi, qd_max, xp=xp)
        assert bool(refused) and np.asarray(v).shape == (7,) and not np.any(np.asarray(v))
    with pytest.raises(types.SafetyError, match="shape"):
        types.safe_torque(np.zeros(6), tau_max)


def test_pushes_act_in_their_window(model):
    """A push is MuJoCo's xfrc_applied on the link body over [onset, onset + duration) and nothing
    outside it: the pushed arm moves exactly as an unpushed one before the onset, differently after."""
    import mujoco

    push = scenarios.Push(force_n=np.array([20.0, 5.0]), W_u=np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]),
                          onset_s=np.array([0.010, 0.015]), duration_s=np.array([0.02, 0.01]), link=np.array([4, 4]))
    arm = SimArm(model, hand="none", sensor=QUIET, pushes=push)
    calm = SimArm(model, hand="none", sensor=QUIET)
    body = mujoco.mj_name2id(arm.mj_model, mujoco.mjtObj.mjOBJ_BODY, model.link_names[4])
    for k in range(40):
        t = arm.sim_time
        arm.step()
        calm.step()
        expected = (20.0 * np.array([0.0, 1.0, 0.0]) * (0.010 <= t < 0.030)
                    + 5.0 * np.array([0.0, 0.0, 1.0]) * (0.015 <= t < 0.025))
        np.testing.assert_array_equal(arm.mj_data.xfrc_applied[body, :3], expected, err_msg=f"period {k}")
        assert np.count_nonzero(arm.mj_data.xfrc_applied) == np.count_nonzero(expected)
        if k < 10:
            np.testing.assert_array_equal(arm.true_state()[0], calm.true_state()[0])
    assert np.abs(arm.true_state()[0] - calm.true_state()[0]).max() > 1e-6
    one = scenarios.Push(force_n=10.0, W_u=np.array([1.0, 0.0, 0.0]), onset_s=0.0, duration_s=0.1, link=2)
    SimArm(model, hand="none", pushes=one)  # a push of scalars is one push
    for bad in (one._replace(link=7), one._replace(force_n=-1.0), one._replace(W_u=np.array([np.nan, 0, 0])),
                one._replace(duration_s=np.array([0.1, 0.2]))):
        with pytest.raises(ValueError, match="pushes"):
            SimArm(model, hand="none", pushes=bad)


def test_trace_is_the_ground_truth_of_every_period(model):
    """trace=True: one row per step with MuJoCo's state after it, the tool/hand figures of that period
    and the command held over it (after the limits); off by default."""
    arm = SimArm(model, hand="push", sensor=QUIET, trace=True)
    rows = []
    for k in range(30):
        arm.command_velocity(np.full(7, 5.0 if k < 15 else -0.1))  # beyond qd_max first: clipped
        held = arm.held_command
        arm.step()
        rows.append((*arm.true_state(), arm.tool_position(), arm.hand_target(), arm.hand_force,
                     float(arm.hand_attached), held))
    rec = arm.trace()
    assert isinstance(rec, plant.Record) and rec.q.shape == (30, 7) and rec.grip.shape == (30,)
    for field, column in zip(plant.Record._fields, zip(*rows, strict=True), strict=True):
        np.testing.assert_array_equal(getattr(rec, field), np.asarray(column), err_msg=field)
    np.testing.assert_array_equal(rec.cmd[0], np.asarray(model.qd_max))
    with pytest.raises(types.Gen3jaxError, match="trace=True"):
        SimArm(model, hand="none").trace()


def test_native_and_xla_plant_cycles_deliver_the_same_samples(model):
    """The plant cycle compiled to C (with the sample's decoding and the command limits) against the jitted
    one: 300 periods with a delay and its jitter, NaN readings and torque spikes, a push, speed and torque
    commands (a NaN one refused). Both evaluate the same operations in IEEE double; MuJoCo then integrates
    what differs by summation order only (1e-16 relative per period), far below 1e-9."""
    faults_on = faults.FaultConfig(latency=2, jitter=1, nan_prob=0.05, spike_prob=0.05, seed=3)
    push = scenarios.Push(force_n=15.0, W_u=np.array([0.0, 1.0, 0.0]), onset_s=0.05, duration_s=0.1, link=4)
    arms = {b: SimArm(model, hand="push", faults=faults_on, pushes=push, seed=4, backend=b) for b in ("native", "xla")}
    assert {b: a.backend for b, a in arms.items()} == {"native": "native", "xla": "xla"}
    rng = np.random.default_rng(0)
    n_nan = 0
    for k in range(300):
        cmd = rng.uniform(-0.3, 0.3, 7)
        for arm in arms.values():
            if k == 120:
                with pytest.raises(types.SafetyError):
                    arm.command_velocity(np.full(7, np.nan))
            elif 150 <= k < 200:
                arm.command_torque(10.0 * cmd)
            else:
                arm.command_velocity(cmd)
            arm.step()
        a, b = arms["native"].read(), arms["xla"].read()
        assert a.t == b.t and a.fault == b.fault, k
        for x, y in ((a.q, b.q), (a.qd, b.qd), (a.tau, b.tau), (arms["native"]._out, arms["xla"]._out)):
            np.testing.assert_array_equal(np.isnan(x), np.isnan(y))
            np.testing.assert_allclose(np.nan_to_num(x), np.nan_to_num(y), rtol=1e-9, atol=1e-9, err_msg=str(k))
        np.testing.assert_array_equal(arms["native"].held_command, arms["xla"].held_command)
        n_nan += bool(a.fault & types.FAULT_NAN)
    assert n_nan >= 3  # the faults acted (0.05 x 300 = 15 expected, seeded)
