"""The bring-up check (gen3jax.sessions.check, ``gen3jax check``) against the stand-in kortex_api.

The stand-in's arm is gen3jax's SimArm behind Kortex units; it can read its torques with the other
sign (``measured_sign``), apply commanded torques against the joint axes (``command_sign``), carry a
tool the check's model does not know (a SimArm built with a payload) and sensor offsets
(``sensor_bias``). Each case checks that the report says so.
"""

from __future__ import annotations

import datetime
import functools
import json

import numpy as np
import pytest

from gen3jax.model import Payload, gen3
from gen3jax.robot import kortex
from gen3jax.robot.kortex import KortexArm
from gen3jax.robot.sim_arm import SimArm
from gen3jax.sessions import check
from gen3jax.sim.sensors import SensorParams

IP = "192.168.1.10"


NO_DRIFT = SensorParams(offset_std=0.0)  # white noise only: the offsets are the ones a test sets


def device_of(standin, sim_model, **kw):
    """A stand-in Gen3 whose SimArm (``sim_model``, at home, nobody touching) advances 25 ms per read."""
    sim = SimArm(sim_model, q0="home", hand="none", seed=0, sensor=NO_DRIFT)
    return standin.Gen3Device(sim, feedback_period_ms=25, **kw)


def arm_of(device, model, mode="high_level"):
    return KortexArm(model, ip=device.ip, mode=mode, clock=device.clock)


def factory(device):
    """What run_check opens: KortexArm on the stand-in's clock."""
    return lambda model, ip, mode, **kw: KortexArm(model, ip=ip, mode=mode, clock=device.clock, **kw)


NO_WAIT = dict(sleep=lambda s: None)  # the stand-in's time advances with each read, not the wall clock


def test_report_at_rest_settles_the_sign_and_lists_the_limits(standin, model):
    device = device_of(standin, model)
    with arm_of(device, model) as arm:
        report = check.bringup_report(arm, model, **NO_WAIT)
    assert report["passed"] and report["problems"] == []
    t = report["torque"]
    assert t["sign"] == 1 and t["sign_joints"] == [2, 4]  # home: joints 2 and 4 carry > 2 N m of gravity
    assert t["residual_nm"]["-1"] > 10 * t["residual_nm"]["+1"]
    assert report["device"] == {"ip": IP, "firmware": "2.6.0", "serial": "STANDIN-0001",
                                "servoing_mode": "SINGLE_LEVEL_SERVOING", "speed_limits_source":
                                "ControlConfig (hard, soft)"}
    np.testing.assert_allclose(report["limits"]["command_speed_bounds_deg_s"], [79.2] * 4 + [69.3] * 3)
    assert report["limits"]["arm_speed_limits_deg_s"] == [80.0] * 4 + [70.0] * 3
    assert report["limits"]["limit_margin_deg"] == pytest.approx(2.0)
    assert not [e for e in device.events if e[0] == "SendJointSpeedsCommand" and any(v for _, v, _ in e[1])]


def test_a_reversed_torque_sign_fails_the_check(standin, model):
    device = device_of(standin, model)
    device.measured_sign = -1.0
    with arm_of(device, model) as arm:
        report = check.bringup_report(arm, model, **NO_WAIT)
    assert report["torque"]["sign"] == -1 and not report["passed"]
    assert "opposite sign" in report["problems"][0]


def test_an_undeclared_tool_is_flagged_and_weighed_when_moving(standin, model):
    device = device_of(standin, gen3(payload=Payload(mass=1.0)))  # the arm carries 1 kg; the model does not
    with arm_of(device, model) as arm:
        still = check.bringup_report(arm, model, **NO_WAIT)
        moved = check.bringup_report(arm, model, move=True, **NO_WAIT)
    assert still["torque"]["sign"] == 1 and not still["passed"]
    assert "undeclared tool or payload, or torque-sensor offsets" in still["problems"][0]
    # three poses: the fit tells the tool from offsets; 0.05 kg covers the servo's residual at rest
    assert moved["torque"]["tool_kg"] == pytest.approx(1.0, abs=0.05)
    assert "kg at the flange is not in the model" in moved["problems"][0] and len(moved["rest"]["poses_deg"]) == 3


