"""MJCF export: MuJoCo on the exported model against gen3jax.dynamics, and against the references."""

import jax
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from gen3jax import dynamics, kinematics
from gen3jax.model import Payload, gen3, params, to_mjcf, to_mjmodel

N_CONFIGS = 20

MODELS = {
    "v12": lambda: gen3("v12"),
    "novision": lambda: gen3("novision"),
    "menagerie": lambda: gen3("menagerie"),
    "payload": lambda: gen3(payload=Payload(0.8, (0.01, -0.02, 0.06), np.diag([2e-3, 3e-3, 1.5e-3]))),
    "point_payload_wall": lambda: gen3(payload=Payload(0.4, (0.0, 0.0, 0.03)), gravity="wall"),
}


def random_states(model, n=N_CONFIGS, seed=0):
    """q within limits (continuous joints in [-pi, pi]), qd uniform in +-1 rad/s; shapes (n, 7)."""
    rng = np.random.default_rng(seed)
    lo = np.where(np.isfinite(model.q_lower), model.q_lower, -np.pi)
    hi = np.where(np.isfinite(model.q_upper), model.q_upper, np.pi)
    return rng.uniform(lo, hi, (n, 7)), rng.uniform(-1.0, 1.0, (n, 7))


def mujoco_dynamics(m, q, qd):
    """M (7, 7), C qd (7,), G (7,) of MjModel ``m`` read as the reference README says."""
    d = mujoco.MjData(m)
    d.qpos[:] = q
    mujoco.mj_forward(m, d)
    G = d.qfrc_bias.copy()
    M = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, M)
    d.qvel[:] = qd
    mujoco.mj_forward(m, d)
    return M, d.qfrc_bias - G, G


@jax.jit
def _ours(model, q, qd):
    f = lambda a, b: (dynamics.mass_matrix(model, a), dynamics.coriolis(model, a, b), dynamics.gravity(model, a))  # noqa: E731
    return jax.vmap(f)(q, qd)


def ours(model, q, qd):
    """Batched (M, C qd, G) of gen3jax for q, qd of shape (n, 7).

    The variant name is static metadata; setting it to one value lets every model here share a
    single compilation (the arrays alone decide the dynamics), which keeps the suite fast.
    """
    return _ours(model.replace(variant="under_test"), q, qd)


def rel_err(a, b):
    """Max entry error over max |entry| of the reference b."""
    return np.abs(np.asarray(a) - np.asarray(b)).max() / np.abs(np.asarray(b)).max()


def compare(model, m, tol):
    q, qd = random_states(model)
    M_j, C_j, G_j = (np.asarray(x) for x in ours(model, q, qd))
    for k in range(len(q)):
        M, C, G = mujoco_dynamics(m, q[k], qd[k])
        assert rel_err(M_j[k], M) <= tol, ("M", k, rel_err(M_j[k], M))
        assert rel_err(C_j[k], C) <= tol, ("C qd", k, rel_err(C_j[k], C))
        assert rel_err(G_j[k], G) <= tol, ("G", k, rel_err(G_j[k], G))


@pytest.mark.parametrize("name", sorted(MODELS))
def test_exported_dynamics_match(name):
    # Same parameters, float64 and written at full precision: the only differences are rounding
    # in two different algorithms (RNE/CRB vs autodiff of the Lagrangian) and MuJoCo's
    # eigen-decomposition of fullinertia, all ~1e-15; 1e-10 leaves room for neither to drift.
    model = MODELS[name]()
    compare(model, to_mjmodel(model, actuators=None), 1e-10)


@pytest.mark.parametrize("name", ["v12", "point_payload_wall"])
def test_tool_site_and_sensors(name):
    model = MODELS[name]()
    m = to_mjmodel(model, actuators=None)
    d = mujoco.MjData(m)
    q, qd = random_states(model, n=5, seed=1)
    adr = {s: m.sensor_adr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, s)] for s in ("tool_pos", "tool_quat")}
    for qk, qdk in zip(q, qd, strict=True):
        d.qpos[:], d.qvel[:] = qk, qdk
        mujoco.mj_forward(m, d)
        W_R_T, W_p_T = (np.asarray(x) for x in kinematics.tool_pose(model, qk))
        sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tool")
        # Float64 chains of 8 rotations: errors are ~1e-16 per product; 1e-12 is generous.
        np.testing.assert_allclose(d.site_xpos[sid], W_p_T, atol=1e-12)
        np.testing.assert_allclose(d.site_xmat[sid].reshape(3, 3), W_R_T, atol=1e-12)
        np.testing.assert_allclose(d.sensordata[:7], qk, atol=0)
        np.testing.assert_allclose(d.sensordata[7:14], qdk, atol=0)
        np.testing.assert_allclose(d.sensordata[adr["tool_pos"]:][:3], W_p_T, atol=1e-12)
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, d.sensordata[adr["tool_quat"]:][:4])
        np.testing.assert_allclose(R.reshape(3, 3), W_R_T, atol=1e-12)


