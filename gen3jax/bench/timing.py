"""Latency and throughput measurement, the way a controller sees it: NumPy in, NumPy out.

One "call" is ``np.asarray(jax.block_until_ready(fn(*args)))``: the dispatch, the computation,
and the copy of the result back into host memory, which is what a control loop pays. Plain
NumPy/C++ functions (Pinocchio, MuJoCo, the finite-difference reference) go through the same
path, so figures are comparable.
"""

from __future__ import annotations

import time
from typing import NamedTuple

import jax
import numpy as np


class Latency(NamedTuple):
    """Per-call wall time statistics [us]."""

    median_us: float
    p99_us: float
    min_us: float
    n_calls: int


class Throughput(NamedTuple):
    """Batched evaluation rate."""

    states_per_s: float
    """Median over repeats of batch / seconds per call [1/s]."""
    seconds_per_call: float
    """Median wall time of one batched call [s]."""
    batch: int


def _host(out):
    """Wait for ``out`` and bring every array leaf to host memory as NumPy."""
    out = jax.block_until_ready(out)
    return jax.tree_util.tree_map(np.asarray, out)


def latency(fn, *args, n_calls: int = 1000, warmup: int = 20, budget_s: float | None = None) -> Latency:
    """Median and p99 latency of ``fn(*args)`` over ``n_calls`` calls after ``warmup`` calls.

    Args:
      fn: any callable; JAX results are waited for and copied to NumPy inside the timed region.
      args: its arguments (pass NumPy arrays to include the host-to-device transfer).
      n_calls: timed calls; fewer if ``budget_s`` seconds run out first (at least 10).
      warmup: untimed calls before (compilation, caches).
    """
    for _ in range(warmup):
        _host(fn(*args))
    times = []
    start = time.perf_counter()
    for i in range(n_calls):
        t = time.perf_counter()
        _host(fn(*args))
        times.append(time.perf_counter() - t)
        if budget_s is not None and i >= 9 and time.perf_counter() - start > budget_s:
            break
    us = np.asarray(times) * 1e6
    return Latency(float(np.median(us)), float(np.percentile(us, 99)), float(us.min()), len(us))


def throughput(fn, *batched_args, repeats: int = 5, warmup: int = 1, budget_s: float | None = None) -> Throughput:
    """States per second of a batched ``fn`` (leading axis of ``batched_args`` = the batch).

    The median over ``repeats`` timed calls after ``warmup`` untimed ones (compilation; pass an
    ahead-of-time compiled function and ``warmup=0`` for batches that take seconds per call).
    Stops after the first call that ends past ``budget_s`` seconds of timed calls.
    """
    batch = int(np.shape(batched_args[0])[0])
    for _ in range(warmup):
        _host(fn(*batched_args))
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        _host(fn(*batched_args))
        times.append(time.perf_counter() - t)
        if budget_s is not None and sum(times) > budget_s:
            break
    sec = float(np.median(times))
    return Throughput(batch / sec, sec, batch)


def target_table(targets, name_width: int) -> list[str]:
    """Text rows of a benchmark's target checks: dicts with ``name``, ``value``, ``target``,
    ``passed`` (True, False or None for not measured) and optionally ``op`` (default ``"<="``)."""
    rows = [f"  {'target':<{name_width}} {'value':>10} {'target':>10}  result"]
    for t in targets:
        verdict = {True: "pass", False: "FAIL", None: "n/a"}[t["passed"]]
        value = "-" if t["value"] is None else f"{t['value']:.3g}"
        bound = t.get("op", "<=") + " " + format(t["target"], "g")
        rows.append(f"  {t['name']:<{name_width}} {value:>10} {bound:>10}  {verdict}")
    return rows
