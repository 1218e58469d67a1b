"""The registry of control laws: every law gen3jax runs, by name.

A law is one module that defines a :class:`gen3jax.control.law.ControlLaw` named ``LAW``, plus one
line here. Everything that picks a law (``--mode``, ``ControllerConfig(mode=...)``, the ``kind`` of a
gains file, tuning, the benchmarks) asks this registry and the record it returns.
"""

from __future__ import annotations

from gen3jax.control import cartesian, joint, paper
from gen3jax.control.law import ControlLaw

LAWS: dict[str, ControlLaw] = {law.name: law for law in (cartesian.LAW, joint.LAW, paper.LAW)}
"""name -> law, the default first."""
DEFAULT_LAW = cartesian.LAW.name
"""The law of ``gen3jax drag``, ``demo``, ``tune`` and ``bench feel`` unless ``--mode`` says otherwise."""


def get_law(name: str) -> ControlLaw:
    """The law named ``name``; ValueError (one line, the names allowed) for any other."""
    law = LAWS.get(name) if isinstance(name, str) else None
    if law is None:
        raise ValueError(f"unknown control law {name!r}: expected one of {tuple(LAWS)}")
    if law.name != name:
        raise ValueError(f"control law registered as {name!r} is named {law.name!r}: register it under its name")
    return law


def law_of_gains(gains) -> ControlLaw:
    """The law whose gains type ``gains`` is; TypeError naming the types allowed for anything else."""
    for law in LAWS.values():
        if isinstance(gains, law.gains_type):
            return law
    names = ", ".join(law.gains_type.__name__ for law in LAWS.values())
    raise TypeError(f"gains: expected one of {names}, got {type(gains).__name__}")


def tunable_laws() -> tuple:
    """Names of the laws that tuning can move (those with a ``tuning`` record)."""
    return tuple(name for name, law in LAWS.items() if law.tuning is not None)


def torque_laws() -> tuple:
    """Names of the laws that can command joint torques (Kortex low-level torque mode)."""
    return tuple(name for name, law in LAWS.items() if "torque" in law.outputs)
