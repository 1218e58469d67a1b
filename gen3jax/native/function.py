"""The callable around a built library: pytrees in, one packed buffer per dtype, ctypes, pytrees out.

A call flattens its arguments (their structure must be the example's), writes every leaf into
its slot of a preallocated input buffer (one per dtype: the one copy the ABI needs, with NumPy's
casting; Python scalars, NumPy and JAX arrays alike), calls the C function once through ctypes and
returns read-only NumPy arrays (scalars for shape ()), views of one fresh read-only copy of each output
buffer. A single call keeps the interpreter (the GIL) while the C runs: it is straight-line code of
microseconds, and releasing the GIL around it would hand the interpreter to another thread (a page's, a
watchdog's) that a 1 kHz loop must then wait for, up to the switch interval or longer if that thread lost its
CPU; the batched calls, long, release it.
A top-level argument passed again as the same object is not written again when all its leaves are
immutable (JAX arrays, scalars, read-only arrays): a controller's gains cost nothing to pass again.
A part of the last result passed back (the state of ``(state, command)``) is copied buffer to buffer
in one slice per contiguous run. One call at a time per callable (a lock).
"""

from __future__ import annotations

import ctypes
import hashlib
import threading

import jax
import numpy as np

from gen3jax.native import compiler
from gen3jax.native.emit import Layout
from gen3jax.native.errors import NativeError

_SCALARS = (float, int, bool)
_frombuffer = np.frombuffer  # of ``bytes``: a read-only array, made in one step


def _immutable(x) -> bool:
    t = type(x)
    if t is np.ndarray:
        return not x.flags.writeable
    return t in _SCALARS or isinstance(x, np.generic | jax.Array)


def _shape(x) -> tuple:
    t = type(x)
    return x.shape if t is np.ndarray else () if t in _SCALARS else np.shape(x)


