"""``gen3jax identify [--robot IP] [--out FILE] [--json]``: fit the tool's mass and centre of mass, write a tool file.

The arm visits a few poses and stands still at each (:mod:`gen3jax.sessions.identify`, on the standard
runner with its watchdog and checks); the tool's mass, centre of mass and the torque sensors' offsets
are fitted by least squares. The simulated arm is used by default (``--sim-payload-kg`` and
``--sim-payload-com`` give it a tool its controller does not know); ``--robot IP`` runs the real arm
(keep its workspace clear: it moves the wrist by up to 1.2 rad and the elbow by 0.6 rad, slowly); it
needs a passed ``gen3jax check`` of the arm, made with any tool declared (the tool is what this finds:
check the bare arm, mount the tool, identify it, then check again with ``--tool FILE``), or
``--skip-check``.
The tool file (default ``runs/tool.json``) is what ``--tool FILE`` reads.
"""

from __future__ import annotations

import sys

from gen3jax.cli.common import (
    SEED,
    CommandError,
    add_calibration_option,
    add_real_arm_options,
    add_skip_check,
    command_name,
    control_rate,
    output_file,
    payload_model,
    print_json,
    real,
    require_bringup_check,
    robot_from_args,
    setup,
)

MASS = real(0.0, 20.0, unit="kg")
SIM_RATE_HZ = 100.0
"""Default control rate of the moves on the simulated arm [Hz] (slow moves need no more)."""
COM = real(-1.0, 1.0, unit="m")


def run_identify(args) -> int:
    """``gen3jax identify``."""
    out = output_file(args.out, "--out", ".json")
    sim_default = args.robot is None and args.rate is None
    rate = SIM_RATE_HZ if sim_default else control_rate(args.rate, args.robot, args.kortex_mode)
    if args.robot is not None and (args.sim_payload_kg or args.sim_payload_com is not None):
        raise CommandError("--sim-payload-kg/--sim-payload-com: only for the simulated arm (no --robot)")
    if args.robot is not None:
        require_bringup_check(args, compare_tool=False)  # the tool is the unknown here
    setup(command_name(args))
    import dataclasses

    import jax.numpy as jnp

    from gen3jax.sessions.identify import identify_tool, save_tool
    from gen3jax.types import Gen3jaxError

    model = payload_model(args)  # the bare arm (the tool is the unknown), calibrated with --calibration
    realtime = args.robot is not None
    if realtime:
        robot = robot_from_args(args, model)
    else:  # the simulated arm may carry a tool its controller does not know
        com = tuple(args.sim_payload_com) if args.sim_payload_com is not None else (0.0, 0.0, 0.0)
        arm_model = dataclasses.replace(model, payload_mass=jnp.asarray(args.sim_payload_kg, model.dtype),
                                        T_c_payload=jnp.asarray(com, model.dtype)) if args.sim_payload_kg else model
        robot = robot_from_args(args, arm_model, hand="none", seed=args.seed)
    if not args.json:
        print(f"{command_name(args)}: moving through the poses ({'real arm' if realtime else 'simulated arm'})...",
              file=sys.stderr)
    try:
        fit, result = identify_tool(robot, model, rate_hz=rate, realtime=realtime)
    except Gen3jaxError as err:
        raise CommandError(str(err)) from None
    meta = {"robot": args.robot or "SimArm", "rate_hz": rate, "seed": args.seed}
    save_tool(out, fit, meta)
    report = {"mass_kg": fit.mass_kg, "com_m": list(fit.com_m), "offsets_nm": list(fit.offsets),
              "residual_rms_nm": fit.residual_rms, "condition": fit.condition, "n_poses": fit.n_poses,
              "tool_file": str(out), "duration_s": float(result.log["t"][-1] - result.log["t"][0])}
    if args.json:
        print_json(report)
    else:
        c = ", ".join(f"{1e3 * x:.1f}" for x in fit.com_m)
        print(f"tool: {fit.mass_kg:.3f} kg, centre of mass ({c}) mm in the tool frame; "
              f"residual {fit.residual_rms:.3f} N m over {fit.n_poses} poses (condition {fit.condition:.0f})")
        print(f"wrote {out}")
    return 0


def register(subparsers) -> None:
    """Add ``identify`` to the ``gen3jax`` command."""
    p = subparsers.add_parser(
        "identify", help="fit the tool's mass and centre of mass at a few still poses; write a tool file",
        description="Move the arm slowly through a few poses, stand still at each, fit the tool's mass, centre "
                    "of mass and the torque sensors' offsets by least squares, and write a tool file for --tool.")
    add_real_arm_options(p, SIM_RATE_HZ)
    p.add_argument("--out", default="runs/tool.json", metavar="FILE.json",
                   help="tool file to write (default runs/tool.json)")
    p.add_argument("--sim-payload-kg", type=MASS, default=0.0, metavar="KG",
                   help="simulated arm: mass of a tool its controller does not know (default 0)")
    p.add_argument("--sim-payload-com", type=COM, nargs=3, metavar=("X", "Y", "Z"),
                   help="simulated arm: that tool's centre of mass in the tool frame [m] (default 0 0 0)")
    add_calibration_option(p)
    add_skip_check(p)
    p.add_argument("--seed", type=SEED, default=0, help="sensor-noise seed of the simulated arm (default 0)")
    p.add_argument("--json", action="store_true", help="print one JSON object of the fit, nothing else")
    p.set_defaults(func=run_identify)
