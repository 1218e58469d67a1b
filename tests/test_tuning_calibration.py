"""The calibrated twin in the MJX plant of ``gen3jax tune`` / ``recover`` (issue 24): a calibration's servo lag,
latency, armature, damping, dry friction and sensor offsets reach the plant, a longer fitted lag answers a push
later in the same scenario, the latency is the same as that much more feedback delay, and a calibration the
plant cannot take is one line.

The rollouts use test_mjx_rollout.py's config (600 periods, max_delay 3) and a calibration without viscous
friction, so the plant's structure is the nominal one and the compiled rollout is shared with that file (the
persistent cache); the latency check compiles one more rollout and is marked slow.
"""

import dataclasses
import math

import numpy as np
import pytest
from test_calibration_file import a_fit

from gen3jax.calibration.file import Calibration, write_calibration
from gen3jax.calibration.servo import ServoFit
from gen3jax.cli import main
from gen3jax.control.joint import default_gains
from gen3jax.model import gen3
from gen3jax.sim import mjx_rollout, scenarios
from gen3jax.sim.plant import ARMATURE

CFG = mjx_rollout.RolloutConfig(n_steps=600, max_delay=3)
PUSH = dataclasses.replace(scenarios.QUICK, hand_amplitude=(0.0, 0.0), push_force=(30.0, 30.0),
                           push_duration=(0.15, 0.15), push_onset=(0.1, 0.1), delay=(0, 0))
"""The hand holds still; one 30 N push of 150 ms at 0.1 s: the speed response is the push's alone."""


def a_calibration(model, *, lag_s=0.08, delay_s=0.0, viscous=0.0, coulomb=0.0, armature=ARMATURE, seed=0):
    """test_calibration_file's calibration (a seeded fit, sensor offsets of +-0.5 N m) with the given servo lag
    [s], dead time [s], friction [N m s/rad, N m] and armature [kg m^2] (scalars: every joint)."""
    fit = a_fit(model, seed)._replace(viscous=np.full(7, viscous), coulomb=np.full(7, coulomb),
                                      armature=np.broadcast_to(np.asarray(armature, float), (7,)).copy())
    servo = ServoFit(lag_s=np.full(7, lag_s), delay_s=np.full(7, delay_s), gain=np.ones(7),
                     rms_rad_s=np.full(7, 1e-3), amplitude_rad_s=np.full(7, 0.05))
    return Calibration(dynamics=fit, servo=servo, report={}, arm={"robot": "SimArm"},
                       date="2026-12-25T04:00:00+00:00", gen3jax_version="0.1.0")


@pytest.fixture(scope="module")
def model():
    return gen3()


def test_the_calibration_reaches_the_plant(model):
    """Read back from both plants: the fitted lag (the joints' median), latency (4 ms of dead time at 1 ms per
    period), armature and viscous damping in the MuJoCo model, the sensor offsets; the dry friction only in the
    evaluation plant (a constraint: the differentiable plant has none)."""
    lags = np.array([0.03, 0.05, 0.06, 0.07, 0.08, 0.09, 0.2])
    cal = a_calibration(model, delay_s=0.004, viscous=0.4, coulomb=0.2, armature=np.linspace(0.05, 0.2, 7))
    cal = cal._replace(servo=cal.servo._replace(lag_s=lags))
    nominal = mjx_rollout.make_plant(model)
    for limits in (False, True):
        plant = mjx_rollout.make_plant(model, calibration=cal, limits=limits)
        assert float(plant.servo.tau_lag) == pytest.approx(0.07, abs=1e-12), "the lag is not the fitted median"
        assert plant.latency == 4, f"latency {plant.latency}, not the 4 ms dead time"
        np.testing.assert_allclose(np.asarray(plant.armature), np.linspace(0.05, 0.2, 7), rtol=1e-12,
                                   err_msg="armature")
        np.testing.assert_allclose(np.asarray(plant.mjx_model.dof_armature), np.linspace(0.05, 0.2, 7), rtol=1e-12)
        np.testing.assert_allclose(np.asarray(plant.mjx_model.dof_damping), 0.4, rtol=1e-12, err_msg="damping")
        np.testing.assert_allclose(np.asarray(plant.mjx_model.dof_frictionloss), 0.2 if limits else 0.0,
                                   err_msg=f"frictionloss, limits={limits}")
        np.testing.assert_allclose(np.asarray(plant.sensor_offset), cal.dynamics.sensor_offset, rtol=1e-12)
        for field in ("Kv", "Ki"):  # the gains stay the model's
            np.testing.assert_array_equal(np.asarray(getattr(plant.servo, field)),
                                          np.asarray(getattr(nominal.servo, field)), err_msg=field)
    assert nominal.latency == 0 and float(nominal.servo.tau_lag) != pytest.approx(0.07)
    np.testing.assert_array_equal(np.asarray(nominal.sensor_offset), np.zeros(7))


def rise_time_s(qd, onset_s, dt=1e-3):
    """Time from the push onset until the largest joint speed first reaches half its peak [s] (qd: (T, 7))."""
    speed = np.abs(np.asarray(qd))
    j = int(np.argmax(speed.max(axis=0)))
    k0 = int(round(onset_s / dt))
    return (int(np.argmax(speed[k0:, j] >= 0.5 * speed[k0:, j].max())) + 1) * dt