def test_offsets_are_fitted_when_moving(standin, model):
    device = device_of(standin, model)
    bias = np.array([0.3, -0.8, 0.2, 0.6, -0.1, 0.4, 0.05])  # Kortex sign: the joint-axis offset is -bias
    device.sensor_bias[:] = bias
    with arm_of(device, model) as arm:
        report = check.bringup_report(arm, model, move=True, **NO_WAIT)
        back = arm.read().q
    t = report["torque"]
    assert t["sign"] == 1 and abs(t["tool_kg"]) < 0.05
    # each pose's mean of 40 samples of 0.2 N m noise is off by a few 0.01 N m, and the fitted tool mass
    # takes up some of it (here -0.03 kg, times G_1 of ~5 N m/kg on joint 2): 0.2 N m
    np.testing.assert_allclose(t["offsets_nm"], -bias, atol=0.2)
    assert len(t["offsets_se_nm"]) == 7 and t["tool_kg_se"] > 0
    np.testing.assert_allclose(back, np.deg2rad(report["rest"]["poses_deg"][0]), atol=3e-3)  # moved back


@pytest.mark.parametrize("mode, command_sign, passed", [
    ("low_level_velocity", 1.0, True),
    ("low_level_torque", 1.0, True),
    ("low_level_torque", -1.0, False),  # torque_joint acts against the joint axis: the arm falls
])
def test_low_level_mode_tests(standin, model, mode, command_sign, passed):
    device = device_of(standin, model)
    device.command_sign = command_sign
    result = check.mode_test(IP, model, mode, arm_factory=factory(device))
    assert result["passed"] is passed
    if passed:
        assert result["cycles"] == check.MODE_TEST_CYCLES and result["drift_deg"] < 0.2
    else:
        assert "commanded torque sign" in result["problem"] and result["cycles"] < check.MODE_TEST_CYCLES


def test_a_passed_check_is_recorded_and_required(standin, model, tmp_path, caplog):
    records = tmp_path / "checks.json"
    with pytest.raises(check.CheckRequiredError, match=f"gen3jax check --robot {IP}"):
        check.require_passed_check(IP, path=records)
    device = device_of(standin, model)
    report = check.run_check(IP, model, arm_factory=factory(device), record_path=records, **NO_WAIT)
    assert report["passed"] and report["record"] == str(records)
    record = check.require_passed_check(IP, path=records)
    assert record["serial"] == "STANDIN-0001" and record["torque_sign"] == 1
    with pytest.raises(check.CheckRequiredError, match="torque-mode test"):
        check.require_passed_check(IP, mode="low_level_torque", path=records)
    assert check.require_passed_check("10.0.0.9", override=True, path=records) is None
    assert "pushes with the hand" in caplog.text
    stored = json.loads(records.read_text())
    old = datetime.datetime.now(datetime.UTC) - datetime.timedelta(days=31)
    stored[IP]["passed_at"] = old.isoformat()
    records.write_text(json.dumps(stored))
    with pytest.raises(check.CheckRequiredError, match="older than 30 days"):
        check.require_passed_check(IP, path=records)


