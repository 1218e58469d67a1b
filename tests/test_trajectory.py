"""Trajectories: quintic segments against finite differences, limits on dense grids, moves from a non-zero
speed, wrap-around on continuous joints, no retrace, and tracking on the simulated arm."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gen3jax.control import trajectory
from gen3jax.model import gen3, pose

MODEL = gen3()
HOME = pose("home")
WAYPOINTS = np.array([HOME, HOME + np.array([0.8, 0.4, 0.5, 0.5, 0.6, -0.5, 0.8]), HOME + 0.1])


@functools.partial(jax.jit, static_argnums=1)
def _dense(traj, n):
    t = jnp.linspace(traj.t[0], traj.t[-1], n)
    return (t, *jax.vmap(lambda x: trajectory.evaluate(traj, x))(t))


def dense(traj, n=20001):
    """Reference on a uniform grid over the whole trajectory: (t, q, qd, qdd), NumPy."""
    return tuple(np.asarray(x) for x in _dense(traj, n))


def random_trajectory(seed=0, n=6):
    rng = np.random.default_rng(seed)
    t = np.concatenate([[0.0], np.cumsum(0.2 + rng.random(n - 1))])
    return trajectory.from_samples(t, rng.normal(size=(n, 7)), rng.normal(size=(n, 7)), rng.normal(size=(n, 7)))


def test_acceleration_limit_is_the_simulated_servos():
    from gen3jax.sim import servo

    assert servo.QDD_MAX == trajectory.QDD_MAX


def test_segments_interpolate_the_knots_and_are_continuous():
    traj = random_trajectory()
    for k in range(1, len(traj.t) - 1):  # value at the knot and just left/right of it
        tk = float(traj.t[k])
        for t in (tk, tk - 1e-9, tk + 1e-9):
            q, qd, qdd = trajectory.evaluate(traj, t)
            # 1e-9 s away the values move by at most |derivative| * 1e-9 (derivatives here are O(100)).
            np.testing.assert_allclose(q, traj.q[k], atol=1e-6)
            np.testing.assert_allclose(qd, traj.qd[k], atol=1e-6)
            np.testing.assert_allclose(qdd, traj.qdd[k], atol=1e-5)


def test_speed_and_acceleration_are_the_derivatives():
    traj = random_trajectory(seed=1)
    t = jnp.linspace(0.01, float(traj.t[-1]) - 0.01, 97)
    ev = jax.jit(jax.vmap(lambda x: trajectory.evaluate(traj, x)))
    q_of, qd_of = (lambda x: ev(x)[0]), (lambda x: ev(x)[1])
    h = 1e-5  # central differences: truncation O(h^2 q''') ~ 1e-8, round-off O(eps/h) ~ 1e-11
    _, qd, qdd = ev(t)
    np.testing.assert_allclose(qd, (q_of(t + h) - q_of(t - h)) / (2 * h), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(qdd, (qd_of(t + h) - qd_of(t - h)) / (2 * h), rtol=1e-6, atol=1e-5)


def test_waypoints_are_rest_to_rest_and_within_the_limits():
    lim = trajectory.limits(MODEL, speed=0.5, accel=0.5)
    traj = trajectory.from_waypoints(MODEL, WAYPOINTS, lim)
    np.testing.assert_allclose(traj.q, WAYPOINTS)
    assert np.all(np.asarray(traj.qd) == 0) and np.all(np.asarray(traj.qdd) == 0)
    t, q, qd, qdd = dense(traj)
    v, a = np.asarray(lim.qd_max), np.asarray(lim.qdd_max)
    assert np.all(np.abs(qd) <= v * (1 + 1e-9)) and np.all(np.abs(qdd) <= a * (1 + 1e-9))
    # Time-optimal for the synchronised blend: in each segment some joint reaches a limit (to the grid's
    # resolution: 20001 points over ~5 s put the sampled peak within 1e-5 relative of the true one).
    for k in range(len(traj.t) - 1):
        seg = (t >= float(traj.t[k])) & (t <= float(traj.t[k + 1]))
        ratio = max(np.max(np.abs(qd[seg]) / v), np.max(np.abs(qdd[seg]) / a))
        assert ratio == pytest.approx(1.0, abs=1e-4)
    # Straight joint-space lines between waypoints: within the box of the two ends (so within limits).
    lo, hi = np.minimum(WAYPOINTS[0], WAYPOINTS[1]), np.maximum(WAYPOINTS[0], WAYPOINTS[1])
    first = t <= float(traj.t[1])
    assert np.all(q[first] >= lo - 1e-12) and np.all(q[first] <= hi + 1e-12)


def test_moves_from_a_nonzero_speed_stay_within_the_limits():
    lim = trajectory.limits(MODEL, speed=0.6, accel=0.8)
    rng = np.random.default_rng(2)
    plan = jax.jit(lambda a, v, b: trajectory.plan_move(MODEL, a, v, b, lim))
    for _ in range(20):
        q0 = HOME + rng.uniform(-0.5, 0.5, 7)
        q1 = HOME + rng.uniform(-0.5, 0.5, 7)
        v0 = rng.uniform(-1, 1, 7) * 0.8 * np.asarray(lim.qd_max)
        move = plan(q0, v0, q1)
        t, q, qd, qdd = dense(move, 4001)
        np.testing.assert_allclose(q[0], q0, atol=1e-12)
        np.testing.assert_allclose(qd[0], v0, atol=1e-12)
        np.testing.assert_allclose(q[-1], q1, atol=1e-12)
        np.testing.assert_allclose(qd[-1], 0.0, atol=1e-12)
        # The duration comes from triangle-inequality bounds on the quintic basis: never exceeded.
        assert np.all(np.abs(qd) <= np.asarray(lim.qd_max) * (1 + 1e-9))
        assert np.all(np.abs(qdd) <= np.asarray(lim.qdd_max) * (1 + 1e-9))


def test_continuous_joints_take_the_short_way_round():
    a, b = HOME.copy(), HOME.copy()
    a[0], b[0] = 3.0, -3.0  # 0.283 rad apart through +-pi, 6 rad the long way
    traj = trajectory.from_waypoints(MODEL, np.array([a, b]), trajectory.limits(MODEL))
    assert float(traj.q[1, 0]) == pytest.approx(2 * np.pi - 3.0)
    q_end = trajectory.evaluate(traj, traj.t[-1])[0]
    assert float(trajectory.joint_offset(MODEL, q_end, jnp.asarray(b))[0]) == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize(
    "bad, match",
    [
        (np.array([HOME]), "at least 2"),
        (np.array([HOME, HOME + np.array([0, 3.0, 0, 0, 0, 0, 0])]), "joint 2 .* outside its limits"),
        (np.array([HOME, np.full(7, np.nan)]), "point 1, joint 1 is not finite"),
        (np.zeros((2, 6)), "shape"),
    ],
)
def test_bad_waypoints_are_refused_with_a_clear_error(bad, match):
    with pytest.raises(ValueError, match=match):
        trajectory.from_waypoints(MODEL, bad, trajectory.limits(MODEL))


def test_time_scaling_and_limits_validation():
    traj = random_trajectory(seed=3)
    slow = trajectory.time_scale(traj, 2.0)
    q1, qd1, qdd1 = trajectory.evaluate(traj, 0.7)
    q2, qd2, qdd2 = trajectory.evaluate(slow, 1.4)
    np.testing.assert_allclose(q2, q1, atol=1e-12)
    np.testing.assert_allclose(qd2, qd1 / 2, atol=1e-12)
    np.testing.assert_allclose(qdd2, qdd1 / 4, atol=1e-12)
    with pytest.raises(ValueError, match="speed must be a fraction"):
        trajectory.limits(MODEL, speed=1.5)


def test_tracking_is_jitted_once_for_trajectories_of_one_size():
    gains = trajectory.track_gains(MODEL)
    traces = []

    @jax.jit
    def cmd(traj, s, q):
        traces.append(1)
        return trajectory.track_velocity(MODEL, traj, gains, s, 1.0, q)

    lim = trajectory.limits(MODEL)
    a = trajectory.from_waypoints(MODEL, WAYPOINTS, lim)
    b = trajectory.from_waypoints(MODEL, WAYPOINTS[::-1], lim)
    for traj in (a, b):
        q_r, qd_r, qdd_r = trajectory.evaluate(traj, 1.0)
        out = cmd(traj, 1.0, q_r)  # on the reference: the command is the feed-forward alone
        np.testing.assert_allclose(out, qd_r + float(gains.lead) * qdd_r, atol=1e-12)
    assert len(traces) == 1


def test_float32_trajectories():
    m32 = gen3(dtype=jnp.float32)
    traj = trajectory.from_waypoints(m32, WAYPOINTS, trajectory.limits(m32))
    q, qd, qdd = jax.jit(trajectory.evaluate)(traj, jnp.float32(1.0))
    assert q.dtype == qd.dtype == qdd.dtype == jnp.float32
    q64 = trajectory.evaluate(trajectory.from_waypoints(MODEL, WAYPOINTS, trajectory.limits(MODEL)), 1.0)[0]
    np.testing.assert_allclose(q, q64, atol=1e-5)  # float32 eps ~1e-7 times |q| ~ 3 and the polynomial


def test_tracking_on_the_simulated_arm():
    """Feed-forward + P through the Kortex-like servo (25 ms lag): the lead removes most of the lag error."""
    from gen3jax.robot.sim_arm import SimArm

    lim = trajectory.limits(MODEL)
    w = np.array([HOME, HOME + np.array([0.3, 0.2, 0.3, 0.3, 0.3, -0.3, 0.4])])
    traj = trajectory.from_waypoints(MODEL, w, lim)
    errors = {}
    for lead in (0.0, 0.025):
        gains = trajectory.track_gains(MODEL, lead=lead)
        cmd = jax.jit(lambda s, q, g=gains: trajectory.track_velocity(MODEL, traj, g, s, 1.0, q))
        arm = SimArm(MODEL, q0=w[0], hand="none")
        n = int(float(traj.t[-1]) * 1000) + 200
        qs = np.empty((n, 7))
        for k in range(n):
            fb = arm.read()
            qs[k] = fb.q
            arm.command_velocity(np.asarray(cmd(k * 1e-3, fb.q)))
            arm.step()
        q_ref = jax.vmap(lambda x: trajectory.evaluate(traj, x)[0])(jnp.arange(n) * 1e-3)
        errors[lead] = float(np.abs(trajectory.joint_offset(MODEL, q_ref, jnp.asarray(qs))).max())
    # Without lead the P loop leaves lag * speed / (1 + ...) ~ 0.025 s * 0.3 rad/s; with it, measured ~1e-4.
    assert errors[0.025] < 1e-3
    assert errors[0.025] < 0.25 * errors[0.0]


def test_torque_path_tracking_on_the_simulated_arm():
    """Computed torque with the rotor inertia (the motor accelerates the rotor as well as the links)."""
    from gen3jax.control import observer
    from gen3jax.robot.sim_arm import SimArm
    from gen3jax.sim.plant import ARMATURE

    w = np.array([HOME, HOME + np.array([0.3, 0.2, 0.3, 0.3, 0.3, -0.3, 0.4])])
    traj = trajectory.from_waypoints(MODEL, w, trajectory.limits(MODEL))
    gains = trajectory.track_gains(MODEL, rotor_inertia=ARMATURE)

    @jax.jit
    def cmd(s, q, qd):
        return trajectory.track_torque(MODEL, traj, gains, s, 1.0, q, qd, observer.dynamics_terms(MODEL, q, qd))

    arm = SimArm(MODEL, q0=w[0], hand="none")
    n = int(float(traj.t[-1]) * 1000) + 200
    qs = np.empty((n, 7))
    for k in range(n):
        fb = arm.read()
        qs[k] = fb.q
        arm.command_torque(np.asarray(cmd(k * 1e-3, fb.q, fb.qd)))
        arm.step()
    q_ref = jax.vmap(lambda x: trajectory.evaluate(traj, x)[0])(jnp.arange(n) * 1e-3)
    # Model and plant agree (the MJCF comes from the same Model): measured 8e-5 rad; without the rotor
    # inertia the wrist lags by ~0.1 rad.
    assert float(np.abs(trajectory.joint_offset(MODEL, q_ref, jnp.asarray(qs))).max()) < 1e-3
