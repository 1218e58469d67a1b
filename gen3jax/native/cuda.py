"""Many periods of a loop as one kernel: a scalar graph's period as a device function, the time loop inside.

A period ``f(*leaves) -> out_leaves`` traced by :func:`gen3jax.native.api.trace_graph` (constants folded,
common subexpressions shared) is written as one straight-line function (the expressions of
:mod:`gen3jax.native.emit`), and around it a loop over N periods run by one thread per record::

    x = record t (every input leaf, in packed buffers as emit's Layout)
    for p in 0..N-1:
        x[counter] = p * counter_step               # e.g. the period's first physics index k0
        x[stream]  = stream[p, t % rows]            # per-period inputs read from memory (e.g. sensor noise)
        y = period(x)
        x[in_leaf] = y[out_leaf] for each feedback pair   # the state carried to the next period
        log[(p + 1) / log_every - 1, t] = y[log leaves]   # every log_every periods, if asked
    out[t] = y

The state lives in the thread's locals (registers, else local memory), so nothing is stored per period unless a
log is asked for. One source, two builds (:func:`build`): on a GPU ``nvcc -arch=sm_90`` (``__global__``
kernel, one thread a record, 128 a block) behind an XLA FFI handler on the stream XLA gives it; on a CPU
the same period and loop compiled as host C++ behind a CPU FFI handler (records in sequence), so the
loop, the buffers and the handler are checked where there is no GPU. The library is cached by the SHA-256 of
source, compiler identity and flags (:func:`gen3jax.native.compiler.cache_dir`, ``cuda/``); ``nvcc -Xptxas -v``'s
register and spill lines and the compile time are kept beside it (:attr:`Kernel.build_info`).

Example::

    traced = trace_graph(period, *example_record)
    kern = kernel(traced, Loop(feedback=((0, 2),), counter=3, counter_step=1, stream=4))
    outs = kern(inputs, stream, n_periods=1000)      # inputs: Kernel.pack of batched leaves

Errors: :class:`KernelUnavailable` (one line: no nvcc, no GPU, no FFI headers, a failed build); a loop that
does not fit the graph (a feedback pair of two shapes, a counter that is not a scalar integer): ValueError.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import pathlib
import shutil
import tempfile
import threading
import time

import numpy as np

from gen3jax.native import compiler, emit
from gen3jax.native.api import Traced
from gen3jax.native.errors import BuildError, CompileTimeout, NativeError

BLOCK = 128
"""Threads a block on the GPU."""
NVCC_FLAGS = ("-arch=sm_90", "-O3", "-std=c++17", "-shared", "-Xcompiler", "-fPIC", "-Xptxas", "-v")
"""IEEE division and square root kept (no ``--use_fast_math``): parity with XLA matters more than a few percent."""
HOST_FLAGS = ("-x", "c++", "-std=c++17", "-O1", "-fno-math-errno", "-shared", "-fPIC")
NVCC_TIMEOUT_S = 1800.0
"""Longest one nvcc may run [s] (a 100k-operation period; ptxas is the slow part)."""
CUDA_TYPES = dict(emit.C_TYPES, **{"?": "bool"})


class KernelUnavailable(NativeError):
    """The kernel cannot be built or run here (no nvcc, no GPU, no FFI headers, a compiler error): one line."""


@dataclasses.dataclass(frozen=True)
class Loop:
    """What the time loop does with the period's leaves (indices into the flat input and output leaves)."""

    feedback: tuple = ()
    """(output leaf, input leaf) pairs: the output of a period is that input of the next (same shape and dtype)."""
    counter: int | None = None
    """A scalar integer input leaf set to ``p * counter_step`` before period p."""
    counter_step: int = 1
    stream: int | None = None
    """An input leaf read before period p from the stream buffer (N, rows, leaf size), row ``t % rows``."""
    log: tuple = ()
    """Output leaves (one dtype) written every ``log_every`` periods to a log (N // log_every, T, their size)."""


