"""Build native callables: trace to C (:func:`lower`), compile or find in the cache, load (:func:`jit`, :func:`build`).

``jit(fn, *example_args)`` returns a callable with ``fn``'s signature (pytrees in and out) that
runs compiled C. ``fn`` closes over its static parts (the model: its numbers become constants of
the C code); the example arguments give the shapes and dtypes of the traced ones (their values
do not matter). ``backend``: ``"native"`` (raise :class:`gen3jax.native.errors.NativeError` when
it cannot be built), ``"auto"`` (the XLA function instead, with the one-line reason in its
``note``, also issued as a :class:`NativeFallback` warning, once per reason in a process), ``"xla"``
(``jax.jit``).

Cache (:mod:`gen3jax.native.compiler`): the library is stored by a hash of its source, the
compiler and the flags. A second key finds it without tracing where the function can be
described for certain (:mod:`gen3jax.native.keys`: gen3jax functions and partials of them over
models, configs and arrays); that index maps it to the library, the buffer layout and the output
structure, so a second process loads a library in milliseconds. No entry is trusted by its name: a
library is used only when its bytes match the SHA-256 stored beside it (:func:`gen3jax.native.compiler.load_library`
loads those very bytes), an index that does not unpickle into a well-formed entry of its own key (a file
copied from another key's) is ignored, and either
way the entry is built again (and rewritten). An interrupted build kills its compilers.
"""

from __future__ import annotations

import atexit
import concurrent.futures
import dataclasses
import hashlib
import os
import pathlib
import pickle
import shutil
import sys
import tempfile
import threading
import time
import warnings

import jax
import numpy as np

from gen3jax.native import arrays, compiler, emit, keys, split, trace, vector
from gen3jax.native.errors import NativeError, UnknownBackend
from gen3jax.native.function import NativeFunction, XlaFunction
from gen3jax.native.graph import Graph

SYMBOL = "gen3jax_native_fn"
BACKENDS = ("auto", "native", "xla")
INDEX_VERSION = 1


