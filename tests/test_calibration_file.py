"""The calibration file (gen3jax.calibration.file): written and read back exactly, every bad field named on a line
of its own, the calibrated model and the twin's options taken from it."""

import json

import numpy as np
import pytest

from gen3jax.calibration.file import (
    Calibration,
    CalibrationFileError,
    calibrated_model,
    read_calibration,
    twin_options,
    write_calibration,
)
from gen3jax.calibration.servo import ServoFit


def a_fit(model, seed=0):
    """A DynamicsFit with every field filled: the URDF's inertials scaled by a seeded +-10 %, friction, offsets."""
    from gen3jax.calibration.fit import DynamicsFit

    rng = np.random.default_rng(seed)
    values = {
        "mass": np.asarray(model.mass) * (1 + rng.uniform(-0.1, 0.1, 7)),
        "L_c": np.asarray(model.L_c) + rng.uniform(-0.01, 0.01, (7, 3)),
        "L_I": np.asarray(model.L_I) * (1 + rng.uniform(-0.1, 0.1, (7, 1, 1))),
        "viscous": rng.uniform(0, 1, 7), "coulomb": rng.uniform(0, 0.5, 7), "armature": np.full(7, 0.1),
        "sensor_offset": rng.uniform(-0.5, 0.5, 7), "sensor_scale": rng.uniform(0.98, 1.02, 7),
        "residual_rms": np.full(7, 0.2), "unidentified": ("link_1.m: not seen at all", "scale_1 + link_2.m"),
    }
    out = {}
    for field in DynamicsFit._fields:
        base = field.removesuffix("_std")
        if field in values:
            out[field] = values[field]
        elif field.endswith("_std") and base in values:
            out[field] = np.abs(values[base]) * 0.01
        elif field in DynamicsFit._field_defaults:
            out[field] = DynamicsFit._field_defaults[field]
        else:  # an array this test does not know the meaning of: any shape is kept as it is
            out[field] = rng.normal(size=(5, 3))
    return DynamicsFit(**out)


STIFFNESS = {"kv": np.array([48.0, 51.0, 55.0, 50.0, 4.6, 5.3, 5.4]),
             "ki": np.array([585.0, 607.0, 630.0, 603.0, 65.0, 62.0, 70.0]),
             "kv_std": np.array([1.8, 0.1, 5.7, 0.1, 1.0, 0.1, 0.7]),
             "ki_std": np.array([9.0, 0.5, 40.0, 0.4, 3.9, 0.4, 3.3]),
             "load_nm": np.array([1.2, 25.0, 0.6, 12.3, 0.3, 3.5, 0.35])}
"""A measured stiffness (calibrate's on the simulated unknown arm, rounded; joint 3's standard error raised past 5 %):
joints 1, 2, 4 and 6 seen."""


def a_calibration(model, stiffness=True):
    servo = ServoFit(lag_s=np.full(7, 0.035), delay_s=np.full(7, 0.004), gain=np.full(7, 0.99),
                     rms_rad_s=np.full(7, 1e-3), amplitude_rad_s=np.full(7, 0.05),
                     **(STIFFNESS if stiffness else {}))
    return Calibration(dynamics=a_fit(model), servo=servo, report={"heldout_tau_rms_nm": {"urdf": [0.5] * 7}},
                       arm={"robot": "SimArm", "serial": None}, date="2026-12-25T03:00:00+00:00",
                       gen3jax_version="0.1.0")


def test_written_and_read_back_exactly(model, tmp_path):
    cal = a_calibration(model)
    path = tmp_path / "cal.json"
    write_calibration(path, cal)
    back = read_calibration(path)
    for field in cal.dynamics._fields:
        a, b = getattr(cal.dynamics, field), getattr(back.dynamics, field)
        if isinstance(a, tuple | str | bool | int | float):
            assert a == b, field
        else:
            np.testing.assert_array_equal(np.asarray(b), np.asarray(a), err_msg=field)
    for field in cal.servo._fields:
        np.testing.assert_array_equal(getattr(back.servo, field), getattr(cal.servo, field), err_msg=field)
    assert (back.report, back.arm, back.date, back.format_version) == (cal.report, cal.arm, cal.date, 2)


def test_a_version_1_file_is_read_without_stiffness_and_the_twin_keeps_the_plant_gains(model, tmp_path):
    path = tmp_path / "cal.json"
    write_calibration(path, a_calibration(model, stiffness=False)._replace(format_version=1))
    doc = json.loads(path.read_text())
    assert doc["format_version"] == 1 and "ki" not in doc["servo"]
    back = read_calibration(path)
    assert back.format_version == 1 and back.servo.ki is None
    twin = twin_options(back, 60.0, 900.0)
    np.testing.assert_array_equal(twin.servo["Ki"], np.full(7, 900.0))
    doc["servo"]["ki"] = [600.0] * 7  # a stiffness in a version 1 file: no such field there
    path.write_text(json.dumps(doc))
    with pytest.raises(CalibrationFileError, match="servo: unknown field ki .format_version 1 has no servo stiffness"):
        read_calibration(path)


def test_the_stiffness_fields_go_together(model, tmp_path):
    path = tmp_path / "cal.json"
    write_calibration(path, a_calibration(model))
    doc = json.loads(path.read_text())
    del doc["servo"]["ki_std"]
    path.write_text(json.dumps(doc))
    with pytest.raises(CalibrationFileError, match="go together") as err:
        read_calibration(path)
    assert len(str(err.value).splitlines()) == 1, str(err.value)


