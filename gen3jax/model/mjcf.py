"""Export the :class:`~gen3jax.model.types.Model` pytree to mesh-free MJCF: ``to_mjcf``, ``to_mjmodel``.

The MJCF is generated from the one Model, so MuJoCo (CPU or MJX) simulates exactly the arm that
``gen3jax.dynamics`` describes: every number is written with ``repr`` (round-trip float64), the
body frames are the joint frames (pos/quat from ``P_p_J``/``P_R_J``), each hinge turns about its
local z axis, inertials use ``fullinertia`` about the CoM in link axes, and the capsules that
draw the links carry no mass and take part in no contact. A payload becomes a body welded to the
bracelet at the tool frame, which MuJoCo merges into the bracelet's inertia as we do.

Example::

    from gen3jax.model import gen3
    from gen3jax.model.mjcf import to_mjmodel
    m = to_mjmodel(gen3(), actuators="velocity")
"""

from __future__ import annotations

from typing import TYPE_CHECKING
from xml.sax.saxutils import quoteattr

import numpy as np

from gen3jax.model import params
from gen3jax.model.types import N_JOINTS, Model

if TYPE_CHECKING:
    import mujoco

ACTUATORS = ("velocity", "motor", None)
_LINK_RADIUS = 0.04  # capsule radius [m], for drawing only (no mass, no contacts)


def _f(x) -> str:
    """A float at full (round-trip) precision; -0.0 is written as 0.0."""
    x = float(x)
    return repr(x + 0.0 if x == 0.0 else x)


def _v(xs) -> str:
    return " ".join(_f(x) for x in np.ravel(xs))


