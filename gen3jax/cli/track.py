"""``gen3jax track``, ``gen3jax teach --out FILE``, ``gen3jax replay FILE [--speed S]``: interrupting and teaching.

All three run on the simulated arm by default and on the real one with ``--robot IP`` (Kortex), with the
standard runner (:mod:`gen3jax.runtime.loop`) and the interrupt machine of :mod:`gen3jax.control.interrupt`
as its controller; the sessions are :mod:`gen3jax.sessions.track` and :mod:`gen3jax.sessions.teach`.

- ``track``: a waypoint task (``--waypoints FILE``, JSON list of 7-vectors [rad]; default
  :func:`gen3jax.sessions.track.default_task`), pushed once by the simulated hand (``--push-force``,
  ``--push-at``); it yields, holds, returns (``--target``) and goes on.
- ``teach``: drag along a scripted hand path (simulated) or by hand (real arm) for ``--duration``, in
  ``--mode`` (default the Cartesian admittance, as ``gen3jax drag``); the recording is processed
  (:func:`gen3jax.control.teach.process`) and saved to ``--out``.
- ``replay``: load and validate the file (a bad file is an error before any robot is opened), approach
  its first point, replay at ``--speed`` (capped to the planning limits), interruptible.

All three take the tool (``--tool FILE`` or ``--payload-kg KG --payload-com X Y Z``), declared in the model
the controller and the simulated arm use, and ``--backend`` of :mod:`gen3jax.cli.common`: what computes the
controller (the interrupt machine of track and replay, the drag controller of teach) and the simulated arm.

``--json`` prints one JSON object (NaN as null); the figures are those of
:func:`gen3jax.runtime.metrics.track_metrics` and :func:`gen3jax.runtime.metrics.replay_rms_rad`.
Flags, input files and output paths are checked before anything runs (exit status 2); a ``teach`` run
that stopped early is saved as ``NAME.partial.npz`` beside ``--out``, which it never replaces.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import numpy as np

from gen3jax.cli.common import (
    DURATION,
    EXIT_FAILURE,
    FRACTION,
    LOW_LEVEL_RATE_HZ,
    MAX_DURATION_S,
    RATE,
    SEED,
    CommandError,
    add_backend_option,
    add_calibration_option,
    add_payload_options,
    add_skip_check,
    command_name,
    control_rate,
    finite,
    output_file,
    partial_name,
    payload,
    payload_model,
    print_json,
    real,
    require_bringup_check,
    robot_address,
    robot_from_args,
    setup,
    twin_options,
)
from gen3jax.cli.view import add_watch_options, check_watch_args, guide_watched, interrupt_watched
from gen3jax.files import JsonInputError, parse_json, read_text
from gen3jax.runtime.realtime import hold_signals
from gen3jax.sessions import teach as teach_session
from gen3jax.sessions import track as track_session
from gen3jax.sessions.drag import DEFAULT_MODE, MODES, controller_output

SPEED = real(0.0, 4.0, lo_open=True)
PUSH_FORCE = real(0.0, 100.0, unit="N")
DURATION_FROM_0 = real(0.0, MAX_DURATION_S, unit="s")


def _config(args, dt: float, output: str = "velocity"):
    from gen3jax.control.interrupt import InterruptConfig
    from gen3jax.control.step import ControllerConfig

    # zero_s=0: the machine moves the arm from the first sample (interrupt.InterruptConfig says why)
    return InterruptConfig(ControllerConfig(dt=dt, output=output, zero_s=0.0), signal=args.signal,
                           target=args.target)


def _check(args, out_suffix: str = ".png") -> None:
    """What can be checked before anything runs: the rate, the tool and the output paths (status 2)."""
    if args.robot is None:
        if args.rate is not None and args.rate != LOW_LEVEL_RATE_HZ:
            raise CommandError(f"--rate {args.rate:g}: the simulated arm runs {args.command} at 1000 Hz; "
                               "--rate is for the real arm (--robot IP)")
    else:
        control_rate(args.rate, args.robot, args.kortex_mode)
    payload(args)
    check_watch_args(args)
    if args.robot is not None:
        require_bringup_check(args)
    if args.log:
        output_file(args.log, "--log", ".npz")
    if args.out:
        output_file(args.out, "--out", out_suffix)


def _real_arm(args, model):
    rate = control_rate(args.rate, args.robot, args.kortex_mode)
    output = "torque" if args.kortex_mode == "low_level_torque" else "velocity"
    return robot_from_args(args, model), 1.0 / rate, output


def _emit(args, report: dict, lines) -> None:
    if args.json:
        print_json(report)
        return
    print(f"gen3jax {args.command}:")
    for key in lines:
        v = report.get(key)
        print(f"  {key:22s} {v:.4g}" if isinstance(v, float) else f"  {key:22s} {v}")


def _save_outputs(args, result, report: dict, model, params) -> None:
    from gen3jax.runtime.log import save_log

    report.update({key: result.log.meta.get(key) for key in ("backend", "plant_backend", "backend_note")})

    if args.log:
        result.log.meta["summary"] = {k: v for k, v in report.items() if not isinstance(v, list)}
        report["log"] = str(save_log(args.log, result.log))
    if args.out:
        from gen3jax.runtime.plots import plot_track

        plot_track(result.log, model, params, args.out)
        report["plot"] = str(args.out)


def _only_numbers(value) -> bool:
    """JSON numbers only (``true``/``false`` are not numbers), in nested lists."""
    if isinstance(value, list):
        return all(_only_numbers(v) for v in value)
    return isinstance(value, int | float) and not isinstance(value, bool)


def load_waypoints(path) -> np.ndarray:
    """The waypoints of a ``--waypoints`` file: a JSON list of 7-vectors [rad], shape (K, 7).

    Raises:
      CommandError: a missing or unreadable file, not JSON, not a list of lists of numbers (status 2);
        shape, NaN and limits are checked by :func:`gen3jax.control.trajectory.from_waypoints`.
    """
    try:
        text = read_text(path, "waypoints file")
    except (OSError, ValueError) as err:
        raise CommandError(f"--waypoints: {err}") from None
    try:  # strict and bounded: NaN, numbers beyond a float, deep nesting and duplicate keys refused
        data = parse_json(text, f"waypoints file {path}")
    except JsonInputError as err:
        raise CommandError(f"--waypoints: {err}") from None
    if not isinstance(data, list) or not _only_numbers(data):
        raise CommandError(f"--waypoints: waypoints file {path}: must be a JSON list of 7-vectors of numbers [rad]")
    try:
        return np.asarray(data, float)
    except ValueError:  # ragged
        raise CommandError(f"--waypoints: waypoints file {path}: every waypoint must have 7 numbers [rad]") from None


def run_track(args) -> int:
    """``gen3jax track``."""
    _check(args)
    simulated_push = args.robot is None and args.push_force > 0
    if simulated_push and float(np.linalg.norm(args.push_direction)) < 1e-9:
        raise CommandError(f"--push-direction {' '.join(f'{x:g}' for x in args.push_direction)}: must be a non-zero "
                           "vector (world frame)")
    waypoints = track_session.default_task() if args.waypoints is None else load_waypoints(args.waypoints)
    setup(command_name(args))
    from gen3jax.control import trajectory

    model = payload_model(args)
    try:
        traj = trajectory.from_waypoints(model, waypoints, trajectory.limits(model, args.speed_fraction,
                                                                             args.accel_fraction))
    except ValueError as err:
        raise CommandError(f"--waypoints: {err}" if args.waypoints else str(err)) from None
    duration = float(traj.t[-1]) + (4.0 if simulated_push else 1.0) if args.duration is None else args.duration
    if duration > MAX_DURATION_S:
        raise CommandError(f"the task takes {float(traj.t[-1]):.4g} s, longer than the {MAX_DURATION_S:g} s a run "
                           "may take: fewer waypoints or higher --speed-fraction")
    if simulated_push and args.push_at >= duration:
        raise CommandError(f"--push-at {args.push_at:g}: the run ends at {duration:.4g} s; push before that")
    if args.robot is None:
        pushes = [track_session.HandPush(args.push_at, args.push_force, tuple(args.push_direction))] if simulated_push \
            else []
        result, report, params = track_session.simulate_track(model, traj, pushes, config=_config(args, 1e-3),
                                                              duration_s=duration, seed=args.seed,
                                                              backend=args.backend,
                                                              sim_kwargs=twin_options(args, model))
    else:
        from gen3jax.control import interrupt

        robot, dt, output = _real_arm(args, model)
        config = _config(args, dt, output)
        params = interrupt.interrupt_params(model, config, traj)
        result = interrupt_watched(args, robot, model, config, params, duration + 10.0,
                                   meta={"ip": args.robot})  # --view: the page
        from gen3jax.runtime.metrics import track_metrics

        with hold_signals():  # a Ctrl-C now waits for the log and the JSON
            report = track_metrics(model, params, result.log)
    with hold_signals():
        report.update(stop_reason=result.stop_reason, cycle_median_us=result.stats.median_us,
                      cycle_p99_us=result.stats.p99_us, overruns=result.stats.overruns)
        _save_outputs(args, result, report, model, params)
        _emit(args, report, ("detect_latency_ms", "false_positives", "max_deviation_m", "return_time_s",
                             "limit_violations", "track_rms_rad", "peak_force_N", "cycle_median_us", "stop_reason"))
    return 1 if result.stop_reason else 0


def run_teach(args) -> int:
    """``gen3jax teach --out FILE``: a run that stopped early is saved as NAME.partial.npz, never over FILE."""
    try:
        output = controller_output(args.mode, None if args.robot is None else args.kortex_mode)
    except ValueError as err:
        raise CommandError(str(err)) from None
    _check(args, ".npz")
    setup(command_name(args))
    from gen3jax.sessions.drag import simulate_drag

    model = payload_model(args)
    if args.robot is None:
        result, _ = simulate_drag(args.mode, args.hand_path, args.duration, 1000.0, model=model, seed=args.seed,
                                  backend=args.backend, sim_kwargs=twin_options(args, model))
        source = {"robot": "SimArm", "hand_path": args.hand_path, "seed": args.seed, "mode": args.mode}
    else:
        robot, dt, _ = _real_arm(args, model)
        if not args.json:
            print(f"gen3jax teach: guide the arm for {args.duration:g} s", file=sys.stderr)
        result = guide_watched(args, robot, model, args.mode, dt=dt, output=output, duration_s=args.duration,
                               backend=args.backend)  # --view: the page
        source = {"robot": "KortexArm", "ip": args.robot, "mode": args.mode}
    with hold_signals():  # a Ctrl-C now waits for the recording (or its partial file) and the JSON
        return _keep_recording(args, model, result, source)


def _keep_recording(args, model, result, source: dict) -> int:
    """Write the recording of ``gen3jax teach`` (NAME.partial.npz if the run stopped early) and report it."""
    out = pathlib.Path(args.out)
    stopped = result.stop_reason
    target = partial_name(out) if stopped else out
    try:
        report = teach_session.save_recording(model, result.log, target, source)
    except ValueError as err:
        early = f" (the run stopped early: {stopped})" if stopped else ""
        raise CommandError(f"nothing written{early}: {err}", EXIT_FAILURE) from None
    if stopped:
        kept = f"{out} left as it was" if out.exists() else f"{out} not written"
        print(f"gen3jax teach: the run stopped early ({stopped}): wrote {target}, {kept}", file=sys.stderr)
    report["stop_reason"] = stopped
    _emit(args, report, ("file", "samples", "recorded_s", "duration_s", "time_scale", "trimmed_s", "stop_reason"))
    return 1 if stopped else 0


def run_replay(args) -> int:
    """``gen3jax replay FILE [--speed S]``."""
    _check(args)
    setup(command_name(args))
    from gen3jax.control import teach, trajectory

    model = payload_model(args)
    try:  # validated before any robot exists: a bad file never moves the arm
        traj, arrays, meta = teach.load_teach(args.file, model)
        teach.replay_trajectory(traj, args.speed, trajectory.limits(model))  # too long at --speed: refused now
    except (OSError, teach.TeachFileError) as err:
        raise CommandError(str(err)) from None
    if args.robot is None:
        result, report, params = teach_session.simulate_replay(model, args.file, args.speed,
                                                               config=_config(args, 1e-3), seed=args.seed,
                                                               backend=args.backend,
                                                               sim_kwargs=twin_options(args, model))
    else:
        from gen3jax.control import interrupt

        traj, used = teach.replay_trajectory(traj, args.speed, trajectory.limits(model))
        robot, dt, output = _real_arm(args, model)
        config = _config(args, dt, output)
        params = interrupt.interrupt_params(model, config, traj)
        result = interrupt_watched(args, robot, model, config, params, float(traj.t[-1]) + 15.0,
                                   meta={"ip": args.robot, "file": str(args.file)})  # --view: the page
        with hold_signals():  # a Ctrl-C now waits for the log and the JSON
            report = teach_session.replay_report(model, params, result, arrays, meta, args.speed, used)
    if report["speed_used"] < report["speed_requested"] and not args.json:
        print(f"gen3jax replay: speed capped at {report['speed_used']:.3g} (the planning limits)", file=sys.stderr)
    with hold_signals():
        _save_outputs(args, result, report, model, params)
        _emit(args, report, ("replay_rms_rad", "speed_used", "approach_s", "replay_s", "track_rms_rad",
                             "limit_violations", "finished", "stop_reason"))
    return 1 if result.stop_reason else 0


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", metavar="IP", type=robot_address,
                   help="the real arm's address (default: the simulated arm)")
    p.add_argument("--kortex-mode", choices=("high_level", "low_level_velocity", "low_level_torque"),
                   default="high_level", help="real arm: Kortex control path (default high_level, ~40 Hz)")
    p.add_argument("--rate", type=RATE, metavar="HZ",
                   help="real arm: control rate [Hz], 10-100 on the high-level path (default 40), 1000 on the "
                        "low-level paths (the simulated arm runs at 1000)")
    add_skip_check(p)
    add_payload_options(p)
    add_calibration_option(p)
    add_backend_option(p, "compute backend of the controller (the interrupt machine of track and replay, teach's "
                          "drag controller) and of the simulated arm: native C code when a C compiler builds it, "
                          "else XLA with a one-line note (auto, default), native only, or xla")
    p.add_argument("--seed", type=SEED, default=0, help="sensor-noise seed of the simulated arm, >= 0 (default 0)")
    p.add_argument("--json", action="store_true", help="print one JSON object of the metrics, nothing else")
    p.add_argument("--log", metavar="FILE.npz", help="write the run log (.npz) with the mode trace")


def _interrupting(p: argparse.ArgumentParser) -> None:
    p.add_argument("--signal", choices=("momentum", "acceleration"), default="momentum",
                   help="detection: momentum-observer residual (default) or the report's acceleration trigger")
    p.add_argument("--target", choices=("resume", "nearest", "initial"), default="resume",
                   help="after a push return to where the task paused (default), the nearest point, or the start")
    p.add_argument("--out", metavar="FILE.png", help="write the figure of the run (PNG)")


def register(subparsers) -> None:
    """Add ``track``, ``teach`` and ``replay`` to the ``gen3jax`` command."""
    track = subparsers.add_parser(
        "track", help="follow a waypoint task, yield to a push and return",
        description="Follow a waypoint task; when pushed (by the simulated hand, or by you on the real arm), "
                    "yield, hold, return and go on.")
    _common(track)
    _interrupting(track)
    track.add_argument("--waypoints", metavar="FILE.json",
                       help="task waypoints: a JSON list of at least two 7-vectors [rad] within the joint limits "
                            "(default: a built-in task)")
    track.add_argument("--speed-fraction", type=FRACTION, default=0.5, metavar="F",
                       help="planning speed, fraction of the joint speed limits, in (0, 1] (default 0.5)")
    track.add_argument("--accel-fraction", type=FRACTION, default=0.5, metavar="F",
                       help="planning acceleration, fraction of 5 rad/s^2, in (0, 1] (default 0.5)")
    track.add_argument("--duration", type=DURATION, metavar="S",
                       help=f"run length [s], in (0, {MAX_DURATION_S:g}] (default: the task + 4 s if pushed, "
                            "else + 1 s)")
    track.add_argument("--push-force", type=PUSH_FORCE, default=15.0, metavar="N",
                       help="simulated push, nominal force [N], in [0, 100] (0: no push; default 15)")
    track.add_argument("--push-at", type=DURATION_FROM_0, default=1.2, metavar="S",
                       help="simulated push, grip time [s], before the run ends (default 1.2)")
    track.add_argument("--push-direction", type=finite, nargs=3, default=(0.0, 1.0, 0.0), metavar=("X", "Y", "Z"),
                       help="simulated push direction, world frame, non-zero (default 0 1 0)")
    add_watch_options(track)
    track.set_defaults(func=run_track)

    teach_parser = subparsers.add_parser(
        "teach", help="record a guided motion and save it for replay",
        description="Record a guided motion (the scripted hand on the simulated arm, your hand on the real one) "
                    "and save it as a teach file for gen3jax replay. A run that stops early is saved as "
                    "NAME.partial.npz and never replaces FILE.")
    _common(teach_parser)
    teach_parser.add_argument("--mode", choices=MODES, default=DEFAULT_MODE,
                              help=f"drag controller while recording, as gen3jax drag (default {DEFAULT_MODE}); "
                                   "--kortex-mode low_level_torque needs --mode admittance")
    teach_parser.add_argument("--out", required=True, metavar="FILE.npz", help="teach file to write (.npz)")
    teach_parser.add_argument("--duration", type=DURATION, default=7.0, metavar="S",
                              help=f"recording length [s], in (0, {MAX_DURATION_S:g}] (default 7)")
    teach_parser.add_argument("--hand-path", default="push_pull_hold_release",
                              choices=("push", "pull", "push_pull_hold_release", "circle"),
                              help="simulated arm: the scripted hand that guides it (default push_pull_hold_release)")
    add_watch_options(teach_parser)
    teach_parser.set_defaults(func=run_teach)

    replay = subparsers.add_parser(
        "replay", help="replay a teach file (approach move first), interruptible",
        description="Replay a teach file written by gen3jax teach: check it, move to its first point, replay it "
                    "at --speed times the recorded pace (capped to the planning limits), yielding to pushes.")
    _common(replay)
    _interrupting(replay)
    replay.add_argument("file", metavar="FILE", help="teach file written by gen3jax teach")
    replay.add_argument("--speed", type=SPEED, default=1.0, metavar="S",
                        help="speed factor on the recorded pace, in (0, 4] (default 1)")
    add_watch_options(replay)
    replay.set_defaults(func=run_replay)
