"""``gen3jax bench throughput``: its flags, and the rows of :func:`gen3jax.bench.throughput.collect` as a
table or one JSON object."""

from __future__ import annotations

import json

from gen3jax import dynamics
from gen3jax.bench.throughput import FUNCTIONS


def add_arguments(parser) -> None:
    """The options of ``gen3jax bench throughput``."""
    parser.add_argument("--batch", type=int, nargs="+", default=[1024, 65536], help="vmap batch sizes")
    parser.add_argument("--dtype", nargs="+", choices=["float32", "float64"], default=["float32"])
    parser.add_argument("--functions", nargs="+", choices=sorted(FUNCTIONS), default=["forward_dynamics"])
    parser.add_argument("--form", nargs="+", choices=dynamics.FORMS, default=list(dynamics.FORMS),
                        help="formulations (gen3jax.dynamics: 'ops' for single calls, 'flops' for batches)")
    parser.add_argument("--repeats", type=int, default=10, help="timed calls per point (median)")
    parser.add_argument("--no-native", action="store_true", help="skip the native backend and Pinocchio rows")
    parser.add_argument("--no-fused", action="store_true",
                        help="skip the mjx.forward / mjx.step rows and the fused (lanes, CUDA kernel) rows")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def run(args) -> int:
    """Run ``gen3jax bench throughput``; 0."""
    from gen3jax.bench.throughput import collect

    result = collect(args.functions, args.form, args.dtype, args.batch, args.repeats, native=not args.no_native,
                     fused=not args.no_fused)
    rows = result["rows"]
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"device {result['device']}, jax {result['jax']} (median of {args.repeats} calls, on-device data)")
    print(f"{'function':<18} {'form':<5} {'dtype':<8} {'batch':>9} {'states/s':>12} {'ms/call':>9} {'compile s':>10} "
          f"{'temp kB/state':>13} {'flops/state':>11}  backend")
    for r in rows:
        if "error" in r or "skipped" in r:
            what = r["error"] if "error" in r else f"{r.get('backend', '')} skipped: {r['skipped']}"
            print(f"{r['function']:<18} {r['form']:<5} {r['dtype']:<8} {r['batch']:>9d} {what}")
            continue
        per_state = "-" if r["temp_bytes"] is None else f"{r['temp_bytes'] / r['batch'] / 1e3:.1f}"
        flops = "-" if r["flops_per_state"] is None else f"{r['flops_per_state']:.3g}"
        ratio = f", {r['over_pinocchio']:.2f}x Pinocchio" if "over_pinocchio" in r else ""
        if "worst_relative_vs_xla" in r:
            ratio += f", worst {r['worst_relative_vs_xla']:.1e} relative vs XLA"
        if "over_mjx_forward" in r:
            ratio += f", {r['over_mjx_forward']:.2f}x mjx.forward"
        print(
            f"{r['function']:<18} {r['form']:<5} {r['dtype']:<8} {r['batch']:>9d} {r['states_per_s']:>12.3e} "
            f"{r['seconds_per_call'] * 1e3:>9.3f} {r['compile_s']:>10.2f} {per_state:>13} {flops:>11}  "
            f"{r.get('backend', 'XLA ' + result['device'])}{ratio}"
        )
    return 0
