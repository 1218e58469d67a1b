"""'Drag and Drop' on the simulated arm: a hand drags the tool to a new place and lets go; the arm stays.

The scripted hand grips the tool at rest, drags it 20 cm (x +12 cm, y +14 cm, z -6 cm) in 2 s along a
minimum-jerk path, holds 0.5 s, lets go ("drop") and withdraws; 2.5 s more show whether the arm stays.
Every drag law runs (:data:`gen3jax.sessions.drag.MODES`: the Cartesian admittance, the default, the
joint-space admittance and the report's Algorithm 1), each with the gains and rate ``gen3jax drag`` uses.

Prints, per law, the runner's metrics (:func:`gen3jax.runtime.metrics.summarize`) and
``placement_error_m`` (tool against the drop point at the end) and ``moved_after_drop_m`` (tool motion
from 0.5 s after the drop to the end); writes ``drag_and_drop_<mode>.png`` and ``drag_and_drop.json``
(and a GIF of the default law where MuJoCo's offscreen renderer works) to ``--out``
(default ``runs/experiments/``). ``--quick``: 1 s after the drop instead of 2.5 s (the test suite's size).

    python experiments/drag_and_drop.py [--quick] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import sys
from typing import NamedTuple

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
from gen3jax.sessions.drag import DEFAULT_MODE, MODES, simulate_drag  # noqa: E402
from gen3jax.sim import hand as hand_model  # noqa: E402

OUT = pathlib.Path(__file__).resolve().parent.parent / "runs" / "experiments"
DRAG = np.array([0.12, 0.14, -0.06])  # m
KEYS = ("effort_Ns", "peak_force_N", "tracking_rms_m", "placement_error_m", "moved_after_drop_m",
        "stop_time_s", "oscillation_index", "limit_violations", "cycle_median_us", "cycle_p99_us")
"""The figures printed per law."""


class Timeline(NamedTuple):
    """Phases of the drag [s]."""

    grip: float
    """Approach until the hand grips the tool at rest."""
    drag: float
    """The minimum-jerk drag of :data:`DRAG`."""
    hold: float
    """Gripped and still before the drop."""
    after: float
    """Simulated time after the drop."""

    @property
    def drop(self) -> float:
        return self.grip + self.drag + self.hold


FULL = Timeline(grip=0.5, drag=2.0, hold=0.5, after=2.5)
QUICK = Timeline(grip=0.5, drag=2.0, hold=0.5, after=1.0)


def drag_hand(model, timeline: Timeline = FULL, stiffness=1000.0, damping=30.0):
    """Hand knots: approach (released), grip at the tool, drag, hold, drop, withdraw 5 cm up;
    returns ``(hand, drop point (3,) [m])``."""
    p0 = np.asarray(kinematics.tool_pose(model, jnp.asarray(pose("home")))[1])
    p1 = p0 + DRAG
    times = [0.0, timeline.grip, timeline.grip + timeline.drag, timeline.drop, timeline.drop + 0.5]
    pos = [p0, p0, p1, p1, p1 + np.array([0.0, 0.0, 0.05])]
    grip = [0.0, 1.0, 1.0, 0.0, 0.0]
    hand = hand_model.hand_from_knots(times, np.stack(pos), grip, stiffness=stiffness, damping=damping,
                                      dtype=model.dtype)
    return hand, p1


def drop_figures(result, p_drop, t_drop: float) -> dict:
    """Placement error and motion after the drop [m] (module docstring; NaN where the run stopped before),
    the distance dragged [m] and the runner's stop reason."""
    a = result.log.arrays
    t = a["t"] - a["t"][0]
    after = t >= t_drop + 0.5
    p = a["tool_position"]
    return dict(placement_error_m=float(np.linalg.norm(p[-1] - p_drop)),
                moved_after_drop_m=float(np.max(np.linalg.norm(p[after] - p[after][0], axis=1))) if after.any()
                else math.nan,
                dragged_m=float(np.linalg.norm(p[-1] - p[0])), stop_reason=result.stop_reason)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="1 s after the drop, not 2.5 s (the test suite's size)")
    p.add_argument("--out", type=pathlib.Path, default=OUT, metavar="DIR", help=f"output folder (default {OUT})")
    args = p.parse_args(argv)
    timeline = QUICK if args.quick else FULL
    if args.quick:
        print(f"quick: drag 20 cm in {timeline.drag:g} s, drop at {timeline.drop:g} s, {timeline.after:g} s after it",
              flush=True)
    enable_compilation_cache()
    args.out.mkdir(parents=True, exist_ok=True)
    model = gen3()
    hand, p_drop = drag_hand(model, timeline)
    report, logs = {}, {}
    for mode in MODES:
        result, summary = simulate_drag(mode, hand, timeline.drop + timeline.after, model=model)
        summary.update(drop_figures(result, p_drop, timeline.drop))
        report[mode], logs[mode] = summary, result.log
        plot_run(result.log, model, args.out / f"drag_and_drop_{mode}.png", summary,
                 title=f"Drag and Drop ({mode}): drag 20 cm in {timeline.drag:g} s, drop at {timeline.drop:g} s")
        print(f"{mode}: " + ", ".join(f"{k} {summary[k]:.4g}" for k in KEYS), flush=True)
    print(render_gif(logs[DEFAULT_MODE], model, args.out / "drag_and_drop.gif"))
    (args.out / "drag_and_drop.json").write_text(json.dumps(json_safe(report), indent=1) + "\n")
    print(f"wrote {args.out / 'drag_and_drop.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
