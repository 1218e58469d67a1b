"""The calibration session (gen3jax.sessions.calibrate): its plan, a stop at any time, a refused excitation, and
the whole run on a simulated arm whose hidden truth differs from the URDF."""

import os
import signal

import numpy as np
import pytest

from gen3jax.sessions.calibrate import (
    LOAD_OFFSET,
    LOAD_S,
    CalibrationStopped,
    calibrate,
    plan,
    simulated_load,
    table_controller,
    unknown_arm,
)


def small_excitation(model, period_s=4.0):
    """A hand-made excitation about Home (no design: fast), 0.1-0.2 rad of motion per joint."""
    from gen3jax.calibration.excitation import Excitation
    from gen3jax.model import pose

    rng = np.random.default_rng(0)
    return Excitation(period_s=period_s, q_center=pose("home"), a=rng.uniform(-0.1, 0.1, (7, 2)),
                      b=rng.uniform(-0.1, 0.1, (7, 2)), n_periods=1, fade_s=1.0)


def test_plan_starts_where_the_arm_stands_and_ends_at_rest_within_the_limits(model):
    from gen3jax.model import pose

    exc = small_excitation(model)
    q_start = pose("home") + 0.3
    p = plan(model, exc, q_start, 100.0)
    np.testing.assert_allclose(p.q_ref[0], q_start, atol=1e-12, err_msg="starts where the arm stands")
    np.testing.assert_allclose(p.qd_ref[[0, -1]], 0.0, atol=1e-12, err_msg="starts and ends at rest")
    assert set(np.unique(p.segment)) == {-1, 0, 1, 2, 3, 4}
    assert np.all(np.abs(p.qd_ref) <= 0.6 * np.asarray(model.qd_max)), "under the controller's speed bound"
    move = p.qd_ref[p.segment == 0]
    assert np.abs(move).max() <= 0.35 + 1e-9, "the move to the start is slow"
    fit, held = p.q_ref[p.segment == 1], p.q_ref[p.segment == 2]
    np.testing.assert_allclose(held, fit[::-1], atol=1e-12, err_msg="the held-out motion is the fit's, backwards")
    servo = (p.segment == 3) | (p.segment == 4)
    assert np.all(p.kp[servo] == 0.0) and np.all(p.kp[~servo] > 0.0), "the speed steps and the hold: no feedback"
    hold = p.segment == 4
    assert np.flatnonzero(hold)[0] == p.load_start and hold.sum() == round(LOAD_S * 100.0)
    assert np.all(p.qd_ref[hold] == 0.0) and np.ptp(p.q_ref[hold], axis=0).max() == 0.0, "a still hold"


def test_the_simulated_load_falls_inside_the_hold(model):
    from gen3jax.model import pose

    exc = small_excitation(model)
    p = plan(model, exc, pose("home"), 100.0)
    push = simulated_load(model, exc, 100.0, pose("home"))
    rows = np.round(np.stack([push.onset_s, push.onset_s + push.duration_s], axis=1) * 100.0).astype(int)
    assert np.all(p.segment[rows.ravel()] == 4), "every push starts and ends inside the hold"
    np.testing.assert_allclose(np.linalg.norm(push.W_u, axis=1), 1.0)
    assert np.all(push.link == 6) and np.all(push.force_n > 0)
    # every joint but the 7th feels one of them at the hold's pose, 2 N m at least: J^T F at the bracelet's CoM, the
    # Jacobian by finite differences of the CoM positions (independent of the pushes' own choice)
    from gen3jax import kinematics

    q = p.q_ref[p.load_start]
    h = 1e-6
    J = np.stack([(np.asarray(kinematics.com_positions(model, q + h * e))[6]
                   - np.asarray(kinematics.com_positions(model, q - h * e))[6]) / (2 * h) for e in np.eye(7)], axis=1)
    tau = np.abs(J.T @ (push.force_n[:, None] * push.W_u).T).max(axis=1)
    assert np.all(tau[:6] > 2.0), tau
    np.testing.assert_allclose(q, exc.q_center + np.asarray(LOAD_OFFSET), atol=1e-12, err_msg="the hold's pose")


