"""Evaluation rules of the elementwise, shape, reduction and contraction primitives on :class:`Arr` values.

A rule is ``rule(g, params, args, out_avals) -> list[Arr]`` with ``g`` the scalar graph, ``params``
the equation's parameters, ``args`` the operands and ``out_avals`` the result avals (shape, dtype).
:data:`RULES` maps primitive names to rules; :mod:`gen3jax.native.indexing`,
:mod:`gen3jax.native.linalg` and :mod:`gen3jax.native.trace` add theirs.
"""

from __future__ import annotations

import numpy as np

from gen3jax.native import arrays
from gen3jax.native.arrays import Arr
from gen3jax.native.errors import UnsupportedPrimitive

RULES: dict = {}

_SAME = {
    "add": "add", "add_any": "add", "sub": "sub", "mul": "mul", "div": "div", "rem": "rem", "neg": "neg",
    "max": "max", "min": "min", "pow": "pow", "atan2": "atan2", "sin": "sin", "cos": "cos", "tan": "tan",
    "asin": "asin", "acos": "acos", "atan": "atan", "sinh": "sinh", "cosh": "cosh", "exp": "exp", "exp2": "exp2",
    "log": "log", "log1p": "log1p", "expm1": "expm1", "sqrt": "sqrt", "rsqrt": "rsqrt", "cbrt": "cbrt",
    "tanh": "tanh", "abs": "abs", "sign": "sign", "floor": "floor", "ceil": "ceil", "eq": "eq", "ne": "ne",
    "lt": "lt", "le": "le", "gt": "gt", "ge": "ge", "and": "and", "or": "or", "xor": "xor", "not": "not",
    "is_finite": "is_finite", "select_n": "select", "eq_to": "eq_to", "lt_to": "lt_to", "le_to": "le_to",
}


def _elementwise_rule(op):
    def rule(g, params, args, out_avals):
        return [arrays.elementwise(g, op, out_avals[0].dtype, *args)]

    return rule


for _name, _op in _SAME.items():
    RULES[_name] = _elementwise_rule(_op)


def _identity(g, params, args, out_avals):
    return list(args)


for _name in ("copy", "copy_p", "stop_gradient", "optimization_barrier", "reduce_precision"):
    RULES[_name] = _identity
RULES["device_put"] = _identity  # jnp.asarray of a traced value: placement means nothing in one C function


def _round(g, params, args, out_avals):
    return [arrays.elementwise(g, "round", out_avals[0].dtype, args[0], param=int(params["rounding_method"]))]


def _convert(g, params, args, out_avals):
    x, dtype = args[0], np.dtype(out_avals[0].dtype)
    if x.dtype == dtype:
        return [x]
    return [arrays.elementwise(g, "cvt", dtype, x)]


def _square(g, params, args, out_avals):
    return [arrays.elementwise(g, "mul", out_avals[0].dtype, args[0], args[0])]


def _one_minus_square(g, params, args, out_avals):
    """1 - x**2 as jax 0.11 lowers it (its derivative of tanh): (1 + x) * (1 - x)."""
    dtype, one = out_avals[0].dtype, arrays.full((), 1, out_avals[0].dtype)
    return [arrays.elementwise(g, "mul", dtype, arrays.elementwise(g, "add", dtype, one, args[0]),
                               arrays.elementwise(g, "sub", dtype, one, args[0]))]


def _integer_pow(g, params, args, out_avals):
    """x ** y by repeated squaring, in the order of JAX's own lowering; 1 / x ** -y for y < 0."""
    x, y, dtype = args[0], int(params["y"]), out_avals[0].dtype
    if y == 0:
        return [arrays.full(x.shape, 1, dtype)]
    n, acc, base = abs(y), None, x
    while n:
        if n & 1:
            acc = base if acc is None else arrays.elementwise(g, "mul", dtype, acc, base)
        n >>= 1
        if n:
            base = arrays.elementwise(g, "mul", dtype, base, base)
    if y < 0:
        acc = arrays.elementwise(g, "div", dtype, arrays.full((), 1, dtype), acc)
    return [acc]


def _clamp(g, params, args, out_avals):
    lo, x, hi = args
    dtype = out_avals[0].dtype
    return [arrays.elementwise(g, "min", dtype, arrays.elementwise(g, "max", dtype, x, lo), hi)]