class NativeFunction:
    """``fn(*args)`` running the compiled C function; attributes describe the build.

    Attributes:
      backend: ``"native"``.
      path: the shared library.
      info: build facts (``cached``, ``trace_s``, ``compile_s``, ``load_s``, ``nodes``, ``flags``).
      note: None (a fallback's reason on :class:`XlaFunction`).
    """

    backend = "native"
    note = None

    def __init__(self, path, symbol: str, layout: Layout, in_tree, out_tree, info: dict):
        self.path, self.layout, self.in_tree, self.out_tree, self.info = path, layout, in_tree, out_tree, dict(info)
        self._lib = compiler.load_library(path)  # the bytes checked against the entry's digest, then loaded
        # a prototype of the Python calling convention: the call keeps the GIL (module docstring)
        self._fn = ctypes.PYFUNCTYPE(None, ctypes.c_void_p, ctypes.c_void_p)((symbol, self._lib))
        batch = getattr(self._lib, symbol + "_batch")
        batch.restype, batch.argtypes = None, [ctypes.c_int64, ctypes.c_void_p, ctypes.c_void_p]
        self._batch = batch
        self._symbol, self._vector = symbol, None
        self._in, self._out = layout.buffers("in"), layout.buffers("out")
        self._out_dtypes = [b.dtype for b in self._out]
        self._in_ptrs = (ctypes.c_void_p * max(len(self._in), 1))(*[b.ctypes.data for b in self._in])
        self._out_ptrs = (ctypes.c_void_p * max(len(self._out), 1))(*[b.ctypes.data for b in self._out])
        self._args = (ctypes.addressof(self._in_ptrs), ctypes.addressof(self._out_ptrs))
        self._views = [self._in[s.group][s.offset : s.offset + s.size].reshape(s.shape) for s in layout.in_slots]
        self._shapes = [s.shape for s in layout.in_slots]
        self._out_index = [(s.group, s.offset if s.shape == () else
                            slice(s.offset, s.offset + s.size), None if len(s.shape) <= 1 else s.shape)
                           for s in layout.out_slots]
        # The structure and leaf span of each top-level argument (the example's).
        self._arg_trees = in_tree.children()
        self._arg_spans, start = [], 0
        for child in self._arg_trees:
            self._arg_spans.append((start, start + child.num_leaves))
            start += child.num_leaves
        self._single = [t.num_nodes == 1 and t.num_leaves == 1 for t in self._arg_trees]
        self._writers = [_arg_writer(t, self._views[a:b], self._shapes[a:b])
                         for t, (a, b) in zip(self._arg_trees, self._arg_spans, strict=True)]
        self._last = [None] * len(self._arg_spans)
        self._seen = [None] * len(self._arg_spans)
        self._mutable = [None] * len(self._arg_spans)
        self._plans = _feedback_plans(layout, self._arg_trees, self._arg_spans, out_tree, self._in)
        self._returned = [None] * len(out_tree.children()) if any(p is not None for p in self._plans) else []
        self._prev = None
        self._build = _result_builder(out_tree, layout)
        self._lock = threading.Lock()
        # Arrays in, one array out (the dynamics): a shorter path, no pytree work.
        single_out = out_tree.num_nodes == 1 and out_tree.num_leaves == 1 and layout.out_slots[0].size > 0
        self._simple = all(self._single) and single_out
        self._out_shape = layout.out_slots[0].shape if single_out else None

    def _write(self, args) -> None:
        if len(args) != len(self._arg_spans):
            raise NativeError(f"gen3jax.native: expected {len(self._arg_spans)} arguments, got {len(args)}")
        last, seen, mutable, writers = self._last, self._seen, self._mutable, self._writers
        for i, arg in enumerate(args):
            if arg is last[i]:
                continue
            plan = self._plans[i]
            if plan is not None and arg is self._returned[plan[0]]:  # the state this function returned
                prev = self._prev
                for dst, group, src in plan[1]:
                    dst[...] = prev[group][src]
                last[i] = arg
                continue
            if arg is not seen[i] or arg is mutable[i]:  # a new object (or one known to be mutable)
                seen[i] = arg
                if writers[i] is not None and writers[i](arg):
                    continue
            keep = self._write_leaves(i, arg)  # seen twice in a row: is it immutable?
            last[i] = arg if keep else None
            mutable[i] = None if keep else arg

    def _write_leaves(self, i: int, arg) -> bool:
        """Argument ``i`` leaf by leaf, its structure checked; whether all its leaves are immutable."""
        views, shapes = self._views, self._shapes
        a, b = self._arg_spans[i]
        leaves, tree = jax.tree_util.tree_flatten(arg)
        if tree != self._arg_trees[i]:
            raise NativeError(f"gen3jax.native: argument {i} has structure {tree}, built for {self._arg_trees[i]}")
        keep = True
        for k, x in zip(range(a, b), leaves, strict=True):
            shape = _shape(x)
            if shape != shapes[k]:
                raise NativeError(f"gen3jax.native: argument {i} leaf {k - a} has shape {shape}, built for {shapes[k]}")
            views[k][...] = x
            keep = keep and _immutable(x)
        return keep

    def __call__(self, *args):
        if self._simple:
            if len(args) != len(self._views):
                raise NativeError(f"gen3jax.native: expected {len(self._views)} arguments, got {len(args)}")
            with self._lock:
                for v, shape, x in zip(self._views, self._shapes, args):  # noqa: B905  (lengths checked)
                    if (x.shape if type(x) is np.ndarray else _shape(x)) != shape:
                        raise NativeError(f"gen3jax.native: an argument has shape {_shape(x)}, built for {shape}")
                    v[...] = x
                self._fn(*self._args)
                out = _frombuffer(self._out[0].tobytes(), self._out_dtypes[0])  # a read-only copy
            return out if len(self._out_shape) == 1 else out.reshape(self._out_shape)
        with self._lock:
            self._write(args)
            self._fn(*self._args)
            flat = [_frombuffer(b.tobytes(), t) for b, t in zip(self._out, self._out_dtypes)]  # noqa: B905 (read-only)
            if self._build is not None:
                out = self._build(*flat)
            else:
                leaves = [flat[g][i] if shape is None else flat[g][i].reshape(shape) for g, i, shape in self._out_index]
                out = jax.tree_util.tree_unflatten(self.out_tree, leaves)
            if self._returned:
                self._returned = list(out)
                self._prev = flat
        return out

    def batch(self, *args):
        """The function over a batch: every leaf of every argument with a leading axis of length n.

        The leaves are packed into one (n, record) array per dtype, the C loop runs over the records
        on this thread, and the outputs come back with the leading axis (one C call per batch).
        """
        leaves, tree = jax.tree_util.tree_flatten(args)
        if tree != self.in_tree:
            raise NativeError(f"gen3jax.native: arguments have structure {tree}, built for {self.in_tree}")
        n = int(np.shape(leaves[0])[0]) if leaves else 1
        layout = self.layout
        ins = layout.buffers("in", n)
        for s, x in zip(layout.in_slots, leaves, strict=True):
            x = np.asarray(x)
            if x.shape != (n, *s.shape):
                raise NativeError(f"gen3jax.native: batched leaf of shape {x.shape}, built for (n, *{s.shape})")
            ins[s.group][:, s.offset : s.offset + s.size] = x.reshape(n, s.size)
        outs = layout.buffers("out", n)
        in_ptrs = (ctypes.c_void_p * max(len(ins), 1))(*[b.ctypes.data for b in ins])
        out_ptrs = (ctypes.c_void_p * max(len(outs), 1))(*[b.ctypes.data for b in outs])
        done = 0
        vbatch, lanes = self._vector_batch()
        if vbatch is not None and n >= lanes:
            vbatch(n, ctypes.addressof(in_ptrs), ctypes.addressof(out_ptrs))
            done = n - n % lanes
        if done < n:
            rest_in = (ctypes.c_void_p * len(ins))(*[b[done:].ctypes.data for b in ins])
            rest_out = (ctypes.c_void_p * len(outs))(*[b[done:].ctypes.data for b in outs])
            self._batch(n - done, ctypes.addressof(rest_in), ctypes.addressof(rest_out))
        results = [outs[s.group][:, s.offset : s.offset + s.size].reshape(n, *s.shape) for s in layout.out_slots]
        return jax.tree_util.tree_unflatten(self.out_tree, results)

    def _vector_batch(self):
        """The SIMD batch function and its lanes (compiled from the stored source on first use), or (None, 1)."""
        if self._vector is None:
            self._vector = (None, 1)
            name = self.info.get("batch_source")
            source_path = self.path.parent / name if name else None
            data = source_path.read_bytes() if source_path is not None and source_path.is_file() else b""
            if data and hashlib.sha256(data).hexdigest() == self.info.get("batch_sha256"):  # else: no batch form
                source, lanes = data.decode(), int(self.info["batch_lanes"])
                flags = tuple(self.info.get("flags", "").split())
                if lanes * self.layout.in_groups[0].itemsize > 16 and "-march=native" not in flags:
                    flags += ("-march=native",)  # the vector width was chosen for this processor
                cc = compiler.find_compiler()
                path = self.path.parent / f"{compiler.library_key(source, cc, flags)}.so"
                if not compiler.library_ok(path):
                    compiler.compile_library(source, path, cc, flags)
                lib = compiler.load_library(path)
                fn = getattr(lib, self._symbol + "_vbatch")
                fn.restype, fn.argtypes = None, [ctypes.c_int64, ctypes.c_void_p, ctypes.c_void_p]
                self._vector = (fn, lanes, lib)
        return self._vector[:2]

    def __repr__(self):
        return f"NativeFunction({self.path.name}, {self.info.get('nodes')} nodes)"