def test_the_controller_follows_the_plan_and_commands_zero_on_a_bad_sample(model):
    from gen3jax.model import pose
    from gen3jax.types import Feedback

    p = plan(model, small_excitation(model), pose("home"), 100.0)
    c = table_controller(model, p, 100.0)
    fb = Feedback(10.0, p.q_ref[0], np.zeros(7), np.zeros(7), 0)
    state = c.init(None, fb)
    k = 250
    q = p.q_ref[k] + 0.01
    _, v = c.step(None, state, fb._replace(t=10.0 + k / 100.0, q=q))
    np.testing.assert_allclose(v, np.clip(p.qd_ref[k] - 4.0 * 0.01, -0.6 * np.asarray(model.qd_max), None),
                               atol=1e-12)
    _, v = c.step(None, state, fb._replace(t=10.5, q=np.full(7, np.nan)))
    assert np.all(v == 0.0)
    _, v = c.step(None, state, fb._replace(t=10.0 + len(p.kp) / 100.0 + 1.0))
    assert np.all(v == 0.0), "after the last row"


def test_ctrl_c_mid_run_stops_the_arm_and_fits_nothing(model):
    from gen3jax.robot.sim_arm import SimArm

    arm = SimArm(model, hand="none")
    seen = []

    def progress(fraction):
        seen.append(fraction)
        if fraction > 0.3 and len(seen) < 100:
            os.kill(os.getpid(), signal.SIGINT)
            seen.extend([0.0] * 100)

    with pytest.raises(CalibrationStopped, match="interrupted") as err:
        calibrate(arm, model, excitation=small_excitation(model), rate_hz=100.0, progress=progress)
    assert "nothing was fitted or written" in str(err.value) and "\n" not in str(err.value)
    assert np.all(arm.held_command == 0.0) and not arm.torque_mode, "the arm was stopped"
    assert 0.3 < seen[0 if len(seen) == 1 else -101] < 0.6


def test_an_excitation_beyond_the_limits_is_refused_before_anything_moves(model):
    from gen3jax.robot.sim_arm import SimArm
    from gen3jax.types import Gen3jaxError

    exc = small_excitation(model)
    exc = exc._replace(a=exc.a * 40.0)  # several rad/s
    arm = SimArm(model, hand="none")
    with pytest.raises(Gen3jaxError, match="joint"):
        calibrate(arm, model, excitation=exc, rate_hz=100.0)
    assert arm.sim_time == 0.0


