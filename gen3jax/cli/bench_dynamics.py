"""``gen3jax bench dynamics``: its flags, and its report as tables or one JSON object.

The benchmark is :func:`gen3jax.bench.dynamics.collect` (latency, throughput, compile and start-up time
of the dynamics on the CPU). Targets are printed beside the figures; the exit status is 0 unless
``--strict`` and a target is missed, 2 for a ``--native-opt`` the native backend does not know.
"""

from __future__ import annotations

import json
import sys


def add_arguments(parser) -> None:
    """The options of ``gen3jax bench dynamics``."""
    parser.add_argument("--n-calls", type=int, default=2000, help="timed calls per function (default 2000)")
    parser.add_argument("--batch", type=int, nargs="+", default=[1024, 65536], help="vmap batch sizes")
    parser.add_argument("--dtype", choices=("float64", "float32"), default="float64", help="dtype of the latencies")
    parser.add_argument("--no-startup", action="store_true", help="skip the fresh-process compile/start-up timing")
    parser.add_argument("--no-native", action="store_true", help="skip the native backend's rows")
    parser.add_argument("--native-opt", default="fast",
                        help="the native backend's optimisation level: fast (default), O0, O1, O2, Os, O2-native")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of the tables")
    parser.add_argument("--strict", action="store_true", help="exit 1 when a target is missed")


def run(args) -> int:
    """Run ``gen3jax bench dynamics``; 0 unless ``--strict`` and a target is missed (2: a bad ``--native-opt``)."""
    from gen3jax.bench.dynamics import collect
    from gen3jax.native import OPT_LEVELS

    if args.native_opt not in OPT_LEVELS:
        print(f"gen3jax bench dynamics: --native-opt must be one of {', '.join(OPT_LEVELS)}, got {args.native_opt!r}",
              file=sys.stderr)
        return 2
    report = collect(args.n_calls, tuple(args.batch), args.dtype, startup=not args.no_startup,
                     native_opt=None if args.no_native else args.native_opt)
    print(json.dumps(report) if args.json else format_report(report))
    missed = any(t["passed"] is False for t in report["targets"])
    return 1 if (args.strict and missed) else 0


def format_report(r: dict) -> str:
    """The report as plain-text tables."""
    from gen3jax.bench.timing import target_table

    out = [
        f"gen3jax bench dynamics: {r['device']}, {r['dtype']}, NumPy in / NumPy out, one state of the V12 arm",
        "",
        f"  {'latency per call':<42} {'median us':>10} {'p99 us':>10} {'x aba':>7} {'calls':>6} {'ops':>5}",
    ]
    for name, v in r["latency_us"].items():
        ratio = "-" if v["over_aba"] is None else f"{v['over_aba']:.2f}"
        n_ops = r["ops"].get(name.removeprefix("gen3jax "), "") if name.startswith("gen3jax ") else ""
        out.append(f"  {name:<42} {v['median_us']:10.1f} {v['p99_us']:10.1f} {ratio:>7} {v['n_calls']:6d} {n_ops!s:>5}")
    fd_ops = r["ops_breakdown"]["forward_dynamics"]
    out.append("  forward_dynamics top-level ops: " + ", ".join(f"{k} {v}" for k, v in fd_ops.items()))
    out += [
        "",
        f"  {'jit(vmap(forward_dynamics)) throughput':<42} {'batch':>7} {'states/s':>12} {'ms/call':>9}"
        f" {'compile s':>9}",
    ]
    for t in r["throughput"]:
        note = ""
        if t["chunk"] < t["batch"]:
            note = f"  in chunks of {t['chunk']} (one call would need {t['temp_bytes_full_batch'] / 1e9:.1f} GB)"
        out.append(
            f"  {t['dtype']:<42} {t['batch']:7d} {t['states_per_s']:12.3g} {t['seconds_per_call'] * 1e3:9.1f}"
            f" {t['compile_s']:9.1f}{note}"
        )
    if r["startup"]:
        c, w = r["startup"]["cold"], r["startup"]["cached"]
        out += [
            "",
            "  start-up (fresh processes, forward_dynamics, float64)",
            f"  {'':<42} {'total s':>8} {'imports':>8} {'trace':>8} {'compile':>8} {'run':>8}",
        ]
        for label, v in (("cold: no persistent cache", c), ("second process, persistent cache", w)):
            out.append(
                f"  {label:<42} {v['spawn_to_ready_s']:8.2f} {v['import_s']:8.2f} {v['trace_lower_s']:8.2f}"
                f" {v['compile_s']:8.2f} {v['first_run_s']:8.3f}"
            )
    build = r.get("native_build")
    if build:
        out += ["", f"  native real-time set ({build['opt_level']}): first build {build['first_build_s']:.1f} s, "
                    f"cached load {build['cached_load_s'] * 1e3:.1f} ms (fresh processes; scalar operations: "
                    + ", ".join(f"{k} {v}" for k, v in build["nodes"].items()) + ")"]
        out += [f"  native fell back: {note}" for note in build["notes"]]
    out += ["", *target_table(r["targets"], 44)]
    return "\n".join(out)
