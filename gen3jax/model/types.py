"""The arm as data: a frozen pytree of the kinematic chain, inertials, limits, gravity and payload.

Frames follow jaxsim's naming: ``P_R_J`` is the rotation of joint frame J in its parent link P,
``L_c`` a CoM in its own link frame L, ``T_*`` quantities in the tool frame, ``W_g`` gravity in
the world (= base) frame. Every array leaf is traced by ``jit``; names and the variant are static
metadata, so two models with equal metadata never trigger a recompile.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import numpy as np

from gen3jax.types import N_JOINTS

_DATA_FIELDS = (
    "P_R_J",
    "P_p_J",
    "mass",
    "L_c",
    "L_I",
    "B_R_T",
    "B_p_T",
    "payload_mass",
    "T_c_payload",
    "T_I_payload",
    "q_lower",
    "q_upper",
    "qd_max",
    "tau_max",
    "W_g",
    "base_mass",
    "base_c",
    "base_I",
)
_META_FIELDS = ("variant", "link_names", "joint_names", "base_name", "tool_name")


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=list(_DATA_FIELDS),
    meta_fields=list(_META_FIELDS),
)
@dataclasses.dataclass(frozen=True)
class Model:
    """A serial 7-joint revolute arm; every joint turns about its own local z axis.

    Link i (0-based) hangs from joint i; joint 0's parent is the fixed base link.
    """

    P_R_J: Any
    """Joint-frame rotations in the parent link at q = 0, shape (7, 3, 3)."""
    P_p_J: Any
    """Joint-frame origins in the parent link [m], shape (7, 3)."""
    mass: Any
    """Link masses [kg], shape (7,)."""
    L_c: Any
    """Link CoMs in link frames [m], shape (7, 3)."""
    L_I: Any
    """Link inertia tensors about the CoM, link axes [kg m^2], shape (7, 3, 3)."""
    B_R_T: Any
    """Tool-flange rotation in the bracelet (last link) frame, shape (3, 3)."""
    B_p_T: Any
    """Tool-flange origin in the bracelet frame [m], shape (3,)."""
    payload_mass: Any
    """Payload mass at the flange [kg], shape () (0 for none)."""
    T_c_payload: Any
    """Payload CoM in the tool frame [m], shape (3,)."""
    T_I_payload: Any
    """Payload inertia about its CoM, tool axes [kg m^2], shape (3, 3)."""
    q_lower: Any
    """Lower joint position limits [rad], shape (7,) (-inf: continuous)."""
    q_upper: Any
    """Upper joint position limits [rad], shape (7,) (+inf: continuous)."""
    qd_max: Any
    """Joint speed limits [rad/s], shape (7,)."""
    tau_max: Any
    """Joint torque limits [N m], shape (7,)."""
    W_g: Any
    """Gravity acceleration in the world (base) frame [m/s^2], shape (3,)."""
    base_mass: Any
    """Base-link mass [kg], shape () (export only: the base does not move)."""
    base_c: Any
    """Base-link CoM [m], shape (3,)."""
    base_I: Any
    """Base-link inertia about its CoM [kg m^2], shape (3, 3)."""
    variant: str = "v12"
    link_names: tuple[str, ...] = ()
    joint_names: tuple[str, ...] = ()
    base_name: str = "base_link"
    tool_name: str = "end_effector_link"

    def replace(self, **changes) -> Model:
        """A copy with fields changed, validated when the values are concrete."""
        new = dataclasses.replace(self, **changes)
        validate(new)
        return new

    @property
    def dtype(self):
        return self.mass.dtype


def _concrete(x) -> np.ndarray | None:
    """The value of ``x`` as numpy, or None while ``x`` is traced (inside jit, grad, vmap)."""
    try:
        return np.asarray(x)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return None


def check_inertia(I, name: str, field: str = "inertia", allow_zero: bool = False) -> None:
    """Raise ValueError unless I is a symmetric positive-definite inertia obeying the triangle rule.

    ``allow_zero`` accepts the zero tensor (a point mass, e.g. a payload given by mass and CoM only).
    """
    I = np.asarray(I, dtype=float)
    if I.shape != (3, 3):
        raise ValueError(f"{name}: {field} must have shape (3, 3), got {I.shape}")
    if not np.all(np.isfinite(I)):
        raise ValueError(f"{name}: {field} contains NaN or inf")
    scale = max(np.abs(I).max(), 1e-300)
    if np.abs(I - I.T).max() > 1e-9 * scale:
        raise ValueError(f"{name}: {field} is not symmetric")
    if allow_zero and not I.any():
        return
    eig = np.linalg.eigvalsh(I)
    if eig.min() <= 0.0:
        raise ValueError(f"{name}: {field} is not positive definite (eigenvalues {eig})")
    a, b, c = eig
    tol = 1e-12 * scale
    if a + b < c - tol:
        raise ValueError(
            f"{name}: {field} violates the triangle inequality "
            f"(principal moments {a:.3g} + {b:.3g} < {c:.3g})"
        )


_SHAPES = {
    "P_R_J": (N_JOINTS, 3, 3),
    "P_p_J": (N_JOINTS, 3),
    "mass": (N_JOINTS,),
    "L_c": (N_JOINTS, 3),
    "L_I": (N_JOINTS, 3, 3),
    "B_R_T": (3, 3),
    "B_p_T": (3,),
    "payload_mass": (),
    "T_c_payload": (3,),
    "T_I_payload": (3, 3),
    "q_lower": (N_JOINTS,),
    "q_upper": (N_JOINTS,),
    "qd_max": (N_JOINTS,),
    "tau_max": (N_JOINTS,),
    "W_g": (3,),
    "base_mass": (),
    "base_c": (3,),
    "base_I": (3, 3),
}
# Fields where +-inf is allowed (continuous joints).
_INF_OK = {"q_lower", "q_upper"}


def validate(model: Model) -> None:
    """Check shapes and physical consistency; raise ValueError naming the link and the field.

    Skipped for traced values (inside jit/grad), where the checks cannot run.
    """
    values = {}
    for field in _DATA_FIELDS:
        v = _concrete(getattr(model, field))
        if v is None:
            return
        values[field] = v
    names = model.link_names or tuple(f"link_{i + 1}" for i in range(N_JOINTS))
    if len(names) != N_JOINTS:
        raise ValueError(f"model: link_names must name {N_JOINTS} links, got {len(names)}")
    for field, shape in _SHAPES.items():
        v = values[field]
        if v.shape != shape:
            raise ValueError(f"model: {field} must have shape {shape}, got {v.shape}")
        bad = np.isnan(v) if field in _INF_OK else ~np.isfinite(v)
        if bad.any():
            idx = np.argwhere(bad)[0]
            where = names[idx[0]] if v.ndim >= 1 and shape[0] == N_JOINTS else "model"
            raise ValueError(f"{where}: {field} contains NaN or inf")
    for i, name in enumerate(names):
        if values["mass"][i] <= 0.0:
            raise ValueError(f"{name}: mass must be positive, got {values['mass'][i]}")
        check_inertia(values["L_I"][i], name, "inertia")
        R = values["P_R_J"][i]
        if np.abs(R @ R.T - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
            joint = model.joint_names[i] if model.joint_names else name
            raise ValueError(f"{joint}: origin rotation is not a rotation")
        if values["q_lower"][i] >= values["q_upper"][i]:
            raise ValueError(f"{name}: q_lower must be below q_upper")
        for field in ("qd_max", "tau_max"):
            if values[field][i] <= 0.0:
                raise ValueError(f"{name}: {field} must be positive, got {values[field][i]}")
    if values["payload_mass"] < 0.0:
        raise ValueError(f"payload: mass must be >= 0, got {values['payload_mass']}")
    if values["payload_mass"] > 0.0:
        check_inertia(values["T_I_payload"], "payload", "inertia", allow_zero=True)
    if values["base_mass"] < 0.0:
        raise ValueError(f"{model.base_name}: mass must be >= 0")
