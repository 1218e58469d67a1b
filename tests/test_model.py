"""The Model pytree: variants, validation errors, payload, and no recompiles for equal metadata."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gen3jax import dynamics, kinematics
from gen3jax.model import Payload, gen3


def test_variants_differ_where_they_should():
    v12, nov, men = gen3("v12"), gen3("novision"), gen3("menagerie")
    assert (v12.variant, nov.variant, men.variant) == ("v12", "novision", "menagerie")
    np.testing.assert_array_equal([v12.mass[-1], nov.mass[-1], men.mass[-1]], [0.5006, 0.364, 0.5])
    # Menagerie: the bracelet CoM mirrored in x and y and Iyz flipped; links 1-6 are the V12 ones.
    np.testing.assert_array_equal(men.L_c[-1], np.asarray(v12.L_c[-1]) * np.array([-1.0, -1.0, 1.0]))
    assert float(men.L_c[-1, 1]) == 0.011402 and float(v12.L_c[-1, 1]) == -0.011402
    assert float(men.L_I[-1, 1, 2]) == -float(v12.L_I[-1, 1, 2]) == -0.000118
    for f in ("mass", "L_c", "L_I"):
        np.testing.assert_array_equal(getattr(men, f)[:6], getattr(v12, f)[:6])
    # novision: rounded masses of links 1-6, same CoMs and inertias there.
    np.testing.assert_array_equal(nov.mass[:6], [1.377, 1.163, 1.163, 0.93, 0.678, 0.678])
    np.testing.assert_array_equal(nov.L_c[:6], v12.L_c[:6])
    # The kinematics are shared by all variants.
    for f in ("P_R_J", "P_p_J", "B_R_T", "B_p_T", "q_lower", "q_upper", "qd_max", "tau_max"):
        np.testing.assert_array_equal(getattr(men, f), getattr(v12, f))
        np.testing.assert_array_equal(getattr(nov, f), getattr(v12, f))


def test_mounts_and_unknown_names():
    np.testing.assert_array_equal(gen3(gravity="wall").W_g, [-9.81, 0.0, 0.0])
    np.testing.assert_array_equal(gen3(gravity=(0.0, 0.0, -9.80665)).W_g, [0.0, 0.0, -9.80665])
    with pytest.raises(ValueError, match="variant.*'v13'"):
        gen3("v13")
    with pytest.raises(ValueError, match="gravity.*mount 'floor'"):
        gen3(gravity="floor")
    with pytest.raises(ValueError, match="gravity.*3-vector"):
        gen3(gravity=(0.0, -9.81))


@pytest.mark.parametrize(
    "field, index, value, match",
    [
        ("mass", 2, -1.0, "half_arm_2_link: mass must be positive"),
        ("mass", 0, 0.0, "shoulder_link: mass must be positive"),
        ("L_I", 4, np.diag([1e-3, 1e-3, -1e-4]), "spherical_wrist_1_link: inertia is not positive definite"),
        ("L_I", 6, np.diag([1e-4, 1e-4, 3e-4]), "bracelet_link: inertia violates the triangle inequality"),
        ("L_c", 1, np.array([np.nan, 0.0, 0.0]), "half_arm_1_link: L_c contains NaN"),
        ("L_I", 3, np.full((3, 3), np.nan), "forearm_link: L_I contains NaN"),
        ("tau_max", 5, -9.0, "spherical_wrist_2_link: tau_max must be positive"),
    ],
)
def test_validation_names_link_and_field(field, index, value, match):
    m = gen3()
    with pytest.raises(ValueError, match=match):
        m.replace(**{field: getattr(m, field).at[index].set(value)})


def test_validation_of_shapes_and_payload():
    m = gen3()
    with pytest.raises(ValueError, match=r"mass must have shape \(7,\)"):
        m.replace(mass=m.mass[:6])
    with pytest.raises(ValueError, match=r"P_R_J must have shape \(7, 3, 3\)"):
        m.replace(P_R_J=m.P_R_J[:, :2])
    with pytest.raises(ValueError, match="payload: mass must be >= 0"):
        m.replace(payload_mass=jnp.asarray(-0.1))
    with pytest.raises(ValueError, match="payload: inertia is not positive definite"):
        gen3(payload=Payload(0.5, (0, 0, 0.05), np.diag([1e-3, 1e-3, -1e-3])))
    with pytest.raises(ValueError, match="joint_3: origin rotation"):
        m.replace(P_R_J=m.P_R_J.at[2].set(2 * jnp.eye(3)))
    # A valid change passes and is kept.
    assert float(m.replace(mass=m.mass.at[0].set(1.5)).mass[0]) == 1.5


def test_payload_changes_G_by_its_weight():
    # A point payload m_p at c_p adds -J_v(c_p)^T m_p g to G: the holding torque of its weight.
    m_p, T_c = 1.2, np.array([0.01, -0.02, 0.08])
    bare, loaded = gen3(), gen3(payload=Payload(m_p, T_c))
    rotor = gen3(payload=Payload(m_p, T_c, np.diag([3e-3, 3e-3, 2e-3])))
    G = jax.jit(dynamics.gravity)  # equal metadata: one compilation for all three models
    q = np.random.default_rng(4).uniform(-2.0, 2.0, 7)

    def payload_pose(x):
        W_R_T, W_p_T = kinematics.tool_pose(bare, x)
        return W_R_T, W_p_T + W_R_T @ T_c

    J_v = np.asarray(kinematics.frame_jacobian(payload_pose, jnp.asarray(q)))[:3]
    expected = -J_v.T @ (m_p * np.asarray(bare.W_g))
    dG = np.asarray(G(loaded, q) - G(bare, q))
    assert np.abs(dG).max() > 1.0  # a 1.2 kg payload is a real load (N m)
    # Two float64 autodiff paths on the same chain: round-off ~1e-15 N m; 1e-12 is ample.
    np.testing.assert_allclose(dG, expected, atol=1e-12)
    # The payload's inertia does not enter G.
    np.testing.assert_allclose(G(rotor, q), G(loaded, q), atol=1e-13)


def test_equal_metadata_does_not_recompile():
    traces = []

    @jax.jit
    def energy(model, q):
        traces.append(1)  # runs once per trace, not per call
        return dynamics.potential_energy(model, q)

    q = jnp.zeros(7)
    a = gen3()
    b = gen3(payload=Payload(0.5, (0.0, 0.0, 0.05)), gravity="wall")  # other arrays, same metadata
    energy(a, q)
    energy(b, q)
    energy(a.replace(mass=a.mass * 1.1), q)
    assert len(traces) == 1
    energy(gen3("menagerie"), q)  # the variant is static metadata: this one must retrace
    assert len(traces) == 2
    assert float(energy(b, q)) != float(energy(a, q))
