r"""Which input elements decide whether a node is finite: the pruning of poison sets.

For every node (incrementally, in creation order):

- ``mask``: the input elements it depends on (a bit set over the graph's input nodes);
- ``keep``: the input elements that reach it through operations that keep a non-finite operand
  non-finite (:data:`KEEPS_NONFINITE`: an infinite or NaN one gives a non-finite result,
  whatever the other operands);
- ``bounded``: whether interval arithmetic proves it finite whenever its inputs are finite
  (inputs range over all finite numbers; ``sin``, ``cos``, ``tanh``, ``atan2`` are bounded
  whatever their argument, products and sums of bounded values are bounded; a division by an
  interval holding 0, or anything that may overflow, is not).

A bounded node with ``keep == mask`` is finite exactly when all its inputs are: a poison set may
then hold those inputs instead of the node. The forward kinematics (functions of ``q`` through
``sin`` and ``cos``) reduce this way to the 7 joint angles, whatever the number of structural
zeros of the Jacobians built from them.
"""

from __future__ import annotations

import math

import numpy as np

from gen3jax.native.values import Node

KEEPS_NONFINITE = frozenset({"add", "sub", "mul", "neg", "sin", "cos", "tan", "sqrt", "abs"})
"""Operations through which a NaN or an infinite operand gives a non-finite result."""

_UNBOUNDED = (-math.inf, math.inf)


def _interval(v, lo, hi):
    if type(v) is Node:
        return lo[v.id], hi[v.id]
    x = float(v)
    return (x, x) if math.isfinite(x) else _UNBOUNDED


def _finite(a, b) -> bool:
    return math.isfinite(a) and math.isfinite(b)


def _mul(a, b):
    products = [a[0] * b[0], a[0] * b[1], a[1] * b[0], a[1] * b[1]]
    if any(p != p for p in products):
        return _UNBOUNDED
    return min(products), max(products)


def _bounds(n: Node, args, limit: float):
    """Interval of node ``n`` from its operands' intervals ``args``; (-inf, inf) where unknown."""
    op = n.op
    if n.dtype.kind in "biu":
        if n.dtype.kind == "b":
            return (0.0, 1.0)
        info = np.iinfo(n.dtype)
        return (float(info.min), float(info.max))
    if op == "in":
        return (-limit, limit)
    if any(not _finite(*a) for a in (args[1:] if op == "select" else args)) and op not in ("sin", "cos", "tanh"):
        return _UNBOUNDED
    if op == "add":
        out = (args[0][0] + args[1][0], args[0][1] + args[1][1])
    elif op == "sub":
        out = (args[0][0] - args[1][1], args[0][1] - args[1][0])
    elif op == "mul":
        out = _mul(args[0], args[1])
    elif op == "neg":
        out = (-args[0][1], -args[0][0])
    elif op == "div":
        lo, hi = args[1]
        if lo <= 0.0 <= hi:
            return _UNBOUNDED
        out = _mul(args[0], (1.0 / hi, 1.0 / lo))
    elif op in ("sin", "cos"):  # finite for a finite argument; a non-finite one gives NaN
        return (-1.0, 1.0) if _finite(*args[0]) else _UNBOUNDED
    elif op == "tanh":
        return (-1.0, 1.0) if _finite(*args[0]) else _UNBOUNDED
    elif op == "atan2":
        return (-math.pi, math.pi)
    elif op == "abs":
        lo, hi = args[0]
        out = (0.0 if lo <= 0.0 <= hi else min(abs(lo), abs(hi)), max(abs(lo), abs(hi)))
    elif op == "sqrt":
        lo, hi = args[0]
        if lo < 0.0:
            return _UNBOUNDED
        out = (math.sqrt(lo), math.sqrt(hi))
    elif op in ("max", "min"):
        pick = max if op == "max" else min
        out = (pick(args[0][0], args[1][0]), pick(args[0][1], args[1][1]))
    elif op == "select":
        cases = args[1:]
        out = (min(c[0] for c in cases), max(c[1] for c in cases))
    elif op == "cvt":
        out = args[0]
    else:
        return _UNBOUNDED
    return out if _finite(*out) and max(abs(out[0]), abs(out[1])) <= limit else _UNBOUNDED


class Finiteness:
    """The per-node facts of the module docstring, extended to new nodes on demand."""

    def __init__(self, graph):
        self.graph = graph
        self.mask: list[int] = []
        self.keep: list[int] = []
        self.lo: list[float] = []
        self.hi: list[float] = []
        self.inputs: list[Node] = []
        self._bit: dict = {}

    def _extend(self) -> None:
        nodes = self.graph.nodes
        mask, keep, lo, hi = self.mask, self.keep, self.lo, self.hi
        for k in range(len(mask), len(nodes)):
            n = nodes[k]
            limit = float(np.finfo(n.dtype).max) if n.dtype.kind == "f" else math.inf
            if n.op == "in":
                bit = 1 << len(self.inputs)
                self._bit[n.id] = len(self.inputs)
                self.inputs.append(n)
                m = kp = bit
            else:
                m = kp = 0
                keeps = n.op in KEEPS_NONFINITE
                for a in n.args:
                    if type(a) is Node:
                        m |= mask[a.id]
                        if keeps:
                            kp |= keep[a.id]
            b = _bounds(n, [_interval(a, lo, hi) for a in n.args], limit)
            mask.append(m)
            keep.append(kp)
            lo.append(b[0])
            hi.append(b[1])

    def replacement(self, n: Node):
        """The input nodes that can stand for ``n`` in a poison set, or None where ``n`` must stay."""
        self._extend()
        i = n.id
        if not (math.isfinite(self.lo[i]) and math.isfinite(self.hi[i])) or self.keep[i] != self.mask[i]:
            return None
        m, out, k = self.mask[i], [], 0
        while m:
            if m & 1:
                out.append(self.inputs[k])
            m >>= 1
            k += 1
        return out
