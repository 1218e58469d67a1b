"""Synchronous dispatch of CPU computations, for control loops made of small jitted calls.

By default JAX dispatches a CPU computation asynchronously: the call returns a future and a worker
thread runs it. For one small computation whose result is needed at once (a controller step, a
forward-dynamics call with NumPy in and out) the hand-over costs more than it saves.
``gen3jax bench dispatch`` measures it (fresh processes, alternating); on the 2-core development
machine: median 574 and 638 us asynchronous against 177 and 177 us synchronous (3.4x).

The ``gen3jax`` command switches it on before anything touches JAX (:func:`gen3jax.cli.main`);
library users call :func:`synchronous_cpu_dispatch` first thing. Batched work is unaffected: a
large computation costs the same either way.
"""

from __future__ import annotations

import jax


def synchronous_cpu_dispatch() -> bool:
    """Run CPU computations on the calling thread (``jax_cpu_enable_async_dispatch = False``).

    Takes effect for CPU clients created afterwards: call it before the first JAX computation.
    Returns False (and changes nothing) on a JAX without the option.
    """
    if "jax_cpu_enable_async_dispatch" not in jax.config.values:
        return False
    jax.config.update("jax_cpu_enable_async_dispatch", False)
    return True
