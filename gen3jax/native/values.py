"""The values of the scalar graph (see :mod:`gen3jax.native.graph`): nodes and tainted values."""

from __future__ import annotations


class Node:
    """One operation: ``op`` on ``args`` (values), of numpy dtype ``dtype``; ``param`` for a few ops."""

    __slots__ = ("id", "op", "args", "dtype", "param")

    def __init__(self, id_, op, args, dtype, param):
        self.id, self.op, self.args, self.dtype, self.param = id_, op, args, dtype, param

    def __repr__(self):
        return f"Node({self.id}, {self.op})"


class Tainted:
    """``base`` (a constant or a node), NaN instead when a node of the poison set is not finite.

    ``poison`` is a bit set (a Python int) over the graph's atoms (:meth:`gen3jax.native.graph.Graph.leaf`).
    """

    __slots__ = ("base", "poison")

    def __init__(self, base, poison):
        self.base, self.poison = base, poison