def _check(traced: Traced, loop: Loop, layout: emit.Layout) -> None:
    n_in, n_out = len(traced.in_avals), len(traced.out_avals)
    for o, i in loop.feedback:
        if not (0 <= o < n_out and 0 <= i < n_in):
            raise ValueError(f"native.cuda: feedback pair ({o}, {i}) outside {n_out} outputs, {n_in} inputs")
        if layout.out_slots[o].shape != layout.in_slots[i].shape or \
                layout.out_slots[o].dtype != layout.in_slots[i].dtype:
            raise ValueError(f"native.cuda: feedback output {o} {layout.out_slots[o].shape} "
                             f"{layout.out_slots[o].dtype} does not fit input {i} {layout.in_slots[i].shape} "
                             f"{layout.in_slots[i].dtype}")
    if loop.counter is not None:
        s = layout.in_slots[loop.counter]
        if s.shape != () or s.dtype.kind not in "iu":
            raise ValueError(f"native.cuda: the counter leaf {loop.counter} must be a scalar integer, "
                             f"got {s.shape} {s.dtype}")
    if loop.stream is not None and not 0 <= loop.stream < n_in:
        raise ValueError(f"native.cuda: stream leaf {loop.stream} outside {n_in} inputs")
    if loop.log and len({layout.out_slots[o].dtype for o in loop.log}) != 1:
        raise ValueError("native.cuda: the logged leaves must share one dtype")


def _sizes(layout: emit.Layout, which: str) -> list:
    return [max(k, 1) for k in layout.group_sizes(which)]


def _ptr_params(layout: emit.Layout, const_in: str) -> tuple:
    ins = ", ".join(f"{const_in}{CUDA_TYPES[d.char]} *x{g}" for g, d in enumerate(layout.in_groups))
    outs = ", ".join(f"{CUDA_TYPES[d.char]} *y{g}" for g, d in enumerate(layout.out_groups))
    return ins, outs


def source(traced: Traced, loop: Loop, name: str) -> str:
    """The kernel's C++/CUDA file: period, thread loop, ``__global__`` kernel (under nvcc) and the FFI handler
    ``NAME_ffi`` (CUDA under nvcc, CPU otherwise). Module docstring for the loop."""
    layout = emit.Layout.of(traced.in_avals, traced.out_avals)
    _check(traced, loop, layout)
    nodes = traced.graph.nodes
    ref = emit.node_ref(layout)

    ins, outs = _ptr_params(layout, "const ")
    lines = [
        "/* generated by gen3jax.native.cuda from a jaxpr: do not edit */",
        "#include <math.h>", "#include <stdint.h>", "#include <string>",
        "#ifdef __CUDACC__", "#define G3 __device__ static inline",  # the host never runs it under nvcc
        "#define G3_INLINE __device__ static __forceinline__",
        "#else", "#define G3 static inline", "#define G3_INLINE static inline", "#endif",
        "#define _Bool bool", emit.helpers("G3"),
        f"G3_INLINE void {name}_period({ins}, {outs}) {{",
    ]
    for i in traced.live:
        n = nodes[i]
        if n.op != "in":
            lines.append(f"  const {CUDA_TYPES[n.dtype.char]} v{i} = {emit.expression(n, ref)};")
    k = 0
    for s in layout.out_slots:
        for j in range(s.size):
            lines.append(f"  y{s.group}[{s.offset + j}] = {ref(traced.outputs[k], s.dtype)};")
            k += 1
    lines.append("}")
    lines += _thread_loop(layout, loop, name)
    lines += _handler(layout, loop, name)
    return "\n".join(lines) + "\n"


def _buffer_params(layout: emit.Layout, loop: Loop) -> tuple:
    """The thread function's buffer parameters and the names passed."""
    params, names = [], []
    for g, d in enumerate(layout.in_groups):
        params.append(f"const {CUDA_TYPES[d.char]} *__restrict__ in{g}")
        names.append(f"in{g}")
    if loop.stream is not None:
        params.append(f"const {CUDA_TYPES[layout.in_slots[loop.stream].dtype.char]} *__restrict__ stream")
        names.append("stream")
    for g, d in enumerate(layout.out_groups):
        params.append(f"{CUDA_TYPES[d.char]} *__restrict__ out{g}")
        names.append(f"out{g}")
    if loop.log:
        params.append(f"{CUDA_TYPES[layout.out_slots[loop.log[0]].dtype.char]} *__restrict__ log")
        names.append("log")
    return params, names