def test_a_longer_fitted_lag_answers_a_push_later(model):
    """Same scenarios (hand still, a 30 N push), the nominal plant (lag 25 ms) against a calibrated one of lag
    80 ms: the joint speed reaches half its peak later in every scenario. The law's command answers the
    push's force at once; the servo's speed follows it through the lag, a first order whose half-rise time is
    tau ln 2, so the 55 ms more lag gives ~38 ms later (less where the law's own dynamics share the rise); at
    least a third of it is asked, a margin no nominal-vs-nominal difference (exactly 0) comes near. Measured
    (seed 7): half-rise 85, 156, 216 ms nominal, 105, 201, 292 ms calibrated: 20, 45, 76 ms later."""
    gains = default_gains(model)
    scn = scenarios.sample(PUSH, 3, 7, model)
    nominal = mjx_rollout.make_plant(model)
    calibrated = mjx_rollout.make_plant(model, calibration=a_calibration(model, lag_s=0.08))
    _, rec_n = mjx_rollout.simulate(nominal, CFG, gains, scn)
    _, rec_c = mjx_rollout.simulate(calibrated, CFG, gains, scn)
    expected = (0.08 - float(nominal.servo.tau_lag)) * math.log(2)
    for i in range(scn.n):
        t_n = rise_time_s(rec_n.qd[i], 0.1)
        t_c = rise_time_s(rec_c.qd[i], 0.1)
        assert np.isfinite(np.asarray(rec_c.qd[i])).all() and np.abs(np.asarray(rec_c.qd[i])).max() > 0.01
        assert t_c - t_n >= expected / 3, (f"scenario {i}: half-rise {t_c * 1e3:.0f} ms calibrated vs "
                                           f"{t_n * 1e3:.0f} ms nominal, expected ~{expected * 1e3:.0f} ms later")


@pytest.mark.slow
def test_the_latency_is_that_much_more_feedback_delay(model):
    """A calibration of 3 ms dead time on scenarios without delay is, period for period, the nominal plant on
    the same scenarios with a 3 ms delay (the same ring buffer, the same history): equal to rounding (1e-12;
    the two differ only by the sensor offsets, here zero)."""
    gains = default_gains(model)
    cal = a_calibration(model, lag_s=0.025, delay_s=0.003)
    cal = cal._replace(dynamics=cal.dynamics._replace(sensor_offset=np.zeros(7)))
    plant = mjx_rollout.make_plant(model, calibration=cal)
    plant_nominal = dataclasses.replace(plant, latency=0)
    assert plant.latency == 3
    scn = scenarios.sample(PUSH, 2, 3, model)
    _, rec_cal = mjx_rollout.simulate(plant, dataclasses.replace(CFG, max_delay=0), gains, scn)
    _, rec_ref = mjx_rollout.simulate(plant_nominal, CFG, gains, scn._replace(delay=np.full(scn.n, 3)))
    for field in ("q", "qd", "cmd"):
        np.testing.assert_allclose(np.asarray(getattr(rec_cal, field)), np.asarray(getattr(rec_ref, field)),
                                   rtol=0, atol=1e-12, err_msg=field)
    _, rec_0 = mjx_rollout.simulate(plant_nominal, CFG, gains, scn)
    assert np.abs(np.asarray(rec_0.cmd) - np.asarray(rec_cal.cmd)).max() > 1e-4  # the delay changes the run


def test_a_calibration_the_plant_cannot_take_is_one_line(model, tmp_path, capsys):
    """A 60 ms feedback dead time (the file allows 0.5 s) is refused by the MJX plant, in one line, before any
    tuning or study: by the library and by ``gen3jax tune`` / ``recover``."""
    cal = a_calibration(model, delay_s=0.06)
    with pytest.raises(mjx_rollout.PlantCalibrationError, match="latency 60 ms") as err:
        mjx_rollout.make_plant(model, calibration=cal)
    assert "\n" not in str(err.value)
    path = tmp_path / "cal.json"
    write_calibration(path, cal)
    for argv in (["tune", "--quick", "--out", str(tmp_path / "run")], ["recover", "--n", "1"]):
        assert main([*argv, "--calibration", str(path)]) == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and "--calibration" in lines[0] and "exceeds the MJX plant's 20 ms" in lines[0], lines
    assert not (tmp_path / "run").exists(), "tune wrote its folder for a calibration it refused"


def test_the_cpu_check_runs_the_same_twin(model):
    """The CPU spot check (``cpu_rollout`` with the calibration: the SimArm of ``robot.sim_arm.twin_options``)
    and the MJX plant of the same calibration (lag 80 ms, armature 0.15 kg m^2, sensor offsets, no friction, the
    rollout's own 3 ms delay) give the same trajectories to 1e-9, as test_mjx_rollout's nominal parity: float64
    rounding through 600 closed-loop periods (measured ~1e-13 N on gen3jax calibrate's twin)."""
    from gen3jax.control.step import make_step
    from gen3jax.tuning.evaluate import cpu_rollout

    gains = default_gains(model)
    cal = a_calibration(model, lag_s=0.08, armature=0.15)
    scn = scenarios.sample(scenarios.QUICK, 3, 7, model)
    _, rec = mjx_rollout.simulate(mjx_rollout.make_plant(model, calibration=cal), CFG, gains, scn)
    step = make_step(model, CFG.controller)
    for i in (1,):  # a 3 ms delay (one scenario: the CPU loop is the cost here)
        ref = cpu_rollout(model, CFG, gains, scn, i, step=step, calibration=cal)
        for field in ("q", "qd", "W_F", "cmd"):
            np.testing.assert_allclose(np.asarray(getattr(rec, field)[i]), getattr(ref, field), rtol=0, atol=1e-9,
                                       err_msg=f"scenario {i}: {field}")
