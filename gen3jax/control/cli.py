"""``gen3jax track``, ``gen3jax teach --out FILE``, ``gen3jax replay FILE [--speed S]``: interrupting and teaching.

All three run on the simulated arm by default and on the real one with ``--robot IP`` (Kortex), with the
standard runner (:mod:`gen3jax.runtime.loop`) and the interrupt machine of :mod:`gen3jax.control.interrupt`
as its controller.

- ``track``: a waypoint task (``--waypoints FILE``, JSON list of 7-vectors [rad]; default
  :func:`default_task`), pushed once by the simulated hand (``--push-force``, ``--push-at``); it yields,
  holds, returns (``--target``) and goes on.
- ``teach``: drag along a scripted hand path (simulated) or by hand (real arm) for ``--duration``;
  the recording is processed (:func:`gen3jax.control.teach.process`) and saved to ``--out``.
- ``replay``: load and validate the file (a bad file is an error before any robot is opened), approach
  its first point, replay at ``--speed`` (capped to the planning limits), interruptible.

``--json`` prints one JSON object (NaN as null). ``track``: ``detect_latency_ms`` (worst push, from the
first sample with a hand force of at least :data:`F_ONSET_N` to the first contact declared while it
lasts; ``missed_pushes`` counts those without one), ``false_positives`` (contacts declared with less
hand force than that), ``max_deviation_m`` (tool from the reference point of the
task, the paused point during a yield), ``return_time_s`` (worst push, from the start of the hold to
tracking again), ``limit_violations``, and ``signal_peak`` (largest detection signal per joint while
tracking untouched: the entry levels must stay above it on the arm at hand; the real arm's hand force
is unknown, so run it there untouched, ``--push-force 0``). ``replay``:
``replay_rms_rad``, the RMS over joints and samples of
the measured position against the recording at the same point of the motion.
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import sys
from typing import NamedTuple

import numpy as np

F_ONSET_N = 1.0
"""Hand force that marks the start of a push [N] (well below any entry level: 2.5 N m at 0.5 m is 5 N)."""
TASK_POSES = ((0.7, 0.55, 3.5, -1.8, 0.4, 0.6, 2.2), (-0.5, 0.1, 2.8, -2.0, -0.4, 1.2, 1.0))
"""The two poses [rad] the default task visits between its start and end at Kortex Home."""


def default_task() -> np.ndarray:
    """Waypoints of the default task [rad], shape (4, 7): Home, :data:`TASK_POSES`, Home (rest to rest)."""
    from gen3jax.model import pose

    home = pose("home")
    return np.array([home, *TASK_POSES, home])


class Push(NamedTuple):
    """A push of the simulated hand: it grips the tool at ``t`` and presses ``force`` / K along ``direction``."""

    t: float
    """Grip time [s]."""
    force: float
    """Nominal force K |d| [N] (what the hand would exert on a rigid arm)."""
    direction: tuple = (0.0, 1.0, 0.0)
    """Push direction, world frame."""
    rise_s: float = 0.1
    """Time to press to full depth [s]."""
    hold_s: float = 0.5
    """Time held at full depth before letting go [s]."""


def push_hand(W_p_grips, pushes, *, stiffness: float = 1000.0, damping: float = 30.0, dtype=None):
    """:class:`gen3jax.sim.hand.HandParams` of up to two pushes; ``W_p_grips`` the tool position at each grip [m].

    Each push is three knots (grip at the tool, pressed, let go), after a first knot not gripping.
    """
    import jax.numpy as jnp

    from gen3jax.sim import hand as hd

    if not 1 <= len(pushes) <= (hd.N_KNOTS - 1) // 3:
        raise ValueError(f"push_hand: 1 or 2 pushes, got {len(pushes)}")
    base = hd.hand_params("none", W_p_grips[0], stiffness=stiffness, damping=damping, dtype=dtype)
    times, pos, grip = [0.0], [np.asarray(W_p_grips[0], float)], [0.0]
    for p, push in zip(W_p_grips, pushes, strict=True):
        u = np.asarray(push.direction, float) / np.linalg.norm(push.direction)
        d = push.force / stiffness * u
        times += [push.t, push.t + push.rise_s, push.t + push.rise_s + push.hold_s]
        pos += [np.asarray(p, float), p + d, p + d]
        grip += [1.0, 1.0, 0.0]
    if np.any(np.diff(times) < 0):
        raise ValueError("push_hand: pushes must not overlap")
    pad = hd.N_KNOTS - len(times)
    dt = base.t_knots.dtype
    return base._replace(
        t_knots=jnp.asarray(times + times[-1:] * pad, dt),
        W_p_knots=jnp.asarray(np.stack(pos + pos[-1:] * pad), dt),
        grip_knots=jnp.asarray(grip + grip[-1:] * pad, dt),
    )


def interrupt_controller(model, config, approach: bool = True):
    """A runner :class:`~gen3jax.runtime.loop.Controller` of the interrupt machine, and its trace.

    The controller runs :func:`gen3jax.control.interrupt.make_flat_step` (params and state packed into
    one vector each; the runner's ``gains`` argument is the :class:`InterruptParams`, packed at ``init``).
    The trace is a list with one ``(mode, s, signal...)`` vector per step, emptied at every ``init``;
    :func:`attach_trace` adds it to the run log.
    """
    from gen3jax.control import interrupt as it
    from gen3jax.runtime.loop import Controller

    init_j = it.make_init(model, config)
    trace: list = []
    flat: list = []

    def init(params, fb):
        trace.clear()
        flat[:] = [it.make_flat_step(model, config, params, init_j(params, fb, approach))]
        return flat[0].x

    def step(params, x, fb):
        x, cmd, aux = flat[0].step(flat[0].p, x, fb)
        trace.append(aux)
        return x, cmd

    return Controller(config=config.controller, step=step, init=init), trace


def attach_trace(log, trace) -> None:
    """Add the trace as log arrays ``mode`` (n,), ``traj_s`` (n,) [s] and ``signal`` (n, 7), NaN-padded."""
    n = len(log)
    rows = np.full((n, 9), np.nan)
    if trace:
        rows[: min(n, len(trace))] = np.asarray(trace[:n])
    log.arrays.update(mode=rows[:, 0], traj_s=rows[:, 1], signal=rows[:, 2:])


def _runs(flag):
    """[start, end) index pairs of the runs where ``flag`` is true."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], np.asarray(flag, int), [0]])))
    return list(zip(edges[::2], edges[1::2], strict=True))


def track_metrics(model, params, log) -> dict:
    """The ``track`` metrics (module docstring) of a run log with its trace (:func:`attach_trace`)."""
    import jax

    from gen3jax import kinematics
    from gen3jax.control import interrupt as it
    from gen3jax.control import trajectory as tr
    from gen3jax.runtime import metrics

    a = log.arrays
    t, mode = a["t"] - a["t"][0], a["mode"]
    contact = (mode == it.YIELD) | (mode == it.HOLD)
    F = np.linalg.norm(a["hand_force"], axis=1)
    started = np.flatnonzero(mode == it.TRACK)
    first = int(started[0]) if len(started) else len(t)
    contacts = _runs(contact)
    rises = np.array([start for start, _ in contacts], dtype=int)
    false_pos = int(np.sum(F[rises] < F_ONSET_N)) if len(rises) else 0  # NaN force (real arm): not counted
    latencies, missed = [], 0
    for f0, f1 in _runs(F >= F_ONSET_N):  # each push: its first contact while the hand presses
        hit = rises[(rises >= f0) & (rises < f1)]
        if len(hit):
            latencies.append(1e3 * (t[hit[0]] - t[f0]))
        else:
            missed += 1
    returns = []
    for start, end in contacts:
        hold = np.flatnonzero(mode[start:end] != it.HOLD)
        hold_start = start + (int(hold[-1]) + 1 if len(hold) else 0)
        back = np.flatnonzero(mode[end:] == it.TRACK)
        returns.append(float(t[end + back[0]] - t[hold_start]) if len(back) else math.nan)
    fk = jax.jit(jax.vmap(lambda s: kinematics.tool_pose(model, tr.evaluate(params.traj, s)[0])[1]))
    valid = np.isfinite(a["traj_s"])
    ref = np.full((len(t), 3), np.nan)
    ref[valid] = np.asarray(fk(a["traj_s"][valid]))
    dev = np.linalg.norm(a["tool_position"] - ref, axis=1)[first:]
    q_ref = np.asarray(jax.vmap(lambda s: tr.evaluate(params.traj, s)[0])(np.nan_to_num(a["traj_s"])))
    err = np.asarray(tr.joint_offset(model, q_ref, a["q"]))
    free = (mode == it.TRACK) & valid
    free[:first] = False
    # Tracking untouched, after the observer's first 50 ms: where the detection signal is noise and model
    # error alone, what the entry levels must stay above on this arm.
    quiet = free & ~(F >= F_ONSET_N)
    quiet[:50] = False
    lims = [np.asarray(x, float) for x in (model.q_lower, model.q_upper, model.qd_max, model.tau_max)]
    return {
        "detect_latency_ms": max(latencies) if latencies else math.nan,
        "false_positives": false_pos,
        "max_deviation_m": float(np.nanmax(dev)) if len(dev) else math.nan,
        "return_time_s": max(returns) if returns else math.nan,
        "limit_violations": metrics.limit_violations(a["q"], a["qd"], a["tau"], *lims),
        "detections": len(contacts),
        "missed_pushes": missed,
        "detect_latencies_ms": latencies,
        "return_times_s": returns,
        "track_rms_rad": float(np.sqrt(np.mean(err[free] ** 2))) if free.any() else math.nan,
        "peak_force_N": metrics.peak_force_N(a["hand_force"]),
        "signal_peak": np.nanmax(np.abs(a["signal"][quiet]), axis=0).tolist() if quiet.any() else None,
        "finished": bool(mode[-1] == it.TRACK and a["traj_s"][-1] >= float(params.traj.t[-1])),
    }


def run_interrupt(robot, model, config, params, duration_s: float, *, approach: bool = True, realtime=False,
                  meta: dict | None = None):
    """Run the interrupt machine on ``robot`` with the standard runner; returns the LoopResult (trace in the log)."""
    from gen3jax.runtime.loop import LoopConfig, run_loop

    controller, trace = interrupt_controller(model, config, approach)
    n_phys = round(config.controller.dt / robot.dt) if callable(getattr(robot, "step", None)) else None
    loop = LoopConfig(rate_hz=1.0 / config.controller.dt, duration_s=duration_s, realtime=realtime,
                      physics_per_cycle=n_phys)
    result = run_loop(robot, controller, params, loop, meta={"target": config.target, "signal": config.signal,
                                                             **(meta or {})})
    attach_trace(result.log, trace)
    return result


def simulate_track(model, traj, pushes=(), *, config=None, duration_s=None, seed: int = 0, stiffness=1000.0,
                   params_kwargs=None, grips=None, q0=None):
    """The task ``traj`` on the simulated arm, starting on it, pushed by ``pushes``; ``(result, metrics, params)``.

    Grip positions default to the reference tool position at each grip time (``grips`` overrides them).
    """
    from gen3jax import kinematics
    from gen3jax.control import interrupt as it
    from gen3jax.control import trajectory as tr
    from gen3jax.robot.sim import SimArm

    config = it.InterruptConfig() if config is None else config
    params = it.interrupt_params(model, config, traj, **(params_kwargs or {}))
    q0 = np.asarray(traj.q[0]) if q0 is None else q0
    if pushes:
        if grips is None:
            grips = [np.asarray(kinematics.tool_pose(model, tr.evaluate(traj, p.t)[0])[1]) for p in pushes]
        hand = push_hand(grips, pushes, stiffness=stiffness, dtype=model.dtype)
    else:
        hand = "none"
    robot = SimArm(model, q0=q0, hand=hand, seed=seed)
    duration_s = float(traj.t[-1]) + 1.0 if duration_s is None else duration_s
    result = run_interrupt(robot, model, config, params, duration_s, approach=False, meta={"seed": seed})
    return result, track_metrics(model, params, result.log), params


def replay_rms_rad(model, log, arrays, meta, speed_used: float) -> float:
    """RMS [rad] of measured q against the recording, over the replay (TRACK samples within the motion).

    Replay time s maps to file time s * speed_used and to recording time s * speed_used / time_scale.
    """
    from gen3jax.control import interrupt as it
    from gen3jax.control import trajectory as tr
    from gen3jax.control.teach import unwrap_continuous

    a = log.arrays
    s = a["traj_s"]
    t_end = float(arrays["t"][-1]) / speed_used
    on = (a["mode"] == it.TRACK) & np.isfinite(s) & (s <= t_end)
    t_rec = s[on] * speed_used / float(meta["time_scale"])
    rec_q = unwrap_continuous(model, arrays["rec_q"])
    q_rec = np.stack([np.interp(t_rec, arrays["rec_t"], rec_q[:, j]) for j in range(rec_q.shape[1])], axis=1)
    err = np.asarray(tr.joint_offset(model, q_rec, a["q"][on]))
    return float(np.sqrt(np.mean(err**2))) if err.size else math.nan


# --------------------------------------------------------------------------------------------- commands
def _setup():
    import gen3jax
    from gen3jax.runtime.cache import enable_compilation_cache

    enable_compilation_cache()
    gen3jax.enable_float64()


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
    from gen3jax.runtime.log import json_safe

    if args.json:
        print(json.dumps(json_safe(report), allow_nan=False))
        return
    print(f"gen3jax {args.command}:")
    for key in lines:
        v = report.get(key)
        print(f"  {key:22s} {v:.4g}" if isinstance(v, float) else f"  {key:22s} {v}")


def plot_track(log, model, params, path=None, title: str | None = None):
    """Figure of an interrupt run: joints against the reference, detection signal, hand force, command; PNG at ``path``.

    Shaded: yield (orange), hold (yellow), return (blue). Returns the matplotlib figure.
    """
    import jax
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    from gen3jax.control import interrupt as it
    from gen3jax.control import trajectory as tr

    a = log.arrays
    t, mode, s = a["t"] - a["t"][0], a["mode"], np.nan_to_num(a["traj_s"])
    q_ref = np.asarray(jax.vmap(lambda x: tr.evaluate(params.traj, x)[0])(s))
    q = np.asarray(q_ref - tr.joint_offset(model, q_ref, a["q"]))  # measured, unwrapped like the reference
    fig, axes = plt.subplots(4, 1, figsize=(10, 10), sharex=True, constrained_layout=True)
    colors = {it.YIELD: "tab:orange", it.HOLD: "gold", it.RETURN: "tab:blue"}
    for ax in axes:
        for m, c in colors.items():
            for i0, i1 in _runs(mode == m):
                ax.axvspan(t[i0], t[min(i1, len(t) - 1)], color=c, alpha=0.15, lw=0)
    for j in range(q.shape[1]):
        line, = axes[0].plot(t, q[:, j], lw=1.2, label=f"q{j + 1}")
        axes[0].plot(t, q_ref[:, j], ls="--", lw=0.8, color=line.get_color())
    axes[0].set_ylabel("q [rad]")
    axes[0].set_title(title or "joints (solid) against the task reference at s (dashed)")
    axes[0].legend(ncol=7, fontsize=7)
    sig, enter = a["signal"], np.asarray(params.detect.enter)
    axes[1].plot(t, np.nanmax(np.abs(sig) / enter, axis=1), color="k", lw=1)
    axes[1].axhline(1.0, color="r", ls="--", lw=0.8, label="entry level")
    axes[1].axhline(float(np.max(np.asarray(params.detect.exit) / enter)), color="g", ls="--", lw=0.8,
                    label="exit level")
    axes[1].set_ylabel("max |signal| / entry")
    axes[1].set_yscale("symlog", linthresh=1.0)
    axes[1].legend(fontsize=7)
    axes[2].plot(t, np.linalg.norm(a["hand_force"], axis=1), color="k", lw=1)
    axes[2].set_ylabel("|hand force| [N]")
    axes[3].plot(t, a["command"], lw=1)
    axes[3].set_ylabel("command [rad/s]")
    axes[3].set_xlabel("t [s]")
    if path is not None:
        fig.savefig(path, dpi=110)
    return fig


def render_gif(log, model, path, fps: float = 20.0, size=(320, 240)) -> str:
    """An animated GIF of a run, rendered offscreen by MuJoCo from the logged joint angles; returns what it did.

    The simulated hand's point is drawn as a sphere (red while it grips). Needs an OpenGL context for
    MuJoCo (``MUJOCO_GL=egl`` or ``osmesa``, set before MuJoCo is imported) and Pillow; without them the
    video is skipped and the message says why.
    """
    try:
        import mujoco
        from PIL import Image

        from gen3jax.model.mjcf import to_mjmodel

        mj = to_mjmodel(model, actuators=None)
        mj.vis.headlight.ambient[:] = 0.35
        mj.vis.headlight.diffuse[:] = 0.75
        mj.geom_rgba[:] = (0.85, 0.55, 0.2, 1.0)
        renderer = mujoco.Renderer(mj, size[1], size[0])
    except Exception as err:  # noqa: BLE001 (any missing GL/Pillow piece means: no video, say why)
        return f"video skipped: MuJoCo's offscreen renderer is not available here ({type(err).__name__}: {err})"
    data = mujoco.MjData(mj)
    camera = mujoco.MjvCamera()
    camera.lookat[:] = (0.35, 0.0, 0.35)
    camera.distance, camera.azimuth, camera.elevation = 1.5, 140.0, -20.0
    a = log.arrays
    t = a["t"] - a["t"][0]
    frames = []
    for k in np.searchsorted(t, np.arange(0.0, t[-1], 1.0 / fps)):
        data.qpos[:] = a["q"][k]
        mujoco.mj_kinematics(mj, data)
        renderer.update_scene(data, camera)
        scene = renderer.scene
        extra = [(mujoco.mjtGeom.mjGEOM_PLANE, (0.8, 0.8, 0.01), (0.3, 0.0, 0.0), (0.45, 0.5, 0.55, 1.0))]
        if np.all(np.isfinite(a["hand_position"][k])):
            grip = a["hand_attached"][k] > 0.5
            extra.append((mujoco.mjtGeom.mjGEOM_SPHERE, (0.025, 0, 0), a["hand_position"][k],
                          (0.9, 0.1, 0.1, 1.0) if grip else (0.6, 0.6, 0.6, 0.6)))
        for kind, gsize, pos, rgba in extra:
            if scene.ngeom < scene.maxgeom:
                mujoco.mjv_initGeom(scene.geoms[scene.ngeom], int(kind), np.asarray(gsize, float),
                                    np.asarray(pos, float), np.eye(3).ravel(), np.asarray(rgba, np.float32))
                scene.ngeom += 1
        frames.append(Image.fromarray(renderer.render()))
    renderer.close()
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=round(1000 / fps), loop=0)
    return f"wrote {path} ({len(frames)} frames at {fps:g} fps)"