def _log_size(layout: emit.Layout, loop: Loop) -> int:
    return sum(layout.out_slots[o].size for o in loop.log)


def _thread_loop(layout: emit.Layout, loop: Loop, name: str) -> list:
    in_sizes, out_sizes = _sizes(layout, "in"), _sizes(layout, "out")
    params, _ = _buffer_params(layout, loop)
    lines = ["", f"G3_INLINE void {name}_thread(int64_t t, int64_t n_threads, int64_t n_periods, int64_t rows, "
             f"int64_t log_every, {', '.join(params)}) {{"]
    for g, d in enumerate(layout.in_groups):
        ct, size = CUDA_TYPES[d.char], in_sizes[g]
        lines.append(f"  {ct} x{g}[{size}];")
        lines.append(f"  for (int j = 0; j < {size}; j++) x{g}[j] = in{g}[t * {size} + j];")
    for g, d in enumerate(layout.out_groups):
        lines.append(f"  {CUDA_TYPES[d.char]} y{g}[{out_sizes[g]}];")
    lines.append("  for (int64_t p = 0; p < n_periods; p++) {")
    if loop.counter is not None:
        s = layout.in_slots[loop.counter]
        lines.append(f"    x{s.group}[{s.offset}] = ({CUDA_TYPES[s.dtype.char]})(p * {int(loop.counter_step)});")
    if loop.stream is not None:
        s = layout.in_slots[loop.stream]
        lines.append(f"    for (int j = 0; j < {s.size}; j++) "
                     f"x{s.group}[{s.offset} + j] = stream[(p * rows + t % rows) * {s.size} + j];")
    ins = ", ".join(f"x{g}" for g in range(len(layout.in_groups)))
    outs = ", ".join(f"y{g}" for g in range(len(layout.out_groups)))
    lines.append(f"    {name}_period({ins}, {outs});")
    for o, i in loop.feedback:
        so, si = layout.out_slots[o], layout.in_slots[i]
        lines.append(f"    for (int j = 0; j < {so.size}; j++) "
                     f"x{si.group}[{si.offset} + j] = y{so.group}[{so.offset} + j];")
    if loop.log:
        lines.append("    if (log_every > 0 && (p + 1) % log_every == 0) {")
        lines.append(f"      int64_t at = (((p + 1) / log_every - 1) * n_threads + t) * {_log_size(layout, loop)};")
        k = 0
        for o in loop.log:
            s = layout.out_slots[o]
            lines.append(f"      for (int j = 0; j < {s.size}; j++) log[at + {k} + j] = y{s.group}[{s.offset} + j];")
            k += s.size
        lines.append("    }")
    lines.append("  }")
    for g in range(len(layout.out_groups)):
        size = out_sizes[g]
        lines.append(f"  for (int j = 0; j < {size}; j++) out{g}[t * {size} + j] = y{g}[j];")
    lines.append("}")
    return lines


