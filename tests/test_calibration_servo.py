"""The equivalent servo (gen3jax.calibration.servo): fitted on an independent simulation of a known lag and dead
time, on the simulated arm with another servo, mapped back onto the twin; bad data in one line."""

import numpy as np
import pytest

from gen3jax.calibration.servo import (
    ServoFitError,
    feedback_latency,
    fit_servo,
    predict_speed,
    servo_kwargs,
    servo_steps,
    step_response,
)

LAG = np.array([0.020, 0.025, 0.030, 0.035, 0.040, 0.045, 0.050])
DELAY = np.array([0.000, 0.002, 0.004, 0.006, 0.008, 0.010, 0.012])
GAIN = np.array([1.0, 0.98, 1.02, 1.0, 0.97, 1.0, 1.01])


def reference_response(cmd, rate_hz, lag, delay, gain, substeps=100):
    """An independent simulation of ``lag y' + y = gain u(t - delay)``: forward Euler on a 0.1 ms grid (at 100 Hz),
    the commands held over each period; the samples at the period starts, (T, 7)."""
    h = 1.0 / rate_hz / substeps
    u = np.repeat(cmd, substeps, axis=0)
    d = np.round(delay / h).astype(int)
    y = np.zeros(7)
    out = np.zeros_like(cmd)
    for i in range(u.shape[0]):
        if i % substeps == 0:
            out[i // substeps] = y
        ud = np.array([u[i - d[j], j] if i >= d[j] else 0.0 for j in range(7)])
        y = y + h * (gain * ud - y) / lag
    return out


def test_fit_recovers_a_known_lag_dead_time_and_gain():
    rate = 100.0
    cmd = servo_steps(rate, n_steps=8, seed=3)
    y = reference_response(cmd, rate, LAG, DELAY, GAIN)
    y += np.random.default_rng(0).normal(0.0, 2e-4, y.shape)  # speed noise, 0.3 % of the step
    t = np.arange(len(cmd)) / rate
    fit = fit_servo(t, cmd, y)
    # Euler at 0.1 ms against the exact hold of the fit: a bias of h / 2T < 0.25 % in the lag; the dead time on
    # the fit's 1 ms grid trades against the lag by under a millisecond
    np.testing.assert_allclose(fit.lag_s, LAG, rtol=0.03, err_msg="lag")
    np.testing.assert_allclose(fit.delay_s, DELAY, atol=1.01e-3, err_msg="dead time")
    np.testing.assert_allclose(fit.gain, GAIN, rtol=0.01, err_msg="gain")
    assert np.all(fit.rms_rad_s < 1e-3), fit.rms_rad_s


def test_step_response_is_the_prediction_of_a_step():
    rate = 100.0
    cmd = servo_steps(rate, n_steps=4, seed=1)
    fit = fit_servo(np.arange(len(cmd)) / rate, cmd, reference_response(cmd, rate, LAG, DELAY, GAIN, 10))
    t = np.arange(30) / rate
    step = np.ones((30, 7)) * 0.05
    np.testing.assert_allclose(predict_speed(fit, t, step), step_response(fit, t, 0.05), atol=1e-12)
    assert np.all(step_response(fit, t[:1], 1.0) == 0.0)  # nothing before the dead time


def test_servo_steps_return_to_the_start_and_never_reverse_inside_a_step():
    cmd = servo_steps(100.0, amplitude_rad_s=0.05, hold_s=0.2, n_steps=8, seed=7)
    np.testing.assert_allclose(cmd.sum(axis=0) / 100.0, 0.0, atol=1e-12, err_msg="each joint ends where it started")
    changes = np.diff(cmd, axis=0)
    jumps = changes[changes != 0]
    assert np.all(np.isclose(np.abs(jumps), 0.05)), "every step starts or ends at rest, never -A to +A"
    assert set(np.unique(cmd)) == {-0.05, 0.0, 0.05}
    with pytest.raises(ServoFitError, match="multiple of 4"):
        servo_steps(100.0, n_steps=6)


@pytest.mark.parametrize("case, match", [
    ("shape", "need t"), ("nan", "finite"), ("uneven", "evenly spaced"), ("still", "joint 3 was never commanded"),
    ("period", "no multiple of 1 ms"),
])
def test_bad_speed_data_is_one_line(case, match):
    rate = 100.0
    cmd = servo_steps(rate, n_steps=4)
    t = np.arange(len(cmd)) / rate
    y = cmd.copy()
    if case == "shape":
        y = y[:, :6]
    elif case == "nan":
        y[5, 2] = np.nan
    elif case == "uneven":
        t[10] += 0.003
    elif case == "still":
        cmd[:, 2] = 0.0
    elif case == "period":
        t = np.arange(len(cmd)) * 0.0025
    with pytest.raises(ServoFitError, match=match) as err:
        fit_servo(t, cmd, y)
    assert "\n" not in str(err.value)


@pytest.mark.slow  # two SimArm runs of 4 s and a fit: 15 s on this machine
def test_sim_arm_with_another_servo_is_fitted_and_the_twin_runs_it(model):
    """A SimArm whose servo lags 40 ms (not 25) with other PI gains and 5 ms of feedback latency: the fitted step
    response is the measured one within 5 % of the step, and the twin made of the fit (servo_kwargs,
    feedback_latency) answers the same steps within 5 % of the truth."""
    from gen3jax.model import pose
    from gen3jax.robot.sim_arm import SimArm
    from gen3jax.runtime.loop import LoopConfig, run_loop
    from gen3jax.sessions.calibrate import Plan, step_curves, table_controller
    from gen3jax.sim import servo as servo_model
    from gen3jax.sim.faults import FaultConfig

    rate = 100.0
    cmd = servo_steps(rate, amplitude_rad_s=0.08, n_steps=8, seed=2)
    q = pose("home") + np.concatenate([np.zeros((1, 7)), np.cumsum(cmd, axis=0)[:-1] / rate])
    plan = Plan(q, cmd, np.zeros(len(cmd)), np.full(len(cmd), 3), len(cmd))

    def run(**options):
        arm = SimArm(model, hand="none", **options)
        res = run_loop(arm, table_controller(model, plan, rate), None,
                       LoopConfig(rate_hz=rate, duration_s=len(cmd) / rate))
        assert res.stop_reason is None, res.stop_reason
        a = res.log.arrays
        return a["t"], a["command"], a["qd"]

    truth = servo_model.servo_params(model, tau_lag=0.04, Kv=(80.0,) * 4 + (8.0,) * 3, Ki=(600.0,) * 4 + (60.0,) * 3)
    t, u, qd = run(servo=truth, faults=FaultConfig(latency=5))
    fit = fit_servo(t, u, qd)
    st, measured = step_curves(t, u, qd, 0.08, rate)
    assert np.abs(measured - step_response(fit, st)).max() < 0.05, np.abs(measured - step_response(fit, st)).max(0)
    np.testing.assert_allclose(fit.lag_s, 0.04, rtol=0.05, err_msg="lag")
    assert feedback_latency(fit) == pytest.approx(5, abs=1)

    twin = servo_model.servo_params(model, **servo_kwargs(fit))
    _, u2, qd2 = run(servo=twin, faults=FaultConfig(latency=feedback_latency(fit)))
    np.testing.assert_array_equal(u2, u)  # open-loop commands: the same steps
    _, twin_steps = step_curves(t, u2, qd2, 0.08, rate)
    assert np.abs(twin_steps - measured).max() < 0.05, np.abs(twin_steps - measured).max(0)
