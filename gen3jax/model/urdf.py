"""URDF export and import of the :class:`~gen3jax.model.types.Model`: ``to_urdf``, ``from_urdf``.

``to_urdf`` writes the Model as Kinova's URDFs do (base link, 7 links, revolute joints for
limited joints and continuous otherwise, a fixed joint to the tool link, the payload as a fixed
child link of the tool), every number at full precision, so ``from_urdf(to_urdf(m))`` gives
back ``m`` to rounding.

``from_urdf`` reads any URDF of a serial chain of 7 revolute/continuous joints turning about
their local +z axis (another Gen3 variant, a user's tool link), with plain ``xml.etree``:

- the root link is the base; the link frame of each moving joint's child is that joint's frame;
- links fixed to a body (the base or a moving link) are merged into its inertial, with their
  origins composed into the next joint's origin (rigid-body merge, parallel-axis theorem);
- after the last joint, the fixed links form the tool: the tool frame is ``tool_link`` if given,
  else the last massless link on the fixed path after the last joint (the last link of the path
  when all carry mass); every fixed link carrying mass after the last joint becomes the payload,
  expressed in the tool frame;
- inertial origins with non-zero ``rpy`` are handled by rotating the inertia, ``I = R I' R^T``.

Errors raise ValueError naming the link or joint and the field.
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET

import numpy as np

from gen3jax.model.build import MOUNTS, Payload, from_arrays, inertia_matrix, matrix_to_rpy, rpy_to_matrix
from gen3jax.model.types import N_JOINTS, Model

_MOVING = ("revolute", "continuous")


def _f(x) -> str:
    x = float(x)
    return repr(x + 0.0 if x == 0.0 else x)


def _v(xs) -> str:
    return " ".join(_f(x) for x in np.ravel(xs))


def _origin(indent: str, p, R=None) -> str:
    rpy = (0.0, 0.0, 0.0) if R is None else matrix_to_rpy(R)
    return f'{indent}<origin xyz="{_v(p)}" rpy="{_v(rpy)}"/>\n'


def _inertial(m, c, I) -> str:
    I = np.asarray(I, dtype=float)
    return (
        f"    <inertial>\n{_origin('      ', c)}      <mass value=\"{_f(m)}\"/>\n"
        f'      <inertia ixx="{_f(I[0, 0])}" ixy="{_f(I[0, 1])}" ixz="{_f(I[0, 2])}" '
        f'iyy="{_f(I[1, 1])}" iyz="{_f(I[1, 2])}" izz="{_f(I[2, 2])}"/>\n    </inertial>\n'
    )


def to_urdf(model: Model) -> str:
    """The Model as a URDF string (no meshes): base, 7 links, tool link, optional payload link.

    The robot name is ``model.variant``; the tool joint is named ``end_effector`` as in Kinova's
    URDFs, the payload link ``payload_link``. Gravity is not part of URDF.
    """
    links = model.link_names or tuple(f"link_{i + 1}" for i in range(N_JOINTS))
    joints = model.joint_names or tuple(f"joint_{i + 1}" for i in range(N_JOINTS))
    a = {k: np.asarray(getattr(model, k), dtype=float) for k in ("P_R_J", "P_p_J", "mass", "L_c", "L_I")}
    lo, hi = np.asarray(model.q_lower, float), np.asarray(model.q_upper, float)
    out = [f'<?xml version="1.0"?>\n<robot name="{model.variant}">\n', f'  <link name="{model.base_name}">\n']
    if float(model.base_mass) > 0:
        out.append(_inertial(model.base_mass, model.base_c, model.base_I))
    out.append("  </link>\n")
    parent = model.base_name
    for i in range(N_JOINTS):
        out.append(f'  <link name="{links[i]}">\n{_inertial(a["mass"][i], a["L_c"][i], a["L_I"][i])}  </link>\n')
        finite = np.isfinite(lo[i]) and np.isfinite(hi[i])
        lim = f'lower="{_f(lo[i])}" upper="{_f(hi[i])}" ' if finite else ""
        out.append(
            f'  <joint name="{joints[i]}" type="{"revolute" if finite else "continuous"}">\n'
            f"{_origin('    ', a['P_p_J'][i], a['P_R_J'][i])}"
            f'    <parent link="{parent}"/>\n    <child link="{links[i]}"/>\n    <axis xyz="0 0 1"/>\n'
            f'    <limit {lim}effort="{_f(model.tau_max[i])}" velocity="{_f(model.qd_max[i])}"/>\n  </joint>\n'
        )
        parent = links[i]
    out.append(f'  <link name="{model.tool_name}"/>\n  <joint name="end_effector" type="fixed">\n')
    out.append(_origin("    ", model.B_p_T, model.B_R_T))
    out.append(f'    <parent link="{parent}"/>\n    <child link="{model.tool_name}"/>\n  </joint>\n')
    if float(model.payload_mass) > 0:
        payload = _inertial(model.payload_mass, model.T_c_payload, model.T_I_payload)
        out.append(f'  <link name="payload_link">\n{payload}')
        out.append('  </link>\n  <joint name="payload_joint" type="fixed">\n')
        out.append(f"{_origin('    ', (0, 0, 0))}    <parent link=\"{model.tool_name}\"/>\n")
        out.append('    <child link="payload_link"/>\n  </joint>\n')
    out.append("</robot>\n")
    return "".join(out)


def _floats(text, n: int, where: str, default=None) -> np.ndarray:
    if text is None:
        if default is None:
            raise ValueError(f"{where}: missing")
        return np.asarray(default, dtype=float)
    try:
        v = np.array([float(t) for t in text.split()])
    except ValueError:
        raise ValueError(f"{where}: not a number in {text!r}") from None
    if v.shape != (n,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{where}: expected {n} finite numbers, got {text!r}")
    return v


def _pose(elem, where: str):
    """(R (3, 3), p (3,)) of an ``<origin>`` child of ``elem`` (identity when absent)."""
    o = elem.find("origin")
    if o is None:
        return np.eye(3), np.zeros(3)
    p = _floats(o.get("xyz"), 3, f"{where}: origin xyz", (0, 0, 0))
    return rpy_to_matrix(_floats(o.get("rpy"), 3, f"{where}: origin rpy", (0, 0, 0))), p


def _link_inertial(link):
    """(mass, c (3,), I (3, 3)) of a link in its own frame; zero mass when it has no inertial."""
    name = link.get("name")
    inert = link.find("inertial")
    if inert is None:
        return 0.0, np.zeros(3), np.zeros((3, 3))
    m_el, i_el = inert.find("mass"), inert.find("inertia")
    if m_el is None:
        raise ValueError(f"link {name!r}: inertial mass missing")
    m = float(_floats(m_el.get("value"), 1, f"link {name!r}: inertial mass value")[0])
    if i_el is None:
        raise ValueError(f"link {name!r}: inertial inertia missing")
    keys = ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")
    I = inertia_matrix(*(_floats(i_el.get(k), 1, f"link {name!r}: inertia {k}")[0] for k in keys))
    R, c = _pose(inert, f"link {name!r}: inertial")
    return m, c, R @ I @ R.T


def _merge(parts):
    """Combine rigid parts [(m, c (3,), I (3, 3))] given in one frame into one (m, c, I)."""
    parts = [p for p in parts if p[0] != 0.0]
    if len(parts) == 1:  # exact: no round-off from a zero parallel-axis shift
        return parts[0]
    m = sum(p[0] for p in parts)
    if not parts or m <= 0:
        return 0.0, np.zeros(3), np.zeros((3, 3))
    c = sum(p[0] * p[1] for p in parts) / m
    I = np.zeros((3, 3))
    for mi, ci, Ii in parts:
        d = ci - c
        I = I + Ii + mi * (d @ d * np.eye(3) - np.outer(d, d))
    return m, c, I


def _tree(text_or_path):
    """(robot element, links by name, each link's child joints, the root link's name) of a URDF."""
    s = os.fspath(text_or_path)
    root_el = ET.fromstring(s) if s.lstrip().startswith("<") else ET.parse(s).getroot()
    links = {el.get("name"): el for el in root_el.findall("link")}
    children: dict[str, list] = {name: [] for name in links}
    child_of = set()
    for j in root_el.findall("joint"):
        jn = j.get("name")
        par, chi = j.find("parent"), j.find("child")
        for tag, el in (("parent", par), ("child", chi)):
            if el is None or el.get("link") not in links:
                raise ValueError(f"joint {jn!r}: {tag} link missing or unknown")
        if j.get("type") not in _MOVING + ("fixed",):
            raise ValueError(f"joint {jn!r}: type {j.get('type')!r} is not revolute, continuous or fixed")
        children[par.get("link")].append(j)
        child_of.add(chi.get("link"))
    roots = [n for n in links if n not in child_of]
    if len(roots) != 1:
        raise ValueError(f"robot: expected one root link, found {roots}")
    return root_el, links, children, roots[0]


def _bodies(links: dict, children: dict, root: str):
    """Walk the tree from ``root``, lumping fixed links into the body of the moving joint before them.

    Returns (frames, parts, moving): link name -> (body index, R (3, 3), p (3,)), the link frame in its
    body's frame (body 0 = base, k = the link of moving joint k); per body, its rigid parts
    (m, c (3,), I (3, 3), link name) in the body frame; the moving joints as (joint element, the body
    frame's R, p in the parent body).
    """
    frames = {}
    parts: list[list] = [[]]
    moving = []

    def visit(name, body, R, p):
        frames[name] = (body, R, p)
        m, c, I = _link_inertial(links[name])
        if m != 0.0:
            parts[body].append((m, R @ c + p, R @ I @ R.T, name))
        n_moving = 0
        for j in children[name]:
            Rj, pj = _pose(j, f"joint {j.get('name')!r}")
            R2, p2 = R @ Rj, R @ pj + p
            child = j.find("child").get("link")
            if j.get("type") in _MOVING:
                n_moving += 1
                if n_moving > 1 or body != len(moving):
                    raise ValueError(f"link {name!r}: a second moving joint {j.get('name')!r} (not a serial chain)")
                moving.append((j, R2, p2))
                parts.append([])
                visit(child, len(moving), np.eye(3), np.zeros(3))
            else:
                visit(child, body, R2, p2)

    visit(root, 0, np.eye(3), np.zeros(3))
    if len(moving) != N_JOINTS:
        raise ValueError(f"robot: expected {N_JOINTS} revolute/continuous joints, found {len(moving)}")
    return frames, parts, moving


def _joint_limits(moving) -> dict:
    """``q_lower``, ``q_upper`` [rad] (infinite for continuous joints), ``qd_max`` [rad/s], ``tau_max`` [N m]
    of the moving joints, lists of 7; ValueError for an axis other than local +z or a missing limit."""
    out = dict(q_lower=[], q_upper=[], qd_max=[], tau_max=[])
    for j, _, _ in moving:
        jn = j.get("name")
        ax = j.find("axis")
        axis = _floats(None if ax is None else ax.get("xyz"), 3, f"joint {jn!r}: axis xyz", (1, 0, 0))
        if np.abs(axis / np.linalg.norm(axis) - (0, 0, 1)).max() > 1e-9:
            raise ValueError(f"joint {jn!r}: axis {axis.tolist()} is not +z (only local +z axes are supported)")
        lim = j.find("limit")
        if lim is None:
            raise ValueError(f"joint {jn!r}: limit missing (effort and velocity are needed)")
        out["tau_max"].append(float(_floats(lim.get("effort"), 1, f"joint {jn!r}: limit effort")[0]))
        out["qd_max"].append(float(_floats(lim.get("velocity"), 1, f"joint {jn!r}: limit velocity")[0]))
        if j.get("type") == "revolute":
            out["q_lower"].append(float(_floats(lim.get("lower"), 1, f"joint {jn!r}: limit lower", (0,))[0]))
            out["q_upper"].append(float(_floats(lim.get("upper"), 1, f"joint {jn!r}: limit upper", (0,))[0]))
        else:
            out["q_lower"].append(-np.inf)
            out["q_upper"].append(np.inf)
    return out


def _tool_link(tool_link, links: dict, children: dict, frames: dict, moving) -> str:
    """The tool link: ``tool_link`` checked, or by default the last massless fixed link after the last joint
    (the last link of that fixed chain, or the last moving link, where none is massless)."""
    last = moving[-1][0].find("child").get("link")
    if tool_link is None:
        path, cur = [], last
        while children[cur]:
            if len(children[cur]) > 1:
                raise ValueError(f"link {cur!r}: several fixed children after the last joint; pass tool_link")
            cur = children[cur][0].find("child").get("link")
            path.append(cur)
        massless = [n for n in path if _link_inertial(links[n])[0] == 0.0]
        return massless[-1] if massless else (path[-1] if path else last)
    if tool_link not in frames or frames[tool_link][0] != N_JOINTS:
        last_joint = moving[-1][0].get("name")
        raise ValueError(f"tool_link {tool_link!r}: not a fixed link after the last joint {last_joint!r}")
    return tool_link


def from_urdf(text_or_path, *, tool_link: str | None = None, gravity=MOUNTS["table"], dtype=None) -> Model:
    """A Model from a URDF (text or file path) of a serial 7-joint chain; see the module docstring.

    Args:
      text_or_path: URDF XML text, or a path to a URDF file.
      tool_link: the link whose frame is the tool frame (a fixed link after the last joint, or
        the last moving link itself); default: the last massless fixed link after the last joint.
      gravity: a mount name or a 3-vector in the root (base) link frame [m/s^2] (URDF has none).
      dtype: array dtype, as in :func:`gen3jax.model.from_arrays`.
    """
    root_el, links, children, root = _tree(text_or_path)
    frames, parts, moving = _bodies(links, children, root)
    limits = _joint_limits(moving)
    link_names = [j.find("child").get("link") for j, _, _ in moving]
    last = link_names[-1]
    tool_link = _tool_link(tool_link, links, children, frames, moving)
    _, B_R_T, B_p_T = frames[tool_link]

    own = [p[:3] for p in parts[N_JOINTS] if p[3] == last]
    carried = [(m, B_R_T.T @ (c - B_p_T), B_R_T.T @ I @ B_R_T) for m, c, I, n in parts[N_JOINTS] if n != last]
    inertials = [_merge([p[:3] for p in parts[k]]) for k in range(1, N_JOINTS)] + [_merge(own)]
    pm, pc, pI = _merge(carried)
    return from_arrays(
        P_R_J=[R for _, R, _ in moving],
        P_p_J=[p for _, _, p in moving],
        mass=[m for m, _, _ in inertials],
        L_c=[c for _, c, _ in inertials],
        L_I=[I for _, _, I in inertials],
        B_R_T=B_R_T,
        B_p_T=B_p_T,
        **limits,
        gravity=gravity,
        payload=Payload(pm, pc, pI) if pm > 0 else None,
        base=_merge([p[:3] for p in parts[0]]),
        variant=root_el.get("name") or "urdf",
        link_names=link_names,
        joint_names=[j.get("name") for j, _, _ in moving],
        base_name=root,
        tool_name=tool_link,
        dtype=dtype,
    )