def _handler(layout: emit.Layout, loop: Loop, name: str) -> list:
    params, names = _buffer_params(layout, loop)
    n_in = len(layout.in_groups) + (loop.stream is not None)
    n_out = len(layout.out_groups) + bool(loop.log)
    ffi_args = [f"ffi::AnyBuffer a{k}" for k in range(n_in)] + [f"ffi::Result<ffi::AnyBuffer> r{k}"
                                                                   for k in range(n_out)]
    ptrs = []
    for k, p in enumerate(params):
        ctype = p.split("*")[0].replace("const ", "").strip()
        const = "const " if k < n_in else ""
        src = f"a{k}.untyped_data()" if k < n_in else f"r{k - n_in}->untyped_data()"
        ptrs.append(f"({const}{ctype} *){src}")
    in_size0 = _sizes(layout, "in")[0]
    rows = f"a{len(layout.in_groups)}.dimensions()[1]" if loop.stream is not None else "1"
    call = f"t, n_threads, n_periods, rows, log_every, {', '.join(ptrs)}"
    bind = "".join(".Arg<ffi::AnyBuffer>()" for _ in range(n_in)) + "".join(
        ".Ret<ffi::AnyBuffer>()" for _ in range(n_out)) + '.Attr<int64_t>("n_periods").Attr<int64_t>("log_every")'
    lines = ["", '#include "xla/ffi/api/ffi.h"', "namespace ffi = xla::ffi;", "#ifdef __CUDACC__",
             f"__global__ void {name}_kernel(int64_t n_threads, int64_t n_periods, int64_t rows, int64_t log_every, "
             f"{', '.join(params)}) {{",
             "  int64_t t = (int64_t)blockIdx.x * blockDim.x + threadIdx.x;",
             f"  if (t < n_threads) {name}_thread(t, n_threads, n_periods, rows, log_every, {', '.join(names)});",
             "}",
             f"static ffi::Error {name}_impl(cudaStream_t cuda_stream, {', '.join(ffi_args)}, int64_t n_periods, "
             "int64_t log_every) {", "#else",
             f"static ffi::Error {name}_impl({', '.join(ffi_args)}, int64_t n_periods, int64_t log_every) {{",
             "#endif",
             "  int64_t n_threads = a0.dimensions().size() ? a0.dimensions()[0] : 0;",
             f"  int64_t rows = {rows};",
             f"  if (n_periods < 1) return ffi::Error::InvalidArgument(\"{name}: n_periods must be >= 1\");",
             f"  if ((int64_t)a0.element_count() != n_threads * {in_size0}) "
             f"return ffi::Error::InvalidArgument(\"{name}: input record size\");",
             "  if (rows < 1) rows = 1;",
             "  if (n_threads == 0) return ffi::Error::Success();",
             "#ifdef __CUDACC__",
             f"  int64_t blocks = (n_threads + {BLOCK} - 1) / {BLOCK};",
             f"  {name}_kernel<<<blocks, {BLOCK}, 0, cuda_stream>>>(n_threads, n_periods, rows, log_every, "
             f"{', '.join(ptrs)});",
             "  cudaError_t err = cudaGetLastError();",
             "  if (err != cudaSuccess) return ffi::Error::Internal(std::string(\"" + name +
             ": \") + cudaGetErrorString(err));",
             "#else",
             f"  for (int64_t t = 0; t < n_threads; t++) {name}_thread({call});",
             "#endif",
             "  return ffi::Error::Success();",
             "}",
             "#ifdef __CUDACC__",
             f"XLA_FFI_DEFINE_HANDLER_SYMBOL({name}_ffi, {name}_impl, ffi::Ffi::Bind()"
             f".Ctx<ffi::PlatformStream<cudaStream_t>>(){bind});",
             "#else",
             f"XLA_FFI_DEFINE_HANDLER_SYMBOL({name}_ffi, {name}_impl, ffi::Ffi::Bind(){bind});",
             "#endif"]
    return lines


# --- build and call ---------------------------------------------------------------------------------------------


def platform() -> str:
    """``"cuda"`` where JAX's default device is a GPU, else ``"cpu"``."""
    import jax

    return "cuda" if jax.default_backend() in ("gpu", "cuda") else "cpu"


def _include_dir() -> str:
    import jax.ffi

    inc = jax.ffi.include_dir()
    if not os.path.isfile(os.path.join(inc, "xla", "ffi", "api", "ffi.h")):
        raise KernelUnavailable(f"native.cuda: no XLA FFI headers under {inc}")
    return inc


def _command(where: str) -> tuple:
    """(compiler path, flags) of ``where`` ("cuda" or "cpu")."""
    if where == "cuda":
        nvcc = os.environ.get("NVCC") or shutil.which("nvcc") or (
            "/usr/local/cuda/bin/nvcc" if os.path.exists("/usr/local/cuda/bin/nvcc") else None)
        if nvcc is None:
            raise KernelUnavailable("native.cuda: nvcc not found (set $NVCC or put CUDA's bin on PATH)")
        return nvcc, NVCC_FLAGS
    cxx = os.environ.get("CXX") or shutil.which("g++") or shutil.which("c++") or shutil.which("clang++")
    if cxx is None:
        raise KernelUnavailable("native.cuda: no C++ compiler found for the host kernel (set $CXX)")
    return cxx, HOST_FLAGS


