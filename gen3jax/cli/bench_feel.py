"""``gen3jax bench feel``: its flags, and its report as tables or one JSON object.

The benchmark is :func:`gen3jax.bench.feel.collect`: the matrix (``--quick``: 8 of it) and ``--n`` randomised
draws of ``--seed`` (each row says its parameters; ``--only r007`` reruns one draw). ``--json`` prints
``{"mode", "seed", "n", "targets": [...], "rows": [...], "wall_s", "margins", "bounds"}`` (``margins`` and
``bounds`` with the hand-set Cartesian gains; ``gains`` with ``--gains``). ``--gains FILE``: a gains file of the
mode, used at the control rates it records (:func:`gen3jax.bench.feel.gains_plan`); a file whose rates the
matrix and the draws do not run is refused in one line. The exit status is 0 unless ``--strict`` and a target is missed.

``--against-defaults`` (with ``--gains``): the judge of issue 24's figure of merit,
:func:`gen3jax.bench.feel_judge.judge`: the same bench with the defaults, then with the file, and the ratio table
(``--json``: the judgement); with ``--strict`` the exit status is 1 unless the figure of merit holds.
"""

from __future__ import annotations

import math

from gen3jax.bench.feel_random import N_DEFAULT
from gen3jax.cli.common import add_calibration_option, calibration, print_json
from gen3jax.control.laws import DEFAULT_LAW, LAWS


def add_arguments(parser) -> None:
    """The options of ``gen3jax bench feel``."""
    parser.add_argument("--mode", choices=tuple(LAWS), default=DEFAULT_LAW,
                        help="controller: " + "; ".join(f"{name}, {law.summary} (at "
                                                         f"{' and '.join(f'{r:g}' for r in law.rates_hz)} Hz)"
                                                         for name, law in LAWS.items()))
    parser.add_argument("--gains", metavar="FILE", help="gains file of the chosen mode (default: the hand-set gains)")
    parser.add_argument("--quick", action="store_true", help="8 matrix scenarios instead of the whole matrix")
    parser.add_argument("--seed", type=int, default=0, help="seed of the randomised draws and the sensor noise")
    parser.add_argument("--n", type=int, default=N_DEFAULT,
                        help=f"randomised draws (default {N_DEFAULT}: every kind once and more; 0: the matrix only)")
    parser.add_argument("--only", metavar="NAME", help="run only this matrix scenario or draw (r007, r000_pull3_b)")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of the tables")
    parser.add_argument("--strict", action="store_true",
                        help="exit 1 when a target is missed (with --against-defaults: unless the figure of merit "
                             "holds)")
    parser.add_argument("--against-defaults", action="store_true",
                        help="with --gains: run the bench with the hand-set defaults too and judge the file against "
                             "them (no target lost, no figure worse by more than 5 %%, peak force or let-go better)")
    add_calibration_option(parser)


def run(args) -> int:
    """Run ``gen3jax bench feel``; 0 unless ``--strict`` and a target is missed."""
    import sys

    cal = calibration(args)  # a bad --calibration file: one line before anything runs
    if args.against_defaults and (args.gains is None or args.only is not None):
        from gen3jax.cli.common import CommandError

        raise CommandError("--against-defaults judges a --gains FILE on the whole bench (no --only)")
    import gen3jax
    from gen3jax.bench.feel import collect
    from gen3jax.runtime.cache import enable_compilation_cache

    enable_compilation_cache()
    gen3jax.enable_float64()

    def progress(row):
        if not args.json:
            print(f"  ran {row['name']} ({row['wall_s']:.0f} s)", file=sys.stderr)

    if args.against_defaults:
        from gen3jax.bench.feel_judge import format_judgement, judge

        judgement = judge(args.gains, cal, mode=args.mode, quick=args.quick, n=args.n, seed=args.seed,
                          progress=lambda which, row: progress(dict(row, name=f"{which}: {row['name']}")))
        if args.json:
            print_json(judgement)
        else:
            print(format_judgement(judgement))
        return 1 if (args.strict and not judgement["holds"]) else 0
    report = collect(args.mode, args.quick, args.gains, args.seed, progress, n=args.n, only=args.only,
                     calibration=cal)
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


def _mm(v):
    return _fmt(None if v is None else 1e3 * v)


