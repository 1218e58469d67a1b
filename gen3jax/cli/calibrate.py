"""``gen3jax calibrate [--robot IP [--skip-check]] [--out FILE] [--json]``: measure the arm, write a calibration file.

The arm runs an excitation designed for the identification, the same motion backwards (held out), small
speed steps per joint and a still hold at a bent pose under a load that comes and goes (a person pushes the
tool and lets go; on the simulated arm, pushes) (:mod:`gen3jax.sessions.calibrate`, on the standard runner with
its watchdog, checks and stop; Ctrl-C stops the arm and writes nothing); the link inertials, friction, armature
and sensor offsets are fitted through the differentiable model, the servo's lag and dead time from the steps,
its gains (the integral stiffness per joint, with its standard error) from the hold. It writes the
calibration file (default ``runs/calibration.json``, what ``--calibration FILE`` reads) and a PNG beside it
(the step response measured against predicted, the held-out torque error against the URDF model's, the
stiffness per joint).

The simulated arm is the default: by default an "unknown arm" whose hidden truth differs from the URDF
(:data:`gen3jax.sessions.calibrate.UNKNOWN_ARM`; ``--sim-truth nominal``: the URDF's own arm). ``--robot IP``
runs the real arm (keep its workspace clear: the excitation moves every joint, at up to 40 % of its speed
limit, within 0.15 rad of its position limits); it needs a passed ``gen3jax check`` of the arm, or
``--skip-check``.
"""

from __future__ import annotations

import sys

from gen3jax.cli.common import (
    SEED,
    CommandError,
    add_real_arm_options,
    add_skip_check,
    command_name,
    control_rate,
    output_file,
    print_json,
    real,
    require_bringup_check,
    robot_from_args,
    setup,
)

PERIOD = real(4.0, 60.0, unit="s")
SIM_RATE_HZ = 1000.0
"""Control rate on the simulated arm [Hz] (the low-level path it stands in for)."""


def progress_bar(label: str):
    """A ``progress(fraction)`` that redraws one bar on stderr."""
    def show(fraction: float) -> None:
        n = int(round(30 * fraction))
        end = "\n" if fraction >= 1.0 else ""
        print(f"\r{label} [{'#' * n}{'.' * (30 - n)}] {100 * fraction:3.0f} %", end=end, file=sys.stderr, flush=True)

    return show


