"""The calibration's building blocks: log-Cholesky inertials, the regressor (against the dynamics and MuJoCo),
and the Fourier excitation (bounds, rest at both ends, derivatives by finite differences, condition number)."""

import mujoco
import numpy as np
import pytest

from gen3jax.calibration import excitation, inertial
from gen3jax.calibration import regressor as regressor_model
from gen3jax.model import Payload, gen3, to_mjmodel
from gen3jax.model.types import check_inertia


@pytest.fixture(scope="module")
def designed(model):
    """A short design (40 evaluations, ~5 s) and the same seed's random start (1 evaluation)."""
    return (excitation.design_excitation(model, iterations=40, seed=3),
            excitation.design_excitation(model, iterations=1, seed=3))


def test_log_cholesky_round_trip_and_every_value_is_a_body():
    rng = np.random.default_rng(0)
    model = gen3()
    J = inertial.pseudo_from_inertials(np.asarray(model.mass), np.asarray(model.L_c), np.asarray(model.L_I), xp=np)
    theta = inertial.log_cholesky_from_pseudo(J)
    np.testing.assert_allclose(np.asarray(inertial.pseudo_from_log_cholesky(theta)), J, rtol=1e-12, atol=1e-15,
                               err_msg="log-Cholesky -> pseudo-inertia does not invert the URDF's")
    # Arbitrary log-Cholesky values (far from any URDF) are still physical bodies.
    for th in rng.normal(scale=2.0, size=(20, 10)):
        m, c, I_c = inertial.inertials_from_pseudo(np.asarray(inertial.pseudo_from_log_cholesky(th)), xp=np)
        assert m > 0, f"mass {m} from log-Cholesky {th}"
        check_inertia(I_c, "random body")
    # Standard parameters <-> pseudo-inertia is a linear bijection.
    p = inertial.standard_from_pseudo(J, xp=np)
    np.testing.assert_allclose(inertial.pseudo_from_standard(p, xp=np), J, rtol=1e-12, atol=1e-15)
    with pytest.raises(ValueError, match="not positive definite"):
        inertial.log_cholesky_from_pseudo(-J[0])


def test_regressor_is_the_inverse_dynamics_and_mujoco():
    """Y p + tau_tool against MuJoCo's mj_inverse (an independent implementation: recursive Newton-Euler)."""
    model = gen3(payload=Payload(0.7, (0.01, -0.02, 0.06)))
    rng = np.random.default_rng(1)
    q, qd, qdd = rng.normal(size=(3, 5, 7))
    Y, tau_tool = regressor_model.regressor(model, q, qd, qdd)
    tau = np.einsum("tjp,p->tj", Y, regressor_model.standard_parameters(model).ravel()) + tau_tool
    mj = to_mjmodel(model, actuators=None, limits=False)
    data = mujoco.MjData(mj)
    for k in range(len(q)):
        data.qpos[:], data.qvel[:], data.qacc[:] = q[k], qd[k], qdd[k]
        mujoco.mj_inverse(mj, data)
        # MuJoCo's float64 RNE against our Lagrangian: both exact, rounding at ~1e-12 N m.
        np.testing.assert_allclose(tau[k], data.qfrc_inverse, atol=1e-9, err_msg=f"state {k}: regressor vs MuJoCo")


def test_excitation_keeps_bounds_and_rests_at_both_ends(model, designed):
    exc, _ = designed
    excitation.check_excitation(model, exc)  # raises on a broken bound
    t = np.linspace(0.0, exc.duration_s, 4001)
    q, qd, qdd = excitation.excitation_trajectory(exc, t)
    for row, where in ((0, "start"), (-1, "end")):
        np.testing.assert_allclose(q[row], exc.q_center, atol=1e-12, err_msg=f"not at q_center at the {where}")
        np.testing.assert_allclose(qd[row], 0.0, atol=1e-12, err_msg=f"moving at the {where}")
        np.testing.assert_allclose(qdd[row], 0.0, atol=1e-12, err_msg=f"accelerating at the {where}")
    assert np.abs(qd).max(0).min() > 0.2, "every joint should move (amplitudes scaled to their bounds)"
    speed_bound = 0.4 * np.asarray(model.qd_max)
    assert np.all(np.abs(qd).max(0) <= speed_bound + 1e-9), "speed above 0.4 x qd_max"
    assert np.all(np.abs(qd).max(0) >= 0.6 * speed_bound) or np.any(np.abs(q - exc.q_center).max(0) > 0.3), \
        "amplitudes should reach a bound"


def test_excitation_derivatives_match_finite_differences(designed):
    exc, _ = designed
    t = np.linspace(0.5, exc.duration_s - 0.5, 301)
    h = 1e-5
    q_p, qd_p, _ = excitation.excitation_trajectory(exc, t + h)
    q_m, qd_m, _ = excitation.excitation_trajectory(exc, t - h)
    _, qd, qdd = excitation.excitation_trajectory(exc, t)
    # Central differences: truncation h^2 |q'''| / 6 ~ 1e-10, rounding 1e-16 / h ~ 1e-11.
    np.testing.assert_allclose((q_p - q_m) / (2 * h), qd, atol=1e-8, err_msg="qd is not dq/dt")
    np.testing.assert_allclose((qd_p - qd_m) / (2 * h), qdd, atol=1e-8, err_msg="qdd is not dqd/dt")


def test_design_lowers_the_condition_number(model, designed):
    exc, start = designed
    basis = excitation.identifiable_basis(model)
    cond, cond_start = excitation.condition_number(model, exc, basis), excitation.condition_number(model, start, basis)
    # A naive excitation: every joint the same single sinusoid, at the same speed bound.
    naive = excitation.Excitation(12.0, np.zeros(7), np.tile([[0.5, 0, 0, 0]], (7, 1)), np.zeros((7, 4)), 1, 3.0)
    cond_naive = excitation.condition_number(model, naive, basis)
    assert basis[1].shape[1] == 69, f"41 link base parameters + 21 drive + 7 offsets expected, got {basis[1].shape}"
    assert cond < 0.8 * cond_start, f"design {cond:.1f} not below its random start {cond_start:.1f}"
    assert cond < 1e-2 * cond_naive, f"design {cond:.1f} against the naive {cond_naive:.3g}"


def test_check_excitation_names_the_joint_and_the_bound(model, designed):
    exc, _ = designed
    fast = exc._replace(a=exc.a * 3, b=exc.b * 3)
    with pytest.raises(excitation.ExcitationError, match=r"joint_\d: (speed above|position)"):
        excitation.check_excitation(model, fast)
    off_centre = exc._replace(q_center=np.array([0, 2.2, 0, 0, 0, 0, 0.0]))
    with pytest.raises(excitation.ExcitationError, match="joint_2: centre 2.200 rad is within 0.15 rad"):
        excitation.check_excitation(model, off_centre)
    with pytest.raises(excitation.ExcitationError, match="NaN"):
        excitation.excitation_trajectory(exc._replace(a=exc.a * np.nan), [0.0])
    with pytest.raises(excitation.ExcitationError, match="tool_kg"):
        excitation.check_excitation(model, exc, tool_kg=-1.0)
