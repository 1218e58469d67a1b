"""The Gen3 arm as data (one source of truth): ``gen3()``, the Model pytree, export and import."""

from gen3jax.model.build import MOUNTS, Payload, from_arrays, gen3, gravity_vector, pose
from gen3jax.model.types import Model, check_inertia, validate

__all__ = ["MOUNTS", "Model", "Payload", "check_inertia", "from_arrays", "gen3", "gravity_vector", "pose", "validate"]
