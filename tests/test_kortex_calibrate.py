"""``gen3jax calibrate --robot`` through Kinova's real kortex_api client on the wire-level stand-in (run with the
venv that has the real client; skipped without it, as tests/test_kortex.py's wire tests)."""

import functools
import json

import numpy as np
import pytest
from test_kortex import wire  # noqa: F401 (the fixture: the stand-in Gen3 behind real sockets)

from gen3jax.robot import kortex
from gen3jax.robot.kortex import KortexArm


@pytest.mark.slow  # about 25 s of motion paced by the wall clock at 40 Hz, then the fits
def test_real_client_calibrate_end_to_end(wire, model, tmp_path, monkeypatch, capsys):  # noqa: F811
    """The bare arm passes its check; then the arm behind the wire becomes the "unknown arm" (hidden truth) and
    ``gen3jax calibrate --robot`` runs its excitation and steps at 40 Hz through the real client, writes a file
    that reads back, its calibrated model predicts the held-out torques better than the URDF's, and the load hold
    (pushes on the arm behind the wire) gives the servo's stiffness."""
    from gen3jax.calibration.excitation import design_excitation
    from gen3jax.calibration.file import read_calibration
    from gen3jax.calibration.servo import stiffness_seen
    from gen3jax.cli import main
    from gen3jax.model import pose
    from gen3jax.robot.sim_arm import SimArm
    from gen3jax.sessions import check_record
    from gen3jax.sessions.calibrate import UNKNOWN_ARM, simulated_load, unknown_arm

    device, server = wire
    device.feedback_period_ms = 25  # one 40 Hz cycle a read: simulated time keeps pace with the loop
    monkeypatch.setenv(check_record.RECORD_ENV, str(tmp_path / "checks.json"))
    monkeypatch.setattr(kortex, "KortexArm", functools.partial(KortexArm, ports=server.ports, clock=device.clock))
    assert main(["check", "--robot", "127.0.0.1", "--json"]) == 0, capsys.readouterr()
    assert json.loads(capsys.readouterr().out)["passed"]
    truth, options = unknown_arm(model, seed=0)
    options.pop("faults")  # the feedback's delay is the wire's own here
    exc = design_excitation(model, period_s=4.0, seed=0)  # the command's own
    pushes = simulated_load(model, exc, 40.0, pose("home"))  # the person at the load hold
    device.sim = SimArm(truth, q0="home", hand="none", seed=0, pushes=pushes, **options)
    out = tmp_path / "cal.json"
    assert main(["calibrate", "--robot", "127.0.0.1", "--period", "4", "--json", "--out", str(out)]) == 0, \
        capsys.readouterr()
    report = json.loads(capsys.readouterr().out)
    cal = read_calibration(out)
    assert report["rate_hz"] == 40.0 and cal.arm["robot"] == "127.0.0.1"
    cal_rms = np.array(report["heldout_tau_rms_nm"]["calibrated"])
    urdf_rms = np.array(report["heldout_tau_rms_nm"]["urdf"])
    assert np.mean(cal_rms) < np.mean(urdf_rms), (cal_rms, urdf_rms)
    # the servo at 40 Hz: a 35 ms lag and a dead time of the latency and the link, seen through 25 ms samples
    np.testing.assert_allclose(np.median(cal.servo.lag_s), 0.035, rtol=0.25)
    # the stiffness from the load hold at 40 Hz, in the sensors' own units (times the fitted scale: the hold sees
    # the torque as the sensors read it; the scale is the dynamics fit's, 7-12 % off here after a 4 s excitation
    # through 25 ms samples, measured 2026-12-25): the loaded joints within 5 %
    seen = stiffness_seen(cal.servo)
    assert seen[[1, 3, 5]].all(), report["servo_stiffness"]
    np.testing.assert_allclose((cal.servo.ki * cal.dynamics.sensor_scale)[seen], np.asarray(UNKNOWN_ARM["Ki"])[seen],
                               rtol=0.05, err_msg="Ki x sensor scale")
    assert device.protocol_errors == []
