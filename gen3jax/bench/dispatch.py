"""Asynchronous against synchronous CPU dispatch: latency of one jitted forward_dynamics call.

Each measurement runs in a fresh process (the dispatch mode is fixed when JAX creates its CPU
client): forward_dynamics jitted with the model closed over (as the controller is), float64,
NumPy in and out, ``warmup`` calls, then ``calls`` timed ones; median and p99. The modes
alternate over ``rounds`` rounds so that both see the same machine load (:func:`compare`). See
:mod:`gen3jax.runtime.dispatch`.
"""

from __future__ import annotations

import json
import subprocess
import sys

_CHILD = """
import json, sys, time
import numpy as np
import jax
if sys.argv[1] == "sync":
    jax.config.update("jax_cpu_enable_async_dispatch", False)
jax.config.update("jax_enable_x64", True)
from gen3jax import dynamics, model
m = model.gen3()
f = jax.jit(lambda q, qd, tau: dynamics.forward_dynamics(m, q, qd, tau))
q = np.linspace(-1.0, 1.0, 7)
qd, tau = 0.1 * q, q.copy()
for _ in range(int(sys.argv[2])):
    np.asarray(f(q, qd, tau))
times = []
for _ in range(int(sys.argv[3])):
    t = time.perf_counter()
    np.asarray(f(q, qd, tau))
    times.append(time.perf_counter() - t)
us = np.asarray(times) * 1e6
print(json.dumps({"median_us": float(np.median(us)), "p99_us": float(np.percentile(us, 99))}))
"""


def measure(mode: str, warmup: int, calls: int) -> dict:
    """One fresh process in dispatch ``mode`` ("async" or "sync"): its median and p99 [us]."""
    out = subprocess.run([sys.executable, "-c", _CHILD, mode, str(warmup), str(calls)], capture_output=True,
                         text=True, check=True, timeout=600)
    return json.loads(out.stdout.strip().splitlines()[-1])


def compare(rounds: int = 2, calls: int = 3000, warmup: int = 300) -> dict:
    """``rounds`` pairs of fresh processes, async then sync, each ``warmup`` untimed and ``calls`` timed calls:
    ``{"rows": [{"round", "mode", "median_us", "p99_us"}, ...], "async_over_sync_median": [one ratio per round]}``."""
    rows = [dict(round=i, mode=mode, **measure(mode, warmup, calls))
            for i in range(rounds) for mode in ("async", "sync")]
    ratio = [a["median_us"] / s["median_us"] for a, s in zip(rows[::2], rows[1::2], strict=True)]
    return {"rows": rows, "async_over_sync_median": ratio}
