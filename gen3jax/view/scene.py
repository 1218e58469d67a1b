"""The arm as the page draws it: MuJoCo's geoms of the model's MJCF (capsules; no meshes), posed from joint angles.

:class:`ArmDrawing` holds one triangle mesh per link in the link's own frame (:func:`capsule_mesh` of each geom
of :func:`gen3jax.model.mjcf.to_mjmodel`) and gives the world poses of the links at a joint vector
(:meth:`ArmDrawing.link_poses`, MuJoCo's forward kinematics on a data of its own: the loop's is never touched).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import mujoco
import numpy as np

from gen3jax.model.mjcf import to_mjmodel
from gen3jax.model.types import Model
from gen3jax.types import N_JOINTS

CAMERA_POSITION_M = (1.85, -0.47, 0.93)
"""Where the page's camera starts, world frame [m] (in front of the arm at home, its y axis across the view)."""
CAMERA_LOOK_AT_M = (0.35, 0.0, 0.4)
"""Where the camera looks, world frame [m]."""
CAMERA_FOV_RAD = 50.0 * math.pi / 180.0
"""The camera's vertical field of view [rad]."""
LINK_COLOR = (95, 105, 125)
"""The links' colour (RGB)."""


def capsule_mesh(radius: float, half_length: float, n_around: int = 16, n_cap: int = 4):
    """A closed capsule along z, centred at the origin: ``(vertices [m] (V, 3) float32, faces (F, 3) int32)``.

    A lathe of a profile: a hemisphere of ``radius`` at each end of a cylinder of length ``2 half_length``; rings
    of ``n_around`` vertices, ``n_cap`` rings per hemisphere (its equator included), one vertex at each pole.
    """
    a = np.linspace(0.0, np.pi / 2, n_cap + 1)[1:]  # from the pole (excluded) to the equator
    top = [(radius * np.sin(x), half_length + radius * np.cos(x)) for x in a]
    rings = np.array(top + [(r, -z) for r, z in reversed(top)])  # (r, z) of each ring, top to bottom
    phi = np.linspace(0.0, 2 * np.pi, n_around, endpoint=False)
    r, z = rings[:, 0:1], rings[:, 1:2]
    ring_v = np.stack([r * np.cos(phi), r * np.sin(phi), np.repeat(z, n_around, axis=1)], axis=-1).reshape(-1, 3)
    n_ring = len(rings) * n_around
    vertices = np.concatenate([ring_v, [[0.0, 0.0, half_length + radius], [0.0, 0.0, -half_length - radius]]])
    top_pole, bottom_pole = n_ring, n_ring + 1
    faces = []
    for j in range(n_around):
        k = (j + 1) % n_around
        faces.append((top_pole, j, k))
        last = (len(rings) - 1) * n_around
        faces.append((bottom_pole, last + k, last + j))
        for i in range(len(rings) - 1):
            p, q = i * n_around + j, i * n_around + k
            faces += [(p, p + n_around, q), (q, p + n_around, q + n_around)]
    return vertices.astype(np.float32), np.asarray(faces, dtype=np.int32)


def _quat_matrix(wxyz) -> np.ndarray:
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, np.asarray(wxyz, dtype=float))
    return m.reshape(3, 3)


class LinkMesh(NamedTuple):
    """The geometry of one link, in the link's frame."""

    name: str
    """The link's body name in the MJCF."""
    vertices: np.ndarray
    """Vertices [m], shape (V, 3), float32, link frame."""
    faces: np.ndarray
    """Triangles, shape (F, 3), int32."""


class ArmDrawing:
    """The links' meshes of ``model`` and their world poses at a joint vector (module docstring)."""

    def __init__(self, model: Model):
        self.mj_model = to_mjmodel(model, actuators=None, limits=True)
        self.mj_data = mujoco.MjData(self.mj_model)
        m = self.mj_model
        self.bodies = sorted({int(b) for b in m.geom_bodyid if b > 0})
        self.links = []
        for body in self.bodies:
            parts, n = [], 0
            for g in np.flatnonzero(m.geom_bodyid == body):
                if m.geom_type[g] != mujoco.mjtGeom.mjGEOM_CAPSULE:
                    continue  # the MJCF of the model holds capsules only
                v, f = capsule_mesh(float(m.geom_size[g, 0]), float(m.geom_size[g, 1]))
                v = v @ _quat_matrix(m.geom_quat[g]).T + m.geom_pos[g]
                parts.append((v, f + n))
                n += len(v)
            name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, body)
            self.links.append(LinkMesh(name, np.concatenate([p[0] for p in parts]).astype(np.float32),
                                       np.concatenate([p[1] for p in parts]).astype(np.int32)))
        self.tool_site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tool")

    def link_poses(self, q) -> tuple[np.ndarray, np.ndarray]:
        """World poses of the drawn links at joint positions ``q`` [rad], shape (7,): positions [m] (L, 3) and
        orientations as quaternions w, x, y, z (L, 4), in the order of :attr:`links`."""
        q = np.asarray(q, dtype=float)
        if q.shape != (N_JOINTS,) or not np.all(np.isfinite(q)):
            raise ValueError(f"q: need a finite shape ({N_JOINTS},) array [rad], got {q!r}")
        d = self.mj_data
        d.qpos[:] = q
        mujoco.mj_kinematics(self.mj_model, d)
        return d.xpos[self.bodies].copy(), d.xquat[self.bodies].copy()

    def tool_position(self, q) -> np.ndarray:
        """The tool flange's world position [m], shape (3,), at ``q`` [rad] (after :meth:`link_poses`' kinematics)."""
        self.link_poses(q)
        return self.mj_data.site_xpos[self.tool_site].copy()
