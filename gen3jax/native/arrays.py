"""Traced arrays: a dtype and the array's elements, each a value of :mod:`gen3jax.native.graph`.

An :class:`Arr` holds its elements in one of three forms:

- ``const``: a numeric NumPy array, every element a constant (the model's parameters, iota, the
  identity bases of ``jacfwd``);
- ``tconst`` and ``taint``: constants some of which are tainted (the structural zeros of a Jacobian,
  :class:`gen3jax.native.graph.Tainted`): the numeric values and an object array of poison bit
  sets (0: untainted);
- ``objects()``: a NumPy object array of values, once an element is symbolic.

Operations between the first two forms run as whole-array NumPy operations (exact in the dtype;
a NaN-propagating operation ORs the poison sets), shape operations (reshape, transpose, slices,
broadcasts, concatenation) are NumPy's own in every form, and anything else calls
:meth:`gen3jax.native.graph.Graph.apply` element by element.
"""

from __future__ import annotations

import numpy as np

from gen3jax.native import graph as scalar_graph
from gen3jax.native import scalar_ops
from gen3jax.native.values import Node, Tainted


class Arr:
    """One traced array of numpy dtype ``dtype`` (module docstring for its forms)."""

    __slots__ = ("dtype", "const", "tconst", "taint", "_objs")

    def __init__(self, dtype, const=None, objs=None, tconst=None, taint=None):
        self.dtype = np.dtype(dtype)
        if const is not None:
            const = np.asarray(const, self.dtype)
        if tconst is not None:
            tconst = np.asarray(tconst, self.dtype)
        self.const, self._objs, self.tconst, self.taint = const, objs, tconst, taint

    @property
    def shape(self) -> tuple:
        for data in (self.const, self.tconst, self._objs):
            if data is not None:
                return data.shape
        raise ValueError("an Arr without data")

    @property
    def constant_based(self) -> bool:
        """Whether every element is a constant, tainted or not (the first two forms)."""
        return self.const is not None or self.tconst is not None

    def values(self) -> np.ndarray:
        """The numeric values of a constant-based array (tainted elements at their base value)."""
        return self.const if self.const is not None else self.tconst

    def poison(self) -> np.ndarray:
        """The poison bit sets of a constant-based array (an object array of ints; 0 untainted)."""
        if self.taint is not None:
            return self.taint
        return np.zeros(self.const.shape, object)

    def objects(self) -> np.ndarray:
        """The elements as an object array (constants as Python scalars, tainted ones as Tainted)."""
        if self._objs is None:
            data = self.values()
            objs = np.empty(data.shape, object)
            flat = objs.reshape(-1)
            flat[:] = data.reshape(-1).tolist()
            if self.taint is not None:
                for k, bits in enumerate(self.taint.reshape(-1).tolist()):
                    if bits:
                        flat[k] = Tainted(flat[k], bits)
            self._objs = objs
        return self._objs

    def data(self) -> np.ndarray:
        """``const`` if all constant and untainted, else the object array (for shape operations)."""
        return self.const if self.const is not None else self.objects()


def from_objects(dtype, objs) -> Arr:
    """An Arr from an object array (or one value), in the first two forms where its elements allow."""
    objs = np.asarray(objs, object) if not isinstance(objs, np.ndarray) else objs
    if objs.dtype != object:
        return Arr(dtype, const=objs)
    flat = objs.reshape(-1).tolist()
    if any(type(v) is Node for v in flat):
        return Arr(dtype, objs=objs)
    if not any(type(v) is Tainted for v in flat):
        return Arr(dtype, const=np.asarray(flat, dtype=dtype).reshape(objs.shape))
    if any(type(v) is Tainted and type(v.base) is Node for v in flat):
        return Arr(dtype, objs=objs)
    values = [v.base if type(v) is Tainted else v for v in flat]
    bits = np.empty(objs.shape, object)
    bits.reshape(-1)[:] = [v.poison if type(v) is Tainted else 0 for v in flat]
    return Arr(dtype, tconst=np.asarray(values, dtype=dtype).reshape(objs.shape), taint=bits, objs=objs)


