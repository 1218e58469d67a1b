"""'Drag and Drop' on the simulated arm: a hand drags the tool to a new place and lets go; the arm stays.

The scripted hand grips the tool at rest, drags it 20 cm (x +12 cm, y +14 cm, z -6 cm) in 2 s along a
minimum-jerk path, holds 0.5 s, lets go ("drop") and withdraws; 2.5 s more show whether the arm stays.
Both controllers run: the admittance law (default) and the report's Algorithm 1 (mode ``paper``).

Prints, per controller, the runner's metrics (:func:`gen3jax.runtime.metrics.summarize`) and
``placement_error_m`` (tool against the drop point 2.5 s after the drop) and ``moved_after_drop_m``
(tool motion from 0.5 s after the drop to the end); writes ``runs/experiments/drag_and_drop_<mode>.png``
and ``drag_and_drop.json`` (and a GIF where MuJoCo's offscreen renderer works).

    python experiments/drag_and_drop.py
"""

from __future__ import annotations

import json
import os
import pathlib
import sys

os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen rendering for the GIF, where available

import gen3jax  # noqa: E402

gen3jax.enable_float64()

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from gen3jax import kinematics  # noqa: E402
from gen3jax.files import json_safe  # noqa: E402
from gen3jax.model import gen3, pose  # noqa: E402
from gen3jax.runtime.cache import enable_compilation_cache  # noqa: E402
from gen3jax.runtime.plots import plot_run, render_gif  # noqa: E402
from gen3jax.sessions.drag import simulate_drag  # noqa: E402
from gen3jax.sim import hand as hand_model  # noqa: E402

OUT = pathlib.Path(__file__).resolve().parent.parent / "runs" / "experiments"
DRAG = np.array([0.12, 0.14, -0.06])  # m
T_GRIP, T_DRAG, T_HOLD, T_END = 0.5, 2.0, 0.5, 2.5  # s
T_DROP = T_GRIP + T_DRAG + T_HOLD


def drag_hand(model, stiffness=1000.0, damping=30.0):
    """Hand knots: approach (released), grip at the tool, drag, hold, drop, withdraw 5 cm up."""
    p0 = np.asarray(kinematics.tool_pose(model, jnp.asarray(pose("home")))[1])
    p1 = p0 + DRAG
    times = [0.0, T_GRIP, T_GRIP + T_DRAG, T_DROP, T_DROP + 0.5]
    pos = [p0, p0, p1, p1, p1 + np.array([0.0, 0.0, 0.05])]
    grip = [0.0, 1.0, 1.0, 0.0, 0.0]
    hand = hand_model.hand_from_knots(times, np.stack(pos), grip, stiffness=stiffness, damping=damping,
                                      dtype=model.dtype)
    return hand, p1


def main() -> int:
    enable_compilation_cache()
    OUT.mkdir(parents=True, exist_ok=True)
    model = gen3()
    hand, p_drop = drag_hand(model)
    report = {}
    for mode in ("admittance", "paper"):
        result, summary = simulate_drag(mode, hand, T_DROP + T_END, 1000.0, model=model)
        a = result.log.arrays
        t = a["t"] - a["t"][0]
        after = t >= T_DROP + 0.5
        p = a["tool_position"]
        summary.update(
            placement_error_m=float(np.linalg.norm(p[-1] - p_drop)),
            moved_after_drop_m=float(np.max(np.linalg.norm(p[after] - p[after][0], axis=1))),
            dragged_m=float(np.linalg.norm(p[-1] - p[0])),
            stop_reason=result.stop_reason,
        )
        report[mode] = summary
        plot_run(result.log, model, OUT / f"drag_and_drop_{mode}.png", summary,
                 title=f"Drag and Drop ({mode}): drag 20 cm in 2 s, drop at {T_DROP:g} s")
        keys = ("effort_Ns", "peak_force_N", "tracking_rms_m", "placement_error_m", "moved_after_drop_m",
                "stop_time_s", "oscillation_index", "limit_violations", "cycle_median_us", "cycle_p99_us")
        print(f"{mode}: " + ", ".join(f"{k} {summary[k]:.4g}" for k in keys), flush=True)
        if mode == "admittance":
            print(render_gif(result.log, model, OUT / "drag_and_drop.gif"))
    (OUT / "drag_and_drop.json").write_text(json.dumps(json_safe(report), indent=1) + "\n")
    print(f"wrote {OUT / 'drag_and_drop.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
