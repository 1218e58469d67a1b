"""'Guide and Repeat' on the simulated arm: a hand guides the arm through a 3-D loop, the arm repeats it.

1. Teach: the default drag law (the Cartesian admittance, as ``gen3jax teach``) follows a scripted hand
   (grip at rest, a loop through three points with pauses, back, hold, let go) for 7 s; the run is
   processed (trim, zero-phase smoothing, resampling, time scaling) and saved to ``guide.npz``
   (:func:`gen3jax.sessions.teach.save_recording`).
2. Load (validated) and replay from Retract (an approach move first) at 1x, 0.5x and 2x the recorded
   pace; a replay is compared with the recording (joint RMS, tool-path RMS).
3. Replay at 1x again, pushed mid-way (15 N): it yields, holds, returns to where it paused and finishes.

Replays run the interrupt machine of ``gen3jax replay`` (its yield is the joint-space admittance law,
the one law :class:`gen3jax.control.interrupt.InterruptConfig` takes). Prints the metrics, writes
``guide_and_repeat.json``, PNG figures (and a GIF where MuJoCo's offscreen renderer works) to ``--out``
(default ``runs/experiments/``). ``--quick``: one leg out and back, replayed at 1x from Home (no approach)
and pushed (the test suite's size).

    python experiments/guide_and_repeat.py [--quick] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
from typing import NamedTuple

os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen rendering for the GIF, where available

import gen3jax  # noqa: E402

gen3jax.enable_float64()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from gen3jax import kinematics  # noqa: E402
from gen3jax.control import interrupt, teach, trajectory  # noqa: E402
from gen3jax.files import json_safe  # noqa: E402
from gen3jax.model import gen3, pose  # noqa: E402
from gen3jax.runtime.cache import enable_compilation_cache  # noqa: E402
from gen3jax.runtime.plots import plot_track, render_gif  # noqa: E402
from gen3jax.sessions.drag import simulate_drag  # noqa: E402
from gen3jax.sessions.teach import save_recording, simulate_replay  # noqa: E402
from gen3jax.sessions.track import HandPush  # noqa: E402
from gen3jax.sim import hand  # noqa: E402

OUT = pathlib.Path(__file__).resolve().parent.parent / "runs" / "experiments"
class Size(NamedTuple):
    """What the script runs."""

    loop: tuple
    """Points the hand visits from the start point [m], 1 s per leg, the last back at the start."""
    speeds: tuple
    """Replay speeds (a fraction of the recorded pace)."""
    q0: str
    """Pose the replays start from (an approach move first, where it is not the recording's start)."""


FULL = Size(loop=((0.10, 0.0, 0.0), (0.10, 0.12, 0.05), (0.0, 0.12, -0.05), (0.0, 0.0, 0.0)),
            speeds=(1.0, 0.5, 2.0), q0="retract")
QUICK = Size(loop=((0.10, 0.0, 0.0), (0.0, 0.0, 0.0)), speeds=(1.0,), q0="home")
"""``--quick``: one leg out and back, the 1x replay only, from Home (the test suite's size)."""


def teach_seconds(size: Size) -> float:
    """Length of the guided run [s]: approach, the loop, a 1 s hold at the start point, 1.5 s after."""
    return 2.0 + len(size.loop) + 1.0


def guide_hand(model, size: Size = FULL):
    """Knots: approach (released) until 0.5 s, grip, the loop (1 s per leg, pausing at each point), hold 1 s,
    let go, withdraw 5 cm up."""
    p0 = np.asarray(kinematics.tool_pose(model, jnp.asarray(pose("home")))[1])
    n = len(size.loop)
    times = [0.0, 0.5] + [1.5 + k for k in range(n)] + [1.5 + n, 2.0 + n]
    pos = [p0, p0] + [p0 + np.asarray(d) for d in size.loop] + [p0, p0 + np.array([0.0, 0.0, 0.05])]
    grip = [0.0] + [1.0] * (n + 1) + [0.0, 0.0]
    return hand.hand_from_knots(times, np.stack(pos), grip, dtype=model.dtype)


def tool_path_rms_m(model, log, arrays, meta, speed_used):
    """RMS distance [m] of the tool from the recorded tool path at the same point of the motion."""
    a = log.arrays
    s = a["traj_s"]
    on = (a["mode"] == interrupt.TRACK) & np.isfinite(s) & (s <= float(arrays["t"][-1]) / speed_used)
    t_rec = s[on] * speed_used / float(meta["time_scale"])
    rec_q = teach.unwrap_continuous(model, arrays["rec_q"])
    q = np.stack([np.interp(t_rec, arrays["rec_t"], rec_q[:, j]) for j in range(7)], axis=1)
    p_rec = np.asarray(jax.jit(jax.vmap(lambda x: kinematics.tool_pose(model, x)[1]))(q))
    return float(np.sqrt(np.mean(np.sum((a["tool_position"][on] - p_rec) ** 2, axis=1))))


def plot_repeat(model, arrays, meta, runs, path):
    """Tool paths (x-y and x-z) of the recording and of each replay, and joint 1-3 against recording time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fk = jax.jit(jax.vmap(lambda x: kinematics.tool_pose(model, x)[1]))
    rec = np.asarray(fk(arrays["rec_q"]))
    fig, (ax1, ax2, ax3) = plt.subplots(1, 3, figsize=(15, 4.5), constrained_layout=True)
    ax1.plot(rec[:, 0] * 100, rec[:, 1] * 100, "k", lw=3, alpha=0.4, label="recording")
    ax2.plot(rec[:, 0] * 100, rec[:, 2] * 100, "k", lw=3, alpha=0.4, label="recording")
    for k in range(3):
        ax3.plot(arrays["rec_t"], arrays["rec_q"][:, k], "k", lw=3, alpha=0.4)
    for label, (log, used) in runs.items():
        a = log.arrays
        on = (a["mode"] == interrupt.TRACK) & (a["traj_s"] <= float(arrays["t"][-1]) / used)
        p = a["tool_position"][on]
        ax1.plot(p[:, 0] * 100, p[:, 1] * 100, lw=1, label=label)
        ax2.plot(p[:, 0] * 100, p[:, 2] * 100, lw=1, label=label)
        t_rec = a["traj_s"][on] * used / float(meta["time_scale"])
        q_rec = np.stack([np.interp(t_rec, arrays["rec_t"], arrays["rec_q"][:, j]) for j in range(7)], axis=1)
        # measured, unwrapped like the recording
        q = q_rec - np.asarray(trajectory.joint_offset(model, q_rec, a["q"][on]))
        for k in range(3):
            ax3.plot(t_rec, q[:, k], lw=1, label=label if k == 0 else None)
    ax1.set(xlabel="x [cm]", ylabel="y [cm]", title="tool path, top view")
    ax2.set(xlabel="x [cm]", ylabel="z [cm]", title="tool path, side view")
    ax3.set(xlabel="recording time [s]", ylabel="q1..q3 [rad]", title="joints 1-3 against the recording (grey)")
    for ax in (ax1, ax2):
        ax.axis("equal")
        ax.legend(fontsize=7)
    ax3.legend(fontsize=7)
    fig.savefig(path, dpi=110)


def teach_loop(model, size: Size, out: pathlib.Path) -> tuple[pathlib.Path, dict]:
    """Guide the arm through the loop (the default drag law) and save the teach file; ``(path, report)``."""
    result, summary = simulate_drag(hand=guide_hand(model, size), duration_s=teach_seconds(size), model=model)
    report = save_recording(model, result.log, out / "guide.npz", {"robot": "SimArm"})
    report["drag_tracking_rms_m"] = summary["tracking_rms_m"]
    return pathlib.Path(report["file"]), report


def replay_speeds(model, path, arrays, meta, size: Size, out: pathlib.Path, report: dict):
    """Replays of the teach file at the speeds of ``size`` (report rows ``replay_<speed>x``, figures);
    returns the 1x replay's log."""
    runs = {}
    for speed in size.speeds:
        res, rep, params = simulate_replay(model, path, speed, q0=size.q0)
        rep["tool_path_rms_m"] = tool_path_rms_m(model, res.log, arrays, meta, rep["speed_used"])
        report[f"replay_{speed:g}x"] = rep
        runs[f"replay {rep['speed_used']:.3g}x"] = (res.log, rep["speed_used"])
        print(f"replay {speed:g}x: {json.dumps(json_safe(rep))}", flush=True)
        if speed == 1.0:
            plot_track(res.log, model, params, out / "guide_and_repeat_replay.png",
                       title=f"Guide and Repeat: the replay at 1x from {size.q0}")
            print(render_gif(res.log, model, out / "guide_and_repeat.gif"))
            replay_1x = res.log
    plot_repeat(model, arrays, meta, runs, out / "guide_and_repeat_paths.png")
    return replay_1x


def replay_pushed(model, path, arrays, meta, replay_1x, size: Size, out: pathlib.Path) -> dict:
    """The 1x replay pushed (15 N) where the undisturbed one is 1.2 s into the motion; its report."""
    a = replay_1x.arrays
    first = np.flatnonzero(a["mode"] == interrupt.TRACK)[0]
    t_push = float(a["t"][first] - a["t"][0]) + 1.2
    grip = a["tool_position"][int(np.searchsorted(a["t"] - a["t"][0], t_push))]
    res, rep, params = simulate_replay(model, path, 1.0, q0=size.q0, pushes=[HandPush(t_push, 15.0)], grips=[grip],
                                       tail_s=2.0)
    rep["tool_path_rms_m"] = tool_path_rms_m(model, res.log, arrays, meta, rep["speed_used"])
    plot_track(res.log, model, params, out / "guide_and_repeat_pushed.png",
               title="Guide and Repeat, pushed mid-replay (15 N): yield, hold, return, resume")
    print(f"replay pushed: {json.dumps(json_safe(rep))}", flush=True)
    return rep


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="a shorter loop, replayed at 1x from Home (test size)")
    p.add_argument("--out", type=pathlib.Path, default=OUT, metavar="DIR", help=f"output folder (default {OUT})")
    args = p.parse_args(argv)
    size = QUICK if args.quick else FULL
    if args.quick:
        print(f"quick: a loop of {len(size.loop)} legs, replays at {', '.join(f'{s:g}x' for s in size.speeds)} "
              f"from {size.q0}, then pushed", flush=True)
    enable_compilation_cache()
    args.out.mkdir(parents=True, exist_ok=True)
    model = gen3()
    path, teach_report = teach_loop(model, size, args.out)
    report = {"teach": teach_report}
    print(f"teach: {json.dumps(json_safe(teach_report))}", flush=True)
    _, arrays, meta = teach.load_teach(path, model)
    replay_1x = replay_speeds(model, path, arrays, meta, size, args.out, report)
    report["replay_pushed"] = replay_pushed(model, path, arrays, meta, replay_1x, size, args.out)
    (args.out / "guide_and_repeat.json").write_text(json.dumps(json_safe(report), indent=1) + "\n")
    print(f"wrote {args.out / 'guide_and_repeat.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
