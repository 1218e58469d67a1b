"""Mode "cartesian" of the controller step: isotropy, zeroing, stillness after release, the guard, jit and vmap.

Open-loop tests feed synthetic feedback (the arm held still at a pose, the measured torque that of a
known hand wrench, tau = G - J^T F), so every expected value is a closed form of the virtual
dynamics; the closed-loop tests run the simulated arm through the standard runner. One compiled step
per config is shared by the module (compiling is the slow part).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gen3jax import dynamics, kinematics
from gen3jax.control import cartesian, task_space
from gen3jax.control.joint import default_gains
from gen3jax.control.step import ControllerConfig, controller_step, init_state, make_step
from gen3jax.model import gen3, pose
from gen3jax.robot.sim_arm import SimArm
from gen3jax.runtime.controller import make_controller
from gen3jax.runtime.loop import LoopConfig, run_loop
from gen3jax.sim import hand as hand_model
from gen3jax.types import Feedback

MODEL = gen3()
NO_ZERO = ControllerConfig(mode="cartesian", zero_s=0.0)
TOOL = ControllerConfig(mode="cartesian", frame="tool", zero_s=0.0)
ZEROING = ControllerConfig(mode="cartesian")  # the default 0.4 s window


@jax.jit
def _gravity_and_jacobian(model, q):
    return dynamics.gravity(model, q), kinematics.tool_jacobian(model, q)


@pytest.fixture(scope="module")
def gains():
    return cartesian.default_cartesian_gains(MODEL)


@pytest.fixture(scope="module")
def steps():
    cache = {}

    def get(config):
        if config not in cache:
            cache[config] = make_step(MODEL, config)
        return cache[config]

    return get


def _push(step, gains, config, q, wrench, n_ramp=500, n_hold=1000, offset=None):
    """Held still at q, the hand's wrench ramps up smoothly (minimum jerk over n_ramp samples) and is held;
    returns the state and the commands (n, 7)."""
    G, J = (np.asarray(a) for a in _gravity_and_jacobian(MODEL, q))
    offset = np.zeros(7) if offset is None else offset
    state = init_state(MODEL, config, gains, Feedback(0.0, q, np.zeros(7), G + offset))
    commands = []
    for k in range(n_ramp + n_hold):
        s = min(k / n_ramp, 1.0)
        ramp = s**3 * (10 - 15 * s + 6 * s * s)
        fb = Feedback(1e-3 * k, q, np.zeros(7), G + offset - J.T @ (ramp * np.asarray(wrench)))
        state, command = step(gains, state, fb)
        commands.append(np.asarray(command))
    return state, np.array(commands)


def test_the_same_push_gives_the_same_tool_motion_along_x_y_z(gains, steps):
    # Steady state of M dv/dt + D v = dz(F): v = (|F| - d') / D along F, for every axis and either frame
    # (isotropic gains), d' = SLIDE_FRACTION d the dead zone of a moving arm (a sustained 3 N push). With the
    # arm held still the wrench estimate is exact (J is full rank at Home, no singular damping, noise scale
    # 1), so only float64 rounding through ~1500 samples is left: 1e-9 relative.
    q = pose("home")
    J = np.asarray(_gravity_and_jacobian(MODEL, q)[1])
    F = 3.0
    expected = (F - cartesian.SLIDE_FRACTION * float(gains.deadband[0])) / float(gains.damping[0])
    speeds = []
    for config in (NO_ZERO, TOOL):
        for axis in np.eye(3):
            state, commands = _push(steps(config), gains, config, q, np.concatenate([F * axis, np.zeros(3)]))
            twist = J @ commands[-1]
            np.testing.assert_allclose(twist[:3], expected * axis, rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(twist[3:], 0.0, atol=1e-12)  # no moment: the orientation is held
            assert float(jnp.exp(state.law_state.guard.log_level)) == 1.0  # a deliberate push is no oscillation
            speeds.append(np.linalg.norm(twist[:3]))
    assert max(speeds) / min(speeds) == pytest.approx(1.0, abs=1e-9)


def test_inside_the_dead_zone_nothing_moves_exactly(gains, steps):
    # A wrench below the dead zone (force and moment) and an arm near j4's limit: every command is 0.0,
    # bit for bit (the limit weights redistribute motion, they never create it).
    q = pose("home").copy()
    q[3] = float(MODEL.q_lower[3]) + 0.05
    inner = np.asarray(gains.deadband - gains.deadband_width)
    wrench = np.array([0.6, -0.5, 0.4, 0.1, 0.05, -0.1]) * 0.9
    assert np.linalg.norm(wrench[:3]) < inner[0] and np.linalg.norm(wrench[3:]) < inner[1]
    _, commands = _push(steps(NO_ZERO), gains, NO_ZERO, q, wrench, n_ramp=100, n_hold=400)
    assert np.all(commands == 0.0)


def test_zeroing_removes_a_constant_offset(gains, steps):
    # Sensor offsets of up to 2 N m (far above the dead zone: without zeroing they push the arm) are
    # averaged while the arm is at rest and removed: zero command during the window, guiding on after
    # it, and exactly zero commands for ever after (the offset is constant here).
    q = pose("home")
    offset = np.array([0.0, 2.0, 0.0, -1.5, 0.3, 0.3, -0.2])
    state, commands = _push(steps(ZEROING), gains, ZEROING, q, np.zeros(6), n_ramp=1, n_hold=1000, offset=offset)
    assert float(state.zero.guiding) == 1.0
    np.testing.assert_allclose(state.zero.offset, -offset, atol=1e-9)  # tau_ext = G - tau: the offset reversed
    assert np.all(commands == 0.0)
    _, moved = _push(steps(NO_ZERO), gains, NO_ZERO, q, np.zeros(6), n_ramp=1, n_hold=300, offset=offset)
    assert np.abs(moved[-1]).max() > 0.05  # the same offset without zeroing: the arm moves by itself


def test_zeroing_waits_for_a_steady_estimate(gains, steps):
    # A hand that keeps changing its push (a 1 Hz, 6 N wave) never lets the window fill: guiding stays off.
    q = pose("home")
    G, J = (np.asarray(a) for a in _gravity_and_jacobian(MODEL, q))
    step = steps(ZEROING)
    state = init_state(MODEL, ZEROING, gains, Feedback(0.0, q, np.zeros(7), G))
    for k in range(1000):
        F = 6.0 * np.sin(2 * np.pi * 1.0 * 1e-3 * k) * np.array([1.0, 0, 0, 0, 0, 0])
        state, command = step(gains, state, Feedback(1e-3 * k, q, np.zeros(7), G - J.T @ F))
        assert np.all(np.asarray(command) == 0.0)
    assert float(state.zero.guiding) == 0.0


@pytest.mark.slow
def test_step_is_jittable_vmaps_and_differentiates(gains):
    # A batch of two damping values through vmap equals two single calls; the gradient of a short
    # rollout w.r.t. the damping is finite and non-zero (what an MJX tuning run needs).
    q = pose("home")
    G, J = (np.asarray(a) for a in _gravity_and_jacobian(MODEL, q))
    fb = Feedback(0.0, jnp.asarray(q), jnp.zeros(7), jnp.asarray(G - J.T @ np.array([4.0, 0, 0, 0, 0, 0])), 0)
    state = init_state(MODEL, NO_ZERO, gains, fb)

    def rollout(g, n=20):
        def body(s, _):
            return controller_step(MODEL, NO_ZERO, g, s, fb)

        s, cmds = jax.lax.scan(body, state, None, length=n)
        return cmds

    batch = jax.tree.map(lambda a: jnp.stack([a, a]), gains)
    batch = batch._replace(damping=batch.damping.at[1].multiply(2.0))
    both = jax.jit(jax.vmap(rollout))(batch)
    one = jax.jit(rollout)(gains._replace(damping=gains.damping * 2.0))
    np.testing.assert_allclose(both[1], one, rtol=1e-12, atol=1e-15)
    assert both.shape == (2, 20, 7) and np.abs(both[0, -1] - both[1, -1]).max() > 1e-4
    grad = jax.jit(jax.grad(lambda d: jnp.sum(rollout(gains._replace(damping=d))[-1] ** 2)))(gains.damping)
    assert np.all(np.isfinite(grad)) and np.abs(grad[0]) > 0


def test_config_and_gains_are_validated(gains):
    with pytest.raises(ValueError, match="commands joint speeds; output must be .velocity."):
        ControllerConfig(mode="cartesian", output="torque")
    with pytest.raises(ValueError, match="frame"):
        ControllerConfig(mode="cartesian", frame="world")
    with pytest.raises(ValueError, match="paper"):
        ControllerConfig(mode="paper", zero_s=0.4)
    with pytest.raises(TypeError, match="CartesianGains"):
        controller_step(MODEL, NO_ZERO, default_gains(MODEL), None, None)
    cartesian.validate_cartesian_gains(gains)
    cartesian.validate_cartesian_gains(cartesian.default_cartesian_gains(MODEL, dt=0.025))
    for bad, match in ((gains._replace(mass=gains.mass.at[0].set(0.0)), "mass"),
                       (gains._replace(deadband_width=gains.deadband * 2), "true dead zone"),
                       (gains._replace(damping=jnp.full(6, jnp.nan)), "damping"),
                       (gains._replace(guard_rate=jnp.asarray(150.0), mass=gains.mass * 100), "passive")):
        with pytest.raises(ValueError, match=match):
            cartesian.validate_cartesian_gains(bad)


# --- closed loop on the simulated arm -------------------------------------------------------------


def _stiff_hold(stiffness, damping, W_p_T0):
    """Grip after 0.6 s (zeroing), pull 3 cm along y in 0.3 s, hold."""
    p0 = np.asarray(W_p_T0)
    p1 = p0 + np.array([0.0, 0.03, 0.0])
    hand = hand_model.hand_from_knots([0.0, 0.6, 0.9], [p0, p0, p1], [0, 1, 1], stiffness=3000.0, damping=damping)
    return hand._replace(stiffness=jnp.asarray(stiffness, hand.stiffness.dtype))  # beyond the validated range


@pytest.fixture(scope="module")
def cartesian_controller():
    return make_controller(MODEL, ZEROING)


@pytest.mark.slow
def test_guard_stops_the_oscillation_of_a_stiff_grip(gains, cartesian_controller):
    # A braced hand (5000 N/m, 10 N s/m: stiffer and less damped than the design allows) on a feel lighter than
    # the default (10 N s/m; the default's limits by the saturation in the null space no longer ring here:
    # 0.0005 N without the guard): with the guard and the passivity layer off (guard_max 1 caps both) the
    # oscillation grows (measured: a stop at 142 N); with them it is held still. Ripple over the last 0.5 s of
    # a 2 s hold: measured 0.006 N.
    W_p_T0 = np.asarray(jax.jit(kinematics.tool_pose)(MODEL, pose("home"))[1])
    light = gains._replace(damping=gains.damping * 0.4)
    ripples, stops = {}, {}
    for name, g in (("guard", light), ("no guard", light._replace(guard_max=jnp.asarray(1.0)))):
        arm = SimArm(MODEL, hand=_stiff_hold(5000.0, 10.0, W_p_T0), seed=4, trace=True)
        result = run_loop(arm, cartesian_controller, g, LoopConfig(duration_s=2.9))
        stops[name] = result.stop_reason
        F = np.asarray(arm.trace().W_F)[-500:]
        ripples[name] = float(np.max(np.linalg.norm(F - F.mean(axis=0), axis=1)))
    assert stops["no guard"] is not None or ripples["no guard"] > 10.0, (stops, ripples)
    assert stops["guard"] is None and ripples["guard"] < 3.0, (stops, ripples)


@pytest.mark.parametrize("mode", ["admittance", "cartesian"])
def test_an_arm_left_near_the_j4_limit_stays_where_it_is(mode, cartesian_controller):
    # Nobody touches an arm that starts 0.1 rad inside j4's limit zone: it must not move (the joint
    # law's limit repulsion used to push it away, 26 mm in 10 s; now it only brakes motion into the
    # limit). 5 s at 1 kHz; 1 mm is the target for a released arm.
    q0 = pose("home").copy()
    q0[3] = float(MODEL.q_lower[3]) + 0.1
    if mode == "admittance":
        controller, g = make_controller(MODEL, ControllerConfig()), default_gains(MODEL)
    else:
        controller, g = cartesian_controller, cartesian.default_cartesian_gains(MODEL)
    arm = SimArm(MODEL, q0=q0, hand="none", seed=2, trace=True)
    result = run_loop(arm, controller, g, LoopConfig(duration_s=5.0))
    assert result.stop_reason is None
    p = np.asarray(arm.trace().W_p_T)
    assert np.max(np.linalg.norm(p - p[0], axis=1)) <= 1e-3


def test_the_dead_zone_widens_where_the_estimate_amplifies_noise():
    # At Home the wrench map's noise gains are those the defaults are set for (scale exactly 1); at the
    # wrist singularity's 3 degrees the estimate amplifies a torque error more (force 1.7x, moment 2.3x at
    # 1 kHz's damping), so the dead zone grows with it.
    from gen3jax.bench import feel_matrix

    g = cartesian.default_cartesian_gains(MODEL)

    @jax.jit
    def scale(q):
        J = kinematics.tool_jacobian(MODEL, q)
        return task_space.noise_scale(task_space.wrench_map(J, task_space.singular_damping(J, g.singular_value,
                                                                                          g.singular_damping)))

    np.testing.assert_array_equal(scale(jnp.asarray(pose("home"))), [1.0, 1.0])
    wrist = next(s for s in feel_matrix.scenarios() if s.name == "wrist_singular_1000Hz").q0
    assert np.all(np.asarray(scale(jnp.asarray(wrist))) > 1.5)


def test_a_moving_arm_yields_down_to_the_narrower_dead_zone(gains, steps):
    # A sustained 1.2 N (inside the smooth edge of the resting dead zone, 1.0-2.0 N, where the arm used to
    # stall) moves the arm at the speed of the narrower zone of a moving arm, dz(F; s d, s w) / D with
    # s = SLIDE_FRACTION, to float64 rounding (1e-9 relative); a force that flips between +-0.9 N every 50 ms
    # (beyond the narrow zone's inner edge, inside the resting one's) never starts a motion: exactly zero.
    from gen3jax.control.shaping import smooth_deadband

    q = pose("home")
    G, J = (np.asarray(a) for a in _gravity_and_jacobian(MODEL, q))
    step = steps(NO_ZERO)
    axis = np.array([0.0, 1.0, 0.0, 0.0, 0.0, 0.0])
    d, w, D = float(gains.deadband[0]), float(gains.deadband_width[0]), float(gains.damping[0])
    assert cartesian.SLIDE_FRACTION * (d - w) < 0.9 < d - w < 1.2 < d

    def commands(profile):
        state = init_state(MODEL, NO_ZERO, gains, Feedback(0.0, q, np.zeros(7), G))
        out = []
        for k, f in enumerate(profile):
            state, command = step(gains, state, Feedback(1e-3 * k, q, np.zeros(7), G - J.T @ (f * axis)))
            out.append(np.asarray(command))
        return np.array(out)

    s = np.linspace(0.0, 1.0, 300)
    held = commands(np.concatenate([1.2 * s**3 * (10 - 15 * s + 6 * s * s), np.full(1700, 1.2)]))
    k = cartesian.SLIDE_FRACTION
    expected = float(smooth_deadband(jnp.asarray(1.2), k * d, k * w)) / D
    np.testing.assert_allclose((J @ held[-1])[1], expected, rtol=1e-9)
    flips = 0.9 * np.where((np.arange(2000) // 50) % 2 == 0, 1.0, -1.0)
    assert np.all(commands(flips) == 0.0)


def test_the_hold_may_return_to_where_the_hand_let_go_but_never_past_a_limit():
    # 4 mrad inside j4's lower limit the speed toward it is the braking law's alone; with the pose where the
    # hand let go 3 mrad nearer the limit (a servo deflected by the hand springs back from there), the bound
    # is that of a stop at that pose, sqrt(2 a d + (a T)^2) - a T with d = 3 mrad (closed form, rounding);
    # a pose past the limit counts as the limit itself: a stop at the limit (d = 4 mrad), never beyond it.
    q = jnp.asarray(pose("home")).at[3].set(MODEL.q_lower[3] + 4e-3)
    g = cartesian.default_cartesian_gains(MODEL)
    v_max = g.speed_fraction * MODEL.qd_max
    a, lag = cartesian.BRAKE_FRACTION * g.accel_max, cartesian.BRAKE_LAG_S

    def lower(q_keep):
        return float(task_space.braking_bounds(MODEL, q, v_max, g.limit_zone, a, lag, q_keep)[0][3])

    plain = lower(None)
    a3 = float(a[3])

    def stop(d):
        return np.sqrt(2 * a3 * d + (a3 * lag) ** 2) - a3 * lag

    np.testing.assert_allclose(lower(q.at[3].add(-3e-3)), -stop(3e-3), rtol=1e-12)
    assert lower(q.at[3].add(-3e-3)) < plain < 0.0
    np.testing.assert_allclose(lower(q.at[3].add(-0.1)), -stop(4e-3), rtol=1e-12)
    assert lower(q.at[3].add(0.01)) == plain  # a pose farther from the limit relaxes nothing toward it


# --- the saturation in the null space, the passivity layer, poses and quick hands ------------------


def test_a_braked_joints_motion_goes_to_the_others():
    # At Home, a 0.2 m/s pull along the tool motion of j6 alone, with j6 braked (its bounds 0, 0, as at its
    # limit): clipping the plain solution loses 0.13 m/s of it; the saturation in the null space keeps every
    # bound exactly and loses a tenth of that (measured 0.011 m/s: the free joints' least squares are damped to
    # SATURATION_DAMPING, 0.05, against their singular values of 0.1-0.2: a few %). With wide bounds it is the
    # prioritized solution (translation, then the rotation in what is left) exactly.
    q = jnp.asarray(pose("home"))
    J = kinematics.tool_jacobian(MODEL, q)
    w = jnp.ones(7)
    v = 0.2 * J[:3, 5] / jnp.linalg.norm(J[:3, 5])
    omega, extra = jnp.zeros(3), jnp.zeros(7)
    q_t, q_r, _ = task_space.prioritized_speeds(J, w, 0.0, v, omega)
    wide = jnp.full(7, 10.0)
    np.testing.assert_allclose(task_space.saturated_speeds(J, w, 0.0, v, omega, extra, -wide, wide), q_t + q_r,
                               rtol=0, atol=1e-12)
    hi = jnp.full(7, 1.0).at[5].set(0.0)
    lo = -hi
    u = np.asarray(task_space.saturated_speeds(J, w, 0.0, v, omega, extra, lo, hi))
    clipped = np.clip(np.asarray(q_t + q_r), lo, hi)
    assert np.all(u >= np.asarray(lo)) and np.all(u <= np.asarray(hi))
    err, err_clip = (np.linalg.norm(np.asarray(J[:3]) @ x - np.asarray(v)) for x in (u, clipped))
    assert err_clip > 0.1 and err < 0.1 * err_clip, (err, err_clip)


def test_two_sided_share_is_the_largest_that_fits():
    a = jnp.array([0.0, 0.2, -0.1, 0.0, 0.0, 0.0, 0.0])
    b = jnp.array([1.0, -2.0, 0.0, 0.0, 0.0, 0.0, 0.5])
    lo, hi = jnp.full(7, -1.0), jnp.full(7, 0.5)
    # joint 1: (0.5 - 0) / 1; joint 2: (0.2 + 1) / 2; joint 7: 0.5 / 0.5: the least is 0.5
    assert float(task_space.two_sided_share(a, b, lo, hi)) == pytest.approx(0.5, rel=1e-12)
    assert float(task_space.two_sided_share(a, 0.1 * b, lo, hi)) == 1.0


def test_the_energy_tank_raises_damping_on_a_deficit_and_keeps_it():
    # E = 0.01 J, then -0.05 J over the period: a deficit of 0.04 J = 2 E_0 gives P = 3 at once; a refill next
    # period does not undo it (it relaxes over T_r: exp(-dt / T_r)); the multiplier is capped at L_max;
    # the added damping's dissipation is credited, the tank never exceeds E_max.
    from gen3jax.control import guard

    dt, e_max, e0, l_max, t_r = 1e-3, 0.5, 0.02, 30.0, 3.0
    tank, P, log_p = guard.tank_step(0.01, -0.05, 0.0, dt, e_max, e0, l_max, t_r)
    assert float(tank) == pytest.approx(-0.04) and float(P) == pytest.approx(3.0, rel=1e-12)
    tank, P2, _ = guard.tank_step(tank, 1.0, log_p, dt, e_max, e0, l_max, t_r)
    assert float(tank) == pytest.approx(0.5) and float(P2) == pytest.approx(3.0 ** np.exp(-dt / t_r), rel=1e-12)
    _, P3, _ = guard.tank_step(0.0, -10.0, 0.0, dt, e_max, e0, l_max, t_r)
    assert float(P3) == pytest.approx(l_max)
    assert float(guard.tank_credit(-0.04, 10.0, dt, e_max)) == pytest.approx(-0.03)
    assert float(guard.tank_credit(0.499, 10.0, dt, e_max)) == e_max


def _pull_then(stiffness, W_p_T0, knots):
    """Grip after 0.6 s (zeroing), then the knots [(t [s] after the grip, offset [m] base frame)], let go."""
    p0 = np.asarray(W_p_T0)
    times = [0.0, 0.6] + [0.6 + t for t, _ in knots]
    points = [p0, p0] + [p0 + np.asarray(d) for _, d in knots]
    grips = [0, 1] + [1] * (len(knots) - 1) + [0]
    return hand_model.hand_from_knots(times, points, grips, stiffness=stiffness, damping=30.0)


@pytest.mark.slow
def test_reversals_retract_and_a_pull_into_a_limit_run_without_a_stop(gains, cartesian_controller):
    # The failures at 1 kHz: a 3000 N/m hand that reverses mid-pull (164 N and a stop before: the
    # wrist overshot its speed bound), a pull from Retract (j4 1.3 deg from its limit; 22-29 N, anisotropy
    # 2.75), a 1000 N/m hand pulling 10 cm into j4's limit from 3 deg (a stop, ~1000 limit samples). Each must
    # run to its end with no limit violated and no stop; the pulls from Home's figures (12 N for a 20 cm pull in
    # 1 s) apply within 15 N (the target); into the limit the force rises as against a wall, and the
    # arm stays within 2 mm of where the hand let go.
    from gen3jax.bench import feel_matrix
    from gen3jax.runtime import metrics

    cases = {}
    W_p_home = np.asarray(jax.jit(kinematics.tool_pose)(MODEL, pose("home"))[1])
    y = np.array([0.0, 1.0, 0.0])
    cases["reversal_3000"] = (pose("home"), _pull_then(3000.0, W_p_home, [(0.5, 0.1 * y), (1.0, 0 * y),
                                                                          (3.0, 0 * y)]))
    W_p_retract = np.asarray(jax.jit(kinematics.tool_pose)(MODEL, pose("retract"))[1])
    for k, axis in enumerate(np.eye(3)):
        cases[f"retract_{'xyz'[k]}"] = (pose("retract"), _pull_then(1000.0, W_p_retract, [(1.0, 0.2 * axis),
                                                                                         (3.0, 0.2 * axis)]))
    q_lim = np.asarray(feel_matrix.near_limit_pose(3, np.radians(3.0)))
    u = np.asarray(feel_matrix.into_limit_direction(tuple(q_lim), 3))
    W_p_lim = np.asarray(jax.jit(kinematics.tool_pose)(MODEL, jnp.asarray(q_lim))[1])
    cases["into_j4_limit"] = (q_lim, _pull_then(1000.0, W_p_lim, [(1.0, 0.1 * u), (3.0, 0.1 * u)]))
    peaks = {}
    for name, (q0, hand) in cases.items():
        arm = SimArm(MODEL, q0=np.asarray(q0), hand=hand, seed=5, trace=True)
        result = run_loop(arm, cartesian_controller, gains, LoopConfig(duration_s=5.6))
        assert result.stop_reason is None, (name, result.stop_reason)
        counts = metrics.limit_counts(result.log["q"], result.log["qd"], result.log["tau"], MODEL.q_lower,
                                      MODEL.q_upper, MODEL.qd_max, MODEL.tau_max)
        assert counts["any"] == 0, (name, counts)
        tr = arm.trace()
        peaks[name] = float(np.max(np.linalg.norm(np.asarray(tr.W_F), axis=1)))
        p = np.asarray(tr.W_p_T)
        assert np.max(np.linalg.norm(p[-1500:] - p[-1500], axis=1)) <= 2e-3, name  # still after the let-go
    assert max(peaks[f"retract_{a}"] for a in "xyz") <= 15.0, peaks
    assert max(peaks[f"retract_{a}"] for a in "xyz") / min(peaks[f"retract_{a}"] for a in "xyz") <= 1.5, peaks
    assert peaks["reversal_3000"] <= 15.0, peaks


def test_inertial_push_takes_the_arm_own_acceleration_out_of_a_40_hz_estimate():
    # An untouched arm on the simulated servo (25 ms lag), commanded every 25 ms along a speed ramp and back
    # (joints 1, 2, 4, 6 to 0.6 rad/s in 0.3 s): the momentum observer sampled at 40 Hz reads part of the arm's own
    # acceleration as a push (the servo's torque is largest just after each command step, where no sample falls);
    # inertial_push, with the share of stability.sampled_inertia_fraction, takes most of it out (measured: RMS
    # 0.171 -> 0.032 N m). Sensor noise off, so that only the sampling is seen; bounds: the raw estimate peaks over
    # 0.3 N m and the corrected RMS is under a third of the raw one (the share holds for a steady ramp; the ramp's
    # corners are transients it under- or over-shoots).
    from gen3jax.control import observer, stability
    from gen3jax.sim.sensors import SensorParams

    dt, n_phys = 0.025, 25
    arm = SimArm(MODEL, hand="none", seed=3, sensor=SensorParams(noise_std=0.0))
    terms_fn = jax.jit(lambda q, qd: observer.dynamics_terms(MODEL, q, qd, need_bias=True, need_mass=False))
    share = stability.sampled_inertia_fraction(dt)
    gain = jnp.full(7, 80.0)
    push = jax.jit(lambda i, p, p0: cartesian.inertial_push(share, gain, i, p, p0, dt))
    with arm:
        fb = arm.read()
        terms = terms_fn(fb.q, fb.qd)
        obs = observer.observer_init(terms, jnp.asarray(fb.tau))
        r0, inertial, raw, fixed = obs.r, jnp.zeros(7), [], []
        profile = np.concatenate([np.linspace(0.0, 0.6, 13), np.linspace(0.6, 0.0, 13), np.zeros(8)])
        for s in profile:
            arm.command_velocity(np.array([s, s, 0.0, -s, 0.0, s, 0.0]))
            for _ in range(n_phys):
                arm.step()
            fb = arm.read()
            terms = terms_fn(fb.q, fb.qd)
            p_prev = obs.p
            obs = observer.momentum_observer_step(terms, obs, jnp.asarray(fb.tau), gain, dt)
            inertial = push(inertial, terms.p, p_prev)
            raw.append(np.asarray(obs.r - r0))
            fixed.append(np.asarray(obs.r - r0 - inertial))
    raw_rms, fixed_rms = np.sqrt(np.mean(np.square(raw))), np.sqrt(np.mean(np.square(fixed)))
    print(f"40 Hz estimate of an untouched arm on a speed ramp: RMS {raw_rms:.3f} N m raw, {fixed_rms:.3f} corrected")
    assert np.max(np.abs(raw)) > 0.3, np.max(np.abs(raw))  # measured 0.48 N m (corrected: 0.18)
    assert fixed_rms < raw_rms / 3.0, (raw_rms, fixed_rms)


def test_edge_scale_is_heavy_at_the_dead_zone_edge_and_light_beyond():
    # k at a wrench just leaving the zone, 1 + (k - 1)/e one smooth edge beyond it, 1 far beyond; forces and
    # moments each by their own size and edge (closed forms of edge_scale's definition)
    k, w_f, w_m = 3.0, 0.5, 0.2
    at_edge = np.asarray(cartesian.edge_scale(jnp.zeros(6), w_f, w_m, k))
    np.testing.assert_allclose(at_edge, [k] * 6, rtol=1e-6)
    F = jnp.asarray([0.3, 0.0, 0.4, 0.0, 0.0, 0.0])  # |f| = 0.5 N = one edge, no moment
    np.testing.assert_allclose(np.asarray(cartesian.edge_scale(F, w_f, w_m, k)),
                               [1.0 + (k - 1.0) / np.e] * 3 + [k] * 3, rtol=1e-6)
    far = jnp.asarray([10.0, 0.0, 0.0, 0.0, 0.0, 4.0])
    np.testing.assert_allclose(np.asarray(cartesian.edge_scale(far, w_f, w_m, k)), [1.0] * 6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(cartesian.edge_scale(jnp.zeros(6), w_f, w_m, 1.0)), [1.0] * 6)  # off
    # an untouched arm's wrench is exactly 0 inside the zone: the gradient there is finite (tuning's rollouts
    # differentiate through it), 0 by symmetry, and beyond it that of the closed form -(k - 1)/w e^(-|f|/w) f/|f|
    grad = jax.grad(lambda F: jnp.sum(cartesian.edge_scale(F, w_f, w_m, k)))
    np.testing.assert_array_equal(np.asarray(grad(jnp.zeros(6))), np.zeros(6))
    g_F = np.asarray(grad(F))
    np.testing.assert_allclose(g_F[:3], 3 * -(k - 1.0) / w_f * np.exp(-1.0) * np.asarray(F[:3]) / 0.5, rtol=1e-6)


def test_tuning_can_move_intent_at_40_hz_where_it_is_0():
    # intent is 0 at 100 and 40 Hz: its tuning starts from the law's floor in log space (a factor of 0 would stay
    # 0), so theta moves it, every bound is finite and theta = 0 lies inside them
    from gen3jax.tuning.params import law_spec

    spec = law_spec("cartesian")
    base = cartesian.default_cartesian_gains(MODEL, 0.025)
    assert float(base.intent) == 0.0
    lo, hi = spec.bounds(base)
    for field in lo:
        assert np.all(np.isfinite(lo[field])) and np.all(np.isfinite(hi[field])), field
        assert np.all(lo[field] <= 0.0) and np.all(hi[field] >= 0.0), field
    theta = {k: jnp.asarray(v) for k, v in spec.init(jnp.float64).items()}
    theta["intent"] = jnp.asarray(hi["intent"])
    assert 0.0 < float(spec.gains(base, theta).intent) <= cartesian.BOUNDS["intent"].hi
