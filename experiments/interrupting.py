"""'Interrupting the Gen3' on the simulated arm: a task that yields to a push and returns.

Measures, for the momentum-observer residual (default) and the report's acceleration trigger:

1. false positives and the detection signal's peak with nobody touching the arm, at rest (10 s) and
   during the fast task (the default waypoints planned at 0.6 of the speed and acceleration limits);
2. detection latency across push strengths (nominal 3-40 N, grip to full depth in 0.1 s, held 0.5 s),
   at rest and in fast motion (the hand grabs the moving tool), with the peak force, the largest tool
   deviation and the return time;
3. the demonstration: the default task pushed during motion and pushed again during the return, with
   target ``resume`` and with ``initial`` (the report's autonomous return), plotted.

Prints a table, writes ``runs/experiments/interrupting.json`` and PNG figures. ``GEN3JAX_SMALL=1`` runs a
reduced set (two strengths, shorter rest).

    python experiments/interrupting.py
"""

from __future__ import annotations

import json
import os
import pathlib
import sys
import time

import gen3jax

gen3jax.enable_float64()

import numpy as np  # noqa: E402

from gen3jax.control import interrupt, trajectory  # noqa: E402
from gen3jax.control.step import ControllerConfig  # noqa: E402
from gen3jax.files import json_safe  # noqa: E402
from gen3jax.model import gen3  # noqa: E402
from gen3jax.runtime.cache import enable_compilation_cache  # noqa: E402
from gen3jax.runtime.plots import plot_track  # noqa: E402
from gen3jax.sessions.track import HandPush, default_task, simulate_track  # noqa: E402

OUT = pathlib.Path(__file__).resolve().parent.parent / "runs" / "experiments"
SMALL = os.environ.get("GEN3JAX_SMALL") == "1"
FORCES = (5.0, 20.0) if SMALL else (3.0, 5.0, 10.0, 20.0, 40.0)
REST_S = 3.0 if SMALL else 10.0
SIGNALS = ("momentum", "acceleration")
FAST = dict(speed=0.6, accel=0.6)  # planning limits of the fast task
MOTION = dict(speed=0.8, accel=0.9)  # limits of returns and restarts (headroom above the task's)


def config(signal: str, target: str = "resume") -> interrupt.InterruptConfig:
    return interrupt.InterruptConfig(ControllerConfig(dt=1e-3), signal=signal, target=target)


def tasks(model):
    fast = trajectory.from_waypoints(model, default_task(), trajectory.limits(model, **FAST))
    rest = trajectory.from_waypoints(model, default_task()[[0, 0]], trajectory.limits(model))
    return {"fast": fast, "rest": rest}


def run(model, traj, signal, pushes=(), duration=None, target="resume", grips=None):
    kwargs = {"limits": trajectory.limits(model, **MOTION)}
    t0 = time.perf_counter()
    result, m, params = simulate_track(model, traj, pushes, config=config(signal, target), duration_s=duration,
                                       params_kwargs=kwargs, grips=grips)
    m["wall_s"] = time.perf_counter() - t0
    return result, m, params


def signal_peaks(log):
    """Largest |signal| per joint after the first 50 ms (the observer's start)."""
    sig = log.arrays["signal"][50:]
    return np.nanmax(np.abs(sig), axis=0).round(3).tolist()


