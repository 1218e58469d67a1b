"""The Gen3 arm as data (one source of truth): ``gen3()``, the Model pytree, export and import."""

from gen3jax.model.build import MOUNTS, Payload, from_arrays, gen3, gravity_vector, pose
from gen3jax.model.types import Model, check_inertia, validate

__all__ = ["MOUNTS", "Model", "Payload", "check_inertia", "from_arrays", "gen3", "gravity_vector", "pose", "validate"]

from gen3jax.model.mjcf import to_mjcf, to_mjmodel  # noqa: E402  (appended export block)

__all__ += ["to_mjcf", "to_mjmodel"]
from gen3jax.model.dh import dh_tool_pose, dh_transforms  # noqa: E402  (appended export block)
from gen3jax.model.urdf import from_urdf, to_urdf  # noqa: E402  (appended export block)

__all__ += ["dh_tool_pose", "dh_transforms", "from_urdf", "to_urdf"]
