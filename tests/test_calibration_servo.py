"""The equivalent servo (gen3jax.calibration.servo): fitted on an independent simulation of a known lag and dead
time, on the simulated arm with another servo, mapped back onto the twin; bad data in one line."""

import numpy as np
import pytest

from gen3jax.calibration.servo import (
    MAX_RELATIVE_STD,
    ServoFit,
    ServoFitError,
    feedback_latency,
    fit_servo,
    fit_stiffness,
    predict_speed,
    release_motion,
    servo_deflection,
    servo_gains,
    servo_kwargs,
    servo_steps,
    step_response,
    stiffness_seen,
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


KV = np.array([50.0, 50.0, 50.0, 50.0, 5.0, 5.0, 5.0])
KI = np.array([600.0, 600.0, 600.0, 600.0, 60.0, 60.0, 60.0])
INERTIA = np.array([0.9, 1.6, 0.3, 0.5, 0.04, 0.05, 0.035])  # link + rotor [kg m^2], a Gen3-like pose


def held_joints(load, rate_hz=1000.0, duration_s=6.0, noise_nm=0.2, seed=0, substeps=20):
    """An independent simulation of seven decoupled joints held at zero speed by a PI servo (``KV``, ``KI``,
    ``INERTIA``) under an external torque ``load(t)`` [N m] (7,): semi-implicit Euler at 1/substeps of the
    period; the samples (t, q, qd, the drive's torque plus seeded white noise) at the period starts."""
    rng = np.random.default_rng(seed)
    h = 1.0 / rate_hz / substeps
    n = int(round(duration_s * rate_hz))
    q, qd = np.zeros(7), np.zeros(7)
    t_out, q_out, qd_out, tau_out = (np.zeros((n, 7)) for _ in range(4))
    for k in range(n * substeps):
        tau = -KV * qd - KI * q  # the reference stays at 0: s = -q
        if k % substeps == 0:
            i = k // substeps
            q_out[i], qd_out[i], tau_out[i] = q, qd, tau + rng.normal(0.0, noise_nm, 7)
        qd = qd + h * (tau + load(k * h)) / INERTIA
        q = q + h * qd
    return np.arange(n) / rate_hz, q_out, qd_out, tau_out


def a_speed_fit(lag_s=0.035, delay_s=0.004):
    return ServoFit(lag_s=np.full(7, lag_s), delay_s=np.full(7, delay_s), gain=np.ones(7),
                    rms_rad_s=np.zeros(7), amplitude_rad_s=np.full(7, 0.05))


def pushes(t):
    """Two loads of 1.5 s on every joint but the 7th (of opposite signs on joints 2 and 5), 2-12 N m."""
    size = np.array([3.0, 12.0, 2.0, 6.0, 0.0, 2.0, 0.0])
    second = np.array([1.0, -0.5, 1.0, 1.0, 1.0, -1.0, 1.0])
    return size * ((1.0 <= t < 2.5) + second * (4.0 <= t < 5.5))


def test_fit_stiffness_recovers_a_known_pi_servo_under_a_push():
    t, q, qd, tau = held_joints(pushes)
    fit = fit_stiffness(t, np.zeros_like(q), q, qd, tau, a_speed_fit())
    seen = stiffness_seen(fit)
    np.testing.assert_array_equal(seen, [True, True, True, True, False, True, False])  # the unloaded joints: not
    # the noise (0.2 N m) against loads of 2-12 N m over ~3000 samples: ~0.3 % on Ki; the transients give Kv
    np.testing.assert_allclose(fit.ki[seen], KI[seen], rtol=0.01, err_msg="Ki")
    np.testing.assert_allclose(fit.kv[seen], KV[seen], rtol=0.05, err_msg="Kv")
    err = np.abs(fit.ki - KI)[seen]
    assert np.all(err <= 4 * fit.ki_std[seen] + 1e-3 * KI[seen]), (err, fit.ki_std[seen])  # an honest std
    assert np.all(fit.ki_std[seen] <= MAX_RELATIVE_STD * KI[seen])
    np.testing.assert_allclose(fit.load_nm[[1, 3]], [18.0, 6.0], rtol=0.05, err_msg="load span")
    scaled = fit_stiffness(t, np.zeros_like(q), q, qd, tau, a_speed_fit(), scale_std=0.1)
    assert not stiffness_seen(scaled).any(), "a 10 % sensor scale leaves no stiffness within 5 %"


def test_servo_kwargs_take_the_measured_gains_or_their_actuators():
    plant_kv, plant_ki = np.full(7, 60.0), np.full(7, 900.0)
    none = servo_kwargs(a_speed_fit(0.03), plant_kv, plant_ki)
    assert none["tau_lag"] == pytest.approx(0.03)
    np.testing.assert_array_equal(none["Ki"], plant_ki)
    t, q, qd, tau = held_joints(pushes, duration_s=6.0)
    fit = fit_stiffness(t, np.zeros_like(q), q, qd, tau, a_speed_fit())
    kw = servo_kwargs(fit, plant_kv, plant_ki)
    seen = stiffness_seen(fit)  # joints 1-4 and 6: joints 5 and 7 take joint 6's (the small actuators)
    np.testing.assert_array_equal(kw["Ki"][seen], fit.ki[seen])
    np.testing.assert_array_equal(kw["Ki"][[4, 6]], fit.ki[5])
    np.testing.assert_array_equal(kw["Kv"][[4, 6]], fit.kv[5])
    _, _, source = servo_gains(fit, plant_kv, plant_ki)
    assert list(source) == ["measured"] * 4 + ["actuator", "measured", "actuator"]
    small = fit._replace(ki_std=np.where(np.arange(7) >= 4, 1e3, fit.ki_std))  # the small ones not seen
    kw = servo_kwargs(small, plant_kv, plant_ki)
    np.testing.assert_array_equal(kw["Ki"][4:], plant_ki[4:])  # no small actuator measured: the plant's
    np.testing.assert_array_equal(kw["Ki"][:4], fit.ki[:4])


def test_release_motion_is_the_servo_giving_back_its_deflection():
    tau_ext = np.array([3.0, 12.0, -2.0, 6.0, 0.5, 2.0, 0.1])
    np.testing.assert_allclose(servo_deflection(tau_ext, KI), tau_ext / KI)
    # independent: the held_joints simulation loaded to rest, then let go at t = 2 s
    t, q, _, _ = held_joints(lambda s: tau_ext * (s < 2.0), duration_s=3.0, noise_nm=0.0)
    k = int(2.0 * 1000)
    after = t[k:] - t[k]
    predicted = release_motion(tau_ext, KV, KI, INERTIA, after)
    measured = q[k:] - q[k]
    np.testing.assert_allclose(q[k - 1], tau_ext / KI, rtol=1e-3, err_msg="loaded to rest: tau / Ki")
    # the sampling puts the let-go within one 1 ms period: 1e-3 of the motion's scale
    np.testing.assert_allclose(measured, predicted, atol=2e-3 * np.abs(tau_ext / KI).max(), err_msg="release")
    np.testing.assert_allclose(predicted[-1], -tau_ext / KI, rtol=1e-3, err_msg="all of the deflection back")
    light = release_motion(tau_ext, KV * 0.05, KI, INERTIA, after)  # underdamped: it overshoots
    assert np.any(np.abs(light) > np.abs(tau_ext / KI) * 1.05)


def test_bad_stiffness_data_is_one_line():
    t, q, qd, tau = held_joints(pushes, duration_s=0.5)
    tau[7, 3] = np.nan
    with pytest.raises(ServoFitError, match="finite") as err:
        fit_stiffness(t, np.zeros_like(q), q, qd, tau, a_speed_fit())
    assert "\n" not in str(err.value)
    with pytest.raises(ServoFitError, match="need q and tau_load"):
        fit_stiffness(t, np.zeros_like(q), q[:, :6], qd, tau, a_speed_fit())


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

    twin = servo_model.servo_params(model, **servo_kwargs(fit, servo_model.KV, servo_model.KI))
    _, u2, qd2 = run(servo=twin, faults=FaultConfig(latency=feedback_latency(fit)))
    np.testing.assert_array_equal(u2, u)  # open-loop commands: the same steps
    _, twin_steps = step_curves(t, u2, qd2, 0.08, rate)
    assert np.abs(twin_steps - measured).max() < 0.05, np.abs(twin_steps - measured).max(0)
