"""``gen3jax calibrate`` and ``--calibration FILE``: bad flags and files in one line, Ctrl-C writes nothing, and the
file the command writes is what the other commands read."""

import json
import os
import signal

import numpy as np
import pytest
from test_cli_options import MOVING, Reached, argv_of, spies, teach_file  # noqa: F401 (the spies' fixtures)

from gen3jax.cli import main


def one_line_error(capsys, argv, status=2, notes=0):
    """The one error line of ``gen3jax argv`` (after ``notes`` lines of progress)."""
    assert main(argv) == status
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 + notes, err
    return err[-1]


@pytest.mark.parametrize("argv, says", [
    (["calibrate", "--period", "2"], "--period: must be a number in [4, 60] s"),
    (["calibrate", "--out", "runs/x.txt"], "--out runs/x.txt: must be a .json file name"),
    (["calibrate", "--robot", "192.168.1.10", "--sim-truth", "nominal"], "--sim-truth: only for the simulated arm"),
    (["calibrate", "--sim-truth", "other"], "invalid choice"),
])
def test_bad_flags_are_one_line(capsys, argv, says):
    assert says in one_line_error(capsys, argv)


@pytest.mark.parametrize("command", ["calibrate", "identify"])
@pytest.mark.parametrize("flags, says", [
    (["--rate", "5000"], "--rate: must be a number in"),
    (["--kortex-mode", "low_level_torque"], "invalid choice: 'low_level_torque'"),
    (["--robot", "not an address"], "--robot"),
])
def test_the_measuring_commands_share_their_real_arm_flags(capsys, command, flags, says):
    """calibrate and identify declare --robot, --kortex-mode and --rate in one place (cli.common): a bad value
    is the same one line on both, before anything runs."""
    assert says in one_line_error(capsys, [command, *flags])


@pytest.mark.parametrize("command", [["demo"], ["drag"], ["track"], ["teach", "--out", "runs/t.npz"],
                                     ["check", "--robot", "192.168.1.10"], ["identify"], ["tune", "--quick"],
                                     ["recover"], ["bench", "feel", "--quick"]])
def test_a_missing_calibration_file_is_one_line_on_every_command(capsys, tmp_path, command):
    line = one_line_error(capsys, [*command, "--calibration", str(tmp_path / "none.json")])
    assert "--calibration" in line and "none.json" in line, line


def test_a_bad_calibration_file_names_every_bad_field_in_its_line(capsys, tmp_path):
    path = tmp_path / "cal.json"
    path.write_text(json.dumps({"format": "gen3jax.calibration", "format_version": 1, "gen3jax_version": "0.1.0",
                                "date": "yesterday", "arm": {}, "dynamics": {}, "servo": {"lag_s": [0.0] * 7},
                                "report": {}}))
    line = one_line_error(capsys, ["demo", "--calibration", str(path)])
    for field in ("date: must be an ISO 8601 time", "dynamics.mass: missing", "servo.lag_s: must lie in",
                  "servo.delay_s: missing"):
        assert field in line, line


def test_ctrl_c_mid_run_writes_nothing(capsys, tmp_path, monkeypatch, model):
    from gen3jax.calibration import excitation
    from gen3jax.cli import calibrate as cli_calibrate
    from gen3jax.model import pose

    rng = np.random.default_rng(0)
    small = excitation.Excitation(period_s=4.0, q_center=pose("home"), a=rng.uniform(-0.1, 0.1, (7, 2)),
                                  b=rng.uniform(-0.1, 0.1, (7, 2)), n_periods=1, fade_s=1.0)
    monkeypatch.setattr(excitation, "design_excitation", lambda *a, **k: small)

    def interrupting(label):
        def progress(fraction):
            if fraction > 0.3:
                os.kill(os.getpid(), signal.SIGINT)
        return progress

    monkeypatch.setattr(cli_calibrate, "progress_bar", interrupting)
    out = tmp_path / "cal.json"
    line = one_line_error(capsys, ["calibrate", "--out", str(out), "--rate", "100"], status=1, notes=1)
    assert "interrupted" in line and "nothing was fitted or written" in line, line
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow  # a designed excitation of 4 s, 15 s of simulated motion, the fits, then a demo on the twin
def test_calibrate_writes_the_file_the_twin_runs_on(capsys, tmp_path):
    out = tmp_path / "cal.json"
    assert main(["calibrate", "--period", "4", "--out", str(out), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["calibration_file"] == str(out) and out.with_suffix(".png").stat().st_size > 10_000
    assert len(report["heldout_tau_rms_nm"]["calibrated"]) == 7 and len(report["servo"]["lag_s"]) == 7
    assert main(["demo", "--calibration", str(out), "--duration", "2", "--json"]) == 0
    demo = json.loads(capsys.readouterr().out)
    assert demo.get("stop_reason") is None, demo


@pytest.mark.parametrize("command", MOVING)
def test_the_calibration_reaches_the_arm_and_the_controller(command, spies, teach_file,  # noqa: F811 (fixtures)
                                                             tmp_path, monkeypatch, model, jax_cache_kept):
    """--calibration FILE on the commands that run the simulated arm: the controller's model and the arm's carry the
    fitted inertials; the arm gets the fitted servo lag, latency, friction, armature and sensor offsets."""
    from test_calibration_file import a_calibration

    from gen3jax.calibration.file import write_calibration

    cal = a_calibration(model)
    path = tmp_path / "cal.json"
    write_calibration(path, cal)
    monkeypatch.chdir(tmp_path)
    argv = ["replay", str(teach_file)] if command == "replay" else argv_of(command, tmp_path)
    with pytest.raises(Reached):
        main([*argv, "--calibration", str(path), "--backend", "xla"])
    arm_model, arm_kwargs = spies["arm"]
    controller_model = spies["controller"][0]
    for m in (arm_model, controller_model):
        np.testing.assert_allclose(np.asarray(m.mass), cal.dynamics.mass, rtol=1e-12)
    assert float(arm_kwargs["servo"].tau_lag) == pytest.approx(0.035) and arm_kwargs["faults"].latency == 4
    np.testing.assert_allclose(arm_kwargs["damping"], cal.dynamics.viscous)
    np.testing.assert_allclose(arm_kwargs["armature"], cal.dynamics.armature)
    np.testing.assert_allclose(np.asarray(arm_kwargs["sensor"].offset0), cal.dynamics.sensor_offset)
