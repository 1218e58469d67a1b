"""A control law as one record: what the rest of gen3jax asks of a law, instead of comparing its name.

In the spirit of optax's ``(init, update)`` pairs: a :class:`ControlLaw` holds the law's gains type,
its hand-set defaults per control period, their validation, the law's own state at the first sample,
its command of one sample, what it needs from the dynamics, its outputs and zeroing, and what tuning
may move. The dispatcher :func:`gen3jax.control.step.controller_step` runs every law the same way
(the common checks of the sample, the dynamics terms the law asks for, then ``law.command``); the
registry :data:`gen3jax.control.laws.LAWS` names them. A new law is one module that defines a
``LAW`` plus one line in the registry (tuning's stability-margin term knows the joint-space and the
Cartesian laws only: :func:`gen3jax.tuning.loss.margins`).

Every law shares :class:`ControllerState` (the torque estimate, its zeroing, the last command), with
its own state in ``law_state``.
"""

from __future__ import annotations

import types
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import jax
import numpy as np

from gen3jax.control import observer as torque_observer

FASTEST_RATE_HZ = 1000.0
"""The fastest control loop gains are used at (the simulated arm, Kortex low level) [Hz]."""


class Bound(NamedTuple):
    """The physically plausible range of a gains field, [lo, hi] (an end excluded where ``lo_open``/``hi_open``)."""

    lo: float
    hi: float
    unit: str
    why: str
    lo_open: bool = False
    hi_open: bool = False

    def outside(self, v: np.ndarray) -> np.ndarray:
        """Where ``v`` is not finite or lies outside the range (bool, the shape of ``v``)."""
        below = (v <= self.lo) if self.lo_open else (v < self.lo)
        above = (v >= self.hi) if self.hi_open else (v > self.hi)
        return ~np.isfinite(v) | below | above

    def describe(self) -> str:
        """The range as text, e.g. ``"(0, 200] kg"``."""
        text = f"{'(' if self.lo_open else '['}{self.lo:g}, {self.hi:g}{')' if self.hi_open else ']'}"
        return text + (f" {self.unit}" if self.unit else "")


SIGN_RULES = {"pos": ("must be > 0", lambda v: v <= 0.0), "nonneg": ("must be >= 0", lambda v: v < 0.0),
              "fraction": ("must be in (0, 1]", lambda v: (v <= 0.0) | (v > 1.0))}
"""Sign requirements of :func:`check_fields`: name -> (message, where it fails)."""


def _first_bad(bad, v):
    """(``[i]`` or ``""``, value) of the first True entry of ``bad``."""
    idx = tuple(np.argwhere(np.atleast_1d(bad))[0])
    return (f"[{idx[0]}]" if v.ndim else ""), np.atleast_1d(v)[idx]


def check_fields(gains, shapes: Mapping[str, tuple], bounds: Mapping[str, Bound],
                 signs: Mapping[str, str] | None = None) -> dict | None:
    """Check every field of a gains NamedTuple: its shape, then its sign (where ``signs`` names one), then its range.

    Args:
      gains: a gains NamedTuple.
      shapes: field -> shape (a field not listed: shape ``()``).
      bounds: field -> :class:`Bound`.
      signs: field -> a key of :data:`SIGN_RULES`; a field with one is also reported when not finite.

    Returns:
      ``{field: float64 array}``, or None for traced values (inside jit/grad), where the checks cannot run.

    Raises:
      ValueError: one line naming the field (and entry) and what is allowed.
    """
    values = {}
    for field in gains._fields:
        value = getattr(gains, field)
        if isinstance(value, jax.core.Tracer):
            return None
        v = np.asarray(value, dtype=float)
        shape = shapes.get(field, ())
        if v.shape != shape:
            raise ValueError(f"gains: {field} must have shape {shape}, got {v.shape}")
        if signs and field in signs:
            what, fails = SIGN_RULES[signs[field]]
            bad = ~np.isfinite(v)
            bad, what = (bad, "is not finite") if bad.any() else (fails(v), what)
            if bad.any():
                where, got = _first_bad(bad, v)
                raise ValueError(f"gains: {field}{where} {what}, got {got}")
        b = bounds[field]
        bad = b.outside(v)
        if bad.any():
            where, got = _first_bad(bad, v)
            raise ValueError(f"gains: {field}{where} = {got:g} is implausible: allowed {b.describe()} ({b.why})")
        values[field] = v
    return values


