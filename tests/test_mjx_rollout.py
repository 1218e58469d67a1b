"""MJX closed-loop rollouts: the same trajectories as ``run_loop`` on the CPU SimArm, the same boundary,
config and batch errors, no retrace.

The scenario set here (``gen3jax.sim.scenarios.QUICK``, 3 scenarios, 0.6 s, noise-free) is shared
with test_recover.py, test_tune.py and notebook 04, so that compiled rollouts serve them all.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gen3jax import types
from gen3jax.control.joint import default_gains
from gen3jax.control.step import ControllerConfig, make_step
from gen3jax.model import gen3
from gen3jax.robot.sim_arm import SimArm
from gen3jax.runtime.controller import Controller
from gen3jax.runtime.loop import LoopConfig, run_loop
from gen3jax.sim import mjx_rollout, scenarios, sensors
from gen3jax.tuning.evaluate import cpu_rollout

SMALL = scenarios.QUICK
CFG = mjx_rollout.RolloutConfig(n_steps=600, max_delay=3)


@pytest.fixture(scope="module")
def setup():
    model = gen3()
    return model, mjx_rollout.make_plant(model), default_gains(model)


def test_mjx_matches_run_loop_on_the_simarm(setup):
    """Same scenarios (hand, push, delays 0-3 ms), MJX vs ``run_loop`` (what ``gen3jax drag`` runs) on
    the CPU SimArm (MuJoCo C, joint limits as constraints, implicitfast, push as xfrc_applied), through
    ``cpu_rollout``, at 1 kHz: equal to 1e-9 over 0.6 s.

    With no joint damping Euler and implicitfast are the same update and the arm stays clear of its
    limits, so both integrate the same equations behind the same boundary functions; the differences
    are float64 rounding in two implementations of the dynamics (J^T F here vs xfrc_applied there),
    amplified by the closed loop over 600 steps: measured 1e-16 rad, 2e-13 N. 1e-9 leaves room for
    other BLAS builds. (A divisor > 1 is not compared here: its MJX rollout, a nested scan, is one more
    compilation of 70-90 s on a 2-core CPU; the loop's side of it is checked by the test below.)
    """
    model, plant, gains = setup
    scn = scenarios.sample(SMALL, 3, 7, model)
    assert np.asarray(scn.delay).max() > 0 and np.asarray(scn.push.force_n).min() > 0
    _, rec = mjx_rollout.simulate(plant, CFG, gains, scn)
    step = make_step(model, CFG.controller)
    moved = False
    for i in range(scn.n):
        ref = cpu_rollout(model, CFG, gains, scn, i, step=step)
        for field in ("q", "qd", "W_p_T", "W_F", "cmd"):
            np.testing.assert_allclose(np.asarray(getattr(rec, field)[i]), getattr(ref, field), rtol=0, atol=1e-9,
                                       err_msg=f"scenario {i}: {field}")
        moved |= np.abs(ref.W_p_T - ref.W_p_T[0]).max() > 0.01  # the comparison is not of an arm at rest
    assert moved


def test_no_retrace_on_new_values(setup):
    """New scenario values and gains of the same shapes reuse the compiled rollout."""
    model, plant, gains = setup
    scn = scenarios.sample(SMALL, 3, 8, model)
    mjx_rollout.simulate(plant, CFG, gains, scn)
    before = mjx_rollout._rollout_batch_jit._cache_size()
    mjx_rollout.simulate(plant, CFG, gains._replace(damping=gains.damping * 2), scenarios.sample(SMALL, 3, 9, model))
    assert mjx_rollout._rollout_batch_jit._cache_size() == before


def test_rollout_config_errors():
    with pytest.raises(ValueError, match="n_steps"):
        mjx_rollout.RolloutConfig(n_steps=0)
    with pytest.raises(ValueError, match="chunk"):
        mjx_rollout.RolloutConfig(n_steps=100, chunk=30)
    with pytest.raises(ValueError, match="chunk"):
        mjx_rollout.RolloutConfig(n_steps=100, divisor=4, chunk=50)
    with pytest.raises(ValueError, match="controller dt"):
        mjx_rollout.RolloutConfig(n_steps=100, divisor=2, controller=ControllerConfig(dt=1e-3))
    with pytest.raises(ValueError, match="max_delay"):
        mjx_rollout.RolloutConfig(n_steps=100, max_delay=-1)
    assert mjx_rollout.RolloutConfig(n_steps=100, divisor=25).controller.dt == pytest.approx(0.025)


def test_batch_checks(setup):
    model, plant, gains = setup
    scn = scenarios.sample(SMALL, 2, 0, model)
    with pytest.raises(ValueError, match="max_delay"):
        mjx_rollout.check_batch(mjx_rollout.RolloutConfig(n_steps=600, max_delay=0), scn._replace(delay=scn.delay + 1))
    with pytest.raises(ValueError, match="divisor"):
        mjx_rollout.check_batch(mjx_rollout.RolloutConfig(n_steps=600, divisor=2, max_delay=3), scn)
    with pytest.raises(ValueError, match="empty"):
        mjx_rollout.check_batch(CFG, scenarios.take(scn, slice(0, 0)))


def test_push_torque_is_jacobian_transpose(setup):
    """J^T F at the pushed link's CoM equals the numerical Jacobian (central differences) times F."""
    model, _, _ = setup
    scn = scenarios.sample(SMALL, 1, 3, model)
    push = jax.tree.map(lambda x: x[0], scn.push)
    q = np.asarray(scn.q0[0])
    t = float(push.onset_s) + 1e-3
    torque = jax.jit(mjx_rollout.push_torque)
    tau = np.asarray(torque(model, push, t, q))
    from gen3jax.kinematics import com_positions

    h = 1e-6
    coms = jax.jit(jax.vmap(com_positions, in_axes=(None, 0)))(model, q + h * np.concatenate([np.eye(7), -np.eye(7)]))
    J = (np.asarray(coms[:7]) - np.asarray(coms[7:]))[:, int(push.link)].T / (2 * h)  # (3, 7)
    F = float(push.force_n) * np.asarray(push.W_u)
    np.testing.assert_allclose(tau, J.T @ F, atol=1e-7)  # central differences: O(h^2) ~ 1e-12, rounding ~1e-10/h
    assert not np.any(np.asarray(torque(model, push, float(push.onset_s) - 1e-3, q)))


def test_held_command_is_the_simarm_boundary(setup):
    """The command an MJX rollout holds is what a SimArm holds after the same command: the speed
    limits and the stop at a position limit (gen3jax.types.limit_velocity), the torque limits, and
    zero speed in speed mode after a refused (non-finite) command of either kind."""
    model, _, _ = setup
    arm = SimArm(model, hand="none", sensor=sensors.SensorParams(noise_std=0.0, offset_std=0.0))
    q = arm.true_state()[0]
    q_at = np.where(np.arange(7) == 1, np.asarray(model.q_lower)[1], q)  # joint 1 at its lower limit
    fast = np.array([2.0, -0.5, 0.1, -3.0, 0.0, 0.2, -0.2])
    vel, torque = mjx_rollout.RolloutConfig(n_steps=1), mjx_rollout.RolloutConfig(
        n_steps=1, controller=ControllerConfig(output="torque"))
    for cmd, q_now in ((fast, q), (fast, q_at)):
        held, mode = mjx_rollout.held_command(vel, model, jnp.asarray(cmd), jnp.asarray(q_now))
        expected = np.clip(cmd, -np.asarray(model.qd_max), np.asarray(model.qd_max))
        expected[1] = 0.0 if q_now is q_at else expected[1]
        np.testing.assert_array_equal(np.asarray(held), expected)
        assert not bool(mode)
    arm.command_velocity(fast)
    np.testing.assert_array_equal(np.asarray(mjx_rollout.held_command(vel, model, jnp.asarray(fast), q)[0]),
                                  arm.held_command)
    big = 2.0 * np.asarray(model.tau_max) * np.array([1, -1, 1, -1, 1, -1, 0.1])
    held, mode = mjx_rollout.held_command(torque, model, jnp.asarray(big), q)
    arm.command_torque(big)
    np.testing.assert_array_equal(np.asarray(held), arm.held_command)
    assert bool(mode) and arm.torque_mode
    bad = np.where(np.arange(7) == 3, np.nan, big)
    for cfg in (vel, torque):
        held, mode = mjx_rollout.held_command(cfg, model, jnp.asarray(bad), q)
        assert not np.any(np.asarray(held)) and not bool(mode)
    with pytest.raises(types.SafetyError):
        arm.command_torque(bad)
    assert not np.any(arm.held_command) and not arm.torque_mode


def test_simarm_trace_lines_up_with_the_run_log(setup):
    """``run_loop`` with 5 physics periods per cycle on a SimArm(trace=True): the trace has one row per
    physics period, its ``cmd`` is the logged command after the arm's limits, held for the cycle's 5
    periods, and the log's tool position of cycle c is the trace's row 5 c - 1 (the converter that
    gen3jax.tuning.evaluate documents). The controller is a plain function (no compilation)."""
    model, _, _ = setup
    n_div, n_cycles = 5, 12
    qd_max = np.asarray(model.qd_max)

    def step(gains, state, fb):  # beyond qd_max on joint 0 for the first half, then back slowly
        k = state + 1
        return k, np.where(np.arange(7) == 0, 2.0 * qd_max[0] if k <= n_cycles // 2 else -0.1, 0.05)

    controller = Controller(ControllerConfig(dt=n_div * 1e-3), step, lambda gains, fb: 0)
    arm = SimArm(model, hand="none", sensor=sensors.SensorParams(noise_std=0.0, offset_std=0.0), trace=True)
    res = run_loop(arm, controller, None, LoopConfig(rate_hz=200.0, duration_s=n_cycles * n_div * 1e-3))
    assert res.stop_reason is None
    log, rec = res.log, arm.trace()
    assert rec.q.shape == (n_cycles * n_div, 7) and len(log) == n_cycles
    clipped = np.clip(log["command"], -qd_max, qd_max)
    assert np.any(clipped != log["command"])  # the limits acted
    np.testing.assert_array_equal(rec.cmd, np.repeat(clipped, n_div, axis=0))
    np.testing.assert_array_equal(log["tool_position"][1:], rec.W_p_T[n_div - 1:-1:n_div])
    # delivered (decoded from Kortex degrees, wrapped) vs MuJoCo's: the degree round trip, ~1e-15 rad
    q_true = rec.q[n_div - 1:-1:n_div]
    np.testing.assert_allclose(log["q"][1:], np.pi - np.mod(np.pi - q_true, 2 * np.pi), rtol=0, atol=1e-12)


@pytest.mark.slow
def test_whole_use_scenarios_match_run_loop(setup):
    """The fields added with the whole use reach both plants alike: an unknown tool's weight (MJX: J^T F
    through qfrc_applied; SimArm: a second push through xfrc_applied), constant sensor offsets (the sensor
    state's start) and the servo lag (per scenario), with a release after the hold, behind feedback delays of
    1-3 ms; noise-free.

    The joint-space law (the compiled controller of the test above; a new scenario pytree, so one more
    forward compilation; the slow tier). 3 scenarios, as above: the run without the added fields then has
    the shapes of the test above and reuses its compiled rollout (from the persistent cache after plain
    ``pytest``). Agreement 1e-9 as above: the same equations behind
    the same boundary functions.
    Both plants fill the delay line by running the sensors at rest before t = 0 (``delay`` cycles), so a
    sensor offset has decayed alike by t = 0 (exp(-delay dt / 60 s): 5e-5 relative at 3 ms, which the
    comparison sees: filling the MJX line with copies of the first sample differed by up to 7.6e-6 rad).
    """
    model, plant, gains = setup
    dist = scenarios.ScenarioDist(
        horizon_s=0.6, q0_spread=0.1, hand_amplitude=(0.02, 0.05), hand_start_s=0.0, hand_move_s=0.15,
        hand_hold_s=(0.05, 0.1), release=True, push_force=(15.0, 30.0), push_duration=(0.02, 0.05),
        push_onset=(0.1, 0.2), delay=(1, 3), noise_std=(0.0, 0.0), offset_std=(0.0, 0.0), tool_mass=(0.3, 0.5),
        sensor_offset=(0.2, 0.5), servo_lag=(0.015, 0.035))
    scn = scenarios.sample(dist, 3, 4, model)
    assert np.asarray(scn.delay).min() > 0
    _, rec = mjx_rollout.simulate(plant, CFG, gains, scn)
    step = make_step(model, CFG.controller)
    for i in range(scn.n):
        ref = cpu_rollout(model, CFG, gains, scn, i, step=step)
        assert ref.grip[0] == 1 and ref.grip[-1] == 0  # let go inside the horizon
        for field in ("q", "W_p_T", "cmd"):
            np.testing.assert_allclose(np.asarray(getattr(rec, field)[i]), getattr(ref, field), rtol=0, atol=1e-9,
                                       err_msg=f"scenario {i}: {field}")
    # the weight and the lag change the motion (the comparison is not blind to them)
    plain = scn._replace(load=None, servo_lag=None, sensor_offset=None)
    _, rec0 = mjx_rollout.simulate(plant, CFG, gains, plain)
    assert np.abs(np.asarray(rec0.q) - np.asarray(rec.q)).max() > 1e-4


@pytest.mark.slow
def test_a_float32_rollout_runs_with_float64_on(setup):
    """A float32 plant's closed loop with ``jax_enable_x64`` on (this suite's setting): ``mjx.step`` returns float64
    there from a float32 model, and the rollout casts it back, so the scan's carry keeps float32 (it failed with
    "scan body ... carry.qpos float32[7] ... float64[7]" before). Its records match the float64 rollout of the same
    scenarios over 20 periods to 1e-4 of their largest entry plus 1e-5 (rad, rad/s, rad/s): float32 rounding (~1e-7
    relative) carried by the closed loop; an arm nearly at rest has speeds of ~1e-2 rad/s with rounding of ~1e-6
    (measured: qd 1.5e-6 rad/s off at a largest |qd| of 0.013)."""
    if not jax.config.jax_enable_x64:
        pytest.skip("float64 is off")
    model, plant, gains = setup
    m32 = gen3(dtype=jnp.float32)
    scn = scenarios.sample(SMALL, 2, 0, model)
    cfg = mjx_rollout.RolloutConfig(n_steps=20, max_delay=3)
    _, ref = mjx_rollout.simulate(plant, cfg, gains, scn)
    scn32 = jax.tree.map(lambda x: x.astype(jnp.float32) if x.dtype == jnp.float64 else x, scn)
    carry, rec = mjx_rollout.simulate(mjx_rollout.make_plant(m32), cfg, default_gains(m32), scn32)
    assert carry.qpos.dtype == rec.q.dtype == rec.cmd.dtype == jnp.float32
    for name in ("q", "qd", "cmd"):
        a, r = np.asarray(getattr(rec, name), np.float64), np.asarray(getattr(ref, name))
        err = np.abs(a - r).max()
        print(f"float32 under float64 vs float64, {name}: {err:.2e} (largest |entry| {np.abs(r).max():.3g})")
        assert err <= 1e-4 * np.abs(r).max() + 1e-5, (name, err, np.abs(r).max())
