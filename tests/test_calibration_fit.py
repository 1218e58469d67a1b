"""The dynamics fit on a hidden truth: inertias +-20 %, friction, armature, sensor offsets and scales, torques from
MuJoCo's inverse dynamics (an independent implementation) with the sensor noise of gen3jax.sim.sensors (0.2 N m)."""

import mujoco
import numpy as np
import pytest

from gen3jax.calibration import excitation, fit
from gen3jax.calibration import regressor as regressor_model
from gen3jax.model import Payload, gen3, to_mjmodel
from gen3jax.sim.sensors import NOISE_STD

TOOL = Payload(0.5, (0.0, 0.0, 0.05))
DT = 0.01  # [s] the log's sample period in these tests (the arm logs at 1 kHz; the fit thins the data anyway)


def hidden_truth(urdf, seed=1):
    """A truth model and drive/sensor parameters unlike the URDF's, seeded."""
    rng = np.random.default_rng(seed)
    truth = urdf.replace(mass=urdf.mass * rng.uniform(0.8, 1.2, 7), L_c=urdf.L_c * rng.uniform(0.8, 1.2, (7, 3)),
                         L_I=urdf.L_I * rng.uniform(0.8, 1.2, (7, 1, 1)))
    drive = dict(armature=rng.uniform(0.05, 0.15, 7), viscous=rng.uniform(0.1, 1.0, 7),
                 coulomb=rng.uniform(0.2, 1.0, 7))
    sensor = dict(offset=rng.uniform(-0.5, 0.5, 7), scale=rng.uniform(0.97, 1.03, 7))
    return truth, drive, sensor


def measured(truth, drive, sensor, exc, seed, motor_side=True):
    """(t, q, qd, qdd, tau) of a run of ``exc``: MuJoCo's mj_inverse of the truth with its armature and damping, the
    Coulomb term added (MuJoCo's frictionloss is a constraint, not a smooth sign), scaled, offset, noisy. motor_side
    False: the link-side torque a Gen3 joint sensor reads (gen3jax.sim.sensors.transmitted_torque)."""
    t = np.arange(0.0, exc.duration_s, DT)
    q, qd, qdd = excitation.excitation_trajectory(exc, t)
    mj = to_mjmodel(truth, actuators=None, limits=False, armature=drive["armature"], damping=drive["viscous"])
    data = mujoco.MjData(mj)
    tau = np.empty_like(q)
    for k in range(len(t)):
        data.qpos[:], data.qvel[:], data.qacc[:] = q[k], qd[k], qdd[k]
        mujoco.mj_inverse(mj, data)
        tau[k] = data.qfrc_inverse
    if motor_side:
        tau = tau + drive["coulomb"] * np.tanh(qd / excitation.FRICTION_EPS)
    else:
        tau = tau - drive["armature"] * qdd - drive["viscous"] * qd
    noise = NOISE_STD * np.random.default_rng(seed).normal(size=q.shape)
    return t, q, qd, qdd, sensor["scale"] * tau + sensor["offset"] + noise


def truth_fit(fitted, truth, drive, sensor):
    """The truth in a DynamicsFit's fields (for normalized_parameters)."""
    return fitted._replace(mass=np.asarray(truth.mass), L_c=np.asarray(truth.L_c), L_I=np.asarray(truth.L_I),
                           viscous=drive["viscous"], coulomb=drive["coulomb"], armature=drive["armature"],
                           sensor_offset=sensor["offset"], sensor_scale=sensor["scale"])


def urdf_fit(fitted, urdf):
    z = np.zeros(7)
    return fitted._replace(mass=np.asarray(urdf.mass), L_c=np.asarray(urdf.L_c), L_I=np.asarray(urdf.L_I),
                           viscous=z, coulomb=z, armature=z, sensor_offset=z, sensor_scale=z + 1)


@pytest.fixture(scope="module")
def case():
    """The excitation run twice, without the tool and with it (which anchors the sensor scale), then fitted."""
    urdf = gen3(payload=TOOL)
    truth, drive, sensor = hidden_truth(urdf)
    exc = excitation.design_excitation(urdf, iterations=30, seed=0, tool_kg=0.0)
    bare = measured(truth.replace(payload_mass=0.0), drive, sensor, exc, seed=0)
    tooled = measured(truth, drive, sensor, exc, seed=1)
    t = np.concatenate([bare[0], tooled[0] + exc.duration_s])  # both runs start and end at rest at q_center
    q, qd, tau = (np.concatenate([bare[k], tooled[k]]) for k in (1, 2, 4))
    tool_on = np.arange(t.size) >= bare[0].size
    fitted = fit.fit_dynamics(urdf, t, q, qd, tau, tool_on=tool_on)
    held_out = measured(truth, drive, sensor, excitation.design_excitation(urdf, iterations=1, seed=7), seed=2)
    return urdf, truth, drive, sensor, fitted, held_out


