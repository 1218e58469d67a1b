"""Build a :class:`Model` from the published parameter sets: ``gen3()``."""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from gen3jax.model import params
from gen3jax.model.types import Model, validate

MOUNTS = {
    # Gravity in the base frame for the usual mountings, |g| = 9.81 m/s^2.
    "table": (0.0, 0.0, -9.81),
    "wall": (-9.81, 0.0, 0.0),
    "ceiling": (0.0, 0.0, 9.81),
}


class Payload(NamedTuple):
    """A rigid payload fixed to the tool flange (e.g. a gripper)."""

    mass: float
    """Mass [kg]."""
    T_c: Sequence[float] = (0.0, 0.0, 0.0)
    """CoM in the tool frame [m], shape (3,)."""
    T_I: Sequence[Sequence[float]] | None = None
    """Inertia about the CoM in tool axes [kg m^2], shape (3, 3); None for a point mass."""


def rpy_to_matrix(rpy) -> np.ndarray:
    """URDF fixed-axis roll-pitch-yaw [rad] to a rotation matrix: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = (float(v) for v in rpy)
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    R = Rz @ Ry @ Rx
    R[np.abs(R) < 1e-15] = 0.0  # exact zeros for exact multiples of pi/2
    return R


def matrix_to_rpy(R) -> tuple[float, float, float]:
    """Inverse of :func:`rpy_to_matrix` (pitch in [-pi/2, pi/2])."""
    R = np.asarray(R, dtype=float)
    pitch = float(np.arcsin(np.clip(-R[2, 0], -1.0, 1.0)))
    if abs(abs(R[2, 0]) - 1.0) < 1e-12:  # gimbal lock: put everything in yaw
        roll = 0.0
        yaw = float(np.arctan2(-R[0, 1], R[1, 1]))
    else:
        roll = float(np.arctan2(R[2, 1], R[2, 2]))
        yaw = float(np.arctan2(R[1, 0], R[0, 0]))
    return roll, pitch, yaw


def inertia_matrix(ixx, ixy, ixz, iyy, iyz, izz) -> np.ndarray:
    """The symmetric 3x3 tensor of the six URDF inertia entries."""
    return np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]], dtype=float)


def gravity_vector(gravity) -> np.ndarray:
    """A mount name ("table", "wall", "ceiling") or a 3-vector [m/s^2] as a (3,) array."""
    if isinstance(gravity, str):
        if gravity not in MOUNTS:
            raise ValueError(f"gravity: unknown mount {gravity!r}; use one of {sorted(MOUNTS)} or a 3-vector")
        return np.array(MOUNTS[gravity])
    g = np.asarray(gravity, dtype=float)
    if g.shape != (3,):
        raise ValueError(f"gravity: must be a 3-vector, got shape {g.shape}")
    return g


def from_arrays(
    *,
    P_R_J,
    P_p_J,
    mass,
    L_c,
    L_I,
    B_R_T,
    B_p_T,
    q_lower,
    q_upper,
    qd_max,
    tau_max,
    gravity=MOUNTS["table"],
    payload: Payload | None = None,
    base=(0.0, (0.0, 0.0, 0.0), None),
    variant: str = "custom",
    link_names=params.LINK_NAMES,
    joint_names=params.JOINT_NAMES,
    base_name: str = "base_link",
    tool_name: str = "end_effector_link",
    dtype=None,
) -> Model:
    """Assemble and validate a Model from numpy-like arrays (see :class:`Model` for shapes)."""
    if dtype is None:
        dtype = jnp.zeros(()).dtype  # float64 when jax_enable_x64 is on, else float32
    if payload is None:
        payload = Payload(0.0)
    p_I = np.zeros((3, 3)) if payload.T_I is None else np.asarray(payload.T_I, dtype=float)
    base_mass, base_c, base_I = base
    base_I = np.zeros((3, 3)) if base_I is None else np.asarray(base_I, dtype=float)

    def arr(x):
        return jnp.asarray(np.asarray(x, dtype=float), dtype=dtype)

    model = Model(
        P_R_J=arr(P_R_J),
        P_p_J=arr(P_p_J),
        mass=arr(mass),
        L_c=arr(L_c),
        L_I=arr(L_I),
        B_R_T=arr(B_R_T),
        B_p_T=arr(B_p_T),
        payload_mass=arr(payload.mass),
        T_c_payload=arr(payload.T_c),
        T_I_payload=arr(p_I),
        q_lower=arr(q_lower),
        q_upper=arr(q_upper),
        qd_max=arr(qd_max),
        tau_max=arr(tau_max),
        W_g=arr(gravity_vector(gravity)),
        base_mass=arr(base_mass),
        base_c=arr(base_c),
        base_I=arr(base_I),
        variant=variant,
        link_names=tuple(link_names),
        joint_names=tuple(joint_names),
        base_name=base_name,
        tool_name=tool_name,
    )
    validate(model)
    return model


def gen3(
    variant: str = "v12",
    payload: Payload | None = None,
    gravity=MOUNTS["table"],
    dtype=None,
) -> Model:
    """The Kinova Gen3 7-DOF arm.

    Args:
      variant: ``"v12"`` (Kinova's vision-arm URDF V12, default), ``"novision"`` or
        ``"menagerie"`` (kortex_description xacro values, as in MuJoCo Menagerie).
      payload: optional :class:`Payload` at the tool flange.
      gravity: a mount name (``"table"``, ``"wall"``, ``"ceiling"``) or a 3-vector [m/s^2].
      dtype: array dtype; default float64 if ``jax_enable_x64`` is on, else float32.
    """
    if variant not in params.VARIANTS:
        raise ValueError(f"variant: unknown {variant!r}; choose one of {sorted(params.VARIANTS)}")
    links = params.VARIANTS[variant]
    base_m, base_c, base_i = params.BASE_V12
    return from_arrays(
        P_R_J=[rpy_to_matrix(rpy) for rpy in params.JOINT_RPY],
        P_p_J=params.JOINT_XYZ,
        mass=[m for m, _, _ in links],
        L_c=[c for _, c, _ in links],
        L_I=[inertia_matrix(*i) for _, _, i in links],
        B_R_T=rpy_to_matrix(params.TOOL_RPY),
        B_p_T=params.TOOL_XYZ,
        q_lower=params.Q_LOWER,
        q_upper=params.Q_UPPER,
        qd_max=params.QD_MAX,
        tau_max=params.TAU_MAX,
        gravity=gravity,
        payload=payload,
        base=(base_m, base_c, inertia_matrix(*base_i)),
        variant=variant,
        dtype=dtype,
    )


def pose(name: str) -> np.ndarray:
    """A named joint configuration [rad], shape (7,): "home", "retract" or "candle"."""
    if name not in params.POSES:
        raise ValueError(f"pose: unknown {name!r}; choose one of {sorted(params.POSES)}")
    return np.array(params.POSES[name])
