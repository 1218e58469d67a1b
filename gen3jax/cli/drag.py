"""``gen3jax demo`` and ``gen3jax drag``: hand guiding on the simulated arm (default) or the real one.

``demo`` is the quick look: the simulated arm is dragged along the scripted hand path
``push_pull_hold_release`` (grip, push 10 cm, pull back, hold, let go at 5 s), the metrics of
:mod:`gen3jax.runtime.metrics` are printed and a figure is written (default ``runs/demo.png``).
``drag`` is the general command: the real arm with ``--robot IP`` (through ``KortexArm``), any hand
path, rate, gains file, duration, paced or not. Both run the Cartesian admittance at the tool by default
(``--mode admittance``: the joint-space law, ``--mode paper``: the report's P-law), with the tool of
``--tool FILE`` or ``--payload-kg KG --payload-com X Y Z`` declared in the model, and the controller step
(and the simulated arm) computed by ``--backend`` (:mod:`gen3jax.cli.common`).

Paced runs (the real arm, ``--realtime``) may run the loop's thread under ``SCHED_FIFO``
(``--realtime-priority N``, :class:`gen3jax.runtime.loop.LoopConfig`).

With ``--json`` stdout holds one JSON object and nothing else (NaN written as null), a failed start
included (``start_failed``: why). Once the arm is closed, signals wait until the log and the JSON are
written (:func:`gen3jax.runtime.realtime.hold_signals`). Exit status:
0, 1 when the watchdog stopped the run early, 2 for a bad flag, gains file or output path (checked
before anything runs).
"""

from __future__ import annotations

import argparse
import sys

from gen3jax.cli.common import (
    DURATION,
    MAX_DURATION_S,
    RATE,
    SEED,
    WATCHDOG_PERIODS,
    CommandError,
    add_backend_option,
    add_calibration_option,
    add_payload_options,
    add_skip_check,
    command_name,
    control_rate,
    integer,
    output_file,
    payload,
    payload_model,
    print_json,
    require_bringup_check,
    robot_address,
    robot_from_args,
    setup,
    twin_options,
)
from gen3jax.cli.view import add_watch_options, check_watch_args, guide_watched
from gen3jax.runtime.realtime import MAX_REALTIME_PRIORITY, hold_signals
from gen3jax.sessions.drag import (
    DEFAULT_MODE,
    HAND_PATHS,
    KORTEX_MODES,
    MODES,
    control_period,
    controller_output,
    drag_gains,
    feel_figures,
    simulate_drag,
)

_UNITS = {"effort_Ns": "N s", "peak_force_N": "N", "tracking_rms_m": "m", "drift_m": "m", "stop_time_s": "s",
          "cycle_median_us": "us", "cycle_p99_us": "us", "cycle_max_us": "us", "overrun_pct": "%",
          "mean_force_N": "N", "ripple_N": "N", "band_rms_N": "N", "release_motion_m": "m", "release_watch_s": "s"}


def _print_summary(summary: dict, out=None) -> None:
    out = sys.stdout if out is None else out
    for key, value in summary.items():
        unit = _UNITS.get(key, "")
        text = f"{value:.4g}" if isinstance(value, float) else str(value)
        print(f"  {key:22s} {text:>12s} {unit}", file=out)


def _finish(args, result, summary, model) -> int:
    from gen3jax.runtime.log import save_log

    meta = result.log.meta
    report = {**summary, "stop_reason": result.stop_reason,
              **{key: meta.get(key) for key in ("mode", "robot", "rate_hz", "realtime", "backend", "plant_backend",
                                                "backend_note")}}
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
        backends = ", ".join(f"{what} {report[key]}" for what, key in (("controller", "backend"),
                                                                       ("plant", "plant_backend")) if report[key])
        print(f"gen3jax {args.command}: {report['mode']} on {report['robot']} at {report['rate_hz']:g} Hz"
              f"{' (paced)' if report['realtime'] else ''}{f' ({backends})' if backends else ''}")
        _print_summary(summary)
        for key in ("log", "plot"):
            if key in report:
                print(f"  {key:22s} {report[key]}")
        if result.stop_reason:
            print(f"  stopped early: {result.stop_reason}")
    return 1 if result.stop_reason else 0


def _check_outputs(args) -> None:
    """Output paths, before anything runs (a bad name never costs a run)."""
    if args.log:
        output_file(args.log, "--log", ".npz")
    if args.out:
        output_file(args.out, "--out", ".png")


def _gains(args, model, rate_hz: float = 1000.0):
    """The gains of ``--mode`` (``--gains FILE`` or the defaults); CommandError (status 2) for a bad file."""
    try:
        return drag_gains(model, args.mode, args.gains, 1.0 / rate_hz)
    except (OSError, ValueError) as err:
        raise CommandError(f"--gains: {err}") from None


def run_demo(args) -> int:
    """``gen3jax demo``."""
    _check_outputs(args)
    payload(args)  # a bad tool or payload: one line before anything runs
    setup(command_name(args))
    model = payload_model(args)
    gains = _gains(args, model)
    if not args.json:
        print("gen3jax demo: compiling the controller and the simulated arm (cached after the first run)...",
              file=sys.stderr)
    result, summary = simulate_drag(args.mode, "push_pull_hold_release", args.duration, 1000.0, gains,
                                    model=model, seed=args.seed, backend=args.backend,
                                    sim_kwargs=twin_options(args, model))
    return _finish(args, result, summary, model)