def test_a_session_must_declare_the_tool_the_check_passed_with(standin, model, tmp_path, monkeypatch, capsys):
    """The check passed with the bare arm declared (its stand-in carries no tool): a session declaring 0.8 kg
    is refused in one line before any arm is opened; within TOOL_TOL_KG (0.2 kg) it is not."""
    from gen3jax.cli import main
    from gen3jax.robot import kortex

    records = tmp_path / "checks.json"
    report = check.run_check(IP, model, arm_factory=factory(device_of(standin, model)), record_path=records,
                             **NO_WAIT)
    assert report["passed"] and report["payload"] == {"mass_kg": 0.0, "com_m": [0.0, 0.0, 0.0]}
    assert check.require_passed_check(IP, path=records, payload_kg=0.1)["payload_kg"] == 0.0
    with pytest.raises(check.CheckRequiredError, match="passed its check with a 0.00 kg tool declared, this session "
                                                       "declares 0.80 kg"):
        check.require_passed_check(IP, path=records, payload_kg=0.8)
    stored = json.loads(records.read_text())
    del stored[IP]["payload_kg"]  # a record from before tools were declared: the bare arm was checked
    records.write_text(json.dumps(stored))
    with pytest.raises(check.CheckRequiredError, match="passed its check with a 0.00 kg tool declared"):
        check.require_passed_check(IP, path=records, payload_kg=0.8)
    records.write_text(json.dumps({IP: {**stored[IP], "payload_kg": "heavy"}}))
    with pytest.raises(check.CheckRequiredError, match="no readable tool mass"):
        check.require_passed_check(IP, path=records, payload_kg=0.0)
    records.write_text(json.dumps({IP: {**stored[IP], "payload_kg": 0.0}}))

    def no_arm(*args, **kwargs):
        raise AssertionError("an arm was opened")

    monkeypatch.setenv(check.RECORD_ENV, str(records))
    monkeypatch.setattr(kortex, "KortexArm", no_arm)
    assert main(["drag", "--robot", IP, "--payload-kg", "0.8"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("gen3jax drag: the arm at") and "--payload-kg KG" in err[0]


def test_a_failed_check_is_not_recorded(standin, model, tmp_path):
    records = tmp_path / "checks.json"
    device = device_of(standin, model)
    device.measured_sign = -1.0
    report = check.run_check(IP, model, arm_factory=factory(device), record_path=records, **NO_WAIT)
    assert not report["passed"] and "record" not in report and not records.exists()


def test_the_check_command_prints_one_json_object(standin, model, tmp_path, monkeypatch, capsys):
    from gen3jax.cli import main

    monkeypatch.setenv(check.RECORD_ENV, str(tmp_path / "checks.json"))
    device = device_of(standin, model)
    monkeypatch.setattr(kortex, "KortexArm", functools.partial(KortexArm, clock=device.clock))  # the stand-in's time
    assert main(["check", "--robot", IP, "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["passed"] and report["torque"]["sign"] == 1 and (tmp_path / "checks.json").exists()
    assert main(["check", "--robot", IP]) == 0, capsys.readouterr()
    assert "PASSED" in capsys.readouterr().out
    assert main(["check", "--robot", IP, "--mode", "low_level_torque"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("gen3jax check: --mode needs --move")


@pytest.mark.parametrize("argv", [["drag", "--robot", "10.0.0.7"], ["track", "--robot", "10.0.0.7"],
                                  ["teach", "--robot", "10.0.0.7", "--out", "{tmp}/t.npz"]])
def test_real_arm_commands_refuse_an_unchecked_arm(argv, tmp_path, monkeypatch, capsys):
    """Without a passed check the command stops in one line (status 2) before any arm is opened;
    ``--skip-check`` goes past the refusal (the arm's constructor is reached)."""
    from gen3jax.cli import main
    from gen3jax.robot import kortex

    monkeypatch.setenv("GEN3JAX_CHECK_FILE", str(tmp_path / "checks.json"))

    def no_arm(*args, **kwargs):
        raise AssertionError("an arm was opened")

    monkeypatch.setattr(kortex, "KortexArm", no_arm)
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no passed bring-up check" in err[0] and err[0].startswith(f"gen3jax {argv[0]}: ")
    with pytest.raises(AssertionError, match="an arm was opened"):
        main([*argv, "--skip-check"])
