r"""The scalar expression graph: every array element of a traced function becomes one value here.

A value is a constant (a Python ``float``, ``int`` or ``bool``, exactly representable in its dtype),
a :class:`Node` (an operation on other values, hash-consed: equal operations on equal operands are
one node, which shares common subexpressions), or a :class:`Tainted` value.

Constant folding never changes what a NaN or an infinity does (IEEE 754, as under XLA): ``x * 0``
is NaN for an infinite or NaN ``x``, ``x - x`` too, so neither is folded to zero. They become
*tainted* zeros instead, :math:`(0, \{x\})`: the value 0 if every node of the set is finite, NaN
otherwise. NaN-propagating operations carry the union of their operands' sets, so a structural
zero of a Jacobian costs nothing where it meets more arithmetic, and a set is paid for only
where a NaN would stop propagating (a comparison, a select, a conversion to an integer, an
output): there :meth:`Graph.materialize` emits ``base + ((0 * x_1) * x_2) ...``, NaN exactly when
one ``x_i`` is not finite, after replacing each ``x_i`` by the inputs that decide whether it is finite
(:mod:`gen3jax.native.finiteness`) and dropping every ``x_i`` whose non-finiteness already implies
another's (``+``, ``-``, ``*``, ``sin`` ... keep a NaN or an infinity non-finite).
The one difference from XLA is the sign of a zero (``x * 0`` with ``x < 0`` is ``-0`` there).
"""

from __future__ import annotations

import math

from gen3jax.native import scalar_ops
from gen3jax.native.finiteness import KEEPS_NONFINITE, Finiteness
from gen3jax.native.values import Node, Tainted


def _key_arg(a):
    """A dictionary key for an operand that keeps -0.0, 0.0 and 0 (and True, 1) apart."""
    if type(a) is Node:
        return a
    return (type(a), a, math.copysign(1.0, a)) if a == 0 else (type(a), a)


class Graph:
    """Nodes in creation order (a topological order), with common subexpressions shared."""

    def __init__(self):
        self.nodes: list[Node] = []
        self._cse: dict = {}
        self._leaf_bits: dict = {}
        self._atom_index: dict = {}
        self._atoms: list = []
        self._pruned: dict = {}
        self._materialized: dict = {}
        self._finiteness = Finiteness(self)
        self.ufuncs: dict = {}
        """NumPy ufuncs of :meth:`apply` per (op, dtype, param, arity), for :mod:`gen3jax.native.arrays`."""

    # -- nodes -------------------------------------------------------------------------------
    def node(self, op: str, dtype, args: tuple, param=None) -> Node:
        """The node ``op(args)`` (an existing equal one if there is one); no folding."""
        if all(type(a) is Node for a in args):
            key = (op, dtype.char, param, *args)
        else:
            key = (op, dtype.char, param, *map(_key_arg, args))
        found = self._cse.get(key)
        if found is None:
            found = Node(len(self.nodes), op, args, dtype, param)
            self.nodes.append(found)
            self._cse[key] = found
        return found

    def input(self, dtype, leaf: int, index: int) -> Node:
        """Element ``index`` (flat, C order) of input leaf ``leaf``."""
        return self.node("in", dtype, (), (leaf, index))

    # -- operations with folding and poison ----------------------------------------------------
    def apply(self, op: str, dtype, *args, param=None):
        """``op(*args)`` of result dtype ``dtype``, folded where IEEE arithmetic allows (module docstring)."""
        for a in args:
            if type(a) is Tainted:
                return self._apply_tainted(op, dtype, args, param)
        result, dropped = scalar_ops.simplify(self, op, dtype, args, param)
        return result if dropped is None else Tainted(result, self.leaf(dropped))

    def _apply_tainted(self, op: str, dtype, args, param):
        if op in scalar_ops.PROPAGATES_NAN:
            if len(args) == 2:
                a, b = args
                if type(a) is Tainted:
                    poison, a = a.poison, a.base
                    if type(b) is Tainted:
                        poison, b = poison | b.poison, b.base
                else:
                    poison, b = b.poison, b.base
                args = (a, b)
            else:
                poison = None
                for a in args:
                    if type(a) is Tainted:
                        poison = a.poison if poison is None else poison | a.poison
                args = tuple(a.base if type(a) is Tainted else a for a in args)
        elif op == "select" and type(args[0]) is not Node:  # a constant choice keeps the chosen case's set
            return args[1 + int(args[0])]
        elif op == "select" and _same_poison(args[1:]):
            poison = args[1].poison
            args = (args[0], *(c.base for c in args[1:]))
        else:
            poison = None
            args = tuple(self.materialize(a) if type(a) is Tainted else a for a in args)
        result, dropped = scalar_ops.simplify(self, op, dtype, args, param)
        if dropped is not None:
            poison = self.leaf(dropped) if poison is None else poison | self.leaf(dropped)
        if poison is None or (type(result) is float and result != result):
            return result  # a NaN constant is NaN whatever the set holds
        return Tainted(result, poison)

    # -- poison sets: bit sets over "atoms" (nodes whose finiteness is checked) ----------------
    def leaf(self, node: Node) -> int:
        """The poison set of one node: its inputs where they decide its finiteness, else the node itself."""
        bits = self._leaf_bits.get(node.id)
        if bits is None:
            inputs = self._finiteness.replacement(node)
            bits = 0
            for n in [node] if inputs is None else inputs:
                k = self._atom_index.get(n.id)
                if k is None:
                    k = self._atom_index[n.id] = len(self._atoms)
                    self._atoms.append(n)
                bits |= 1 << k
            self._leaf_bits[node.id] = bits
        return bits

    def poison_nodes(self, bits: int) -> list:
        """The nodes of a set that need a check, by id: those not reached from another one through
        operations that keep a non-finite operand non-finite (:data:`KEEPS_NONFINITE`)."""
        found = self._pruned.get(bits)
        if found is None:
            members, k, rest = [], 0, bits
            while rest:
                if rest & 1:
                    members.append(self._atoms[k])
                rest >>= 1
                k += 1
            reached = set()
            for root in members:
                stack = [a for a in root.args if type(a) is Node] if root.op in KEEPS_NONFINITE else []
                while stack:
                    n = stack.pop()
                    if n.id in reached:
                        continue
                    reached.add(n.id)
                    if n.op in KEEPS_NONFINITE:
                        stack += [a for a in n.args if type(a) is Node]
            found = self._pruned[bits] = sorted((n for n in members if n.id not in reached), key=lambda n: n.id)
        return found

    def materialize(self, t):
        """A tainted value as a plain one: ``base + (((0 * x_1) * x_2) ...)`` (NaN iff an ``x_i`` is not finite)."""
        if type(t) is not Tainted:
            return t
        key = (_key_arg(t.base), t.poison)
        found = self._materialized.get(key)
        if found is None:
            nodes = self.poison_nodes(t.poison)
            dtype = nodes[0].dtype if type(t.base) is not Node else t.base.dtype
            zero = self.node("mul", dtype, (nodes[0], 0.0))
            for n in nodes[1:]:
                zero = self.node("mul", dtype, (zero, n))
            found = zero if (type(t.base) is not Node and t.base == 0) else self.node("add", dtype, (t.base, zero))
            self._materialized[key] = found
        return found


def _same_poison(cases) -> bool:
    """Whether every case of a select is tainted with one set (the select then keeps it)."""
    first = cases[0]
    return type(first) is Tainted and all(type(c) is Tainted and c.poison == first.poison for c in cases[1:])
