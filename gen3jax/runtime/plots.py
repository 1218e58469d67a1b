"""The figure of a drag run: tool against hand path, interaction force, joint speeds, cycle times.

Matplotlib is imported inside :func:`plot_run` with the non-interactive Agg backend, so importing
this module costs nothing and no display is needed.
"""

from __future__ import annotations

import pathlib

import numpy as np


def _grip_spans(t, attached):
    grip = np.nan_to_num(np.asarray(attached, float), nan=0.0) > 0.5
    edges = np.flatnonzero(np.diff(np.concatenate([[0], grip.astype(int), [0]])))
    return [(t[a], t[min(b, len(t) - 1)]) for a, b in zip(edges[::2], edges[1::2], strict=True)]


def plot_run(log, model, path=None, summary: dict | None = None, title: str | None = None):
    """A 2x2 figure of a :class:`gen3jax.runtime.log.RunLog`; saved as PNG to ``path`` when given.

    Panels: tool-flange x/y/z (solid) against the hand point (dashed), grip shaded; hand force
    components and magnitude [N]; joint speeds [rad/s] with the model's limits; control compute per
    cycle [us] with the period. Returns the matplotlib figure.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    a = log.arrays
    t = a["t"] - a["t"][0]
    spans = _grip_spans(t, a["hand_attached"])
    fig, axes = plt.subplots(2, 2, figsize=(12, 7.5), sharex=True, constrained_layout=True)
    ax_p, ax_f, ax_v, ax_c = axes.ravel()
    for ax in (ax_p, ax_f, ax_v):
        for t0, t1 in spans:
            ax.axvspan(t0, t1, color="0.9", zorder=0)

    colors = ("tab:red", "tab:green", "tab:blue")
    p_T, p_H = a["tool_position"], a["hand_position"]
    for k, (name, c) in enumerate(zip("xyz", colors, strict=True)):
        ax_p.plot(t, (p_T[:, k] - p_T[0, k]) * 100, color=c, label=f"tool {name}")
        if np.isfinite(p_H[:, k]).any():
            ax_p.plot(t, (p_H[:, k] - p_T[0, k]) * 100, color=c, ls="--", lw=1, label=f"hand {name}")
    ax_p.set_ylabel("position - start [cm]")
    ax_p.set_title("tool (solid) against hand path (dashed); grey: hand grips")
    ax_p.legend(ncol=2, fontsize=7)

    F = a["hand_force"]
    if np.isfinite(F).any():
        for k, (name, c) in enumerate(zip("xyz", colors, strict=True)):
            ax_f.plot(t, F[:, k], color=c, lw=1, label=f"F{name}")
        ax_f.plot(t, np.linalg.norm(F, axis=1), color="k", label="|F|")
        ax_f.legend(ncol=4, fontsize=7)
    else:
        ax_f.text(0.5, 0.5, "hand force unknown on this backend", ha="center", transform=ax_f.transAxes)
    ax_f.set_ylabel("hand force [N]")
    ax_f.set_title("interaction force")

    qd_max = np.asarray(model.qd_max, float)
    for j in range(a["qd"].shape[1]):
        ax_v.plot(t, a["qd"][:, j], lw=1, label=f"j{j + 1}")
    ax_v.axhline(qd_max.min(), color="k", ls=":", lw=1)
    ax_v.axhline(-qd_max.min(), color="k", ls=":", lw=1, label="smallest limit")
    ax_v.set_ylabel("joint speed [rad/s]")
    ax_v.set_xlabel("time [s]")
    ax_v.set_title("joint speeds")
    ax_v.legend(ncol=4, fontsize=7)

    period_us = float(log.meta.get("period_s", 1e-3)) * 1e6
    ax_c.plot(t, a["cycle_us"], ".", ms=1.5, color="tab:purple", label="control compute")
    ax_c.axhline(period_us, color="k", ls="--", lw=1, label=f"period {period_us:g} us")
    finite = a["cycle_us"][np.isfinite(a["cycle_us"])]
    if len(finite):
        ax_c.axhline(np.median(finite), color="tab:orange", lw=1, label=f"median {np.median(finite):.0f} us")
        ax_c.axhline(np.percentile(finite, 99), color="tab:red", lw=1,
                     label=f"p99 {np.percentile(finite, 99):.0f} us")
        ax_c.set_yscale("log")
    ax_c.set_ylabel("cycle [us]")
    ax_c.set_xlabel("time [s]")
    ax_c.set_title("control cycle (read + step + command)")
    ax_c.legend(fontsize=7)

    head = title or f"gen3jax drag: {log.meta.get('mode', '?')} on {log.meta.get('robot', '?')}"
    if summary:
        keys = ("effort_Ns", "peak_force_N", "tracking_rms_m", "drift_m", "oscillation_index")
        parts = [f"{k}={summary[k]:.3g}" for k in keys if isinstance(summary.get(k), float)]
        head += "\n" + ", ".join(parts)
    fig.suptitle(head, fontsize=10)
    if path is not None:
        path = pathlib.Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=110)
    return fig