def test_actuators_limits_and_keyframes():
    model = gen3()
    tau_max, qd_max = np.asarray(model.tau_max), np.asarray(model.qd_max)
    m = to_mjmodel(model, actuators="motor")
    d = mujoco.MjData(m)
    d.ctrl[:] = 2 * tau_max  # beyond the range: clamped to +-tau_max
    mujoco.mj_forward(m, d)
    np.testing.assert_allclose(d.sensordata[14:21], tau_max, rtol=1e-15)

    m = to_mjmodel(model, actuators="velocity", kv=2.0)
    d = mujoco.MjData(m)
    d.qvel[:] = 0.1
    d.ctrl[:] = 0.6
    mujoco.mj_forward(m, d)
    np.testing.assert_allclose(d.actuator_force, np.minimum(2.0 * 0.5, tau_max), rtol=1e-12)
    np.testing.assert_allclose(m.actuator_ctrlrange[:, 1], qd_max)
    np.testing.assert_allclose(m.actuator_forcerange[:, 1], tau_max)

    assert to_mjmodel(model, actuators=None).nu == 0
    limited = np.isfinite(np.asarray(model.q_lower))
    np.testing.assert_array_equal(m.jnt_limited.astype(bool), limited)
    np.testing.assert_allclose(m.jnt_range[limited, 1], np.asarray(model.q_upper)[limited])
    assert not to_mjmodel(model, limits=False).jnt_limited.any()
    assert m.opt.timestep == 1e-3 and m.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    for key in ("home", "retract"):
        k = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_KEY, key)
        np.testing.assert_allclose(m.key_qpos[k], params.POSES[key])
    m = to_mjmodel(model, armature=0.01, damping=[0.1] * 7, frictionloss=0.2)
    np.testing.assert_allclose(m.dof_armature, 0.01)
    np.testing.assert_allclose(m.dof_damping, 0.1)
    np.testing.assert_allclose(m.dof_frictionloss, 0.2)
    np.testing.assert_allclose(m.opt.gravity, model.W_g)
    with pytest.raises(ValueError, match="actuators"):
        to_mjcf(model, actuators="position")
    with pytest.raises(ValueError, match="damping"):
        to_mjcf(model, damping=[0.1] * 6)


def test_geometry_adds_no_inertia_and_no_contacts():
    model = gen3(payload=Payload(0.5))
    m = to_mjmodel(model)
    assert m.ngeom > 0 and not m.geom_contype.any() and not m.geom_conaffinity.any()
    total = float(model.base_mass) + float(np.sum(model.mass)) + 0.5
    np.testing.assert_allclose(m.body_subtreemass[0], total, rtol=1e-15)


@pytest.mark.parametrize("actuators", ["velocity", "motor", None])
def test_loads_in_mjx(actuators):
    mx = mjx.put_model(to_mjmodel(gen3(), actuators=actuators))
    assert mx.nq == 7 and mx.nu == (0 if actuators is None else 7)
    mx = mjx.put_model(to_mjmodel(MODELS["point_payload_wall"](), actuators=actuators))
    assert mx.nbody == 10  # world, base, 7 links, payload


@pytest.mark.parametrize(
    "variant, filename", [("v12", "gen3_v12_nomesh.xml"), ("menagerie", "gen3_menagerie_nomesh.xml")]
)
def test_against_reference_files(reference_dir, variant, filename):
    # The reference files give most inertials as principal axes (quat + diaginertia) rounded to
    # 6 significant digits, i.e. relative errors up to 5e-7 per inertia entry; we measured
    # ~3e-8 relative on M, C qd and G. 1e-6 stays above that rounding while catching any real
    # parameter mistake (a wrong digit or sign shows up at >= 1e-4).
    m = mujoco.MjModel.from_xml_path(str(reference_dir / filename))
    model = gen3(variant)
    np.testing.assert_allclose(m.opt.gravity, model.W_g)
    compare(model, m, 1e-6)
