"""``gen3jax track``, ``gen3jax teach --out FILE``, ``gen3jax replay FILE [--speed S]``: interrupting and teaching.

All three run on the simulated arm by default and on the real one with ``--robot IP`` (Kortex), with the
standard runner (:mod:`gen3jax.runtime.loop`) and the interrupt machine of :mod:`gen3jax.control.interrupt`
as its controller; the sessions are :mod:`gen3jax.sessions.track` and :mod:`gen3jax.sessions.teach`.

- ``track``: a waypoint task (``--waypoints FILE``, JSON list of 7-vectors [rad]; default
  :func:`gen3jax.sessions.track.default_task`), pushed once by the simulated hand (``--push-force``,
  ``--push-at``); it yields, holds, returns (``--target``) and goes on.
- ``teach``: drag along a scripted hand path (simulated) or by hand (real arm) for ``--duration``;
  the recording is processed (:func:`gen3jax.control.teach.process`) and saved to ``--out``.
- ``replay``: load and validate the file (a bad file is an error before any robot is opened), approach
  its first point, replay at ``--speed`` (capped to the planning limits), interruptible.

``--json`` prints one JSON object (NaN as null); the figures are those of
:func:`gen3jax.runtime.metrics.track_metrics` and :func:`gen3jax.runtime.metrics.replay_rms_rad`.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np

from gen3jax.cli.common import CommandError, print_json, setup
from gen3jax.sessions import teach as teach_session
from gen3jax.sessions import track as track_session


def _config(args, dt: float, output: str = "velocity"):
    from gen3jax.control.admittance import ControllerConfig
    from gen3jax.control.interrupt import InterruptConfig

    return InterruptConfig(ControllerConfig(dt=dt, output=output), signal=args.signal, target=args.target)


def _real_arm(args, model):
    from gen3jax.robot.kortex import KortexArm

    rate = args.rate or (40.0 if args.kortex_mode == "high_level" else 1000.0)
    output = "torque" if args.kortex_mode == "low_level_torque" else "velocity"
    return KortexArm(model, ip=args.robot, mode=args.kortex_mode), 1.0 / rate, output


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

    if args.log:
        result.log.meta["summary"] = {k: v for k, v in report.items() if not isinstance(v, list)}
        report["log"] = str(save_log(args.log, result.log))
    if args.out:
        from gen3jax.runtime.plots import plot_track

        plot_track(result.log, model, params, args.out)
        report["plot"] = str(args.out)


def run_track(args) -> int:
    """``gen3jax track``."""
    setup()
    from gen3jax.control import trajectory
    from gen3jax.model import gen3

    model = gen3()
    waypoints = np.asarray(json.loads(pathlib.Path(args.waypoints).read_text()) if args.waypoints else track_session.default_task(),
                           float)
    try:
        traj = trajectory.from_waypoints(model, waypoints, trajectory.limits(model, args.speed_fraction, args.accel_fraction))
    except ValueError as err:
        raise CommandError(str(err)) from err
    pushed = args.robot is None and args.push_force > 0
    duration = float(traj.t[-1]) + (4.0 if pushed else 1.0) if args.duration is None else args.duration
    if args.robot is None:
        pushes = [track_session.Push(args.push_at, args.push_force, tuple(args.push_direction))] if pushed else []
        result, report, params = track_session.simulate_track(model, traj, pushes, config=_config(args, 1e-3),
                                                duration_s=duration, seed=args.seed)
    else:
        from gen3jax.control import interrupt

        robot, dt, output = _real_arm(args, model)
        config = _config(args, dt, output)
        params = interrupt.interrupt_params(model, config, traj)
        result = track_session.run_interrupt(robot, model, config, params, duration + 10.0, realtime=True,
                               meta={"ip": args.robot})
        from gen3jax.runtime.metrics import track_metrics

        report = track_metrics(model, params, result.log)
    report.update(stop_reason=result.stop_reason, cycle_median_us=result.stats.median_us,
                  cycle_p99_us=result.stats.p99_us, overruns=result.stats.overruns)
    _save_outputs(args, result, report, model, params)
    _emit(args, report, ("detect_latency_ms", "false_positives", "max_deviation_m", "return_time_s",
                         "limit_violations", "track_rms_rad", "peak_force_N", "cycle_median_us", "stop_reason"))
    return 1 if result.stop_reason else 0


def run_teach(args) -> int:
    """``gen3jax teach --out FILE``."""
    setup()
    from gen3jax.model import gen3

    model = gen3()
    if args.robot is None:
        from gen3jax.sessions.drag import simulate_drag

        result, _ = simulate_drag("admittance", args.hand_path, args.duration, 1000.0, model=model, seed=args.seed)
        source = {"robot": "SimArm", "hand_path": args.hand_path, "seed": args.seed}
    else:
        from gen3jax.control.admittance import ControllerConfig
        from gen3jax.control.gains import default_gains
        from gen3jax.runtime.loop import LoopConfig, make_controller, run_loop

        robot, dt, output = _real_arm(args, model)
        controller = make_controller(model, ControllerConfig(dt=dt, output=output))
        if not args.json:
            print(f"gen3jax teach: guide the arm for {args.duration:g} s", file=sys.stderr)
        result = run_loop(robot, controller, default_gains(model),
                          LoopConfig(rate_hz=1.0 / dt, duration_s=args.duration, realtime=True))
        source = {"robot": "KortexArm", "ip": args.robot}
    try:
        report = teach_session.save_recording(model, result.log, args.out, source)
    except ValueError as err:
        raise CommandError(str(err)) from err
    report["stop_reason"] = result.stop_reason
    _emit(args, report, ("file", "samples", "recorded_s", "duration_s", "time_scale", "trimmed_s", "stop_reason"))
    return 1 if result.stop_reason else 0


def run_replay(args) -> int:
    """``gen3jax replay FILE [--speed S]``."""
    setup()
    from gen3jax.control import teach
    from gen3jax.model import gen3

    model = gen3()
    try:  # validated before any robot exists: a bad file never moves the arm
        traj, arrays, meta = teach.load_teach(args.file, model)
    except (FileNotFoundError, teach.TeachFileError) as err:
        print(f"gen3jax replay: {err}", file=sys.stderr)
        return 2
    if args.robot is None:
        result, report, params = teach_session.simulate_replay(model, args.file, args.speed, config=_config(args, 1e-3),
                                                 seed=args.seed)
    else:
        from gen3jax.control import interrupt, trajectory

        traj, used = teach.replay_trajectory(traj, args.speed, trajectory.limits(model))
        robot, dt, output = _real_arm(args, model)
        config = _config(args, dt, output)
        params = interrupt.interrupt_params(model, config, traj)
        result = track_session.run_interrupt(robot, model, config, params, float(traj.t[-1]) + 15.0, realtime=True,
                               meta={"ip": args.robot, "file": str(args.file)})
        report = teach_session.replay_report(model, params, result, arrays, meta, args.speed, used)
    if report["speed_used"] < report["speed_requested"] and not args.json:
        print(f"gen3jax replay: speed capped at {report['speed_used']:.3g} (the planning limits)", file=sys.stderr)
    _save_outputs(args, result, report, model, params)
    _emit(args, report, ("replay_rms_rad", "speed_used", "approach_s", "replay_s", "track_rms_rad",
                         "limit_violations", "finished", "stop_reason"))
    return 1 if result.stop_reason else 0


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", metavar="IP", help="the real arm's address (default: the simulated arm)")
    p.add_argument("--kortex-mode", choices=("high_level", "low_level_velocity", "low_level_torque"),
                   default="high_level", help="real arm: Kortex control path (default high_level, ~40 Hz)")
    p.add_argument("--rate", type=float, help="real arm: control rate [Hz] (default 40 high level, else 1000)")
    p.add_argument("--seed", type=int, default=0, help="sensor-noise seed of the simulated arm (default 0)")
    p.add_argument("--json", action="store_true", help="print one JSON object of the metrics, nothing else")
    p.add_argument("--log", metavar="FILE", help="write the run log (.npz) with the mode trace")


def _interrupting(p: argparse.ArgumentParser) -> None:
    p.add_argument("--signal", choices=("momentum", "acceleration"), default="momentum",
                   help="detection: momentum-observer residual (default) or the report's acceleration trigger")
    p.add_argument("--target", choices=("resume", "nearest", "initial"), default="resume",
                   help="after a push return to where the task paused (default), the nearest point, or the start")
    p.add_argument("--out", metavar="PNG", help="write the figure of the run")


def register(subparsers) -> None:
    """Add ``track``, ``teach`` and ``replay`` to the ``gen3jax`` command."""
    track = subparsers.add_parser("track", help="follow a waypoint task, yield to a push and return",
                                  description=__doc__.splitlines()[0])
    _common(track)
    _interrupting(track)
    track.add_argument("--waypoints", metavar="JSON", help="task waypoints, a JSON list of 7-vectors [rad]")
    track.add_argument("--speed-fraction", type=float, default=0.5, help="planning speed, fraction of the limit")
    track.add_argument("--accel-fraction", type=float, default=0.5, help="planning acceleration, fraction of 5 rad/s^2")
    track.add_argument("--duration", type=float, help="run length [s] (default: task + 4 s if pushed, else + 1 s)")
    track.add_argument("--push-force", type=float, default=15.0, help="simulated push, nominal force [N] (0: none)")
    track.add_argument("--push-at", type=float, default=1.2, help="simulated push, grip time [s] (default 1.2)")
    track.add_argument("--push-direction", type=float, nargs=3, default=(0.0, 1.0, 0.0), metavar=("X", "Y", "Z"),
                       help="simulated push direction, world frame (default 0 1 0)")
    track.set_defaults(func=run_track)

    teach_parser = subparsers.add_parser("teach", help="record a guided motion and save it for replay",
                                  description=__doc__.splitlines()[0])
    _common(teach_parser)
    teach_parser.add_argument("--out", required=True, metavar="FILE", help="teach file to write (.npz)")
    teach_parser.add_argument("--duration", type=float, default=7.0, help="recording length [s] (default 7)")
    teach_parser.add_argument("--hand-path", default="push_pull_hold_release",
                       choices=("push", "pull", "push_pull_hold_release", "circle"),
                       help="simulated arm: the scripted hand that guides it (default push_pull_hold_release)")
    teach_parser.set_defaults(func=run_teach)

    replay = subparsers.add_parser("replay", help="replay a teach file (approach move first), interruptible",
                                   description=__doc__.splitlines()[0])
    _common(replay)
    _interrupting(replay)
    replay.add_argument("file", metavar="FILE", help="teach file written by gen3jax teach")
    replay.add_argument("--speed", type=float, default=1.0, help="speed factor on the recorded pace (default 1)")
    replay.set_defaults(func=run_replay)