@pytest.mark.slow  # a designed excitation, 48 s of simulated motion at 1 kHz and the fits: 2-5 min here
def test_an_unknown_arm_is_calibrated(model):
    """The SimArm's truth (sessions.calibrate.UNKNOWN_ARM): masses and inertias +-20 %, CoMs 1 cm, viscous friction,
    30 % more armature, sensor offsets, a 35 ms servo lag and 3 ms latency. The calibrated model predicts the truth's
    gravity within 2 % (the identifiable part: every link's mass moment seen through the poses), the held-out
    torques at the sensors' noise, and the fitted servo's step response the measured one within 5 %."""
    from gen3jax import dynamics
    from gen3jax.calibration.excitation import design_excitation
    from gen3jax.calibration.file import calibrated_model
    from gen3jax.calibration.fit import estimate_acceleration, predict_torque
    from gen3jax.model import pose
    from gen3jax.robot.sim_arm import SimArm
    from gen3jax.sessions.calibrate import UNKNOWN_ARM, rms, urdf_torque

    truth, options = unknown_arm(model, seed=0)
    exc = design_excitation(model, period_s=12.0, seed=0)
    arm = SimArm(truth, hand="none", seed=1, pushes=simulated_load(model, exc, 1000.0, pose("home")), **options)
    cal, result = calibrate(arm, model, excitation=exc, rate_hz=1000.0)
    rng = np.random.default_rng(5)
    qs = rng.uniform(np.maximum(model.q_lower, -2.0), np.minimum(model.q_upper, 2.0), (50, 7))
    g_true = np.array([dynamics.gravity(truth, q) for q in qs])
    # what the sensors read at rest, offsets off: the fit's gravity times its sensor scale (their common scale is
    # not seen by torques alone, only their product)
    zero = np.zeros_like(qs)
    g_fit = predict_torque(model, cal.dynamics, qs, zero, zero) - cal.dynamics.sensor_offset
    g_urdf = np.array([dynamics.gravity(model, q) for q in qs])
    fitted = calibrated_model(model, cal)
    assert np.isfinite(np.asarray(dynamics.gravity(fitted, qs[0]))).all()
    rel = np.linalg.norm(g_fit - g_true) / np.linalg.norm(g_true)
    rel_urdf = np.linalg.norm(g_urdf - g_true) / np.linalg.norm(g_true)
    assert rel < 0.02 < rel_urdf, (rel, rel_urdf)
    r = cal.report
    # the noise level: the truth's own inverse dynamics against the same held-out samples, with the constant offsets
    # that fit the fitted rows best (white noise 0.2 N m, the offsets' wander between the two, the accelerations'
    # estimate): what the best model with constant offsets would do
    a = result.log.arrays
    seg = plan(model, exc, a["q"][0], 1000.0).segment[:len(a["t"])]
    qdd = estimate_acceleration(a["t"], a["qd"])
    resid = {k: a["tau"][seg == k] - urdf_torque(truth, a["q"][seg == k], a["qd"][seg == k], qdd[seg == k])
             for k in (1, 2)}
    floor = rms(resid[2] - resid[1].mean(axis=0))
    cal_rms, urdf_rms = np.array(r["heldout_tau_rms_nm"]["calibrated"]), np.array(r["heldout_tau_rms_nm"]["urdf"])
    print("held-out torque RMS [N m]: calibrated", cal_rms.round(3), "noise level", floor.round(3), "URDF",
          urdf_rms.round(3))
    assert np.all(cal_rms < 1.1 * floor + 0.02), (cal_rms, floor)
    assert np.mean(cal_rms) < np.mean(urdf_rms), (cal_rms, urdf_rms)  # where the URDF's is at the floor, no better
    # the servo: its lag and the step response within 5 % on every joint
    print("servo lag [s]", cal.servo.lag_s.round(4), "dead time [s]", cal.servo.delay_s, "step error",
          r["step_response_error_relative"], "gravity", rel, rel_urdf)
    np.testing.assert_allclose(np.median(cal.servo.lag_s), 0.035, rtol=0.1)
    measured, predicted = (np.array(r["servo_step"][k]) for k in ("measured", "predicted"))
    assert np.abs(measured - predicted).max() < 0.05, np.abs(measured - predicted).max(axis=0)
    # the offsets, against their true mean over the fitted rows (they wander by 0.1 N m: offset0 is long gone)
    print("offsets: fitted", cal.dynamics.sensor_offset.round(3), "true", resid[1].mean(axis=0).round(3))
    np.testing.assert_allclose(cal.dynamics.sensor_offset, resid[1].mean(axis=0), atol=0.1)
    # the servo's stiffness under the hold's pushes: the loaded joints seen, within 5 % of the truth (the sensor
    # scale's own error included), and the spring-back at each let-go as predicted
    from gen3jax.calibration.servo import stiffness_seen

    seen = stiffness_seen(cal.servo)
    st = r["servo_stiffness"]
    print("Ki", np.round(cal.servo.ki, 1), "+-", np.round(cal.servo.ki_std, 1), "seen", seen, "truth",
          UNKNOWN_ARM["Ki"])
    assert seen[[1, 3, 5]].all(), st  # the loads there: 3-25 N m
    np.testing.assert_allclose(cal.servo.ki[seen], np.asarray(UNKNOWN_ARM["Ki"])[seen], rtol=0.05, err_msg="Ki")
    np.testing.assert_allclose(cal.servo.kv[seen], np.asarray(UNKNOWN_ARM["Kv"])[seen], rtol=0.2, err_msg="Kv")
    sb = r["spring_back"]
    measured, predicted = np.array(sb["measured_rad"]), np.array(sb["predicted_rad"])
    print("spring-back [mrad] measured", np.round(1e3 * measured, 2), "predicted", np.round(1e3 * predicted, 2))
    assert measured.shape == (2, 7), measured.shape  # both let-goes found
    # 5 %, or the load's own noise: 50 ms averages of 0.2 N m white noise before and after, 3 sigma, through the
    # wrist's 60 N m/rad (1.4 mrad)
    np.testing.assert_allclose(measured[:, seen], predicted[:, seen], rtol=0.05, atol=1.5e-3)