def _save_outputs(args, result, report: dict, model, params) -> None:
    from gen3jax.runtime.log import save_log

    if args.log:
        result.log.meta["summary"] = {k: v for k, v in report.items() if not isinstance(v, list)}
        report["log"] = str(save_log(args.log, result.log))
    if args.out:
        plot_track(result.log, model, params, args.out)
        report["plot"] = str(args.out)


def run_track(args) -> int:
    """``gen3jax track``."""
    _setup()
    from gen3jax.control import trajectory as tr
    from gen3jax.model import gen3

    model = gen3()
    waypoints = np.asarray(json.loads(pathlib.Path(args.waypoints).read_text()) if args.waypoints else default_task(),
                           float)
    try:
        traj = tr.from_waypoints(model, waypoints, tr.limits(model, args.speed_fraction, args.accel_fraction))
    except ValueError as err:
        raise SystemExit(f"gen3jax track: {err}") from err
    pushed = args.robot is None and args.push_force > 0
    duration = float(traj.t[-1]) + (4.0 if pushed else 1.0) if args.duration is None else args.duration
    if args.robot is None:
        pushes = [Push(args.push_at, args.push_force, tuple(args.push_direction))] if pushed else []
        result, report, params = simulate_track(model, traj, pushes, config=_config(args, 1e-3),
                                                duration_s=duration, seed=args.seed)
    else:
        from gen3jax.control import interrupt as it

        robot, dt, output = _real_arm(args, model)
        config = _config(args, dt, output)
        params = it.interrupt_params(model, config, traj)
        result = run_interrupt(robot, model, config, params, duration + 10.0, realtime=True,
                               meta={"ip": args.robot})
        report = track_metrics(model, params, result.log)
    report.update(stop_reason=result.stop_reason, cycle_median_us=result.stats.median_us,
                  cycle_p99_us=result.stats.p99_us, overruns=result.stats.overruns)
    _save_outputs(args, result, report, model, params)
    _emit(args, report, ("detect_latency_ms", "false_positives", "max_deviation_m", "return_time_s",
                         "limit_violations", "track_rms_rad", "peak_force_N", "cycle_median_us", "stop_reason"))
    return 1 if result.stop_reason else 0