@dataclasses.dataclass(frozen=True, eq=False)
class Kernel:
    """A built loop kernel: call it with the packed inputs (:meth:`pack`) and, if the loop has one, the stream."""

    traced: Traced
    loop: Loop
    layout: emit.Layout
    target: str
    where: str
    build_info: dict
    """compiler, flags, seconds, cached, and (nvcc) the ptxas lines: registers, spills, stack."""

    def pack(self, leaves: list) -> list:
        """Batched input leaves (leading axis T, flat leaf order) as the per-group buffers (T, group size)."""
        import jax.numpy as jnp

        if len(leaves) != len(self.layout.in_slots):
            raise ValueError(f"native.cuda: {len(leaves)} input leaves, the kernel takes {len(self.layout.in_slots)}")
        n = jnp.shape(leaves[0])[0]
        cols = [[] for _ in self.layout.in_groups]
        for x, s in zip(leaves, self.layout.in_slots, strict=True):
            x = jnp.asarray(x, s.dtype)
            if x.shape[1:] != s.shape or x.shape[0] != n:
                raise ValueError(f"native.cuda: an input leaf of shape {x.shape}, expected ({n}, *{s.shape})")
            cols[s.group].append(x.reshape(n, -1))
        out = []
        for g, d in enumerate(self.layout.in_groups):
            parts = [c for c in cols[g] if c.shape[1]]
            out.append(jnp.concatenate(parts, axis=1) if parts else jnp.zeros((n, 1), d))
        return out

    def unpack(self, buffers: list) -> list:
        """Per-group output buffers (T, group size) as the flat output leaves (T, *shape)."""
        n = buffers[0].shape[0]
        return [buffers[s.group][:, s.offset:s.offset + s.size].reshape((n,) + s.shape) for s in self.layout.out_slots]

    def __call__(self, inputs: list, stream=None, n_periods: int = 1, log_every: int = 0):
        """The outputs after ``n_periods`` periods (per-group buffers (T, size); :meth:`unpack`), and the log
        (N // log_every, T, size) last if the loop logs. Inside or outside ``jax.jit``."""
        import jax

        if int(n_periods) < 1:
            raise ValueError(f"native.cuda: n_periods must be >= 1, got {n_periods}")
        if self.loop.log and int(log_every) < 1:
            raise ValueError("native.cuda: a loop with a log needs log_every >= 1")
        n = inputs[0].shape[0]
        types = [jax.ShapeDtypeStruct((n, k), d) for k, d in zip(_sizes(self.layout, "out"),
                                                                   self.layout.out_groups, strict=True)]
        if self.loop.log:
            rows = int(n_periods) // int(log_every)
            log_dtype = self.layout.out_slots[self.loop.log[0]].dtype
            types.append(jax.ShapeDtypeStruct((rows, n, _log_size(self.layout, self.loop)), log_dtype))
        args = list(inputs)
        if self.loop.stream is not None:
            s = self.layout.in_slots[self.loop.stream]
            if stream is None or stream.ndim != 3 or stream.shape[0] < int(n_periods) or stream.shape[2] != s.size:
                raise ValueError(f"native.cuda: the stream must be (>= {n_periods}, rows, {s.size}), got "
                                 f"{None if stream is None else stream.shape}")
            args.append(jax.numpy.asarray(stream, s.dtype))
        return jax.ffi.ffi_call(self.target, types)(*args, n_periods=np.int64(n_periods),
                                                     log_every=np.int64(log_every))


_REGISTERED: dict = {}
_LOCK = threading.Lock()


def named_source(traced: Traced, loop: Loop) -> tuple:
    """``(name, source)``: the kernel's name is a hash of its source (the symbols carry it)."""
    probe = source(traced, loop, "g3k")
    name = "g3k_" + hashlib.sha256(probe.encode()).hexdigest()[:16]
    return name, probe.replace("g3k_", name + "_")