def test_calibrated_model_and_twin_options(model):
    from gen3jax import dynamics
    from gen3jax.model import pose
    from gen3jax.robot.sim_arm import SimArm
    from gen3jax.robot.sim_arm import twin_options as sim_twin

    cal = a_calibration(model)
    arm_model = calibrated_model(model, cal)
    np.testing.assert_allclose(np.asarray(arm_model.mass), cal.dynamics.mass, rtol=1e-12)
    assert not np.allclose(dynamics.gravity(arm_model, pose("retract")), dynamics.gravity(model, pose("retract")))
    twin = twin_options(cal, 60.0, 900.0)
    # seen (load >= 0.5 N m, std within 5 %): joints 1, 2, 4, 6; joint 3 takes the median of 1, 2, 4 (its actuator
    # size's), joints 5 and 7 joint 6's
    ki = np.where([True, True, False, True, False, True, False], STIFFNESS["ki"], [0, 0, 603.0, 0, 62.0, 0, 62.0])
    assert twin.servo["tau_lag"] == 0.035 and twin.latency == 4
    np.testing.assert_array_equal(twin.servo["Ki"], ki)
    np.testing.assert_array_equal(twin.damping, cal.dynamics.viscous)
    np.testing.assert_array_equal(twin.frictionloss, cal.dynamics.coulomb)
    options = sim_twin(cal, arm_model, hand="none")
    arm = SimArm(arm_model, **options)
    assert float(arm.params.servo.tau_lag) == pytest.approx(0.035) and arm.faults.latency == 4
    from gen3jax.sim import servo as servo_model

    np.testing.assert_allclose(np.asarray(arm.params.servo.Ki), ki)
    from gen3jax.sim.mjx_rollout import plant_options

    np.testing.assert_allclose(np.asarray(plant_options(cal, arm_model)["servo"].Ki), ki)
    assert not np.allclose(ki, servo_model.KI)
    np.testing.assert_allclose(arm.mj_model.dof_frictionloss, cal.dynamics.coulomb)
    np.testing.assert_allclose(arm.mj_model.dof_damping, cal.dynamics.viscous)
    np.testing.assert_allclose(np.asarray(arm.params.sensor.offset0), cal.dynamics.sensor_offset)


def broken(doc, case):
    d, s = doc["dynamics"], doc["servo"]
    if case == "mass":
        d["mass"][2] = -1.0
    elif case == "shape":
        d["L_c"] = d["L_c"][:6]
    elif case == "inertia":
        d["L_I"][1] = [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]]
    elif case == "triangle":  # positive definite, yet no body has it (1 + 1 < 3)
        d["L_I"][4] = [[0.01, 0.0, 0.0], [0.0, 0.01, 0.0], [0.0, 0.0, 0.03]]
    elif case == "scale":
        d["sensor_scale"][0] = 5.0
    elif case == "lag":
        s["lag_s"][3] = 7.0
    elif case == "missing":
        del s["delay_s"]
    elif case == "string":
        d["viscous"] = "fast"
    elif case == "unknown":
        doc["colour"] = "blue"
    return doc


@pytest.mark.parametrize("case, names", [
    ("mass", "dynamics.mass"), ("shape", "dynamics.L_c"), ("inertia", "dynamics.L_I[1]"),
    ("triangle", "dynamics.L_I[4]: link inertia [kg m^2] violates the triangle inequality"),
    ("scale", "dynamics.sensor_scale"), ("lag", "servo.lag_s"), ("missing", "servo.delay_s: missing"),
    ("string", "dynamics.viscous"), ("unknown", "unknown field colour"),
])
def test_a_bad_field_is_named(model, tmp_path, case, names):
    path = tmp_path / "cal.json"
    write_calibration(path, a_calibration(model))
    path.write_text(json.dumps(broken(json.loads(path.read_text()), case)))
    with pytest.raises(CalibrationFileError) as err:
        read_calibration(path)
    lines = str(err.value).splitlines()
    assert len(lines) == 1 and names in lines[0] and str(path) in lines[0], lines


def test_every_bad_field_gets_its_line(model, tmp_path):
    path = tmp_path / "cal.json"
    write_calibration(path, a_calibration(model))
    doc = json.loads(path.read_text())
    for case in ("mass", "lag", "scale"):
        doc = broken(doc, case)
    path.write_text(json.dumps(doc))
    with pytest.raises(CalibrationFileError) as err:
        read_calibration(path)
    assert len(str(err.value).splitlines()) == 3, str(err.value)


@pytest.mark.parametrize("text, match", [
    ('{"format": "gen3jax.tool"}', "not a gen3jax.calibration file"),
    ('{"format": "gen3jax.calibration", "format_version": 3}', "format_version 3; this gen3jax reads 1, 2"),
    ('{"format": "gen3jax.calibration", "format_version": true}', "format_version True"),
    ('{"format": "gen3jax.calibration", "format_version": 1, "x": NaN}', "NaN"),
    ("[1, 2", "calibration file"),
])
def test_not_a_calibration_file(tmp_path, text, match):
    path = tmp_path / "cal.json"
    path.write_text(text)
    with pytest.raises(ValueError, match=match):
        read_calibration(path)
    with pytest.raises(FileNotFoundError):
        read_calibration(tmp_path / "none.json")


def test_a_calibration_that_could_not_be_read_is_not_written(model, tmp_path):
    cal = a_calibration(model)
    scale = cal.dynamics.sensor_scale.copy()
    scale[4] = 0.05  # a sensor that reads a twentieth of its torque: no plausible arm
    path = tmp_path / "cal.json"
    with pytest.raises(CalibrationFileError, match=r"calibration: dynamics.sensor_scale: must lie in \[0.5, 2\]"):
        write_calibration(path, cal._replace(dynamics=cal.dynamics._replace(sensor_scale=scale)))
    assert not path.exists()