def run_teach(args) -> int:
    """``gen3jax teach --out FILE``."""
    _setup()
    from gen3jax.control import teach as te
    from gen3jax.control import trajectory as tr
    from gen3jax.model import gen3

    model = gen3()
    if args.robot is None:
        from gen3jax.runtime.cli import simulate_drag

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
    config = te.ProcessConfig()
    try:
        _, arrays, info = te.process(model, te.recording_from_log(result.log), tr.limits(model), config)
    except ValueError as err:
        raise SystemExit(f"gen3jax teach: {err}") from err
    path = te.save_teach(args.out, model, arrays, info, config, {"source": source})
    report = {"file": str(path), "samples": len(arrays["t"]), "recorded_s": float(result.log.arrays["t"][-1]
                                                                                 - result.log.arrays["t"][0]),
              **info, "stop_reason": result.stop_reason}
    _emit(args, report, ("file", "samples", "recorded_s", "duration_s", "time_scale", "trimmed_s", "stop_reason"))
    return 1 if result.stop_reason else 0


def simulate_replay(model, path, speed: float = 1.0, *, config=None, seed: int = 0, q0="home", pushes=(),
                    grips=None, tail_s: float = 1.0):
    """Replay a teach file on the simulated arm (approach move first); ``(result, report, params)``.

    ``pushes`` need ``grips``, the tool positions at their grip times (e.g. from an undisturbed replay).

    Raises:
      FileNotFoundError, TeachFileError: from :func:`gen3jax.control.teach.load_teach` (nothing has moved).
    """
    from gen3jax.control import interrupt as it
    from gen3jax.control import teach as te
    from gen3jax.control import trajectory as tr
    from gen3jax.model import pose
    from gen3jax.robot.sim import SimArm

    traj, arrays, meta = te.load_teach(path, model)
    lim = tr.limits(model)
    traj, used = te.replay_trajectory(traj, speed, lim)
    config = it.InterruptConfig() if config is None else config
    params = it.interrupt_params(model, config, traj)
    q_start = pose(q0) if isinstance(q0, str) else np.asarray(q0, float)
    approach = float(tr.move_duration(tr.joint_offset(model, traj.q[0], q_start), np.zeros(7), params.limits))
    hand = push_hand(grips, pushes, dtype=model.dtype) if pushes else "none"
    robot = SimArm(model, q0=q_start, hand=hand, seed=seed)
    result = run_interrupt(robot, model, config, params, approach + float(traj.t[-1]) + tail_s,
                           meta={"file": str(path), "speed": used})
    report = _replay_report(model, params, result, arrays, meta, speed, used)
    return result, report, params


