"""The real-time functions at native speed, from the same JAX source.

A fixed-shape JAX function is traced to its jaxpr with its static parts (the model) closed over,
evaluated element by element into one scalar graph (constants folded, common subexpressions
shared, NaN and infinities kept as XLA keeps them), written as one straight-line C function,
compiled by the system C compiler, cached on disk and called through ctypes::

    from gen3jax import native
    fd = native.forward_dynamics(model)          # (q, qd, tau) -> qdd, NumPy in and out
    step = native.step(functools.partial(controller_step, model, config), gains, state, feedback)
    fn = native.jit(my_function, *example_args)   # any fixed-shape function of pytrees

``backend="auto"`` (the default) returns the XLA function, with the reason in its ``note``, when no
compiler is found or the build fails; ``"native"`` raises instead. A callable's ``batch(*args)`` runs
it over a leading batch axis in a C loop (SIMD across states for the dynamics). The same scalar graph
(:func:`trace_graph`) also runs as a JAX function over a batch, one elementwise operation a node
(:mod:`~gen3jax.native.lanes`: any JAX device, differentiable), and as the body of one kernel that loops over
many periods of it (:mod:`~gen3jax.native.cuda`: CUDA through ``jax.ffi`` on a GPU, host C++ on a CPU).

Modules: :mod:`~gen3jax.native.api` (build, cache, fallback), :mod:`~gen3jax.native.realtime` (the
dynamics and the controller step), :mod:`~gen3jax.native.trace` with :mod:`~gen3jax.native.rules`,
:mod:`~gen3jax.native.indexing` and :mod:`~gen3jax.native.linalg` (the jaxpr evaluator),
:mod:`~gen3jax.native.arrays` and :mod:`~gen3jax.native.graph` (traced arrays, the scalar graph, its
folding in :mod:`~gen3jax.native.scalar_ops` and NaN bookkeeping in :mod:`~gen3jax.native.finiteness`),
:mod:`~gen3jax.native.emit`, :mod:`~gen3jax.native.split` and :mod:`~gen3jax.native.vector` (C),
:mod:`~gen3jax.native.compiler` (compiler and cache), :mod:`~gen3jax.native.keys` (cache keys without
tracing), :mod:`~gen3jax.native.function` (the callable).
"""

from gen3jax.native.api import (
    BACKENDS,
    Lowered,
    NativeFallback,
    Traced,
    build,
    check_backend,
    jit,
    lower,
    trace_graph,
)
from gen3jax.native.background import start_build
from gen3jax.native.compiler import DEFAULT_OPT, OPT_LEVELS, cache_dir, find_compiler
from gen3jax.native.errors import (
    BuildError,
    CompilerNotFound,
    CompileTimeout,
    NativeError,
    UnknownBackend,
    UnsupportedPrimitive,
)
from gen3jax.native.function import NativeFunction, XlaFunction
from gen3jax.native.realtime import (
    bias,
    coriolis,
    dynamics_functions,
    forward_dynamics,
    forward_dynamics_jacobian,
    gravity,
    mass_matrix,
    realtime_set,
    start_realtime_set,
    step,
)

__all__ = [
    "BACKENDS", "DEFAULT_OPT", "OPT_LEVELS", "BuildError", "CompileTimeout", "CompilerNotFound", "Lowered",
    "NativeError", "NativeFallback", "NativeFunction", "Traced", "UnknownBackend", "UnsupportedPrimitive",
    "XlaFunction", "bias",
    "build", "cache_dir", "check_backend", "coriolis", "dynamics_functions", "find_compiler", "forward_dynamics",
    "forward_dynamics_jacobian", "gravity", "jit", "lower", "mass_matrix", "realtime_set", "start_build",
    "start_realtime_set", "step", "trace_graph",
]