class ControllerState(NamedTuple):
    """Controller state shared by every law (shapes (7,), dtype of the model)."""

    tau_ext: Any
    """Latest external-torque estimate, before deadband and filter [N m]."""
    tau_f: Any
    """Deadbanded, low-passed external torque [N m] (the Cartesian law: the low-passed elbow torque of the null
    space)."""
    qd_cmd: Any
    """Commanded joint speed of the last sample [rad/s] (the virtual velocity; 0 in torque output)."""
    q_anchor: Any
    """Anchor pose of the virtual spring [rad]."""
    observer: torque_observer.ObserverState
    """Momentum-observer state (carried unchanged with the direct estimate and by laws without an observer)."""
    zero: torque_observer.ZeroState
    """Start-up zeroing: the offset removed from ``tau_ext`` and whether guiding is on (``zero.guiding``)."""
    law_state: Any = None
    """The law's own state (``ControlLaw.init``), None for a law without one."""


class Sample(NamedTuple):
    """One feedback sample after the dispatcher's checks, cast to the model dtype (a fault replaced by a rest)."""

    q: Any
    """Joint positions [rad], shape (7,)."""
    qd: Any
    """Joint speeds [rad/s], shape (7,)."""
    tau: Any
    """Measured joint torques along the axes [N m], shape (7,)."""
    terms: torque_observer.DynamicsTerms
    """M(q) and C qd + G at the sample, as far as the law asks for them (``needs_mass``, ``needs_bias``)."""


def identity(gains):
    """The gains unchanged (a law whose tuned gains need no coupling)."""
    return gains


class Tuning(NamedTuple):
    """What gradient tuning (:mod:`gen3jax.tuning.params`) may move of a law's gains."""

    fields: tuple
    """Names of the fields that may be tuned."""
    spec: tuple
    """The default ``(field, grouping)`` pairs of a tuning run."""
    groupings: tuple = ("each", "group", "all")
    """How tuned entries may be grouped (:func:`gen3jax.tuning.params.group_index`)."""
    linked: Mapping[str, str] = types.MappingProxyType({})
    """field -> a field that follows its factor (a dead zone's edge scales with its radius)."""
    floors: Mapping[str, float] = types.MappingProxyType({})
    """Base value of a field whose default is 0 (a factor of 0 would stay 0)."""
    constrain: Callable[[Any], Any] = identity
    """gains -> gains: the couplings that keep tuned gains valid (traceable)."""
    multirate: bool = False
    """Whether one tuning run may train over several control rates (the law's defaults differ per rate)."""
    unused: Callable[[Any], tuple] = lambda config: ()
    """config -> the fields a ``ControllerConfig`` does not read (tuning them would have no effect)."""


class ControlLaw(NamedTuple):
    """One control law: a record of data and pure functions, looked up by name (``ControllerConfig.mode``).

    ``command(model, config, gains, state, sample) -> (state, command)`` and ``init(model, q) -> law_state`` are
    pure and jit-able; ``config`` is the static :class:`gen3jax.control.step.ControllerConfig`.
    """

    name: str
    """The law's name: ``ControllerConfig(mode=name)``, ``--mode``, the ``kind`` of a gains file."""
    summary: str
    """One line for ``--help`` and reports."""
    gains_type: type
    """The NamedTuple of its gains."""
    default_gains: Callable
    """``(model, dt) -> gains``: the hand-set gains of a control period ``dt`` [s], dtype of the model."""
    validate: Callable
    """``gains -> None``: ValueError (one line naming the field) for a wrong shape, sign or an implausible value."""
    command: Callable
    """``(model, config, gains, state, sample) -> (state, command)``: one sample (:class:`Sample`)."""
    bounds: Mapping[str, Bound]
    """field -> its plausible range (what ``validate`` checks, what tuning stays within)."""
    shapes: Mapping[str, tuple]
    """field -> its shape (a field not listed: shape ``()``)."""
    init: Callable = lambda model, q: None
    """``(model, q) -> law_state`` at the first sample (joint positions [rad], shape (7,))."""
    outputs: tuple = ("velocity",)
    """What it can command: ``"velocity"`` (joint speeds [rad/s]) and/or ``"torque"`` (joint torques [N m])."""
    zero_s: float | None = 0.0
    """Default start-up zeroing window [s] (0: off); None: the law takes no zeroing."""
    needs_bias: Callable = lambda config: config.observer == "direct" or config.output == "torque"
    """``config -> bool``: whether a step needs C qd + G."""
    needs_mass: Callable = lambda config: config.output == "torque"
    """``config -> bool``: whether a step needs M(q)."""
    check_config: Callable = lambda config: None
    """``config -> None``: ValueError for a ``ControllerConfig`` choice the law does not support."""
    tuning: Tuning | None = None
    """What tuning may move; None: the law is not tuned."""
    rates_hz: tuple = (1000.0, 40.0)
    """The control rates its defaults are made for [Hz] (``gen3jax bench feel`` runs them)."""
    plausibility: bool = True
    """Whether its runs are held to the loop's plausibility checks (``LoopConfig.plausibility``); False for a law
    that applies no speed limit by design (the report's), whose benchmark runs would trip them."""