RULES.update(round=_round, convert_element_type=_convert, square=_square, one_minus_square=_one_minus_square,
             integer_pow=_integer_pow, clamp=_clamp)


# -- shapes ------------------------------------------------------------------------------------
def _shape_rule(fn):
    def rule(g, params, args, out_avals):
        return [arrays.structural(lambda *d: fn(params, out_avals[0], *d), out_avals[0].dtype, *args)]

    return rule


def _broadcast_in_dim(params, aval, x):
    shape = [1] * len(aval.shape)
    for i, d in enumerate(params["broadcast_dimensions"]):
        shape[d] = x.shape[i]
    return np.broadcast_to(x.reshape(shape), aval.shape)


def _slice(params, aval, x):
    strides = params["strides"] or (1,) * x.ndim
    bounds = zip(params["start_indices"], params["limit_indices"], strides, strict=True)
    return x[tuple(slice(a, b, s) for a, b, s in bounds)]


def _reshape(params, aval, x):
    if params.get("dimensions") is not None:
        x = np.transpose(x, params["dimensions"])
    return x.reshape(aval.shape)


RULES.update(
    broadcast_in_dim=_shape_rule(_broadcast_in_dim),
    reshape=_shape_rule(_reshape),
    squeeze=_shape_rule(lambda p, aval, x: x.reshape(aval.shape)),
    expand_dims=_shape_rule(lambda p, aval, x: x.reshape(aval.shape)),
    transpose=_shape_rule(lambda p, aval, x: np.transpose(x, p["permutation"])),
    rev=_shape_rule(lambda p, aval, x: np.flip(x, tuple(p["dimensions"]))),
    slice=_shape_rule(_slice),
    concatenate=_shape_rule(lambda p, aval, *xs: np.concatenate(xs, axis=p["dimension"])),
)


def _split(g, params, args, out_avals):
    x, axis = args[0], params["axis"]
    cuts = np.cumsum(params["sizes"])[:-1]
    return [arrays.reshape_data(d, x.dtype) for d in np.split(x.data(), cuts, axis=axis)]


def _iota(g, params, args, out_avals):
    shape, dim = tuple(params["shape"]), params["dimension"]
    index = np.arange(shape[dim]).reshape([-1 if d == dim else 1 for d in range(len(shape))])
    return [Arr(params["dtype"], const=np.broadcast_to(index, shape).astype(params["dtype"]))]


def _unstack(g, params, args, out_avals):
    """jax >= 0.7: one array per index along ``axis`` (that axis dropped)."""
    x, axis = args[0], params["axis"]
    data = x.data()
    return [arrays.reshape_data(np.take(data, k, axis=axis), x.dtype) for k in range(data.shape[axis])]


RULES.update(split=_split, iota=_iota, unstack=_unstack)
# jax >= 0.7 emits ``stack`` (equal-shape operands joined along a new axis) where 0.6 emitted
# broadcast_in_dim and concatenate
RULES["stack"] = _shape_rule(lambda p, aval, *xs: np.stack(xs, axis=p["axis"]))


# -- reductions --------------------------------------------------------------------------------
def _reduce_rule(op, empty):
    def rule(g, params, args, out_avals):
        x, dtype = args[0], out_avals[0].dtype
        if any(x.shape[a] == 0 for a in params["axes"]):
            return [arrays.full(out_avals[0].shape, empty(np.dtype(dtype)), dtype)]
        return [arrays.fold_axis(g, op, dtype, x, params["axes"])]

    return rule


def _lowest(dtype):
    return -np.inf if dtype.kind == "f" else False if dtype.kind == "b" else np.iinfo(dtype).min


def _highest(dtype):
    return np.inf if dtype.kind == "f" else True if dtype.kind == "b" else np.iinfo(dtype).max


RULES.update(
    reduce_sum=_reduce_rule("add", lambda d: 0),
    reduce_prod=_reduce_rule("mul", lambda d: 1),
    reduce_max=_reduce_rule("max", _lowest),
    reduce_min=_reduce_rule("min", _highest),
    reduce_and=_reduce_rule("and", lambda d: True if d.kind == "b" else -1),
    reduce_or=_reduce_rule("or", lambda d: False if d.kind == "b" else 0),
    reduce_xor=_reduce_rule("xor", lambda d: False if d.kind == "b" else 0),
)