def check_backend(backend) -> str:
    """``backend`` if it is one of :data:`BACKENDS`, else :class:`gen3jax.native.errors.UnknownBackend` (one line)."""
    if not (isinstance(backend, str) and backend in BACKENDS):
        raise UnknownBackend(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    return backend


class NativeFallback(UserWarning):
    """Issued when ``backend="auto"`` falls back to XLA (the message is the one-line reason)."""


@dataclasses.dataclass(frozen=True)
class Lowered:
    """A traced function as C: ``source`` defines ``SYMBOL`` with the buffers of ``layout``."""

    source: str
    layout: emit.Layout
    in_tree: object
    out_tree: object
    nodes: int
    """Live scalar operations (inputs excluded)."""
    trace_s: float
    batch_source: str | None = None
    """The SIMD batched form (:mod:`gen3jax.native.vector`), where it applies."""
    batch_lanes: int = 1
    """States per vector of ``batch_source``."""


def _dtype_of(x) -> np.dtype:
    """The dtype of an array or a Python scalar (``np.result_type`` of an array warns under NumPy >= 2.5)."""
    return np.dtype(x.dtype) if hasattr(x, "dtype") else np.result_type(x)


def _cast(example_args, dtype):
    if dtype is None:
        return example_args
    dtype = np.dtype(dtype)

    def cast(x):
        return np.asarray(x, dtype) if np.issubdtype(_dtype_of(x), np.floating) else x

    return jax.tree_util.tree_map(cast, example_args)


@dataclasses.dataclass(frozen=True)
class Traced:
    """A traced function as a scalar graph: ``outputs`` (flat, C order of each output leaf, leaves in
    ``out_tree``'s order) are constants or nodes of ``graph`` whose ``in`` nodes are ``(leaf, index)`` of the
    flat inputs (:mod:`gen3jax.native.emit`)."""

    graph: Graph
    outputs: list
    in_avals: tuple
    """(shape, dtype) of each flat input leaf."""
    out_avals: tuple
    """(shape, dtype) of each flat output leaf."""
    in_tree: object
    out_tree: object
    live: list
    """:func:`gen3jax.native.emit.live_nodes` of the outputs."""
    trace_s: float

    @property
    def nodes(self) -> int:
        """Live scalar operations (inputs excluded)."""
        return sum(1 for i in self.live if self.graph.nodes[i].op != "in")


def trace_graph(fn, *example_args) -> Traced:
    """Trace ``fn`` on the example arguments to a jaxpr and evaluate it element by element (module docstring)."""
    start = time.perf_counter()
    closed, out_shape = jax.make_jaxpr(fn, return_shape=True)(*example_args)
    for aval in closed.in_avals:
        if np.dtype(aval.dtype).char not in emit.C_TYPES:
            raise NativeError(f"gen3jax.native: inputs of dtype {np.dtype(aval.dtype).name} are not supported")
    _, in_tree = jax.tree_util.tree_flatten(example_args)
    out_structs, out_tree = jax.tree_util.tree_flatten(out_shape)
    g = Graph()
    inputs = []
    for k, aval in enumerate(closed.in_avals):
        dtype = np.dtype(aval.dtype)
        cells = np.empty(aval.shape, object)
        cells.reshape(-1)[:] = [g.input(dtype, k, i) for i in range(cells.size)]
        inputs.append(arrays.Arr(dtype, objs=cells))
    with np.errstate(all="ignore"):
        outs = trace.evaluate_closed(g, closed, inputs)
        flat = [g.materialize(v) for out in outs for v in out.objects().reshape(-1)]
    in_avals = tuple((tuple(a.shape), np.dtype(a.dtype)) for a in closed.in_avals)
    out_avals = tuple((tuple(s.shape), np.dtype(s.dtype)) for s in out_structs)
    return Traced(g, flat, in_avals, out_avals, in_tree, out_tree, emit.live_nodes(flat), time.perf_counter() - start)


def lower(fn, *example_args) -> Lowered:
    """Trace ``fn`` on the example arguments to a jaxpr, evaluate it element by element, emit C."""
    traced = trace_graph(fn, *example_args)
    g, flat, live = traced.graph, traced.outputs, traced.live
    layout = emit.Layout.of(traced.in_avals, traced.out_avals)
    nodes = traced.nodes
    if nodes > split.SPLIT_ABOVE:  # several files, compiled side by side
        source = split.split_source(g, flat, layout, SYMBOL, live)
    else:
        source = emit.source(g, flat, layout, SYMBOL, live)
    batch, lanes = None, 1
    if vector.vectorizable(g, live, layout):
        lanes = vector.lanes_for(layout.in_groups[0], compiler.processor_identity())
        batch = vector.batch_source(g, flat, layout, SYMBOL, live, lanes)
    return Lowered(source, layout, traced.in_tree, traced.out_tree, nodes, traced.trace_s, batch, lanes)


_PRIVATE_DIR = None
_PRIVATE_LOCK = threading.Lock()


def _private_dir() -> pathlib.Path:
    """A per-process directory for ``cache=False`` builds, removed at exit."""
    global _PRIVATE_DIR
    with _PRIVATE_LOCK:
        if _PRIVATE_DIR is None:
            _PRIVATE_DIR = pathlib.Path(tempfile.mkdtemp(prefix="gen3jax-native-"))
            atexit.register(shutil.rmtree, _PRIVATE_DIR, True)
        return _PRIVATE_DIR


def _cache_directory(cache_path) -> pathlib.Path | None:
    """The cache directory, created if needed; None (after a warning) where it cannot be written."""
    try:
        directory = compiler.cache_dir(cache_path)
        directory.mkdir(parents=True, exist_ok=True, mode=0o700)
        with tempfile.TemporaryFile(dir=directory):
            pass
    except (OSError, RuntimeError) as err:
        warnings.warn(f"gen3jax.native: cache directory unusable ({err}); building without the cache",
                      RuntimeWarning, stacklevel=_caller_level())
        return None
    return directory


def _fast_key(fn, example_args, key, cc: str, flags: tuple) -> str | None:
    leaves, tree = jax.tree_util.tree_flatten(example_args)
    avals = [(type(x).__name__, np.shape(x), _dtype_of(x).str) for x in leaves]
    fingerprint = keys.function_fingerprint(fn, extra=(key, str(tree), avals))
    if fingerprint is None:
        return None
    text = ";".join([fingerprint, keys.environment(), compiler.compiler_identity(cc), " ".join(flags),
                     compiler.processor_identity(), str(INDEX_VERSION)])
    return hashlib.sha256(text.encode()).hexdigest()


def _write_atomic(path: pathlib.Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _load_index(directory: pathlib.Path, fast: str | None, in_tree):
    if fast is None:
        return None
    index = directory / f"{fast}.idx"
    try:
        entry = pickle.loads(index.read_bytes())
        library = entry["library"]
        ok = (isinstance(entry, dict) and entry.get("version") == INDEX_VERSION and entry.get("key") == fast
              and isinstance(library, str)
              and len(library) == 64 and all(c in "0123456789abcdef" for c in library)
              and isinstance(entry["info"], dict) and isinstance(entry["layout"], emit.Layout))
    except Exception:  # noqa: BLE001  (a truncated or foreign index is a miss: the entry is built again)
        return None
    path = directory / f"{library}.so"
    if not ok or not compiler.library_ok(path):
        return None
    start = time.perf_counter()
    try:
        out_tree = jax.tree_util.tree_structure(entry["out_skeleton"])
        info = {**entry["info"], "cached": True, "trace_s": 0.0, "compile_s": 0.0}
        fn = NativeFunction(path, SYMBOL, entry["layout"], in_tree, out_tree, info)
    except (NativeError, OSError, AttributeError, TypeError, ValueError):  # changed since the check: rebuilt
        return None
    fn.info["load_s"] = time.perf_counter() - start
    return fn


@dataclasses.dataclass
class _Job:
    name: str
    fn: object
    args: tuple
    fast: str | None = None
    lowered: Lowered | None = None
    result: object = None
    error: Exception | None = None


def build(functions: dict, *, dtype=None, opt_level=compiler.DEFAULT_OPT, backend: str = "auto", cache: bool = True,
          cache_path=None, key=None, jobs: int | None = None) -> dict:
    """Native callables for ``{name: (fn, example_args)}``, compiled in parallel (``jobs`` compilers).

    Tracing is serial (Python); the compilers run side by side (``jobs`` default: the CPU count).
    Every entry gets a callable: native, or with ``backend="auto"`` the XLA fallback whose ``note``
    says why (``backend="native"`` raises the first error instead). See :func:`jit` for the options.
    """
    check_backend(backend)
    specs = {name: (fn, tuple(_cast(args, dtype))) for name, (fn, args) in functions.items()}
    if backend == "xla":
        return {name: XlaFunction(fn, None) for name, (fn, _) in specs.items()}
    jobs_ = [_Job(name, fn, args) for name, (fn, args) in specs.items()]
    try:
        cc = compiler.find_compiler()
        flags = compiler.flags_of(opt_level)
        compiler.compiler_identity(cc)
    except NativeError as err:
        if backend == "native":
            raise
        return {j.name: _fallback(j.fn, err) for j in jobs_}
    directory = _cache_directory(cache_path) if cache else None
    if directory is None:  # no cache asked for, or none usable: a private directory
        directory, cache = _private_dir(), False
    todo = []
    for j in jobs_:
        try:
            _, in_tree = jax.tree_util.tree_flatten(j.args)
            j.fast = _fast_key(j.fn, j.args, key, cc, flags) if cache else None
            j.result = _load_index(directory, j.fast, in_tree)
            if j.result is None:
                j.lowered = lower(j.fn, *j.args)
                todo.append(j)
        except NativeError as err:
            j.error = err
    with concurrent.futures.ThreadPoolExecutor(max_workers=max(1, jobs or os.cpu_count() or 1)) as pool:
        try:
            errors = list(pool.map(lambda j: _compile(j, directory, cc, flags, cache), todo))
        except BaseException:  # Ctrl-C: the compilers go with the build, none is left running
            compiler.kill_compilers()
            raise
        for j, err in zip(todo, errors, strict=True):
            j.error = err
    out = {}
    for j in jobs_:
        if j.error is not None:
            if backend == "native":
                raise j.error
            out[j.name] = _fallback(j.fn, j.error)
        else:
            out[j.name] = j.result
    return out


def _compile(j: _Job, directory: pathlib.Path, cc: str, flags: tuple, cache: bool):
    """Compile (or find by its source hash) and load one lowered job; returns the error or None."""
    low = j.lowered
    try:
        lib = compiler.library_key(low.source, cc, flags)
        path = directory / f"{lib}.so"
        cached = cache and compiler.library_ok(path)  # its bytes match its digest: else built again
        compile_s = 0.0 if cached else compiler.compile_library(low.source, path, cc, flags)
        info = {"cached": cached, "trace_s": low.trace_s, "compile_s": compile_s, "nodes": low.nodes,
                "flags": " ".join(flags), "compiler": compiler.compiler_identity(cc)}
        if low.batch_source is not None:  # compiled on the first batched call only
            batch_c = directory / f"{lib}.batch.c"
            batch_bytes = low.batch_source.encode()
            digest = hashlib.sha256(batch_bytes).hexdigest()
            if not batch_c.is_file() or hashlib.sha256(batch_c.read_bytes()).hexdigest() != digest:
                _write_atomic(batch_c, batch_bytes)
            info["batch_source"], info["batch_lanes"], info["batch_sha256"] = batch_c.name, low.batch_lanes, digest
        start = time.perf_counter()
        j.result = NativeFunction(path, SYMBOL, low.layout, low.in_tree, low.out_tree, info)
        j.result.info["load_s"] = time.perf_counter() - start
        if cache and j.fast is not None:
            skeleton = jax.tree_util.tree_unflatten(low.out_tree, [0] * low.out_tree.num_leaves)
            kept = ("nodes", "flags", "compiler", "batch_source", "batch_lanes", "batch_sha256")
            entry = {"version": INDEX_VERSION, "key": j.fast, "library": lib, "layout": low.layout,
                     "out_skeleton": skeleton,
                     "info": {k: v for k, v in info.items() if k in kept}}
            _write_atomic(directory / f"{j.fast}.idx", pickle.dumps(entry))
    except NativeError as err:
        return err
    except OSError as err:
        return NativeError(f"gen3jax.native: cannot load or store the library: {err}")
    return None


_FALLBACK_REGISTRY: dict = {}
"""One warnings registry for every fallback: under the default filter a reason is shown once per process."""


def _fallback(fn, err: Exception) -> XlaFunction:
    note = f"{err}; using XLA"
    # one location for all callers (the controller's build, the simulated arm's, ...): the warnings
    # machinery shows each reason once (a filter of "always", as pytest.warns sets, shows each one)
    warnings.warn_explicit(note, NativeFallback, "gen3jax.native", 0, module="gen3jax.native",
                           registry=_FALLBACK_REGISTRY)
    return XlaFunction(fn, note)


def _caller_level() -> int:
    """The ``stacklevel`` of the first frame outside gen3jax.native (the warning names the caller's line)."""
    here = pathlib.Path(__file__).resolve().parent
    level, frame = 1, sys._getframe(1)
    while frame is not None and pathlib.Path(frame.f_code.co_filename).resolve().parent == here:
        frame, level = frame.f_back, level + 1
    return level


def jit(fn, *example_args, dtype=None, opt_level=compiler.DEFAULT_OPT, backend: str = "auto", cache: bool = True,
        cache_path=None, key=None):
    """A callable with ``fn``'s signature running native code (module docstring).

    Args:
      fn: a pure JAX function of fixed-shape pytrees; static parts closed over (or bound by
        ``functools.partial``).
      example_args: arguments of the shapes and dtypes it will be called with.
      dtype: cast the floating example leaves to this dtype first (None: as given).
      opt_level: a name of :data:`gen3jax.native.compiler.OPT_LEVELS` (default ``"fast"``) or a flag sequence.
      backend: ``"auto"``, ``"native"`` or ``"xla"``.
      cache: read and write the on-disk cache (False: a private directory removed at exit).
      cache_path: the cache directory (default :func:`gen3jax.native.compiler.cache_dir`).
      key: anything fingerprintable that, with ``fn``, determines the function (part of the fast key).

    Returns:
      :class:`gen3jax.native.function.NativeFunction`, or :class:`gen3jax.native.function.XlaFunction`
      (``backend="xla"``, or ``"auto"`` when the native build fails: ``note`` holds the reason).
    """
    return build({"fn": (fn, example_args)}, dtype=dtype, opt_level=opt_level, backend=backend, cache=cache,
                 cache_path=cache_path, key=key)["fn"]
