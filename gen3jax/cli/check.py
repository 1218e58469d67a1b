"""``gen3jax check --robot IP``: the bring-up check of a real Gen3, before anything moves it.

Reports the firmware and servoing state, the arm's joint speed limits and the bounds gen3jax commands
inside them, the position and torque limits, and the joint torques at rest against the model's
gravity, which settles the torque sign, estimates the offsets and flags an undeclared tool
(:func:`gen3jax.sessions.check.bringup_report`). With ``--move`` the arm goes slowly to two more poses
(tool mass and offsets told apart: an offset or undeclared tool beyond the tolerances fails) and
``--mode`` adds a short low-gain test of a low-level mode. The verdict, passed or not, replaces the
arm's record (``gen3jax.sessions.check.record_check``; ``--no-record`` keeps a pass off it, never a
failure); real-arm sessions ask for a passed last check of the same arm, firmware, tool and gen3jax
version. The tool on the flange (``--tool FILE`` or ``--payload-kg KG --payload-com X Y Z``) is
declared in the model the rest torques are compared with. Exit status 0 when the check passed, 1 when
it did not.
"""

from __future__ import annotations

import sys

from gen3jax.cli.common import (
    EXIT_FAILURE,
    CommandError,
    add_calibration_option,
    add_payload_options,
    payload,
    payload_model,
    print_json,
    robot_address,
    setup,
)


def _fmt(values, digits: int = 1) -> str:
    return " ".join(f"{v:+.{digits}f}" if v is not None else "-" for v in values)


def _print_report(r: dict, out=None) -> None:
    out = sys.stdout if out is None else out  # looked up now: a captured or replaced stdout is the one used
    d, lim, t = r["device"], r["limits"], r["torque"]
    print(f"gen3jax check: {d['ip']} (serial {d['serial']}, firmware {d['firmware']}, "
          f"servoing {d['servoing_mode']})", file=out)
    print(f"  arm speed limits [deg/s]      {_fmt(lim['arm_speed_limits_deg_s'])}  ({lim['speed_limits_source']})",
          file=out)
    print(f"  gen3jax speed bounds [deg/s]  {_fmt(lim['command_speed_bounds_deg_s'], 2)}", file=out)
    print(f"  position limits [deg]         {_fmt(lim['position_limits_deg']['lower'])}", file=out)
    print(f"                                {_fmt(lim['position_limits_deg']['upper'])}", file=out)
    print(f"  torque limits [N m]           {_fmt(lim['torque_limits_nm'])}", file=out)
    for k, (measured, model) in enumerate(zip(r["rest"]["measured_nm"], r["rest"]["model_gravity_nm"],
                                              strict=True)):
        print(f"  pose {k + 1}: measured [N m]      {_fmt(measured, 2)}", file=out)
        print(f"          model gravity      {_fmt(model, 2)}", file=out)
    sign = {1: "+1 (as gen3jax assumes)", -1: "-1 (REVERSED)", 0: "undecided"}[t["sign"]]
    print(f"  torque sign                   {sign}; fit residual +1: {t['residual_nm']['+1']:.2f} N m, "
          f"-1: {t['residual_nm']['-1']:.2f} N m (joints {t['sign_joints']})", file=out)
    print(f"  offsets [N m]                 {_fmt(t['offsets_nm'], 2)}", file=out)
    declared = r.get("payload") or {}
    if declared.get("mass_kg"):
        com = " ".join(f"{1e3 * x:+.0f}" for x in declared["com_m"])
        print(f"  declared tool                 {declared['mass_kg']:.3f} kg, centre of mass ({com}) mm", file=out)
    if t["tool_kg"] is not None:
        print(f"  undeclared mass at the flange {t['tool_kg']:+.2f} kg", file=out)
    for mode, m in r.get("modes", {}).items():
        status = "passed" if m["passed"] else f"FAILED: {m['problem']}"
        print(f"  {mode:<28}  {m['cycles']} cycles, drift {m['drift_deg']} deg: {status}", file=out)
    for problem in r["problems"]:
        print(f"  problem: {problem}", file=out)
    print(f"  {'PASSED' if r['passed'] else 'NOT PASSED'}" + (f" (recorded in {r['record']})" if "record" in r else ""),
          file=out)
    if not r["passed"] and "record" in r:
        print("  real-arm sessions on this arm are refused until a check passes", file=out)


def run(args) -> int:
    """``gen3jax check``."""
    if args.modes and not args.move:
        raise CommandError("--mode needs --move (a mode test lets the arm hang on the model)")
    payload(args)
    setup()
    from gen3jax.robot.kortex_session import KortexNotInstalledError
    from gen3jax.sessions.check import CheckError, run_check

    try:
        report = run_check(args.robot, payload_model(args), move=args.move,
                           modes=tuple(dict.fromkeys(args.modes or ())), record=not args.no_record)
    except KortexNotInstalledError as err:
        raise CommandError("kortex_api is not installed (Kinova's wheel, not on PyPI): pip install "
                           "protobuf==3.20.3 deprecated, then pip install --no-deps "
                           "kortex_api-2.6.0.post3-py3-none-any.whl", EXIT_FAILURE) from err
    except CheckError as err:
        raise CommandError(f"{err} (recorded as a failed check)", EXIT_FAILURE) from None
    if args.json:
        print_json(report)
    else:
        _print_report(report)
    return 0 if report["passed"] else EXIT_FAILURE


def register(subparsers) -> None:
    """Add ``check`` to the ``gen3jax`` command."""
    p = subparsers.add_parser("check", help="bring-up check of a real arm: torque sign, offsets, tool, limits",
                              description="Bring-up check of a real Gen3 before anything moves it: firmware, "
                                          "servoing state, speed limits, and the joint torques at rest against "
                                          "the model's gravity (torque sign, offsets, undeclared tool).")
    p.add_argument("--robot", metavar="IP", type=robot_address,
                   required=True, help="the arm's address")
    p.add_argument("--move", action="store_true",
                   help="also move the arm slowly (0.15 rad/s) to two more poses and back; keep clear of it")
    p.add_argument("--mode", dest="modes", action="append", choices=("low_level_velocity", "low_level_torque"),
                   help="with --move: also a short low-gain test of this low-level mode (repeatable)")
    p.add_argument("--no-record", action="store_true",
                   help="do not record a pass (the record before stays); a failure is always recorded")
    add_payload_options(p)
    add_calibration_option(p)
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the report")
    p.set_defaults(func=run)
