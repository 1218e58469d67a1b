"""Pure, jit-able control steps ``(gains, state, feedback) -> (state, command)``: drag-to-move.

- :mod:`~gen3jax.control.admittance`: the admittance controller, its static config and ``make_step``.
- :mod:`~gen3jax.control.paper`: the report's Algorithm 1, mode ``"paper"`` of the same step.
- :mod:`~gen3jax.control.observer`: external-torque estimates (direct, momentum observer).
- :mod:`~gen3jax.control.gains`: gains pytrees, defaults, validation, gains files.
"""

from gen3jax.control.admittance import (
    ControllerConfig,
    ControllerState,
    controller_step,
    init_state,
    make_step,
)
from gen3jax.control.gains import (
    LIMITED_JOINTS,
    AdmittanceGains,
    PaperGains,
    default_gains,
    default_paper_gains,
    load_gains,
    save_gains,
    validate_gains,
)

__all__ = [
    "LIMITED_JOINTS",
    "AdmittanceGains",
    "ControllerConfig",
    "ControllerState",
    "PaperGains",
    "controller_step",
    "default_gains",
    "default_paper_gains",
    "init_state",
    "load_gains",
    "make_step",
    "save_gains",
    "validate_gains",
]