def main() -> int:
    enable_compilation_cache()
    OUT.mkdir(parents=True, exist_ok=True)
    model = gen3()
    T = tasks(model)
    report = {"forces_N": FORCES, "quiet": {}, "pushes": [], "demo": {}}

    # 1. Nobody touches the arm.
    for signal in SIGNALS:
        for name, traj, dur in (("rest", T["rest"], REST_S), ("fast", T["fast"], float(T["fast"].t[-1]) + 0.5)):
            result, m, _ = run(model, traj, signal, duration=dur)
            report["quiet"][f"{signal}/{name}"] = {"duration_s": dur, "false_positives": m["false_positives"],
                                                   "signal_peak": signal_peaks(result.log),
                                                   "track_rms_rad": m["track_rms_rad"],
                                                   "limit_violations": m["limit_violations"]}
            print(f"quiet {signal:12s} {name:4s} {dur:5.1f} s: false positives {m['false_positives']}, "
                  f"signal peak {signal_peaks(result.log)}", flush=True)

    # 2. Pushes of increasing strength, at rest (at 0.5 s) and in fast motion (at 1.2 s, mid-segment).
    for signal in SIGNALS:
        for name, t_push in (("rest", 0.5), ("fast", 1.2)):
            traj = T[name]
            for force in FORCES:
                dur = (3.0 if name == "rest" else float(traj.t[-1]) + 3.0)
                _, m, _ = run(model, traj, signal, [HandPush(t_push, force)], duration=dur)
                row = {"signal": signal, "motion": name, "force_N": force,
                       **{k: m[k] for k in ("detect_latency_ms", "false_positives", "detections", "peak_force_N",
                                            "max_deviation_m", "return_time_s", "limit_violations", "finished")}}
                report["pushes"].append(row)
                lat = "missed" if not np.isfinite(row["detect_latency_ms"]) else f"{row['detect_latency_ms']:.0f} ms"
                print(f"push {signal:12s} {name:4s} {force:4.0f} N: latency {lat:>7s}, peak {m['peak_force_N']:5.1f} N,"
                      f" deviation {100 * m['max_deviation_m']:5.2f} cm, return {m['return_time_s']:.2f} s,"
                      f" violations {m['limit_violations']}, finished {m['finished']}", flush=True)

    # 2b. Sensitivity: the entry levels halved (the exit levels with them) on this simulated arm.
    from gen3jax.control import detect

    half = detect.detector_params(model, enter=0.5 * np.asarray(detect.RESIDUAL_ENTER))
    for name, traj, pushes, dur in (("rest", T["rest"], [], REST_S),
                                    ("fast", T["fast"], [], float(T["fast"].t[-1]) + 0.5),
                                    ("rest", T["rest"], [HandPush(0.5, 3.0)], 3.0),
                                    ("rest", T["rest"], [HandPush(0.5, 5.0)], 3.0)):
        _, m, _ = simulate_track(model, traj, pushes, config=config("momentum"), duration_s=dur,
                                 params_kwargs={"limits": trajectory.limits(model, **MOTION), "detect": half})
        row = {"levels": "half", "motion": name, "force_N": pushes[0].force if pushes else 0.0,
               **{k: m[k] for k in ("detect_latency_ms", "false_positives", "detections", "peak_force_N")}}
        report.setdefault("half_levels", []).append(row)
        print(f"half levels {name:4s} {row['force_N']:3.0f} N: {json.dumps(json_safe(row))}", flush=True)

    # 3. The demonstration: a push in motion, another during the return; both return targets.
    traj = T["fast"]
    first = HandPush(1.2, 15.0)
    for target in ("resume", "initial"):
        probe, _, _ = run(model, traj, "momentum", [first], duration=4.0, target=target)
        a = probe.log.arrays
        ret = np.flatnonzero(a["mode"] == interrupt.RETURN)
        t2 = float(a["t"][ret[0]] - a["t"][0]) + 0.2  # 0.2 s into the first return
        grip2 = a["tool_position"][int(np.searchsorted(a["t"] - a["t"][0], t2))]
        second = HandPush(t2, 15.0, (0.0, 0.0, 1.0))
        grips = [a["tool_position"][int(np.searchsorted(a["t"] - a["t"][0], first.t))], grip2]
        result, m, params = run(model, traj, "momentum", [first, second], duration=float(traj.t[-1]) + 6.0,
                                target=target, grips=grips)
        path = OUT / f"interrupting_{target}.png"
        plot_track(result.log, model, params, path,
                   title=f"Interrupting the Gen3: two pushes (15 N), return target '{target}'")
        report["demo"][target] = {k: v for k, v in m.items() if k != "wall_s"} | {"plot": str(path.name)}
        print(f"demo {target:8s}: {json.dumps(json_safe(report['demo'][target]))}", flush=True)

    (OUT / "interrupting.json").write_text(json.dumps(json_safe(report), indent=1) + "\n")
    print(f"wrote {OUT / 'interrupting.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
