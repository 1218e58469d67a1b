"""``gen3jax bench feel``: its flags, and its report as tables or one JSON object.

The benchmark is :func:`gen3jax.bench.feel.collect`. ``--json`` prints ``{"mode", "targets": [...],
"rows": [...], "wall_s", "margins", "bounds"}`` (``margins`` and ``bounds`` with the hand-set Cartesian
gains; ``gains`` with ``--gains``). ``--gains FILE``: a gains file of the mode, used at the control rates it
records (:func:`gen3jax.bench.feel.gains_plan`); a file whose rates the matrix does not run is refused in
one line. The exit status is 0 unless ``--strict`` and a target is missed.
"""

from __future__ import annotations

import math

from gen3jax.cli.common import print_json
from gen3jax.control.laws import DEFAULT_LAW, LAWS


def add_arguments(parser) -> None:
    """The options of ``gen3jax bench feel``."""
    parser.add_argument("--mode", choices=tuple(LAWS), default=DEFAULT_LAW,
                        help="controller: " + "; ".join(f"{name}, {law.summary} (at "
                                                         f"{' and '.join(f'{r:g}' for r in law.rates_hz)} Hz)"
                                                         for name, law in LAWS.items()))
    parser.add_argument("--gains", metavar="FILE", help="gains file of the chosen mode (default: the hand-set gains)")
    parser.add_argument("--quick", action="store_true", help="8 scenarios instead of the whole matrix")
    parser.add_argument("--seed", type=int, default=0, help="sensor-noise seed of the simulated arm")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of the tables")
    parser.add_argument("--strict", action="store_true", help="exit 1 when a target is missed")


def run(args) -> int:
    """Run ``gen3jax bench feel``; 0 unless ``--strict`` and a target is missed."""
    import sys

    import gen3jax
    from gen3jax.bench.feel import collect
    from gen3jax.runtime.cache import enable_compilation_cache

    enable_compilation_cache()
    gen3jax.enable_float64()

    def progress(row):
        if not args.json:
            print(f"  ran {row['name']} ({row['wall_s']:.0f} s)", file=sys.stderr)

    report = collect(args.mode, args.quick, args.gains, args.seed, progress)
    if args.json:
        print_json(report)
    else:
        print(format_report(report))
    missed = any(t["passed"] is False for t in report["targets"])
    return 1 if (args.strict and missed) else 0


def _fmt(v, spec=".3g"):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return format(v, spec)


def format_report(report) -> str:
    """The tables: one row per scenario, then the targets with PASS/FAIL."""
    from gen3jax.bench.timing import target_table

    out = [f"gen3jax bench feel (mode {report['mode']}), {len(report['rows'])} scenarios, "
           f"{report['wall_s']:.0f} s"] + ([report["gains"]["note"]] if report.get("gains") else []) + [""]
    head = f"  {'scenario':<26} {'peak N':>7} {'mean N':>7} {'ripple':>7} {'band':>6} {'growth':>6} " \
           f"{'release mm':>10} {'stop s':>6} {'drift mm':>8} {'viol':>4} {'guard':>5}"
    out.append(head)
    for r in report["rows"]:
        out.append(
            f"  {r['name']:<26} {_fmt(r.get('peak_force_N')):>7} {_fmt(r.get('mean_force_N')):>7} "
            f"{_fmt(r.get('ripple_N')):>7} {_fmt(r.get('band_rms_N')):>6} {_fmt(r.get('growth')):>6} "
            f"{_fmt(None if r.get('release_motion_m') is None else 1e3 * r['release_motion_m']):>10} "
            f"{_fmt(r.get('stop_time_s')):>6} "
            f"{_fmt(None if r.get('drift_m') is None else 1e3 * r['drift_m']):>8} {r['limit_violations']:>4} "
            f"{_fmt(r.get('guard_level')):>5}" + (f"  stopped: {r['stop_reason']}" if r["stop_reason"] else ""))
    if "margins" in report:
        out += ["", "  phase margin of the linearised loop [deg] (hand N/m _ damping N s/m):"]
        for rate, m in report["margins"].items():
            out.append(f"    {rate:>7}: " + ", ".join(f"{k} {v:.0f}" for k, v in m.items()))
    if "bounds" in report:
        out += ["", "  lightest feel whose loop alone keeps the hand stable (30 deg margin, hand damping 30 N s/m):"]
        for rate, b in report["bounds"].items():
            out.append(f"    {rate:>7}: " + ", ".join(f"{k} N/m: D {v['damping']:.0f} N s/m, peak ~{v['peak_N']:.0f} N"
                                                   for k, v in b.items()))
    out += ["", *[row.replace(" pass", " PASS") for row in target_table(report["targets"], 62)]]
    return "\n".join(out)
