"""Asynchronous against synchronous CPU dispatch: latency of one jitted forward_dynamics call.

Each measurement runs in a fresh process (the dispatch mode is fixed when JAX creates its CPU
client): forward_dynamics jitted with the model closed over (as the controller is), float64,
NumPy in and out, ``--warmup`` calls, then ``--calls`` timed ones; median and p99. The modes
alternate over ``--rounds`` rounds so that both see the same machine load. See
:mod:`gen3jax.runtime.dispatch`.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np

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


def add_arguments(parser) -> None:
    parser.add_argument("--rounds", type=int, default=2, help="async/sync pairs of processes (default 2)")
    parser.add_argument("--calls", type=int, default=3000, help="timed calls per process (default 3000)")
    parser.add_argument("--warmup", type=int, default=300, help="untimed calls first (default 300)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def measure(mode: str, warmup: int, calls: int) -> dict:
    """One fresh process in dispatch ``mode`` ("async" or "sync"): its median and p99 [us]."""
    out = subprocess.run([sys.executable, "-c", _CHILD, mode, str(warmup), str(calls)], capture_output=True,
                         text=True, check=True, timeout=600)
    return json.loads(out.stdout.strip().splitlines()[-1])


def run(args) -> int:
    if args.rounds < 1 or args.calls < 1 or args.warmup < 0:
        raise SystemExit("gen3jax bench dispatch: --rounds and --calls must be >= 1, --warmup >= 0")
    rows = [dict(round=i, mode=mode, **measure(mode, args.warmup, args.calls))
            for i in range(args.rounds) for mode in ("async", "sync")]
    ratio = [a["median_us"] / s["median_us"] for a, s in zip(rows[::2], rows[1::2], strict=True)]
    result = {"rows": rows, "async_over_sync_median": ratio}
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"forward_dynamics, jitted, model closed over, NumPy in/out, {args.calls} calls per fresh process")
    print(f"{'round':>5} {'mode':>6} {'median us':>10} {'p99 us':>9}")
    for r in rows:
        print(f"{r['round']:>5} {r['mode']:>6} {r['median_us']:>10.1f} {r['p99_us']:>9.1f}")
    print("async / sync (median), per round: " + ", ".join(f"{x:.2f}" for x in ratio)
          + f"; median {np.median(ratio):.2f}")
    return 0