def matrix_to_quat(R) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation matrix, shape (4,), w >= 0 (Shepperd's method)."""
    R = np.asarray(R, dtype=float)
    t = np.trace(R)
    diag = np.array([t, R[0, 0], R[1, 1], R[2, 2]])
    k = int(np.argmax(diag))
    if k == 0:
        s = 2.0 * np.sqrt(1.0 + t)
        q = np.array([s / 4, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s])
    elif k == 1:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = np.array([(R[2, 1] - R[1, 2]) / s, s / 4, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s])
    elif k == 2:
        s = 2.0 * np.sqrt(1.0 - R[0, 0] + R[1, 1] - R[2, 2])
        q = np.array([(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, s / 4, (R[1, 2] + R[2, 1]) / s])
    else:
        s = 2.0 * np.sqrt(1.0 - R[0, 0] - R[1, 1] + R[2, 2])
        q = np.array([(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, s / 4])
    q = q / np.linalg.norm(q)
    return -q if q[0] < 0 else q


def _fullinertia(I) -> str:
    """MJCF ``fullinertia`` order: ixx iyy izz ixy ixz iyz."""
    I = np.asarray(I, dtype=float)
    return _v([I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]])


def _per_joint(value, name: str) -> np.ndarray:
    """A scalar or a (7,) sequence as a (7,) array; ValueError naming ``name`` otherwise."""
    v = np.asarray(value, dtype=float)
    if v.ndim == 0:
        v = np.full(N_JOINTS, float(v))
    if v.shape != (N_JOINTS,) or not np.all(np.isfinite(v)) or np.any(v < 0):
        raise ValueError(f"{name}: must be a non-negative scalar or shape ({N_JOINTS},), got {value!r}")
    return v


def _inertial(indent: str, mass, c, I) -> str:
    """An ``<inertial>``; a zero tensor (point mass) is written as ``diaginertia="0 0 0"``, which
    MuJoCo accepts for a welded body while ``fullinertia`` demands positive eigenvalues."""
    I = np.asarray(I, dtype=float)
    inertia = 'diaginertia="0 0 0"' if not I.any() else f'fullinertia="{_fullinertia(I)}"'
    return f'{indent}<inertial pos="{_v(c)}" mass="{_f(mass)}" {inertia}/>\n'


def _capsule(indent: str, name: str, p_to) -> str:
    """A massless, contact-free capsule from the body origin to ``p_to`` (skipped when too short)."""
    if np.linalg.norm(p_to) < 1e-6:
        return ""
    return (
        f'{indent}<geom name={quoteattr(name)} type="capsule" size="{_f(_LINK_RADIUS)}" '
        f'fromto="0 0 0 {_v(p_to)}" mass="0" density="0" contype="0" conaffinity="0" group="1"/>\n'
    )


def _joint_options(model: Model, actuators, kv, armature, damping, frictionloss) -> dict:
    """The per-joint options of :func:`to_mjcf`, checked, as (7,) arrays: armature, damping, frictionloss, kv."""
    opts = dict(armature=_per_joint(armature, "armature"), damping=_per_joint(damping, "damping"),
                frictionloss=_per_joint(frictionloss, "frictionloss"))
    opts["kv"] = np.asarray(model.tau_max, float).copy() if kv is None else _per_joint(kv, "kv")
    if actuators == "velocity" and np.any(opts["kv"] <= 0):
        raise ValueError(f"kv: must be positive, got {opts['kv']}")
    return opts


def _names(model: Model) -> tuple[tuple, tuple]:
    """(joint names, link names), 7 each: the model's, or ``joint_i``/``link_i``."""
    joint_names = model.joint_names or tuple(f"joint_{i + 1}" for i in range(N_JOINTS))
    link_names = model.link_names or tuple(f"link_{i + 1}" for i in range(N_JOINTS))
    return joint_names, link_names


def _tool_end(model: Model, ind: str, hand_site: bool) -> list[str]:
    """The bracelet's ``tool`` site (and ``hand`` site), and the payload body welded at the tool frame."""
    B_p_T = np.asarray(model.B_p_T, float)
    q_tool = _v(matrix_to_quat(np.asarray(model.B_R_T, float)))
    out = [f'{ind}<site name="tool" pos="{_v(B_p_T)}" quat="{q_tool}" size="0.01"/>\n']
    if hand_site:
        out.append(f'{ind}<site name="hand" pos="{_v(B_p_T)}" quat="{q_tool}" size="0.015" group="2"/>\n')
    if float(model.payload_mass) > 0:
        out.append(f'{ind}<body name="payload" pos="{_v(B_p_T)}" quat="{q_tool}">\n')
        out.append(_inertial(ind + "  ", model.payload_mass, model.T_c_payload, model.T_I_payload))
        out.append(f"{ind}</body>\n")
    return out


def _worldbody(model: Model, opts: dict, limits: bool, hand_site: bool) -> list[str]:
    """``<worldbody>``: the base, the chain of seven link bodies with their hinges, the tool end."""
    joint_names, link_names = _names(model)
    P_R_J, P_p_J = np.asarray(model.P_R_J, float), np.asarray(model.P_p_J, float)
    mass, L_c, L_I = np.asarray(model.mass, float), np.asarray(model.L_c, float), np.asarray(model.L_I, float)
    q_lo, q_hi = np.asarray(model.q_lower, float), np.asarray(model.q_upper, float)
    B_p_T = np.asarray(model.B_p_T, float)
    out = ["  <worldbody>\n", f"    <body name={quoteattr(model.base_name)}>\n"]
    if float(model.base_mass) > 0:
        out.append(_inertial("      ", model.base_mass, model.base_c, model.base_I))
    out.append(_capsule("      ", model.base_name + "_geom", P_p_J[0]))
    ind = "      "
    for i in range(N_JOINTS):
        out.append(
            f'{ind}<body name={quoteattr(link_names[i])} pos="{_v(P_p_J[i])}" quat="{_v(matrix_to_quat(P_R_J[i]))}">\n'
        )
        ind += "  "
        out.append(_inertial(ind, mass[i], L_c[i], L_I[i]))
        finite = np.isfinite(q_lo[i]) and np.isfinite(q_hi[i])
        rng = f' range="{_f(q_lo[i])} {_f(q_hi[i])}"' if finite else ""
        limited = "true" if (limits and finite) else "false"
        out.append(
            f'{ind}<joint name={quoteattr(joint_names[i])} type="hinge" axis="0 0 1" limited="{limited}"{rng} '
            f'armature="{_f(opts["armature"][i])}" damping="{_f(opts["damping"][i])}" '
            f'frictionloss="{_f(opts["frictionloss"][i])}"/>\n'
        )
        p_next = P_p_J[i + 1] if i + 1 < N_JOINTS else B_p_T
        out.append(_capsule(ind, link_names[i] + "_geom", p_next))
    out += _tool_end(model, ind, hand_site)
    for _ in range(N_JOINTS + 1):
        ind = ind[:-2]
        out.append(f"{ind}</body>\n")
    out.append("  </worldbody>\n")
    return out


def _actuator(model: Model, actuators: str | None, kv) -> list[str]:
    """``<actuator>``: a velocity servo or a torque motor per joint; nothing for ``actuators=None``."""
    if actuators is None:
        return []
    tau_max, qd_max = np.asarray(model.tau_max, float), np.asarray(model.qd_max, float)
    out = ["  <actuator>\n"]
    for i, j in enumerate(_names(model)[0]):
        if actuators == "velocity":
            out.append(
                f'    <velocity name={quoteattr(j)} joint={quoteattr(j)} kv="{_f(kv[i])}" '
                f'ctrllimited="true" ctrlrange="{_f(-qd_max[i])} {_f(qd_max[i])}" '
                f'forcelimited="true" forcerange="{_f(-tau_max[i])} {_f(tau_max[i])}"/>\n'
            )
        else:
            out.append(
                f'    <motor name={quoteattr(j)} joint={quoteattr(j)} '
                f'ctrllimited="true" ctrlrange="{_f(-tau_max[i])} {_f(tau_max[i])}"/>\n'
            )
    out.append("  </actuator>\n")
    return out


def _sensors_and_keys(model: Model) -> list[str]:
    """``<sensor>`` (joint position, speed and torque, the tool site's frame) and ``<keyframe>`` (home, retract)."""
    out = ["  <sensor>\n"]
    for kind, prefix in (("jointpos", "q"), ("jointvel", "qd"), ("jointactuatorfrc", "tau")):
        for j in _names(model)[0]:
            out.append(f"    <{kind} name={quoteattr(prefix + '_' + j)} joint={quoteattr(j)}/>\n")
    out.append('    <framepos name="tool_pos" objtype="site" objname="tool"/>\n')
    out.append('    <framequat name="tool_quat" objtype="site" objname="tool"/>\n')
    out.append("  </sensor>\n")
    out.append("  <keyframe>\n")
    for name in ("home", "retract"):
        out.append(f'    <key name="{name}" qpos="{_v(params.POSES[name])}"/>\n')
    out.append("  </keyframe>\n")
    return out


def to_mjcf(
    model: Model,
    *,
    actuators: str | None = "velocity",
    kv=None,
    limits: bool = True,
    armature=0.0,
    damping=0.0,
    frictionloss=0.0,
    timestep: float = 1e-3,
    integrator: str = "implicitfast",
    hand_site: bool = True,
) -> str:
    """The arm as an MJCF string, mesh-free, with sensors and the Kortex keyframes.

    Args:
      model: the arm (concrete arrays; float64 gives dynamics equal to ours to ~1e-12).
      actuators: ``"velocity"``: a MuJoCo ``<velocity>`` servo per joint standing in for Kortex
        joint-speed control, ``ctrl`` = commanded joint speed [rad/s] within +-qd_max, torque
        ``kv (ctrl - qd)`` clipped to +-tau_max; ``"motor"``: joint torque [N m] within
        +-tau_max; ``None``: no actuators.
      kv: velocity gain [N m s/rad], scalar or shape (7,); default ``tau_max / (1 rad/s)``, so a
        speed error of 1 rad/s saturates the joint torque. Used only with ``"velocity"``.
      limits: write the finite joint position limits as limited ranges.
      armature, damping, frictionloss: joint rotor inertia [kg m^2], viscous damping
        [N m s/rad], dry friction [N m]; scalars or shape (7,). Zero matches ``gen3jax.dynamics``.
      timestep: physics step [s]. integrator: MuJoCo integrator name.
      hand_site: add a site named ``"hand"`` at the tool frame (where a simulated hand applies
        its force), beside the ``"tool"`` site that the frame sensors read.

    Sensors, in order: ``jointpos`` (7), ``jointvel`` (7), ``jointactuatorfrc`` (7, the joint
    torque sensors), ``framepos`` (3) and ``framequat`` (4) of the tool site in the world.
    """
    if actuators not in ACTUATORS:
        raise ValueError(f"actuators: must be one of {ACTUATORS}, got {actuators!r}")
    if not timestep > 0:
        raise ValueError(f"timestep: must be positive, got {timestep!r}")
    opts = _joint_options(model, actuators, kv, armature, damping, frictionloss)
    out = [f'<mujoco model={quoteattr("gen3jax_" + model.variant)}>\n',
           '  <compiler angle="radian" autolimits="false"/>\n',
           f'  <option timestep="{_f(timestep)}" integrator={quoteattr(integrator)} gravity="{_v(model.W_g)}"/>\n']
    out += _worldbody(model, opts, limits, hand_site)
    out += _actuator(model, actuators, opts["kv"])
    out += _sensors_and_keys(model)
    out.append("</mujoco>\n")
    return "".join(out)


def to_mjmodel(model: Model, **kw) -> mujoco.MjModel:
    """``mujoco.MjModel.from_xml_string(to_mjcf(model, **kw))``; keyword arguments as :func:`to_mjcf`."""
    import mujoco  # lazily: gen3jax.model itself does not need MuJoCo

    return mujoco.MjModel.from_xml_string(to_mjcf(model, **kw))
