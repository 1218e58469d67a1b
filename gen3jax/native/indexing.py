"""Rules of the indexing primitives: gather, scatter (set, add, mul, min, max), pad, dynamic (update) slice.

Indices must be constants once the model is folded in (``x[-1]``, ``.at[idx].set`` with a fixed
``idx``, ``jacfwd``'s bases); an index known only at run time is refused by name, except for the
starts of a dynamic slice (a delay line's ``buffer[delay]``), which select among every window. Out-of-bounds
starts follow XLA: gather and dynamic slices clamp (``FILL_OR_DROP`` gathers the fill value
instead), ``FILL_OR_DROP`` scatters drop the update.
"""

from __future__ import annotations

import itertools

import numpy as np

from gen3jax.native import arrays
from gen3jax.native.arrays import Arr
from gen3jax.native.errors import UnsupportedPrimitive
from gen3jax.native.rules import RULES


def _const_indices(arr: Arr, primitive: str) -> np.ndarray:
    if arr.const is None:
        raise UnsupportedPrimitive(primitive, "indices computed at run time")
    return arr.const.astype(np.int64)


def _is_fill(mode) -> bool:
    return "FILL_OR_DROP" in str(mode)


def _gather(g, params, args, out_avals):
    operand, indices = args[0], _const_indices(args[1], "gather")
    dn, sizes = params["dimension_numbers"], tuple(params["slice_sizes"])
    dtype = out_avals[0].dtype
    data = operand.data()
    batch_shape = indices.shape[:-1]
    drop = set(dn.collapsed_slice_dims) | set(dn.operand_batching_dims)
    offset_shape = tuple(s for d, s in enumerate(sizes) if d not in drop)
    fill = params.get("fill_value")
    if fill is None:
        fill = np.nan if np.dtype(dtype).kind == "f" else 0
    out = np.empty(batch_shape + offset_shape, data.dtype)
    for b in itertools.product(*map(range, batch_shape)):
        start = np.zeros(data.ndim, np.int64)
        for k, d in enumerate(dn.start_index_map):
            start[d] = indices[b + (k,)]
        for od, idim in zip(dn.operand_batching_dims, dn.start_indices_batching_dims, strict=True):
            start[od] = b[idim]
        limit = np.asarray(data.shape) - np.asarray(sizes)
        if _is_fill(params["mode"]) and (np.any(start < 0) or np.any(start > limit)):
            out[(*b, Ellipsis)] = fill
            continue
        start = np.clip(start, 0, limit)
        window = data[tuple(slice(s, s + n) for s, n in zip(start, sizes, strict=True))]
        out[(*b, Ellipsis)] = window.reshape(offset_shape)
    nb = len(batch_shape)
    out = np.moveaxis(out, list(range(nb, nb + len(offset_shape))), list(dn.offset_dims))
    return [arrays.reshape_data(out, dtype) if out.dtype != object else arrays.from_objects(dtype, out)]


def _scatter_rule(combine):
    def rule(g, params, args, out_avals):
        operand, indices, updates = args[0], _const_indices(args[1], "scatter"), args[2]
        dn, dtype = params["dimension_numbers"], np.dtype(out_avals[0].dtype)
        out = operand.objects().copy()
        upd = updates.objects()
        window_dims = list(dn.update_window_dims)
        scatter_dims = [d for d in range(upd.ndim) if d not in window_dims]
        inserted = set(dn.inserted_window_dims) | set(dn.operand_batching_dims)
        full_window = [d for d in range(out.ndim) if d not in inserted]
        for b in itertools.product(*[range(upd.shape[d]) for d in scatter_dims]):
            start = np.zeros(out.ndim, np.int64)
            for k, d in enumerate(dn.scatter_dims_to_operand_dims):
                start[d] = indices[b + (k,)]
            for od, idim in zip(dn.operand_batching_dims, dn.scatter_indices_batching_dims, strict=True):
                start[od] = b[idim]
            select = [slice(None)] * upd.ndim
            for d, i in zip(scatter_dims, b, strict=True):
                select[d] = slice(i, i + 1)
            window = upd[(*select, Ellipsis)].reshape([upd.shape[d] for d in window_dims])
            shape = np.ones(out.ndim, np.int64)
            shape[full_window] = window.shape
            limit = np.asarray(out.shape) - shape
            if np.any(start < 0) or np.any(start > limit):
                if _is_fill(params["mode"]):
                    continue
                start = np.clip(start, 0, limit)
            region = tuple(slice(s, s + n) for s, n in zip(start, shape, strict=True))
            window = window.reshape(tuple(shape))
            if combine is None:
                out[region] = window
            else:
                old = arrays.from_objects(dtype, out[region].copy())
                out[region] = arrays.elementwise(g, combine, dtype, old, arrays.from_objects(dtype, window)).objects()
        return [arrays.from_objects(dtype, out)]

    return rule