def test_fit_recovers_the_identifiable_combinations(case):
    urdf, truth, drive, sensor, fitted, _ = case
    V = fitted.seen_directions
    beta_true = V.T @ fit.normalized_parameters(urdf, truth_fit(fitted, truth, drive, sensor))
    beta_fit = V.T @ fit.normalized_parameters(urdf, fitted)
    beta_urdf = V.T @ fit.normalized_parameters(urdf, urdf_fit(fitted, urdf))
    error = np.linalg.norm(beta_fit - beta_true) / np.linalg.norm(beta_true)
    error_urdf = np.linalg.norm(beta_urdf - beta_true) / np.linalg.norm(beta_true)
    print(f"\n{V.shape[1]} seen, error {error:.3%}, URDF {error_urdf:.3%}, iterations {fitted.iterations}")
    assert V.shape[1] >= 15, f"only {V.shape[1]} combinations seen"
    assert error < 0.02, f"identifiable combinations off by {error:.2%} (URDF: {error_urdf:.2%})"
    assert error_urdf > 0.2, f"the hidden truth should differ from the URDF, {error_urdf:.2%}"
    # Parameters seen one by one (friction, offsets): within 4 of their standard errors (an honest covariance).
    for name, true, got, std in (("viscous", drive["viscous"], fitted.viscous, fitted.viscous_std),
                                 ("coulomb", drive["coulomb"], fitted.coulomb, fitted.coulomb_std),
                                 ("offset", sensor["offset"], fitted.sensor_offset, fitted.sensor_offset_std),
                                 ("scale", sensor["scale"], fitted.sensor_scale, fitted.sensor_scale_std)):
        z = np.abs(got - true) / std
        assert np.all(z < 4), f"{name}: {got} against {true}, std {std}"
    np.testing.assert_allclose(fitted.residual_rms, NOISE_STD, rtol=0.1, err_msg="residual is not the noise")
    fit.model_with_fit(urdf, fitted)  # validates: every link a physical body


def test_fit_predicts_held_out_torque_at_the_noise_level(case):
    urdf, _, _, _, fitted, (t, q, qd, qdd, tau) = case
    rms_fit = np.sqrt(np.mean((fit.predict_torque(urdf, fitted, q, qd, qdd) - tau) ** 2, axis=0))
    Y, tau_tool = regressor_model.regressor(urdf, q, qd, qdd)
    tau_urdf = np.einsum("tjp,p->tj", Y, regressor_model.standard_parameters(urdf).ravel()) + tau_tool
    rms_urdf = np.sqrt(np.mean((tau_urdf - tau) ** 2, axis=0))
    # The noise alone gives 0.2 N m (its RMS over ~1200 samples is within ~4 % of it); 15 % leaves room for the
    # held-out motion's own reach beyond the excitation's.
    print(f"\nheld-out RMS fit {rms_fit.round(3)} URDF {rms_urdf.round(3)}")
    assert np.all(rms_fit < 1.15 * NOISE_STD), f"held-out RMS {rms_fit} N m, URDF {rms_urdf}"
    assert np.mean(rms_urdf) > 2 * np.mean(rms_fit), f"URDF {rms_urdf} should be far worse than {rms_fit}"


def test_unseen_combinations_are_named(case):
    fitted = case[4]
    unseen = fitted.unidentified
    assert "link_1.m: not seen at all" in unseen, unseen[:8]
    assert any("link_1.Izz" in u and "armature_1" in u for u in unseen), "link 1's I_zz trades against armature 1"
    scale_unseen = [u for u in unseen if u.startswith("not seen") and "scale_" in u]
    assert not scale_unseen, f"the known tool anchors the scales: {scale_unseen}"


def test_without_a_tool_the_common_scale_is_unseen_and_a_link_side_sensor_hides_the_drive():
    urdf = gen3()
    truth, drive, sensor = hidden_truth(urdf, seed=2)
    exc = excitation.design_excitation(urdf, iterations=1, seed=2)
    t, q, qd, qdd, tau = measured(truth, drive, sensor, exc, seed=2, motor_side=False)
    fitted = fit.fit_dynamics(urdf, t, q, qd, tau, drive_seen=False)
    unseen = [u for u in fitted.unidentified if u.startswith("not seen") or u.endswith("not seen at all")]
    assert "armature_3: not seen at all" in unseen and "coulomb_7: not seen at all" in unseen, unseen
    # s (Y p) = (s / k) (Y k p): one direction moves every scale against every inertial parameter.
    assert any(u.count("scale_") >= 1 and "link_" in u for u in unseen), [u for u in unseen if "scale" in u]
    np.testing.assert_allclose(fitted.armature, 0.0, err_msg="unseen drive terms stay at their prior")
    rms = np.sqrt(np.mean((fit.predict_torque(urdf, fitted, q, qd, qdd) - tau) ** 2, axis=0))
    assert np.all(rms < 1.15 * NOISE_STD), f"link-side torque RMS {rms}"


def test_bad_data_is_refused_in_one_line(model):
    t = np.arange(100) * 0.01
    q = np.zeros((100, 7))
    with pytest.raises(fit.CalibrationDataError, match=r"tau: contains NaN or inf \(row 5\)"):
        bad = q.copy()
        bad[5, 2] = np.nan
        fit.fit_dynamics(model, t, q, q, bad)
    with pytest.raises(fit.CalibrationDataError, match=r"qd: must have shape \(100, 7\)"):
        fit.fit_dynamics(model, t, q, q[:, :6], q)
    with pytest.raises(fit.CalibrationDataError, match="strictly increasing"):
        fit.fit_dynamics(model, t[::-1], q, q, q)
    with pytest.raises(fit.CalibrationDataError, match="gap"):
        fit.fit_dynamics(model, np.r_[t[:50], t[50:] + 1.0], q, q, q)
    with pytest.raises(fit.CalibrationDataError, match="prior_weight"):
        fit.fit_dynamics(model, t, q, q, q, prior_weight=0.0)