def _result_builder(out_tree, layout: Layout):
    """A generated ``build(f0, f1, ...)`` that makes the result pytree from the output copies, or None.

    For results made of tuples, named tuples, lists, dicts and None (a controller's state and
    command): each leaf a view written out as a constant slice, each named tuple made by
    ``tuple.__new__``; 3-4x faster than ``jax.tree_util.tree_unflatten`` of a list of views.
    """
    env, slots = {"_new": tuple.__new__}, iter(layout.out_slots)

    def expr(tree) -> str:
        if tree.num_nodes == 1 and tree.num_leaves == 1:
            s = next(slots)
            if s.shape == ():
                return f"f{s.group}[{s.offset}]"
            view = f"f{s.group}[{s.offset}:{s.offset + s.size}]"
            return view if len(s.shape) == 1 else f"{view}.reshape({s.shape!r})"
        data = tree.node_data()
        if data is None or data[0] is type(None):
            return "None"
        kind, aux = data
        parts = [expr(c) for c in tree.children()]
        if kind is tuple:
            return "(" + "".join(p + ", " for p in parts) + ")"
        if kind is list:
            return "[" + ", ".join(parts) + "]"
        if kind is dict:
            env[f"_k{len(env)}"] = tuple(aux)
            return f"dict(zip(_k{len(env) - 1}, ({''.join(p + ', ' for p in parts)})))"
        if isinstance(kind, type) and issubclass(kind, tuple) and hasattr(kind, "_fields"):
            name = f"_t{len(env)}"
            env[name] = kind
            return f"_new({name}, ({''.join(p + ', ' for p in parts)}))"
        raise LookupError(kind)

    try:
        body = expr(out_tree)
    except LookupError:  # another pytree node type: jax.tree_util.tree_unflatten
        return None
    args = ", ".join(f"f{g}" for g in range(len(layout.out_groups)))
    exec(f"def build({args}):\n    return {body}\n", env)  # noqa: S102  (code written here, from the layout)
    return env["build"]