def _pad(g, params, args, out_avals):
    operand, value = args
    dtype, shape = out_avals[0].dtype, tuple(out_avals[0].shape)
    symbolic = operand.const is None or value.const is None
    data = operand.objects() if symbolic else operand.const
    fill = value.objects()[()] if symbolic else value.const[()]
    out = np.empty(shape, object if symbolic else data.dtype)
    out[...] = fill
    src, dst = [], []
    for n, size, (lo, _hi, interior) in zip(data.shape, shape, params["padding_config"], strict=True):
        pos = lo + np.arange(n) * (interior + 1)
        keep = (pos >= 0) & (pos < size)
        src.append(np.nonzero(keep)[0])
        dst.append(pos[keep])
    out[np.ix_(*dst)] = data[np.ix_(*src)]
    return [arrays.reshape_data(out, dtype) if not symbolic else arrays.from_objects(dtype, out)]


def _starts(args, shape, sizes, primitive):
    starts = [int(_const_indices(a, primitive)) for a in args]
    return [min(max(s, 0), n - k) for s, n, k in zip(starts, shape, sizes, strict=True)]


def _dynamic_slice(g, params, args, out_avals):
    operand, sizes = args[0], tuple(params["slice_sizes"])
    if all(a.const is not None for a in args[1:]):
        starts = _starts(args[1:], operand.shape, sizes, "dynamic_slice")
        region = tuple(slice(s, s + k) for s, k in zip(starts, sizes, strict=True))
        return [arrays.structural(lambda d: d[region], operand.dtype, operand)]
    return [_run_time_slice(g, operand, args[1:], sizes)]


def _run_time_slice(g, operand: Arr, start_args, sizes) -> Arr:
    """A dynamic slice whose starts are known at run time only: every clamped start a window, one chosen
    by selects on ``clamp(start, 0, n - k) == s`` (as XLA clamps); the window of start 0 where none holds."""
    options = []  # per dimension: [(start, condition Arr or None)]
    for a, n, k in zip(start_args, operand.shape, sizes, strict=True):
        if a.const is not None:
            options.append([(min(max(int(a.const), 0), n - k), None)])
            continue
        dtype = np.dtype(a.dtype)
        clamped = arrays.elementwise(g, "min", dtype, arrays.elementwise(g, "max", dtype, a, arrays.full((), 0, dtype)),
                                     arrays.full((), n - k, dtype))
        options.append([(s, arrays.elementwise(g, "eq", np.bool_, clamped, arrays.full((), s, dtype)))
                        for s in range(n - k + 1)])
    out = None
    for combination in itertools.product(*options):
        region = tuple(slice(s, s + k) for (s, _), k in zip(combination, sizes, strict=True))
        window = arrays.structural(lambda d, region=region: d[region], operand.dtype, operand)
        if out is None:
            out = window
            continue
        conditions = [c for _, c in combination if c is not None]
        chosen = conditions[0]
        for c in conditions[1:]:
            chosen = arrays.elementwise(g, "and", np.bool_, chosen, c)
        out = arrays.elementwise(g, "select", operand.dtype, chosen, out, window)
    return out


def _dynamic_update_slice(g, params, args, out_avals):
    operand, update = args[0], args[1]
    starts = _starts(args[2:], operand.shape, update.shape, "dynamic_update_slice")
    region = tuple(slice(s, s + k) for s, k in zip(starts, update.shape, strict=True))
    if operand.const is not None and update.const is not None:
        out = operand.const.copy()
        out[region] = update.const
        return [Arr(operand.dtype, const=out)]
    out = operand.objects().copy()
    out[region] = update.objects()
    return [arrays.from_objects(operand.dtype, out)]


RULES.update({
    "gather": _gather, "scatter": _scatter_rule(None), "scatter-add": _scatter_rule("add"),
    "scatter_add": _scatter_rule("add"), "scatter-mul": _scatter_rule("mul"), "scatter_mul": _scatter_rule("mul"),
    "scatter-min": _scatter_rule("min"), "scatter_min": _scatter_rule("min"), "scatter-max": _scatter_rule("max"),
    "scatter_max": _scatter_rule("max"), "pad": _pad, "dynamic_slice": _dynamic_slice,
    "dynamic_update_slice": _dynamic_update_slice,
})