def _notes(r) -> str:
    """A draw's parameters and verdict notes, one line."""
    p = {k: v for k, v in (r.get("params") or {}).items() if k not in ("seed", "draw")}
    parts = [", ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in p.items())]
    if r.get("guided") is not None:
        parts.append(f"guided={r['guided']} (progress {r['pull_progress']:.2f}), line={r['clear_line']}"
                     + (f", moved {_mm(r['let_go_motion_m'])} mm after the let-go" if "let_go_motion_m" in r else ""))
    if r.get("tool_kg"):
        parts.append(f"named {_fmt(r.get('named_kg'))} kg, moved {_mm(r.get('motion_before_stop_m'))} mm before stop")
    if r["stop_reason"]:
        parts.append(f"stopped at {_fmt(r.get('stop_time_s'))} s: {r['stop_reason']}")
    return "; ".join(x for x in parts if x)


def format_report(report) -> str:
    """The tables: one row per scenario, then the targets with PASS/FAIL."""
    from gen3jax.bench.timing import target_table

    out = [f"gen3jax bench feel (mode {report['mode']}), {len(report['rows'])} runs, "
           f"{report['wall_s']:.0f} s"] + ([report["gains"]["note"]] if report.get("gains") else []) + [""]
    head = f"  {'scenario':<26} {'peak N':>7} {'mean N':>7} {'ripple':>7} {'band':>6} {'growth':>6} " \
           f"{'release mm':>10} {'stop s':>6} {'drift mm':>8} {'viol':>4} {'guard':>5}"
    matrix = [r for r in report["rows"] if r["group"] != "random"]
    if matrix:
        out.append(head)
    for r in matrix:
        out.append(
            f"  {r['name']:<26} {_fmt(r.get('peak_force_N')):>7} {_fmt(r.get('mean_force_N')):>7} "
            f"{_fmt(r.get('ripple_N')):>7} {_fmt(r.get('band_rms_N')):>6} {_fmt(r.get('growth')):>6} "
            f"{_fmt(None if r.get('release_motion_m') is None else 1e3 * r['release_motion_m']):>10} "
            f"{_fmt(r.get('stop_time_s')):>6} "
            f"{_fmt(None if r.get('drift_m') is None else 1e3 * r['drift_m']):>8} {r['limit_violations']:>4} "
            f"{_fmt(r.get('guard_level')):>5}" + (f"  stopped: {r['stop_reason']}" if r["stop_reason"] else ""))
    randomised = [r for r in report["rows"] if r["group"] == "random"]
    if randomised:
        out += ["", f"  randomised draws (seed {report.get('seed')}; rerun one with --only NAME):",
                f"  {'draw':<26} {'Hz':>5} {'start':>5} {'peak N':>7} {'ripple':>7} {'growth':>6} "
                f"{'release mm':>10} {'motion mm':>9} {'drift mm':>8} {'viol':>4}  notes"]
        for r in randomised:
            out.append(f"  {r['name']:<26} {r['rate_hz']:>5g} {r['margin_deg']:>5.1f} "
                       f"{_fmt(r.get('peak_force_N')):>7} {_fmt(r.get('ripple_N')):>7} {_fmt(r.get('growth')):>6} "
                       f"{_mm(r.get('release_motion_m')):>10} {_mm(r.get('motion_m')):>9} {_mm(r.get('drift_m')):>8} "
                       f"{r['limit_violations']:>4}  {_notes(r)}")
    if "margins" in report:
        out += ["", "  phase margin of the linearised loop [deg] (hand N/m _ damping N s/m):"]
        for rate, m in report["margins"].items():
            out.append(f"    {rate:>7}: " + ", ".join(f"{k} {v:.0f}" for k, v in m.items()))
    if "bounds" in report:
        out += ["", "  lightest feel whose loop alone keeps the hand stable (30 deg margin, hand damping 30 N s/m; "
                "the printed bound of the slower rates):"]
        for rate, b in report["bounds"].items():
            out.append(f"    {rate:>7}: " + ", ".join(f"{k} N/m: D {v['damping']:.0f} N s/m, peak ~{v['peak_N']:.0f} N"
                                                   for k, v in b.items()))
    targets = [dict(t, name=t["name"] + (f" ({t['of']} judged)" if "of" in t else "")) for t in report["targets"]]
    out += ["", *[row.replace(" pass", " PASS") for row in target_table(targets, 96)]]
    return "\n".join(out)
