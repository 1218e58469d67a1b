"""URDF export/import: round trips, tool and payload links, rotated inertials, errors, Pinocchio."""

import xml.etree.ElementTree as ET

import numpy as np
import pytest

from gen3jax.model import Payload, gen3
from gen3jax.model.build import matrix_to_rpy, rpy_to_matrix
from gen3jax.model.types import _DATA_FIELDS, _META_FIELDS
from gen3jax.model.urdf import from_urdf, to_urdf

# Numbers are written with repr (exact float64) and rotations pass through rpy once, whose
# trigonometry costs a few ulps: 1e-12 is far above that and far below any real change.
TOL = 1e-12

MODELS = {
    "v12": lambda: gen3("v12"),
    "novision": lambda: gen3("novision"),
    "menagerie": lambda: gen3("menagerie"),
    "payload": lambda: gen3(
        payload=Payload(0.8, (0.01, -0.02, 0.06), [[2e-3, 1e-4, 0], [1e-4, 3e-3, 0], [0, 0, 2e-3]])
    ),
    "point_payload_wall": lambda: gen3(payload=Payload(0.4, (0.0, 0.0, 0.03)), gravity="wall"),
}


def assert_models_equal(a, b, tol=TOL):
    for f in _DATA_FIELDS:
        x, y = np.asarray(getattr(a, f)), np.asarray(getattr(b, f))
        assert x.shape == y.shape, f
        np.testing.assert_array_equal(np.isinf(x), np.isinf(y), err_msg=f)
        fin = np.isfinite(x)
        np.testing.assert_allclose(x[fin], y[fin], rtol=0, atol=tol, err_msg=f)


@pytest.mark.parametrize("name", sorted(MODELS))
def test_round_trip(name):
    m = MODELS[name]()
    back = from_urdf(to_urdf(m), gravity=m.W_g)
    assert_models_equal(m, back)
    for f in _META_FIELDS:
        assert getattr(m, f) == getattr(back, f), f


def test_from_file_and_fixed_root(tmp_path):
    text = to_urdf(gen3()).replace(
        "<robot name=\"v12\">",
        '<robot name="v12">\n  <link name="world"/>\n  <joint name="mount" type="fixed">\n'
        '    <parent link="world"/>\n    <child link="base_link"/>\n  </joint>',
    )
    path = tmp_path / "gen3.urdf"
    path.write_text(text)
    back = from_urdf(path)
    assert back.base_name == "world"  # the root link is the base frame; base_link's mass merges into it
    assert_models_equal(gen3(), back)


def _gripper_urdf(base_text, mass, xyz, rpy, c, c_rpy, I_diag, parent="end_effector_link"):
    link = (
        f'  <link name="gripper_link">\n    <inertial>\n      <origin xyz="{c[0]} {c[1]} {c[2]}" '
        f'rpy="{c_rpy[0]} {c_rpy[1]} {c_rpy[2]}"/>\n      <mass value="{mass}"/>\n'
        f'      <inertia ixx="{I_diag[0]}" ixy="0" ixz="0" iyy="{I_diag[1]}" iyz="0" izz="{I_diag[2]}"/>\n'
        "    </inertial>\n  </link>\n"
        f'  <joint name="gripper_mount" type="fixed">\n    <origin xyz="{xyz[0]} {xyz[1]} {xyz[2]}" '
        f'rpy="{rpy[0]} {rpy[1]} {rpy[2]}"/>\n    <parent link="{parent}"/>\n'
        '    <child link="gripper_link"/>\n  </joint>\n'
    )
    return base_text.replace("</robot>", link + "</robot>")


def test_fixed_tool_link_with_mass_is_merged_as_payload():
    mass, xyz, rpy = 0.925, (0.0, 0.0, 0.02), (0.0, 0.0, np.pi / 2)
    c, c_rpy, I_diag = (0.001, 0.002, 0.058), (0.3, -0.2, 0.1), (4.3e-3, 4.1e-3, 1.2e-3)
    text = _gripper_urdf(to_urdf(gen3()), mass, xyz, rpy, c, c_rpy, I_diag)
    m = from_urdf(text)
    # Tool frame: the massless end_effector_link; the gripper's inertial expressed in it.
    T_R_G, T_R_C = rpy_to_matrix(rpy), rpy_to_matrix(c_rpy)
    T_c = T_R_G @ np.array(c) + np.array(xyz)
    T_I = T_R_G @ T_R_C @ np.diag(I_diag) @ T_R_C.T @ T_R_G.T
    expected = gen3(payload=Payload(mass, T_c, T_I))
    assert m.tool_name == "end_effector_link"
    assert_models_equal(expected, m)

    # With the gripper named as the tool, the tool frame moves there and the payload with it.
    m2 = from_urdf(text, tool_link="gripper_link")
    assert m2.tool_name == "gripper_link"
    G_R_C = rpy_to_matrix(c_rpy)
    np.testing.assert_allclose(m2.B_R_T, np.asarray(gen3().B_R_T) @ T_R_G, atol=TOL)
    np.testing.assert_allclose(m2.T_c_payload, c, atol=TOL)
    np.testing.assert_allclose(m2.T_I_payload, G_R_C @ np.diag(I_diag) @ G_R_C.T, atol=TOL)
    assert float(m2.payload_mass) == mass