def _replay_report(model, params, result, arrays, meta, speed, used) -> dict:
    from gen3jax.control import interrupt as it

    m = track_metrics(model, params, result.log)
    log = result.log.arrays
    tracking = np.flatnonzero(log["mode"] == it.TRACK)
    return {
        "replay_rms_rad": replay_rms_rad(model, result.log, arrays, meta, used),
        "speed_requested": speed, "speed_used": used,
        "approach_s": float(log["t"][tracking[0]] - log["t"][0]) if len(tracking) else math.nan,
        "replay_s": float(arrays["t"][-1]) / used,
        **{k: m[k] for k in ("track_rms_rad", "limit_violations", "detections", "detect_latency_ms",
                             "return_time_s", "finished")},
        "stop_reason": result.stop_reason,
    }


def run_replay(args) -> int:
    """``gen3jax replay FILE [--speed S]``."""
    _setup()
    from gen3jax.control import teach as te
    from gen3jax.model import gen3

    model = gen3()
    try:  # validated before any robot exists: a bad file never moves the arm
        traj, arrays, meta = te.load_teach(args.file, model)
    except (FileNotFoundError, te.TeachFileError) as err:
        print(f"gen3jax replay: {err}", file=sys.stderr)
        return 2
    if args.robot is None:
        result, report, params = simulate_replay(model, args.file, args.speed, config=_config(args, 1e-3),
                                                 seed=args.seed)
    else:
        from gen3jax.control import interrupt as it
        from gen3jax.control import trajectory as tr

        traj, used = te.replay_trajectory(traj, args.speed, tr.limits(model))
        robot, dt, output = _real_arm(args, model)
        config = _config(args, dt, output)
        params = it.interrupt_params(model, config, traj)
        result = run_interrupt(robot, model, config, params, float(traj.t[-1]) + 15.0, realtime=True,
                               meta={"ip": args.robot, "file": str(args.file)})
        report = _replay_report(model, params, result, arrays, meta, args.speed, used)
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

    teach = subparsers.add_parser("teach", help="record a guided motion and save it for replay",
                                  description=__doc__.splitlines()[0])
    _common(teach)
    teach.add_argument("--out", required=True, metavar="FILE", help="teach file to write (.npz)")
    teach.add_argument("--duration", type=float, default=7.0, help="recording length [s] (default 7)")
    teach.add_argument("--hand-path", default="push_pull_hold_release",
                       choices=("push", "pull", "push_pull_hold_release", "circle"),
                       help="simulated arm: the scripted hand that guides it (default push_pull_hold_release)")
    teach.set_defaults(func=run_teach)

    replay = subparsers.add_parser("replay", help="replay a teach file (approach move first), interruptible",
                                   description=__doc__.splitlines()[0])
    _common(replay)
    _interrupting(replay)
    replay.add_argument("file", metavar="FILE", help="teach file written by gen3jax teach")
    replay.add_argument("--speed", type=float, default=1.0, help="speed factor on the recorded pace (default 1)")
    replay.set_defaults(func=run_replay)