def reshape_data(data, dtype) -> Arr:
    """An Arr of a shape operation's result (``data`` numeric or object; an element is boxed as 0-d)."""
    if not isinstance(data, np.ndarray):
        if isinstance(data, np.generic):
            return Arr(dtype, const=np.asarray(data))
        box = np.empty((), object)
        box[()] = data
        return Arr(dtype, objs=box)
    return Arr(dtype, const=data) if data.dtype != object else Arr(dtype, objs=data)


def structural(fn, dtype, *arrs: Arr) -> Arr:
    """``fn`` (a NumPy shape operation) on the arrays' data, in the most compact form they share."""
    if all(a.const is not None for a in arrs):
        return Arr(dtype, const=fn(*(a.const for a in arrs)))
    if all(a.constant_based for a in arrs):
        return Arr(dtype, tconst=fn(*(a.values() for a in arrs)), taint=_as_object(fn(*(a.poison() for a in arrs))))
    return reshape_data(fn(*(a.objects() for a in arrs)), dtype)


def _as_object(x) -> np.ndarray:
    if isinstance(x, np.ndarray) and x.dtype == object:
        return x
    box = np.empty(np.shape(x), object)
    box[...] = x
    return box


def elementwise(g: scalar_graph.Graph, op: str, dtype, *arrs: Arr, param=None) -> Arr:
    """``op`` element by element (NumPy broadcasting), result dtype ``dtype``."""
    dtype = np.dtype(dtype)
    if all(a.const is not None for a in arrs):
        return Arr(dtype, const=scalar_ops.fold_arrays(op, dtype, [a.const for a in arrs], param))
    if all(a.constant_based for a in arrs):
        values = [a.values() for a in arrs]
        if op in scalar_ops.PROPAGATES_NAN:
            bits = None
            for a in arrs:
                if a.taint is not None:
                    bits = a.taint if bits is None else np.bitwise_or(bits, a.taint)
            return Arr(dtype, tconst=scalar_ops.fold_arrays(op, dtype, values, param), taint=_as_object(
                np.broadcast_to(bits, np.broadcast_shapes(*(v.shape for v in values)))))
        if op == "select" and arrs[0].const is not None:  # a constant choice keeps the chosen case's set
            which = arrs[0].const.astype(np.int64)
            return Arr(dtype, tconst=scalar_ops.fold_arrays(op, dtype, values, param),
                       taint=_as_object(np.choose(which, [a.poison() for a in arrs[1:]])))
    key = (op, dtype.char, param, len(arrs))
    ufunc = g.ufuncs.get(key)
    if ufunc is None:
        apply = g.apply
        ufunc = g.ufuncs[key] = np.frompyfunc(lambda *xs: apply(op, dtype, *xs, param=param), len(arrs), 1)
    out = ufunc(*(a.objects() for a in arrs))
    if not isinstance(out, np.ndarray):
        box = np.empty((), object)
        box[()] = out
        out = box
    return from_objects(dtype, out)


def full(shape, value, dtype) -> Arr:
    """A constant array."""
    return Arr(dtype, const=np.full(shape, value, np.dtype(dtype)))


def fold_axis(g, op: str, dtype, arr: Arr, axes) -> Arr:
    """Reduce ``arr`` over ``axes`` with the binary ``op``, left to right in C order of the reduced axes."""
    axes = tuple(sorted(axes))
    if not axes:
        return arr
    keep = [d for d in range(len(arr.shape)) if d not in axes]
    n = int(np.prod([arr.shape[d] for d in axes], dtype=np.int64))
    kept_shape = tuple(arr.shape[d] for d in keep)
    moved = structural(lambda d: np.transpose(d, keep + list(axes)).reshape(kept_shape + (n,)), dtype, arr)
    acc = structural(lambda d: d[..., 0], dtype, moved)
    for k in range(1, n):
        acc = elementwise(g, op, dtype, acc, structural(lambda d, k=k: d[..., k], dtype, moved))
    return acc
