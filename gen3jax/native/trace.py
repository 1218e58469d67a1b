"""Evaluate a jaxpr on traced arrays: every equation by its rule, calls inlined, loops unrolled.

:func:`evaluate` walks the equations in order; calls (``pjit``, ``closed_call``, ``custom_jvp_call``,
``custom_vjp_call``, ``remat``) are evaluated in place (the primal function of a custom rule),
``scan`` is unrolled over its static length, ``while`` iterates as long as its condition folds to
a constant (a trip count known at trace time, as in ``fori_loop`` with constant bounds), ``cond``
takes the branch of a constant index, or evaluates every branch and selects. Any other primitive
is refused by name (:class:`gen3jax.native.errors.UnsupportedPrimitive`).
"""

from __future__ import annotations

import numpy as np
from jax.extend import core as jax_core

from gen3jax.native import (
    arrays,
    indexing,  # noqa: F401  (registers its rules)
    linalg,  # noqa: F401  (registers its rules)
)
from gen3jax.native.arrays import Arr
from gen3jax.native.emit import C_TYPES
from gen3jax.native.errors import UnsupportedPrimitive
from gen3jax.native.rules import RULES

MAX_WHILE_ITERATIONS = 100_000
"""A ``while`` loop unrolled further than this is refused (a trip count that never folds)."""


def _literal(v) -> Arr:
    return Arr(v.aval.dtype, const=np.asarray(v.val, v.aval.dtype))


def const_arr(value) -> Arr:
    """A closed-over constant (a jaxpr's consts) as an Arr."""
    data = np.asarray(value)
    return Arr(data.dtype, const=data)


def evaluate(g, jaxpr, consts, args):
    """The outputs (list of Arr) of an open ``jaxpr`` on ``consts`` and ``args`` (lists of Arr)."""
    env = {}
    for var, val in zip(jaxpr.constvars, consts, strict=True):
        env[var] = val
    for var, val in zip(jaxpr.invars, args, strict=True):
        env[var] = val

    def read(v):
        return _literal(v) if isinstance(v, jax_core.Literal) else env[v]

    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        for v in eqn.outvars:
            dtype = getattr(v.aval, "dtype", None)
            if dtype is not None and np.dtype(dtype).char not in C_TYPES:
                raise UnsupportedPrimitive(name, f"dtype {np.dtype(dtype).name}")
        invals = [read(v) for v in eqn.invars]
        rule = HIGHER_ORDER.get(name)
        if rule is not None:
            outs = rule(g, eqn.params, invals)
        else:
            rule = RULES.get(name)
            if rule is None:
                raise UnsupportedPrimitive(name)
            outs = rule(g, eqn.params, invals, [v.aval for v in eqn.outvars])
        for var, val in zip(eqn.outvars, outs, strict=True):
            if type(var).__name__ != "DropVar":
                env[var] = val
    return [read(v) for v in jaxpr.outvars]


def evaluate_closed(g, closed, args):
    """The outputs of a ClosedJaxpr (its consts closed over) on ``args``; an open Jaxpr without consts (what
    jax >= 0.7 puts in the parameters of ``scan``, ``while`` and ``cond``) likewise."""
    if not hasattr(closed, "consts"):
        return evaluate(g, closed, [], args)
    return evaluate(g, closed.jaxpr, [const_arr(c) for c in closed.consts], args)


def _out_avals(jaxpr) -> list:
    """The output avals of a ClosedJaxpr or an open Jaxpr."""
    return list(jaxpr.out_avals) if hasattr(jaxpr, "out_avals") else [v.aval for v in jaxpr.outvars]


def _scan_counts(params, n_args: int) -> tuple:
    """``(consts, carry)`` operand counts of a scan: ``num_consts``/``num_carry`` up to jax 0.6; from jax 0.7 the
    leaves of the first two groups of ``ft_in`` (a flat tree of groups consts, carry, xs), checked against the
    ``n_args`` operands."""
    if "num_consts" in params:
        return params["num_consts"], params["num_carry"]
    groups = getattr(params["ft_in"], "elts", None)
    if groups is None or len(groups) != 3:
        raise UnsupportedPrimitive("scan", "an operand layout (ft_in) of an unknown form")
    consts, carry, xs = (len(list(group.vals)) for group in groups)
    if consts + carry + xs != n_args:
        raise UnsupportedPrimitive("scan", f"ft_in describes {consts + carry + xs} operands, not {n_args}")
    return consts, carry