def _arg_writer(tree, views, shapes):
    """A generated ``write(arg) -> bool`` storing an argument's leaves into their views, or None.

    For arguments made of tuples, named tuples, None and array or scalar leaves (a feedback sample,
    a controller state): the container types and leaf shapes are checked inline; False (nothing
    trusted, the caller writes leaf by leaf and raises the precise error) on any mismatch.
    """
    env = {"_nd": np.ndarray, "_shape": _shape, "_scalars": _SCALARS}
    lines, counter = [], iter(range(len(views)))

    def visit(tree, ref: str) -> None:
        if tree.num_nodes == 1 and tree.num_leaves == 1:
            k = next(counter)
            env[f"_v{k}"], env[f"_s{k}"] = views[k], shapes[k]
            lines.append(f"    x = {ref}")
            lines.append(f"    if (x.shape if type(x) is _nd else _shape(x) if type(x) in _scalars or "
                         f"not isinstance(x, (tuple, list, dict)) else None) != _s{k}:\n        return False")
            lines.append(f"    _v{k}[...] = x")
            return
        data = tree.node_data()
        if data is None or data[0] is type(None):
            lines.append(f"    if {ref} is not None:\n        return False")
            return
        kind = data[0]
        if not (isinstance(kind, type) and issubclass(kind, tuple)):
            raise LookupError(kind)
        name = f"n{len(lines)}"
        env[f"_t{name}"] = kind
        lines.append(f"    {name} = {ref}")
        lines.append(f"    if type({name}) is not _t{name}:\n        return False")
        for j, child in enumerate(tree.children()):
            visit(child, f"{name}[{j}]")

    try:
        visit(tree, "arg")
    except LookupError:
        return None
    exec("def write(arg):\n" + "\n".join(lines) + "\n    return True\n", env)  # noqa: S102  (generated here)
    return env["write"]


def _feedback_plans(layout: Layout, arg_trees, arg_spans, out_tree, in_buffers) -> list:
    """Per argument: None, or (output child j, copies) when it may be output child j passed back.

    A state returned by the function and passed in again is copied buffer to buffer, one slice per
    contiguous run, instead of leaf by leaf (its leaves are read-only views of the returned copy).
    """
    plans = [None] * len(arg_trees)
    root = out_tree.node_data()
    if out_tree.num_nodes <= 1 or root is None or not (isinstance(root[0], type) and issubclass(root[0], tuple)):
        return plans  # only a tuple result, such as (state, command), is indexed by position
    children = out_tree.children()
    out_spans, start = [], 0
    for c in children:
        out_spans.append((start, start + c.num_leaves))
        start += c.num_leaves
    for i, tree in enumerate(arg_trees):
        for j, child in enumerate(children):
            if child != tree or child.num_leaves == 0:
                continue
            ins = layout.in_slots[arg_spans[i][0] : arg_spans[i][1]]
            outs = layout.out_slots[out_spans[j][0] : out_spans[j][1]]
            if any(a.shape != b.shape or a.dtype != b.dtype for a, b in zip(ins, outs, strict=True)):
                continue
            runs = []  # [in group, in start, out group, out start, size], merged while contiguous
            for a, b in zip(ins, outs, strict=True):
                r = runs[-1] if runs else None
                if r and r[0] == a.group and r[2] == b.group and r[1] + r[4] == a.offset and r[3] + r[4] == b.offset:
                    r[4] += a.size
                else:
                    runs.append([a.group, a.offset, b.group, b.offset, a.size])
            copies = [(in_buffers[g][o : o + n], og, slice(oo, oo + n)) for g, o, og, oo, n in runs]
            plans[i] = (j, copies)
            break
    return plans


class XlaFunction:
    """The XLA fallback with the native callable's attributes (``backend = "xla"``, ``note`` = the reason)."""

    backend = "xla"

    def __init__(self, fn, note: str | None):
        self._fn = jax.jit(fn)
        self._vmapped = jax.jit(jax.vmap(fn))
        self.note = note
        self.info = {}

    def __call__(self, *args):
        return self._fn(*args)

    def batch(self, *args):
        """``jax.vmap`` of the function (the native callable's :meth:`NativeFunction.batch`)."""
        return self._vmapped(*args)

    def __repr__(self):
        return f"XlaFunction(note={self.note!r})"
