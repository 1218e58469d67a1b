"""The torque-step and gain checks of :func:`gen3jax.control.detect.sensor_check_step` on made-up torque series, at
1 kHz and 10 Hz: what a sensor's step or gain change does (jumps within one sample, then stays within the noise)
against what a hand does (jumps at a slow rate too, then moves on). Seeded white noise of 0.2 N m, the nominal.

The arm is still and uncommanded (an untouched arm, the sensor-fault rows of ``bench feel``), guiding is on, the
zeroed estimate follows the torque's departure from where it started (what the observer would give)."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gen3jax.control import detect

jax.config.update("jax_enable_x64", True)

PARAMS = detect.SensorCheckParams()
NOISE = 0.2
# gravity torques of an untouched arm at a pose of little gravity (issue 22's randomised draws: a gain of 1.3
# there changes no joint by more than 2.1 N m, under the per-joint level of the sensor's noise)
LOW_GRAVITY = np.array([0.0, 4.54, -0.96, 6.83, -0.05, 0.95, -0.03])


@functools.cache
def stepper(dt):
    def step(s, tau, est):
        z = jnp.zeros(7)
        return detect.sensor_check_step(PARAMS, s, z, z, tau, z, est, jnp.full(7, NOISE), jnp.asarray(True), dt,
                                        True)

    return jax.jit(step)


def run(series, dt):
    """The verdicts of a (n, 7) torque series [N m]: (first fault code or 0, its sample, torques passed (n, 7))."""
    step = stepper(dt)
    s = detect.sensor_check_init(PARAMS, jnp.zeros(7), jnp.zeros(7), jnp.asarray(series[0]))
    passed = []
    for k, tau in enumerate(series):
        est = -(tau - series[0])  # the estimate G - tau - b of an arm that has not moved
        s, v = step(s, jnp.asarray(tau), jnp.asarray(est))
        passed.append(np.asarray(v.tau))
        if float(v.code) != 0.0:
            return int(float(v.code)), k, np.array(passed)
    return 0, None, np.array(passed)


def series_of(base, n, seed):
    return base + NOISE * np.random.default_rng(seed).standard_normal((n, 7))


@pytest.mark.parametrize("dt", [1e-3, 0.1])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_an_offset_step_on_a_still_arm_is_a_fault_at_1_khz_and_at_10_hz(dt, seed):
    # 3 N m on joint 2 after 2.5 s (issue 22's offset step); at 10 Hz a hand may change its push by far more in
    # a period, but not jump and then stay within the sensor's noise
    n0 = round(2.5 / dt)  # the arm still for 2.5 s first (T_FAULT of test_faults_detect: the noise measured)
    tau = series_of(np.array([0.0, 10.0, 0.0, 5.0, 0.0, 1.0, 0.0]), n0 + 40, seed)
    tau[n0:, 1] += 3.0
    code, k, passed = run(tau, dt)
    assert code == detect.FAULT_STEP, (code, k)
    assert k - n0 <= max(PARAMS.persist_min, round(PARAMS.persist_s / dt)) + 1, k - n0
    # the step never reached the estimate before the sample that stops (the loop stops the arm in that cycle,
    # before its command): the arm does not move on it
    assert np.all(np.abs(passed[n0:k, 1] - passed[n0 - 1, 1]) < 1.5), passed[n0:, 1]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_gain_change_at_a_pose_of_little_gravity_is_a_fault(seed):
    # x1.3 on every joint: 2.05 N m on joint 4, 1.4 N m on joint 2: each within its own joint's noise level
    # (5 sqrt(2) 0.2 = 1.41 N m plus a still arm's hand allowance), but along the torque itself far beyond it
    n0 = 2500
    tau = series_of(LOW_GRAVITY, n0 + 40, seed)
    tau[n0:] = 1.3 * LOW_GRAVITY + (tau[n0:] - LOW_GRAVITY)
    code, k, _ = run(tau, 1e-3)
    assert code == detect.FAULT_STEP and k - n0 <= round(PARAMS.persist_s / 1e-3) + 1, (code, k)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_hand_that_jumps_at_10_hz_and_moves_on_is_passed_after_one_sample(seed):
    # a braced jerk at 10 Hz (issue 22's r021_jerk): +15 N m on joint 4 in one period, then on, back and past
    n0 = 25
    tau = series_of(np.array([0.0, 10.0, 0.0, 5.0, 0.0, 1.0, 0.0]), n0 + 8, seed)
    push = np.array([15.0, 21.0, 9.0, -4.0, -2.0, 0.5, 0.0, 0.0])
    tau[n0:, 3] += push
    code, k, passed = run(tau, 0.1)
    assert code == 0, (code, k)
    # held one sample (its prediction), then passed as measured; on a still arm each new jump of the hand is held
    # again for one sample (the arm, still, is allowed 1 N m a period), never two in a row
    assert abs(passed[n0, 3] - tau[n0 - 1, 3]) < 1.5
    assert np.isclose(passed[n0 + 1, 3], tau[n0 + 1, 3])
    held = ~np.isclose(passed[n0:, 3], tau[n0:, 3])
    assert not np.any(held[1:] & held[:-1]), held


def test_a_hand_that_presses_and_lets_go_at_10_hz_is_no_fault():
    # a press of 4 N m for two periods, then released: a run that returns to where it was is a spike at most, and
    # a let-go toward zero is never a fault
    n0 = 25
    tau = series_of(np.array([0.0, 10.0, 0.0, 5.0, 0.0, 1.0, 0.0]), n0 + 10, 3)
    tau[n0:n0 + 4, 1] += np.array([4.0, 6.5, 3.0, 1.0])
    code, k, _ = run(tau, 0.1)
    assert code == 0, (code, k)


def test_a_hand_held_flat_on_a_moving_arm_at_20_hz_is_no_fault():
    # issue 22's r005_jerk of seed 2 at 20 Hz: the arm moves, the braced hand's push jumps by 11 N m in a period
    # and then holds (the controller held its sample, so the arm did not yield): a sensor's step looks the same,
    # but at 20 Hz a hand changes that much in a period, so only a still arm's step is a fault there
    dt = 0.05
    n0 = 50
    tau = series_of(np.array([0.0, 10.0, 0.0, 5.0, 0.0, 1.0, 0.0]), n0 + 10, 4)
    tau[:, 1] += 0.8 * np.arange(len(tau))  # the arm's own motion: a ramp of 16 N m/s
    tau[n0:, 1] += 11.0

    @jax.jit
    def step(s, q, x, est):
        qd = jnp.full(7, 0.3)  # rad/s: the arm moves and is commanded to
        return detect.sensor_check_step(PARAMS, s, q, qd, x, qd, est, jnp.full(7, NOISE), jnp.asarray(True), dt, True)

    s = detect.sensor_check_init(PARAMS, jnp.zeros(7), jnp.full(7, 0.3), jnp.asarray(tau[0]))
    for k, x in enumerate(tau):
        s, v = step(s, jnp.full(7, 0.3 * k * dt), jnp.asarray(x), jnp.asarray(-(x - tau[0])))
        assert float(v.code) == 0.0, (k, float(v.code))
