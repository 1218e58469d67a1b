"""``gen3jax bench scale``: its flags, and the rows of :func:`gen3jax.bench.scale.collect` as a table or one
JSON document."""

from __future__ import annotations

import json
import sys


def add_arguments(parser) -> None:
    """The options of ``gen3jax bench scale``."""
    parser.add_argument("--batch", type=int, nargs="+", default=[16, 64], help="batch sizes (default 16 64)")
    parser.add_argument("--steps", type=int, default=200, help="physics periods per rollout (default 200)")
    parser.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    parser.add_argument("--divisor", type=int, default=1, help="physics periods per control period (default 1)")
    parser.add_argument("--repeats", type=int, default=3, help="timed calls per point (median; default 3)")
    parser.add_argument("--devices", type=int, nargs="+", default=None,
                        help="device counts to run on (default: 1, 2, 4, ... up to every visible device)")
    parser.add_argument("--tune-batch", type=int, default=None,
                        help="batch of the timed tuning iteration (default: the smallest --batch; 0: skip)")
    parser.add_argument("--plant", choices=("mjx", "fused", "both"), default="both",
                        help="the tuning iteration's plant; fused or both also time the fused closed loop "
                             "(gen3jax.sim.fused_rollout) beside the MJX rows (default both)")
    parser.add_argument("--json", action="store_true", help="print one JSON document instead of a table")


def run(args) -> int:
    """Run ``gen3jax bench scale``; 0 (a ``--devices`` count this process does not see: 1)."""
    from gen3jax.bench.scale import collect

    doc = collect(args.batch, args.steps, args.dtype, args.divisor, args.repeats, args.devices, args.tune_batch,
                  plants=("mjx", "fused") if args.plant == "both" else (args.plant,))
    rows = doc["rows"]
    if args.json:
        json.dump(doc, sys.stdout, indent=1)
        print()
        return 0
    print(f"{doc['device']} ({doc['platform']}), {args.dtype}, {args.steps} steps, divisor {args.divisor}")
    print(f"{'dev':>3} {'scaling':>7} {'batch':>7} {'closed/s':>11} {'bare/s':>11} {'bare_state/s':>12} "
          f"{'closed/bare':>11} {'compile s':>9} {'temp MB':>8}")
    for r in rows:
        print(f"{r['devices']:>3} {r['scaling']:>7} {r['batch']:>7} {r['closed_env_steps_s']:>11.4g} "
              f"{r['bare_env_steps_s']:>11.4g} {r['bare_state_env_steps_s']:>12.4g} {r['ratio_closed_bare']:>11.3f} "
              f"{r['compile_closed_s']:>9.1f} {_mb(r['temp_closed_bytes']):>8}")
    for r in rows:
        if "fused_kernel_env_steps_s" in r:
            print(f"fused kernel, batch {r['batch']}: {r['fused_kernel_env_steps_s']:.4g} env-steps/s "
                  f"({r['fused_kernel_env_steps_s'] / r['closed_env_steps_s']:.2f}x closed MJX)")
        elif "fused_kernel_error" in r:
            print(f"fused kernel, batch {r['batch']}: not built ({r['fused_kernel_error']})")
        if "fused_lanes_env_steps_s" in r:
            ratio = r["fused_lanes_env_steps_s"] / r["closed_env_steps_s"]
            print(f"fused, batch {r['batch']}: xla {r['fused_xla_env_steps_s']:.4g} env-steps/s, lanes "
                  f"{r['fused_lanes_env_steps_s']:.4g} ({ratio:.2f}x closed MJX; "
                  f"{r['lanes_nodes']} scalar ops a period, compile {r['compile_fused_lanes_s']:.1f} s)")
    for tune in (doc["tuning_iteration"], doc.get("tuning_iteration_fused"), doc.get("tuning_iteration_kernel")):
        if not tune:
            continue
        if "error" in tune:
            print(f"tuning iteration ({tune['plant']}): not built ({tune['error']})")
            continue
        if "tangents" in tune:
            print(f"tuning iteration ({tune['plant']}, {tune['what']}): batch {tune['batch']} x {tune['tangents']} "
                  f"tangents, {tune['steps']} steps: {tune['seconds']:.3g} s, first call {tune['compile_s']:.1f} s")
            continue
        print(f"tuning iteration ({tune['plant']}): batch {tune['batch']}, {tune['steps']} steps on "
              f"{tune['devices']} device(s): "
              f"{tune['seconds']:.3g} s ({tune['env_steps_s']:.4g} env-steps/s incl. gradient), "
              f"compile {tune['compile_s']:.1f} s, temp {_mb(tune['temp_bytes'])} MB")
    return 0


def _mb(n):
    return "-" if n is None else f"{n / 2**20:.0f}"