def _argminmax(better):
    """First index of the largest (smallest) element along one axis; a NaN counts as the extreme."""

    def rule(g, params, args, out_avals):
        (axis,) = params["axes"]
        x, index_dtype = args[0], np.dtype(params["index_dtype"])
        data = np.moveaxis(x.data(), axis, -1)
        best = arrays.reshape_data(data[..., 0], x.dtype)
        best_i = arrays.full(best.shape, 0, index_dtype)
        for k in range(1, data.shape[-1]):
            v = arrays.reshape_data(data[..., k], x.dtype)
            take = arrays.elementwise(g, better, np.bool_, v, best)
            if x.dtype.kind == "f":
                v_nan = arrays.elementwise(g, "ne", np.bool_, v, v)
                best_ok = arrays.elementwise(g, "eq", np.bool_, best, best)
                take = arrays.elementwise(g, "or", np.bool_, take,
                                          arrays.elementwise(g, "and", np.bool_, v_nan, best_ok))
            best = arrays.elementwise(g, "select", x.dtype, take, best, v)
            best_i = arrays.elementwise(g, "select", index_dtype, take, best_i, arrays.full((), k, index_dtype))
        return [best_i]

    return rule


def _cumulative(op):
    def rule(g, params, args, out_avals):
        x, axis = args[0], params["axis"]
        data = np.moveaxis(x.data(), axis, 0)
        order = range(data.shape[0] - 1, -1, -1) if params["reverse"] else range(data.shape[0])
        out, acc = [None] * data.shape[0], None
        for k in order:
            v = arrays.reshape_data(data[k, ...], x.dtype)
            acc = v if acc is None else arrays.elementwise(g, op, x.dtype, acc, v)
            out[k] = acc.data() if acc.const is not None else acc.objects()
        if any(o.dtype == object for o in out):
            out = [arrays.reshape_data(o, x.dtype).objects() for o in out]
        return [arrays.reshape_data(np.moveaxis(np.stack(out), 0, axis), x.dtype)]

    return rule


RULES.update(argmax=_argminmax("gt"), argmin=_argminmax("lt"), cumsum=_cumulative("add"),
             cumprod=_cumulative("mul"), cummax=_cumulative("max"), cummin=_cumulative("min"))


# -- contraction -------------------------------------------------------------------------------
def _dot_general(g, params, args, out_avals):
    """Batch dims, then the lhs's free dims, then the rhs's; each sum over the contracted index in order."""
    (lc, rc), (lb, rb) = params["dimension_numbers"]
    lhs, rhs = args
    dtype = np.dtype(out_avals[0].dtype)
    lf = [d for d in range(len(lhs.shape)) if d not in lc and d not in lb]
    rf = [d for d in range(len(rhs.shape)) if d not in rc and d not in rb]
    size = lambda shape, dims: int(np.prod([shape[d] for d in dims], dtype=np.int64))  # noqa: E731
    nb, nl, nr, nk = size(lhs.shape, lb), size(lhs.shape, lf), size(rhs.shape, rf), size(lhs.shape, lc)
    a = arrays.structural(lambda d: np.transpose(d, list(lb) + lf + list(lc)).reshape(nb, nl, nk), lhs.dtype, lhs)
    b = arrays.structural(lambda d: np.transpose(d, list(rb) + list(rc) + rf).reshape(nb, nk, nr), rhs.dtype, rhs)
    if lhs.dtype != dtype:
        a = arrays.elementwise(g, "cvt", dtype, a)
    if rhs.dtype != dtype:
        b = arrays.elementwise(g, "cvt", dtype, b)
    if nk == 0:
        acc = arrays.full((nb, nl, nr), 0, dtype)
    else:
        acc = None
        for k in range(nk):
            term = arrays.elementwise(g, "mul", dtype, arrays.structural(lambda d, k=k: d[:, :, k, None], dtype, a),
                                      arrays.structural(lambda d, k=k: d[:, None, k, :], dtype, b))
            acc = term if acc is None else arrays.elementwise(g, "add", dtype, acc, term)
    return [arrays.structural(lambda d: d.reshape(out_avals[0].shape), dtype, acc)]


RULES["dot_general"] = _dot_general


def unsupported(name: str):
    """A rule that refuses its primitive by name."""

    def rule(g, params, args, out_avals):
        raise UnsupportedPrimitive(name)

    return rule
