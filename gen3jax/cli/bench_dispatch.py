"""``gen3jax bench dispatch``: its flags, and the comparison of :func:`gen3jax.bench.dispatch.compare` as a
table or one JSON object."""

from __future__ import annotations

import json

import numpy as np


def add_arguments(parser) -> None:
    """The options of ``gen3jax bench dispatch``."""
    parser.add_argument("--rounds", type=int, default=2, help="async/sync pairs of processes (default 2)")
    parser.add_argument("--calls", type=int, default=3000, help="timed calls per process (default 3000)")
    parser.add_argument("--warmup", type=int, default=300, help="untimed calls first (default 300)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def run(args) -> int:
    """Run ``gen3jax bench dispatch``; 0."""
    from gen3jax.bench.dispatch import compare

    if args.rounds < 1 or args.calls < 1 or args.warmup < 0:
        raise SystemExit("gen3jax bench dispatch: --rounds and --calls must be >= 1, --warmup >= 0")
    result = compare(args.rounds, args.calls, args.warmup)
    rows, ratio = result["rows"], result["async_over_sync_median"]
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