def run_calibrate(args) -> int:
    """``gen3jax calibrate``."""
    import pathlib

    out = output_file(args.out, "--out", ".json")
    rate = SIM_RATE_HZ if args.robot is None and args.rate is None else control_rate(args.rate, args.robot,
                                                                                     args.kortex_mode)
    if args.robot is not None and args.sim_truth != "unknown":
        raise CommandError("--sim-truth: only for the simulated arm (no --robot)")
    if args.robot is not None:
        require_bringup_check(args, compare_tool=False)
    setup(command_name(args))
    from gen3jax.calibration.excitation import design_excitation
    from gen3jax.calibration.file import check_calibration, write_calibration
    from gen3jax.model import gen3, pose
    from gen3jax.runtime.realtime import hold_signals
    from gen3jax.sessions.calibrate import LOAD_PROMPT, LOAD_S, calibrate, plot_calibration, simulated_load, unknown_arm
    from gen3jax.types import Gen3jaxError

    model = gen3()
    realtime = args.robot is not None
    name = command_name(args)
    if not args.json:
        print(f"{name}: designing the excitation ({args.period:g} s)...", file=sys.stderr)
    try:
        exc = design_excitation(model, period_s=args.period, seed=args.seed)
        if realtime:
            robot = robot_from_args(args, model)
            if not args.json:
                print(f"{name}: the run ends with a {LOAD_S:g} s still hold: {LOAD_PROMPT}", file=sys.stderr)
        else:
            truth, options = unknown_arm(model, seed=args.seed) if args.sim_truth == "unknown" else (model, {})
            pushes = simulated_load(model, exc, rate, pose("home"), seed=args.seed)
            robot = robot_from_args(args, truth, hand="none", seed=args.seed, pushes=pushes, **options)
        cal, _ = calibrate(robot, model, excitation=exc, rate_hz=rate, realtime=realtime, seed=args.seed,
                           progress=None if args.json else progress_bar(f"{name}: running"),
                           arm={"robot": args.robot or f"SimArm ({args.sim_truth} arm, seed {args.seed})"})
        check_calibration(cal)  # a fit outside the physical ranges: nothing written
    except Gen3jaxError as err:
        raise CommandError("; ".join(str(err).splitlines()), 1) from None
    png = pathlib.Path(out).with_suffix(".png")
    with hold_signals():  # a Ctrl-C now waits for the files
        write_calibration(out, cal)
        plot_calibration(cal, png)
    r = cal.report
    report = {"calibration_file": str(out), "plot": str(png), **r,
              "servo": {k: v.tolist() for k, v in cal.servo._asdict().items()},
              "unidentified": list(getattr(cal.dynamics, "unidentified", ()))}
    report.pop("servo_step")
    if args.json:
        print_json(report)
        return 0
    cal_rms, urdf_rms = r["heldout_tau_rms_nm"]["calibrated"], r["heldout_tau_rms_nm"]["urdf"]
    print("held-out torque RMS [N m] per joint, calibrated | URDF:")
    print("  " + "  ".join(f"{c:.3f}|{u:.3f}" for c, u in zip(cal_rms, urdf_rms, strict=True)))
    print("servo lag [ms] " + " ".join(f"{1e3 * x:.1f}" for x in cal.servo.lag_s)
          + "; dead time [ms] " + " ".join(f"{1e3 * x:.0f}" for x in cal.servo.delay_s))
    worst = 100 * r["step_response_error_relative"]
    print(f"step response, measured against predicted: largest difference {worst:.1f} % of the step; "
          "held-out steps RMS " + " ".join(f"{100 * x:.1f}" for x in r["servo_heldout_rms_relative"])
          + " %")
    st = r["servo_stiffness"]
    print("servo stiffness Ki [N m/rad] per joint (+- std; '-': the hold's load did not show it): "
          + "  ".join(f"{k:.0f}+-{s:.0f}" if seen else "-"
                      for k, s, seen in zip(st["ki"], st["ki_std"], st["seen"], strict=True)))
    sb = r["spring_back"]
    if sb["largest_error_rad"] is not None:
        print(f"spring-back at the hold's {len(sb['measured_rad'])} let-go(s), measured against predicted: largest "
              f"difference {1e3 * sb['largest_error_rad']:.2f} mrad")
    print(f"wrote {out} and {png} ({r['duration_s']:.0f} s of motion)")
    return 0


def register(subparsers) -> None:
    """Add ``calibrate`` to the ``gen3jax`` command."""
    p = subparsers.add_parser(
        "calibrate", help="measure the arm's dynamics and servo; write a calibration file for --calibration",
        description="Run an identification excitation and speed steps on the arm, fit the link inertials, friction, "
                    "armature, torque-sensor offsets, the servo's lag and dead time and, from a still hold under a "
                    "push, its stiffness; report them on held-out motion, and write a calibration file (and a PNG "
                    "beside it).")
    add_real_arm_options(p, SIM_RATE_HZ)
    p.add_argument("--out", default="runs/calibration.json", metavar="FILE.json",
                   help="calibration file to write (default runs/calibration.json; the PNG beside it)")
    p.add_argument("--period", type=PERIOD, default=12.0, metavar="S",
                   help="base period of the excitation [s], 4-60 (default 12); the motion lasts twice the excitation "
                        "(the fitted and the held-out run) plus about 25 s of steps, moves and the load hold")
    p.add_argument("--sim-truth", choices=("unknown", "nominal"), default="unknown",
                   help="simulated arm: an 'unknown arm' that differs from the URDF (default), or the URDF's own")
    add_skip_check(p)
    p.add_argument("--seed", type=SEED, default=0,
                   help="seed of the excitation, the servo steps and the simulated arm (default 0)")
    p.add_argument("--json", action="store_true", help="print one JSON object of the report, nothing else")
    p.set_defaults(func=run_calibrate)
