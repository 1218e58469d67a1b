"""The scalar graph as a JAX function over a batch: every node one elementwise operation on a (B,) vector.

The same graph :mod:`gen3jax.native.emit` writes as straight-line C (constants folded, common
subexpressions shared) becomes, node for node, one ``jax.lax`` operation on a vector of B
independent records (a "batch of scalars"): inside ``jax.jit`` XLA fuses the whole straight-line
program into a few elementwise kernels with one thread per record, its values in registers, and no
(B, 7, 7) temporaries or batched small matrix products. It runs on any JAX device (the pure-XLA
form of a fused kernel) and is differentiable (``jax.jvp``, ``jax.grad``) like any JAX function.

Flat interface (what a time loop carries)::

    prog = program(fn, *example_args)          # trace once (fn closes over its static parts)
    ys = prog.flat(xs)                          # xs: one (B,) array per flat input scalar
    out = prog(*batched_args)                   # pytrees with a leading batch axis in and out

The operations keep XLA's semantics (they are XLA's): integer division and conversions, NaN
propagation, total-order comparisons by the integer key of :mod:`gen3jax.native.emit`.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from gen3jax.native.api import Traced, trace_graph
from gen3jax.native.values import Node

_BINARY = {
    "add": lax.add, "sub": lax.sub, "mul": lax.mul, "div": lax.div, "rem": lax.rem, "max": lax.max,
    "min": lax.min, "pow": lax.pow, "atan2": lax.atan2, "eq": lax.eq, "ne": lax.ne, "lt": lax.lt, "le": lax.le,
    "gt": lax.gt, "ge": lax.ge, "and": lax.bitwise_and, "or": lax.bitwise_or, "xor": lax.bitwise_xor,
}
_UNARY = {
    "neg": lax.neg, "sin": lax.sin, "cos": lax.cos, "tan": lax.tan, "asin": lax.asin, "acos": lax.acos,
    "atan": lax.atan, "sinh": lax.sinh, "cosh": lax.cosh, "exp": lax.exp, "exp2": lax.exp2, "log": lax.log,
    "log1p": lax.log1p, "expm1": lax.expm1, "sqrt": lax.sqrt, "rsqrt": lax.rsqrt, "cbrt": lax.cbrt,
    "tanh": lax.tanh, "abs": lax.abs, "sign": lax.sign, "floor": lax.floor, "ceil": lax.ceil,
    "not": lax.bitwise_not, "is_finite": lax.is_finite,
}
_TOTAL = {"eq_to": lax.eq, "lt_to": lax.lt, "le_to": lax.le}
_INT_OF = {4: np.int32, 8: np.int64, 2: np.int16}


def _total_key(x):
    """XLA's TOTALORDER as an integer: the float's bits, negative ones mirrored (as in emit's C)."""
    int_dtype = _INT_OF[x.dtype.itemsize]
    bits = lax.bitcast_convert_type(x, int_dtype)
    return jnp.where(bits < 0, bits ^ np.iinfo(int_dtype).max, bits)


def _apply(n: Node, a: list):
    """Node ``n`` on its operand vectors (or NumPy scalars) ``a``."""
    op, dtype = n.op, n.dtype
    if op in _BINARY:
        return _BINARY[op](*a)
    if op in _UNARY:
        return _UNARY[op](a[0])
    if op in _TOTAL:
        if np.dtype(a[0].dtype).kind == "f":
            return _TOTAL[op](_total_key(a[0]), _total_key(a[1]))
        return _TOTAL[op](a[0], a[1])
    if op == "round":
        method = lax.RoundingMethod.AWAY_FROM_ZERO if n.param == 0 else lax.RoundingMethod.TO_NEAREST_EVEN
        return lax.round(a[0], method)
    if op == "select":
        which = a[0]
        if np.dtype(which.dtype) != np.bool_:
            which = lax.convert_element_type(which, np.int32)
        shape = jnp.broadcast_shapes(*(jnp.shape(c) for c in a))
        return lax.select_n(jnp.broadcast_to(which, shape), *(jnp.broadcast_to(c, shape) for c in a[1:]))
    if op == "cvt":
        if dtype.kind == "b":
            return lax.ne(a[0], np.zeros((), a[0].dtype))
        return lax.convert_element_type(a[0], dtype)
    raise ValueError(f"no JAX form for node op {op!r}")


def _operand_dtype(n: Node, i: int) -> np.dtype:
    """The dtype a constant operand of ``n`` takes (as emit spells it in C)."""
    if n.op == "select" and i == 0:
        return np.dtype(np.int32)
    if n.op in ("eq", "ne", "lt", "le", "gt", "ge", *_TOTAL):
        other = [x for x in n.args if type(x) is Node]
        return other[0].dtype if other else np.dtype(np.float64)
    if n.op == "select":
        other = [x for x in n.args[1:] if type(x) is Node]
        return other[0].dtype if other else n.dtype
    return n.dtype


def _offsets(avals) -> list:
    out, k = [], 0
    for shape, _ in avals:
        out.append(k)
        k += int(np.prod(shape, dtype=np.int64))
    return out


@dataclasses.dataclass(frozen=True, eq=False)  # hashed by identity (jax.jit of a program)
class Program:
    """A traced function as lanes: :meth:`flat` on (B,) vectors, ``__call__`` on batched pytrees."""

    traced: Traced

    @property
    def n_in(self) -> int:
        """Flat input scalars."""
        return sum(int(np.prod(s, dtype=np.int64)) for s, _ in self.traced.in_avals)

    @property
    def n_out(self) -> int:
        """Flat output scalars."""
        return len(self.traced.outputs)

    @property
    def nodes(self) -> int:
        """Live scalar operations (inputs excluded)."""
        return self.traced.nodes

    def flat(self, xs: list) -> list:
        """The outputs (one (B,) array per flat output scalar) of the inputs ``xs`` (one (B,) array per flat
        input scalar, leaves in order, each leaf in C order, each in its leaf's dtype)."""
        t = self.traced
        if len(xs) != self.n_in:
            raise ValueError(f"lanes: {len(xs)} input vectors, the program takes {self.n_in}")
        batch = jnp.shape(xs[0])
        offsets = _offsets(t.in_avals)
        values: dict = {}
        nodes = t.graph.nodes

        def ref(v, dtype):
            if type(v) is Node:
                return values[v.id]
            return np.asarray(v, dtype)

        for i in t.live:
            n = nodes[i]
            if n.op == "in":
                leaf, index = n.param
                values[i] = xs[offsets[leaf] + index]
                continue
            values[i] = _apply(n, [ref(x, _operand_dtype(n, k)) for k, x in enumerate(n.args)])
        out, k = [], 0
        for shape, dtype in t.out_avals:
            for _ in range(int(np.prod(shape, dtype=np.int64))):
                v = t.outputs[k]
                y = values[v.id] if type(v) is Node else np.asarray(v, dtype)
                out.append(jnp.broadcast_to(lax.convert_element_type(y, dtype), batch))
                k += 1
        return out

    def split(self, args, first: int = 0) -> list:
        """Batched pytree arguments (leading axis B) as the flat list of (B,) input vectors: all of them, or
        (``first`` > 0 or fewer leaves) the leaves from input leaf ``first`` on."""
        leaves = jax.tree_util.tree_leaves(args)
        avals = self.traced.in_avals[first : first + len(leaves)]
        if len(avals) != len(leaves) or (first == 0 and len(leaves) != len(self.traced.in_avals) and not leaves):
            raise ValueError(f"lanes: {len(leaves)} argument leaves from leaf {first}, the program takes "
                             f"{len(self.traced.in_avals)}")
        xs = []
        for x, (shape, dtype) in zip(leaves, avals, strict=True):
            x = jnp.asarray(x, dtype)
            if x.shape[1:] != shape:
                raise ValueError(f"lanes: an argument of shape {x.shape}, expected (B, *{shape})")
            flat = x.reshape(x.shape[0], -1)
            xs += [flat[:, j] for j in range(flat.shape[1])]
        return xs

    def join(self, ys: list):
        """Flat output vectors as the output pytree (leading axis B)."""
        leaves, k = [], 0
        for shape, _ in self.traced.out_avals:
            size = int(np.prod(shape, dtype=np.int64))
            part = ys[k : k + size]
            leaves.append(jnp.stack(part, axis=-1).reshape(jnp.shape(part[0]) + shape) if size else
                          jnp.zeros(jnp.shape(ys[0])[:1] + shape))
            k += size
        return jax.tree_util.tree_unflatten(self.traced.out_tree, leaves)

    def __call__(self, *args):
        """``fn`` over the leading axis of every argument leaf (as ``jax.vmap(fn)``)."""
        return self.join(self.flat(self.split(args)))


def program(fn, *example_args) -> Program:
    """``fn`` (fixed shapes; static parts closed over) as a :class:`Program`; the example arguments (one record,
    no batch axis) give the shapes and dtypes of the traced inputs."""
    return Program(trace_graph(fn, *example_args))


def unsupported_ops(traced: Traced) -> set:
    """Node ops of a traced graph with no JAX form here (empty: the program runs)."""
    known = set(_BINARY) | set(_UNARY) | set(_TOTAL) | {"round", "select", "cvt", "in"}
    return {traced.graph.nodes[i].op for i in traced.live} - known