def test_rotated_link_inertial():
    # Write link 3's inertia in its principal axes with a non-zero inertial rpy: the import must
    # rotate it back to the link-axes tensor of gen3().
    m = gen3()
    w, V = np.linalg.eigh(np.asarray(m.L_I[2]))
    if np.linalg.det(V) < 0:
        V[:, 0] *= -1
    root = ET.fromstring(to_urdf(m))
    inertial = root.find("link[@name='half_arm_2_link']/inertial")
    inertial.find("origin").set("rpy", " ".join(repr(float(a)) for a in matrix_to_rpy(V)))
    el = inertial.find("inertia")
    for k, v in zip(("ixx", "ixy", "ixz", "iyy", "iyz", "izz"), (w[0], 0, 0, w[1], 0, w[2]), strict=True):
        el.set(k, repr(float(v)))
    # eigh and rpy round-offs are a few ulps of 1e-2 kg m^2 entries, ~1e-18: 1e-15 is ample.
    assert_models_equal(m, from_urdf(ET.tostring(root, encoding="unicode")), tol=1e-15)


@pytest.mark.parametrize("axis", ["1 0 0", "0 0 -1", None])
def test_non_z_axis_raises(axis):
    text = to_urdf(gen3())
    joint4 = text.index('<joint name="joint_4"')
    end = text.index("</joint>", joint4)
    block = text[joint4:end]
    new = block.replace('<axis xyz="0 0 1"/>', "" if axis is None else f'<axis xyz="{axis}"/>')
    with pytest.raises(ValueError, match="joint_4.*axis"):
        from_urdf(text[:joint4] + new + text[end:])


def test_errors_name_link_and_field():
    text = to_urdf(gen3())
    with pytest.raises(ValueError, match="forearm_link.*mass"):
        from_urdf(text.replace('<mass value="0.9302"/>', '<mass value="heavy"/>'))
    with pytest.raises(ValueError, match="forearm_link.*mass"):
        from_urdf(text.replace('<mass value="0.9302"/>', '<mass value="-0.9302"/>'))
    with pytest.raises(ValueError, match="joint_2.*effort"):
        from_urdf(text.replace('upper="2.24" effort="39.0"', 'upper="2.24"'))
    with pytest.raises(ValueError, match="joint_3.*prismatic"):
        from_urdf(text.replace('<joint name="joint_3" type="continuous">', '<joint name="joint_3" type="prismatic">'))
    with pytest.raises(ValueError, match="expected 7"):
        from_urdf(text.replace('<joint name="joint_7" type="continuous">', '<joint name="joint_7" type="fixed">'))
    branched = _gripper_urdf(text, 0.1, (0, 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0), (1e-4, 1e-4, 1e-4), "bracelet_link")
    with pytest.raises(ValueError, match="bracelet_link.*tool_link"):
        from_urdf(branched)
    with pytest.raises(ValueError, match="tool_link 'forearm_link'"):
        from_urdf(text, tool_link="forearm_link")


def test_pinocchio_on_urdf_matches_mujoco_on_mjcf():
    # Two independent readers of the two exports of one Model: Pinocchio (RNEA/CRBA) on the URDF,
    # MuJoCo on the MJCF. Both are float64 recursive algorithms on the same full-precision
    # numbers, so they agree to ~1e-15 relative; 1e-10 as in test_mjcf.
    pin = pytest.importorskip("pinocchio")
    mujoco = pytest.importorskip("mujoco")
    from gen3jax import kinematics
    from gen3jax.model.mjcf import to_mjmodel

    m = gen3(payload=Payload(0.5, (0.0, 0.01, 0.04)), gravity="wall")
    pm = pin.buildModelFromXML(to_urdf(m))
    pm.gravity.linear = np.asarray(m.W_g)
    assert pm.nv == 7 and pm.nq == 11  # 4 continuous joints as (cos, sin), 3 revolute
    shorts = [pm.joints[i].shortname() for i in range(1, pm.njoints)]
    assert shorts == ["JointModelRUBZ", "JointModelRZ"] * 3 + ["JointModelRUBZ"]
    pdata = pm.createData()
    mm = to_mjmodel(m, actuators=None)
    md = mujoco.MjData(mm)
    rng = np.random.default_rng(3)
    for _ in range(5):
        q, qd = rng.uniform(-2.0, 2.0, 7), rng.uniform(-1.0, 1.0, 7)
        q_pin = np.concatenate([[np.cos(x), np.sin(x)] if i % 2 == 0 else [x] for i, x in enumerate(q)])
        M_pin = pin.crba(pm, pdata, q_pin)
        M_pin = np.triu(M_pin) + np.triu(M_pin, 1).T
        b_pin = pin.rnea(pm, pdata, q_pin, qd, np.zeros(7))
        md.qpos[:], md.qvel[:] = q, qd
        mujoco.mj_forward(mm, md)
        M_mj = np.zeros((7, 7))
        mujoco.mj_fullM(mm, md, M_mj)
        assert np.abs(M_pin - M_mj).max() <= 1e-10 * np.abs(M_mj).max()
        assert np.abs(b_pin - md.qfrc_bias).max() <= 1e-10 * np.abs(md.qfrc_bias).max()
        pin.framesForwardKinematics(pm, pdata, q_pin)
        oMf = pdata.oMf[pm.getFrameId("end_effector_link")]
        W_R_T, W_p_T = kinematics.tool_pose(m, q)
        np.testing.assert_allclose(oMf.translation, W_p_T, atol=1e-12)  # float64 chain of 8 products
        np.testing.assert_allclose(oMf.rotation, W_R_T, atol=1e-12)