def run_drag(args) -> int:
    """``gen3jax drag``."""
    check_watch_args(args)
    rate = control_rate(args.rate, args.robot, args.kortex_mode)
    try:
        output = controller_output(args.mode, None if args.robot is None else args.kortex_mode)
    except ValueError as err:
        raise CommandError(str(err)) from None
    _check_outputs(args)
    payload(args)
    if args.robot is not None:
        require_bringup_check(args)
    setup(command_name(args))
    from gen3jax.runtime import metrics

    model = payload_model(args)
    gains = _gains(args, model, rate)
    loop_kwargs = {"max_cycle_periods": args.watchdog_periods, "realtime_priority": args.realtime_priority}
    if args.robot is None:
        result, summary = simulate_drag(args.mode, args.hand_path, args.duration, rate, gains, model=model,
                                        seed=args.seed, realtime=args.realtime, backend=args.backend,
                                        loop_kwargs=loop_kwargs, sim_kwargs=twin_options(args, model))
        with hold_signals():
            return _finish(args, result, summary, model)

    robot = robot_from_args(args, model)
    result = guide_watched(args, robot, model, args.mode, dt=control_period(robot, rate), output=output,
                           gains=gains, duration_s=args.duration, backend=args.backend, loop_kwargs=loop_kwargs,
                           meta={"ip": args.robot, "kortex_mode": args.kortex_mode})  # --view: the page
    with hold_signals():  # a Ctrl-C now waits for the log and the JSON
        return _finish(args, result, {**metrics.summarize(result.log, model), **feel_figures(result.log)}, model)


def _common(p: argparse.ArgumentParser, duration: float) -> None:
    p.add_argument("--mode", choices=MODES, default=DEFAULT_MODE,
                   help=f"controller (default {DEFAULT_MODE}): cartesian, the Cartesian admittance at the tool; "
                        "admittance, the joint-space law; paper, the report's Algorithm 1")
    p.add_argument("--gains", metavar="FILE", help="gains file (JSON, as gen3jax tune writes) of the chosen mode")
    add_payload_options(p)
    add_calibration_option(p)
    add_backend_option(p)
    p.add_argument("--duration", type=DURATION, default=duration, metavar="S",
                   help=f"run length [s], in (0, {MAX_DURATION_S:g}] (default {duration:g})")
    p.add_argument("--seed", type=SEED, default=0, help="sensor-noise seed of the simulated arm, >= 0 (default 0)")
    p.add_argument("--json", action="store_true", help="print one JSON object of the metrics, nothing else")
    p.add_argument("--log", metavar="FILE.npz", help="write the run log (.npz with JSON metadata)")


def register(subparsers) -> None:
    """Add ``demo`` and ``drag`` to the ``gen3jax`` command."""
    demo = subparsers.add_parser(
        "demo", help="drag the simulated arm along a scripted hand path; metrics + plot",
        description="Drag the simulated arm along a scripted hand path (grip, push 10 cm, pull back, hold, "
                    "let go at 5 s), print the metrics and write a figure.")
    _common(demo, 7.0)
    demo.add_argument("--out", default="runs/demo.png", metavar="FILE.png",
                      help="PNG figure to write (default runs/demo.png)")
    demo.set_defaults(func=run_demo)

    drag = subparsers.add_parser(
        "drag", help="hand guiding: the simulated arm, or the real one with --robot IP",
        description="Hand guiding: the arm follows the hand that pushes it. The simulated arm follows a "
                    "scripted hand path; the real Kinova Gen3 (--robot IP) follows yours.")
    _common(drag, 10.0)
    drag.add_argument("--robot", metavar="IP", type=robot_address,
                      help="the real arm's address (default: the simulated arm)")
    add_skip_check(drag)
    drag.add_argument("--kortex-mode", choices=KORTEX_MODES, default="high_level",
                      help="real arm: Kortex control path (default high_level, ~40 Hz joint speeds); "
                           "low_level_torque runs --mode admittance only")
    drag.add_argument("--rate", type=RATE, metavar="HZ",
                      help="control rate [Hz]: simulated arm 1000/n for n = 1..100 (default 1000); real arm "
                           "10-100 on the high-level path (default 40), 1000 on the low-level paths")
    drag.add_argument("--hand-path", choices=HAND_PATHS, default="push_pull_hold_release",
                      help="simulated arm: scripted hand path (default push_pull_hold_release)")
    drag.add_argument("--realtime", action="store_true",
                      help="simulated arm: pace the loop on the wall clock (the real arm always is)")
    drag.add_argument("--watchdog-periods", type=WATCHDOG_PERIODS, default=10.0, metavar="N",
                      help="paced runs: stop when a cycle takes longer than N periods, N in [1, 50] (default 10)")
    drag.add_argument("--realtime-priority", type=integer(1, MAX_REALTIME_PRIORITY), metavar="N",
                      help="paced runs: the control loop's thread under SCHED_FIFO at priority N in [1, 98], the "
                           "watchdog one above (10-50 is modest); where not permitted the run goes on normally, "
                           "with one note (default: off)")
    drag.add_argument("--out", metavar="FILE.png", help="also write the figure of the run (PNG)")
    add_watch_options(drag)
    drag.set_defaults(func=run_drag)
