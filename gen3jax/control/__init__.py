"""Pure, jit-able control laws ``(model, config, gains, state, feedback) -> (state, command)``: drag-to-move.

- :mod:`~gen3jax.control.law`: what a law is (:class:`ControlLaw`), the state every law shares.
- :mod:`~gen3jax.control.laws`: the registry of laws by name (:data:`LAWS`).
- :mod:`~gen3jax.control.step`: the one dispatcher, its static config and ``make_step``.
- :mod:`~gen3jax.control.cartesian`, :mod:`~gen3jax.control.joint`, :mod:`~gen3jax.control.paper`: the laws.
- :mod:`~gen3jax.control.shaping`, :mod:`~gen3jax.control.task_space`: the primitives they share.
- :mod:`~gen3jax.control.observer`: external-torque estimates (direct, momentum observer), start-up zeroing.
- :mod:`~gen3jax.control.gains`: gains files.
"""

from gen3jax.control.cartesian import CartesianGains, default_cartesian_gains
from gen3jax.control.gains import load_gains, save_gains, validate_gains
from gen3jax.control.joint import AdmittanceGains, default_gains
from gen3jax.control.law import Bound, ControlLaw, ControllerState, Sample, Tuning
from gen3jax.control.laws import DEFAULT_LAW, LAWS, get_law, law_of_gains
from gen3jax.control.paper import PaperGains, default_paper_gains
from gen3jax.control.shaping import LIMITED_JOINTS
from gen3jax.control.step import ControllerConfig, controller_step, init_state, make_step

__all__ = [
    "DEFAULT_LAW",
    "LAWS",
    "LIMITED_JOINTS",
    "AdmittanceGains",
    "Bound",
    "CartesianGains",
    "ControlLaw",
    "ControllerConfig",
    "ControllerState",
    "PaperGains",
    "Sample",
    "Tuning",
    "controller_step",
    "default_cartesian_gains",
    "default_gains",
    "default_paper_gains",
    "get_law",
    "init_state",
    "law_of_gains",
    "load_gains",
    "make_step",
    "save_gains",
    "validate_gains",
]
