"""Fingerprints that find a built library without tracing: the function, its closed-over values, the code.

Tracing a dynamics function to its jaxpr takes 0.3-2 s; a second process should load its library
in milliseconds. :func:`function_fingerprint` therefore describes a function without running it:
a gen3jax function by its module and name (with the source of the whole gen3jax package, the JAX
and NumPy versions and the x64 flag in :func:`environment`), a ``functools.partial`` by its
function and arguments, a closure by its code and cells; arrays by dtype, shape and bytes,
frozen dataclasses and named tuples by their fields. Anything it cannot describe for certain (a
function from outside gen3jax, an object without a value representation) gives None, and the
caller falls back to the jaxpr as the key.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import pathlib
import types

import numpy as np

_PACKAGE = pathlib.Path(__file__).resolve().parent.parent


@functools.lru_cache(maxsize=1)
def package_source_hash() -> str:
    """sha256 over every ``.py`` file of the gen3jax package (path and contents), once per process."""
    h = hashlib.sha256()
    for path in sorted(_PACKAGE.rglob("*.py")):
        h.update(str(path.relative_to(_PACKAGE)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()


def environment() -> str:
    """What else decides a jaxpr: the package source, the JAX and NumPy versions, the x64 flag."""
    import jax

    return f"{package_source_hash()};jax {jax.__version__};numpy {np.__version__};x64 {jax.config.jax_enable_x64}"


class _Unknown(Exception):
    pass


def _update(h, obj, depth: int = 0) -> None:
    if depth > 50:
        raise _Unknown("too deep")
    put = h.update
    if obj is None or isinstance(obj, bool | int | float | str | complex | bytes):
        put(f"{type(obj).__name__}:{obj!r};".encode())
        return
    if isinstance(obj, np.ndarray | np.generic) or type(obj).__module__.startswith("jax"):
        if callable(obj) and not hasattr(obj, "dtype"):
            _function(h, obj, depth)
            return
        arr = np.asarray(obj)
        if arr.dtype == object:
            raise _Unknown("object array")
        put(f"array:{arr.dtype.str}:{arr.shape};".encode())
        put(np.ascontiguousarray(arr).tobytes())
        return
    if isinstance(obj, np.dtype):
        put(f"dtype:{obj.str};".encode())
        return
    if isinstance(obj, tuple | list):
        put(f"{type(obj).__module__}.{type(obj).__qualname__}[{len(obj)}](".encode())
        for x in obj:
            _update(h, x, depth + 1)
        put(b");")
        return
    if isinstance(obj, dict):
        put(b"dict(")
        for k in sorted(obj, key=repr):
            _update(h, k, depth + 1)
            _update(h, obj[k], depth + 1)
        put(b");")
        return
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        if not type(obj).__dataclass_params__.frozen:
            raise _Unknown("mutable dataclass")
        put(f"{type(obj).__module__}.{type(obj).__qualname__}(".encode())
        for f in dataclasses.fields(obj):
            put(f.name.encode())
            _update(h, getattr(obj, f.name), depth + 1)
        put(b");")
        return
    if callable(obj):
        _function(h, obj, depth)
        return
    raise _Unknown(type(obj).__name__)


def _function(h, fn, depth: int) -> None:
    if isinstance(fn, functools.partial):
        h.update(b"partial(")
        _function(h, fn.func, depth + 1)
        _update(h, fn.args, depth + 1)
        _update(h, dict(fn.keywords), depth + 1)
        h.update(b");")
        return
    inner = getattr(fn, "__wrapped__", None)
    if inner is not None and inner is not fn:  # jax.jit and functools.wraps wrappers
        _function(h, inner, depth + 1)
        return
    module = getattr(fn, "__module__", None) or ""
    if not module.startswith("gen3jax") or not isinstance(fn, types.FunctionType):
        raise _Unknown(f"function from {module or 'nowhere'}")
    h.update(f"fn:{module}.{fn.__qualname__};".encode())
    h.update(fn.__code__.co_code)
    if fn.__defaults__:
        _update(h, fn.__defaults__, depth + 1)
    if fn.__kwdefaults__:
        _update(h, dict(fn.__kwdefaults__), depth + 1)
    for cell in fn.__closure__ or ():
        _update(h, cell.cell_contents, depth + 1)


def function_fingerprint(fn, extra=()) -> str | None:
    """sha256 describing ``fn`` and ``extra`` for certain (module docstring), or None."""
    h = hashlib.sha256()
    try:
        _function(h, fn, 0)
        _update(h, extra)
    except (_Unknown, ValueError, TypeError):
        return None
    return h.hexdigest()