def kernel(traced: Traced, loop: Loop, where: str | None = None, cache=None) -> Kernel:
    """Build (or find in the cache) and register the loop kernel of ``traced`` for ``where`` ("cuda", "cpu";
    default :func:`platform`). Raises :class:`KernelUnavailable` (one line) where it cannot."""
    where = platform() if where is None else where
    if where not in ("cuda", "cpu"):
        raise ValueError(f"native.cuda: where must be cuda or cpu, got {where!r}")
    name, src = named_source(traced, loop)
    with _LOCK:
        if (name, where) in _REGISTERED:
            return _REGISTERED[(name, where)]
    lib, info = build(src, name, where, cache)  # outside the lock: several kernels build at once
    import jax

    with _LOCK:
        if (name, where) not in _REGISTERED:
            jax.ffi.register_ffi_target(f"{name}_{where}", jax.ffi.pycapsule(getattr(lib, f"{name}_ffi")),
                                        platform="CUDA" if where == "cuda" else "cpu")
            layout = emit.Layout.of(traced.in_avals, traced.out_avals)
            _REGISTERED[(name, where)] = Kernel(traced, loop, layout, f"{name}_{where}", where, info)
            _LIBS.append(lib)  # kept loaded while the process runs: XLA holds the handler's address
        return _REGISTERED[(name, where)]


_LIBS: list = []


def _identity(comp: str) -> str:
    """The whole ``--version`` text of a compiler (nvcc's first line names no version)."""
    try:
        res = compiler.run_bounded([comp, "--version"], compiler.VERSION_TIMEOUT_S)
    except (OSError, CompileTimeout) as err:
        raise KernelUnavailable(f"native.cuda: {comp} does not run: {err}") from None
    if res.returncode != 0:
        raise KernelUnavailable(f"native.cuda: {comp} --version failed (exit {res.returncode})")
    return res.stdout.strip()


def build(src: str, name: str, where: str, cache=None) -> tuple:
    """``(ctypes library, build_info)`` of a kernel source for ``where``, from the cache when its entry is whole
    (the SHA-256 of its bytes matches), else compiled (the library written atomically). Building for "cuda" needs
    nvcc only, not a GPU (a library built here loads on a device with the same nvcc release and jaxlib)."""
    comp, flags = _command(where)
    inc = _include_dir()
    ident = _identity(comp)
    import jax

    # the compiler's release line and jaxlib's version (its FFI headers) are part of the key, not paths
    release = [ln for ln in ident.splitlines() if "release" in ln] or ident.splitlines()[:1]
    parts = (src, release[0], " ".join(flags), where, jax.__version__)
    key = hashlib.sha256("\0".join(parts).encode()).hexdigest()[:32]
    folder = compiler.cache_dir(cache) / "cuda"
    folder.mkdir(parents=True, exist_ok=True)
    lib_path, info_path = folder / f"{name}_{key}.so", folder / f"{name}_{key}.json"
    if compiler.library_ok(lib_path) and info_path.is_file():
        info = dict(json.loads(info_path.read_text()), cached=True)
        return compiler.load_library(lib_path), info
    with tempfile.TemporaryDirectory(dir=folder) as tmp:
        src_path = pathlib.Path(tmp) / (f"{name}.cu" if where == "cuda" else f"{name}.cc")
        src_path.write_text(src)
        out = pathlib.Path(tmp) / "lib.so"
        cmd = [comp, *flags, "-I", inc, str(src_path), "-o", str(out)]
        t0 = time.perf_counter()
        try:
            res = compiler.run_bounded(cmd, NVCC_TIMEOUT_S)
        except (OSError, CompileTimeout) as err:
            raise KernelUnavailable(f"native.cuda: {pathlib.Path(comp).name} did not run: {err}") from None
        seconds = time.perf_counter() - t0
        if res.returncode != 0:
            first = next((ln for ln in res.stderr.splitlines() if "error" in ln), res.stderr.strip()[:300])
            raise KernelUnavailable(f"native.cuda: {pathlib.Path(comp).name} failed: {first.strip()}")
        info = {"compiler": release[0], "flags": list(flags), "compile_s": round(seconds, 2), "cached": False,
                "ptxas": [ln.strip() for ln in res.stderr.splitlines() if "ptxas" in ln and
                          ("registers" in ln or "spill" in ln or "stack" in ln)]}
        os.replace(out, lib_path)
    compiler.write_digest(lib_path)
    info_path.write_text(json.dumps(info))
    try:
        return compiler.load_library(lib_path), info
    except (OSError, BuildError) as err:
        raise KernelUnavailable(f"native.cuda: the built library does not load: {err}") from None
