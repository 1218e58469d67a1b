"""The first build in the background of a start-up: in a thread, or in a child process.

:func:`start_build` returns a ``concurrent.futures.Future`` whose result is the dict of
:func:`gen3jax.native.api.build`. In a thread (the default) the build's tracing holds the GIL in
turns with the caller, so a Python loop running meanwhile (a 1 kHz control loop on the XLA step)
is delayed by up to the interpreter's switch interval (5 ms) at a time. With ``process=True`` a
spawned child process traces and compiles into the cache and the caller then loads the libraries
from it (milliseconds, no tracing) where the functions can be fingerprinted
(:mod:`gen3jax.native.keys`: gen3jax functions and partials of them); the functions and example
arguments must then be picklable. A failure in the child is handed to the caller's own
:func:`~gen3jax.native.api.build`, which then falls back (or raises) as it would have.
"""

from __future__ import annotations

import concurrent.futures
import multiprocessing
import threading

from gen3jax.native import api


def _child_setup(x64: bool) -> None:
    """Before any task is unpickled: the parent's x64 flag (its arrays keep their dtypes)."""
    import jax

    jax.config.update("jax_enable_x64", x64)


def _child(functions: dict, options: dict) -> None:
    api.build(functions, **{**options, "backend": "native"})


def start_build(functions: dict, *, process: bool = False, **options) -> concurrent.futures.Future:
    """:func:`gen3jax.native.api.build` of ``functions`` in the background (module docstring).

    Returns a future: ``done()``, ``result(timeout)`` (the dict of callables), ``exception()``.
    """
    future: concurrent.futures.Future = concurrent.futures.Future()

    def work():
        if not future.set_running_or_notify_cancel():
            return
        try:
            if process and options.get("cache", True):
                import jax

                context = multiprocessing.get_context("spawn")
                with concurrent.futures.ProcessPoolExecutor(
                        max_workers=1, mp_context=context, initializer=_child_setup,
                        initargs=(bool(jax.config.jax_enable_x64),)) as pool:
                    try:
                        pool.submit(_child, functions, options).result()
                    except Exception:  # noqa: BLE001  (the build below meets the same error and reports it)
                        pass
            future.set_result(api.build(functions, **options))
        except BaseException as err:  # noqa: BLE001  (handed to the waiting thread)
            future.set_exception(err)

    threading.Thread(target=work, name="gen3jax-native-build", daemon=True).start()
    return future
