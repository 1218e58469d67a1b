"""``gen3jax demo`` and ``gen3jax drag``: hand guiding on the simulated arm (default) or the real one.

``demo`` is the quick look: the simulated arm is dragged along the scripted hand path
``push_pull_hold_release`` (grip, push 10 cm, pull back, hold, let go at 5 s), the metrics of
:mod:`gen3jax.runtime.metrics` are printed and a figure is written (default ``runs/demo.png``).
``drag`` is the general command: the real arm with ``--robot IP`` (through ``KortexArm``), any hand
path, rate, gains file, duration, paced or not.

With ``--json`` stdout holds one JSON object and nothing else (NaN written as null). Exit status:
0, or 1 when the watchdog stopped the run early.
"""

from __future__ import annotations

import argparse
import sys

from gen3jax.cli.common import CommandError, print_json, setup
from gen3jax.sessions.drag import HAND_PATHS, KORTEX_MODES, drag_gains, simulate_drag

_UNITS = {"effort_Ns": "N s", "peak_force_N": "N", "tracking_rms_m": "m", "drift_m": "m", "stop_time_s": "s",
          "cycle_median_us": "us", "cycle_p99_us": "us", "cycle_max_us": "us", "overrun_pct": "%"}


def _print_summary(summary: dict, out=sys.stdout) -> None:
    for key, value in summary.items():
        unit = _UNITS.get(key, "")
        text = f"{value:.4g}" if isinstance(value, float) else str(value)
        print(f"  {key:22s} {text:>12s} {unit}", file=out)


def _finish(args, result, summary, model) -> int:
    from gen3jax.runtime.log import save_log

    report = {**summary, "stop_reason": result.stop_reason, "mode": result.log.meta.get("mode"),
              "robot": result.log.meta.get("robot"), "rate_hz": result.log.meta.get("rate_hz"),
              "realtime": result.log.meta.get("realtime")}
    result.log.meta["summary"] = summary
    if getattr(args, "log", None):
        save_log(args.log, result.log)
        report["log"] = str(args.log)
    plot = getattr(args, "out", None)
    if plot:
        from gen3jax.runtime.plots import plot_run

        plot_run(result.log, model, plot, summary)
        report["plot"] = str(plot)
    if args.json:
        print_json(report)
    else:
        print(f"gen3jax {args.command}: {report['mode']} on {report['robot']} at {report['rate_hz']:g} Hz"
              f"{' (paced)' if report['realtime'] else ''}")
        _print_summary(summary)
        for key in ("log", "plot"):
            if key in report:
                print(f"  {key:22s} {report[key]}")
        if result.stop_reason:
            print(f"  stopped early: {result.stop_reason}")
    return 1 if result.stop_reason else 0


def run_demo(args) -> int:
    """``gen3jax demo``."""
    setup()
    from gen3jax.model import gen3

    model = gen3()
    gains = drag_gains(model, args.mode, args.gains)
    if not args.json:
        print("gen3jax demo: compiling the controller and the simulated arm (cached after the first run)...",
              file=sys.stderr)
    result, summary = simulate_drag(args.mode, "push_pull_hold_release", args.duration, 1000.0, gains,
                                    model=model, seed=args.seed)
    return _finish(args, result, summary, model)


def run_drag(args) -> int:
    """``gen3jax drag``."""
    setup()
    from gen3jax.control.admittance import ControllerConfig
    from gen3jax.model import gen3
    from gen3jax.runtime import metrics
    from gen3jax.runtime.loop import LoopConfig, make_controller, run_loop

    model = gen3()
    gains = drag_gains(model, args.mode, args.gains)
    if args.robot is None:
        rate = 1000.0 if args.rate is None else args.rate
        try:
            result, summary = simulate_drag(args.mode, args.hand_path, args.duration, rate, gains, model=model,
                                            seed=args.seed, realtime=args.realtime,
                                            loop_kwargs={"max_cycle_periods": args.watchdog_periods})
        except ValueError as err:
            raise CommandError(str(err)) from err
        return _finish(args, result, summary, model)

    from gen3jax.robot.kortex import KortexArm

    rate = args.rate or (40.0 if args.kortex_mode == "high_level" else 1000.0)
    output = "torque" if args.kortex_mode == "low_level_torque" else "velocity"
    if output == "torque" and args.mode == "paper":
        raise CommandError("--mode paper commands joint speeds; it cannot run in low_level_torque")
    robot = KortexArm(model, ip=args.robot, mode=args.kortex_mode)
    controller = make_controller(model, ControllerConfig(mode=args.mode, output=output, dt=1.0 / rate))
    config = LoopConfig(rate_hz=rate, duration_s=args.duration, realtime=True,
                        max_cycle_periods=args.watchdog_periods)
    result = run_loop(robot, controller, gains, config, meta={"ip": args.robot, "kortex_mode": args.kortex_mode})
    return _finish(args, result, metrics.summarize(result.log, model), model)


def _common(p: argparse.ArgumentParser, duration: float) -> None:
    p.add_argument("--mode", choices=("admittance", "paper"), default="admittance",
                   help="controller: the admittance law or the report's Algorithm 1 (default admittance)")
    p.add_argument("--gains", metavar="FILE", help="gains file (gen3jax.gains JSON) of the chosen mode")
    p.add_argument("--duration", type=float, default=duration, help=f"run length [s] (default {duration:g})")
    p.add_argument("--seed", type=int, default=0, help="sensor-noise seed of the simulated arm (default 0)")
    p.add_argument("--json", action="store_true", help="print one JSON object of the metrics, nothing else")
    p.add_argument("--log", metavar="FILE", help="write the run log (.npz with JSON metadata)")


def register(subparsers) -> None:
    """Add ``demo`` and ``drag`` to the ``gen3jax`` command."""
    demo = subparsers.add_parser("demo", help="drag the simulated arm along a scripted hand path; metrics + plot",
                                 description=__doc__.splitlines()[0])
    _common(demo, 7.0)
    demo.add_argument("--out", default="runs/demo.png", help="PNG figure to write (default runs/demo.png)")
    demo.set_defaults(func=run_demo)

    drag = subparsers.add_parser("drag", help="hand guiding: the simulated arm, or the real one with --robot IP",
                                 description=__doc__.splitlines()[0])
    _common(drag, 10.0)
    drag.add_argument("--robot", metavar="IP", help="the real arm's address (default: the simulated arm)")
    drag.add_argument("--kortex-mode", choices=KORTEX_MODES, default="high_level",
                      help="real arm: Kortex control path (default high_level, ~40 Hz joint speeds)")
    drag.add_argument("--rate", type=float, help="control rate [Hz] (default 1000; 40 on the high-level path)")
    drag.add_argument("--hand-path", choices=HAND_PATHS, default="push_pull_hold_release",
                      help="simulated arm: scripted hand path (default push_pull_hold_release)")
    drag.add_argument("--realtime", action="store_true",
                      help="simulated arm: pace the loop on the wall clock (the real arm always is)")
    drag.add_argument("--watchdog-periods", type=float, default=10.0,
                      help="paced runs: stop when a cycle takes longer than this many periods (default 10)")
    drag.add_argument("--out", metavar="PNG", help="also write the figure of the run")
    drag.set_defaults(func=run_drag)