def _call(key):
    def rule(g, params, args):
        inner = params[key]
        if hasattr(inner, "jaxpr") and hasattr(inner, "consts"):
            return evaluate_closed(g, inner, args)
        return evaluate(g, inner, [], args)

    return rule


def _custom_vjp(g, params, args):
    inner = params.get("call_jaxpr", params.get("fun_jaxpr"))
    return evaluate_closed(g, inner, args)


def _scan(g, params, args):
    """Unrolled: carry through ``length`` steps, the per-step outputs stacked along a new axis 0."""
    (n_consts, n_carry), length = _scan_counts(params, len(args)), params["length"]
    consts, carry, xs = args[:n_consts], list(args[n_consts : n_consts + n_carry]), args[n_consts + n_carry :]
    body = params["jaxpr"]
    steps = range(length - 1, -1, -1) if params["reverse"] else range(length)
    ys = [None] * length
    for i in steps:
        x_i = [arrays.structural(lambda d, i=i: d[i, ...], x.dtype, x) for x in xs]
        out = evaluate_closed(g, body, list(consts) + carry + x_i)
        carry, ys[i] = out[:n_carry], out[n_carry:]
    stacked = []
    for k, aval in enumerate(_out_avals(body)[n_carry:]):
        parts = [step[k] for step in ys]
        stacked.append(arrays.structural(lambda *d: np.stack(d), aval.dtype, *parts) if length else
                       arrays.full((0, *aval.shape), 0, aval.dtype))
    return carry + stacked


def _while(g, params, args):
    nc, nb = params["cond_nconsts"], params["body_nconsts"]
    cond_consts, body_consts, carry = args[:nc], args[nc : nc + nb], list(args[nc + nb :])
    cond, body = params["cond_jaxpr"], params["body_jaxpr"]
    for _ in range(MAX_WHILE_ITERATIONS):
        (pred,) = evaluate_closed_with(g, cond, cond_consts, carry)
        if pred.const is None:
            raise UnsupportedPrimitive("while", "a trip count that depends on the inputs")
        if not bool(pred.const):
            return carry
        carry = evaluate_closed_with(g, body, body_consts, carry)
    raise UnsupportedPrimitive("while", f"more than {MAX_WHILE_ITERATIONS} iterations")


def evaluate_closed_with(g, closed, leading, args):
    """A ClosedJaxpr whose first inputs are ``leading`` (a loop's consts), then ``args``."""
    return evaluate_closed(g, closed, list(leading) + list(args))


def _cond(g, params, args):
    index, operands = args[0], args[1:]
    branches = params["branches"]
    if index.const is not None:
        k = int(np.clip(int(index.const), 0, len(branches) - 1))
        return evaluate_closed(g, branches[k], operands)
    outs = [evaluate_closed(g, b, operands) for b in branches]
    last = arrays.full((), len(branches) - 1, index.dtype)
    clamped = arrays.elementwise(g, "min", index.dtype, arrays.elementwise(
        g, "max", index.dtype, index, arrays.full((), 0, index.dtype)), last)
    return [arrays.elementwise(g, "select", aval.dtype, clamped, *[o[k] for o in outs])
            for k, aval in enumerate(_out_avals(branches[0]))]


HIGHER_ORDER = {
    "pjit": _call("jaxpr"),
    "jit": _call("jaxpr"),
    "closed_call": _call("call_jaxpr"),
    "core_call": _call("call_jaxpr"),
    "custom_jvp_call": _call("call_jaxpr"),
    "custom_vjp_call": _custom_vjp,
    "custom_vjp_call_jaxpr": _custom_vjp,
    "remat": _call("jaxpr"),
    "checkpoint": _call("jaxpr"),
    "scan": _scan,
    "while": _while,
    "cond": _cond,
}
