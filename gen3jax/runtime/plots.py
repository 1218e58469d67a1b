"""The figure of a drag run: tool against hand path, interaction force, joint speeds, cycle times.

Matplotlib is imported inside :func:`plot_run` with the non-interactive Agg backend, so importing
this module costs nothing and no display is needed.
"""

from __future__ import annotations

import pathlib

import numpy as np

from gen3jax.runtime import metrics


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


def plot_track(log, model, params, path=None, title: str | None = None):
    """Figure of an interrupt run: joints against the reference, detection signal, hand force, command; PNG at ``path``.

    Shaded: yield (orange), hold (yellow), return (blue). Returns the matplotlib figure.
    """
    import jax
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    from gen3jax.control import interrupt, trajectory

    a = log.arrays
    t, mode, s = a["t"] - a["t"][0], a["mode"], np.nan_to_num(a["traj_s"])
    q_ref = np.asarray(jax.vmap(lambda x: trajectory.evaluate(params.traj, x)[0])(s))
    q = np.asarray(q_ref - trajectory.joint_offset(model, q_ref, a["q"]))  # measured, unwrapped like the reference
    fig, axes = plt.subplots(4, 1, figsize=(10, 10), sharex=True, constrained_layout=True)
    colors = {interrupt.YIELD: "tab:orange", interrupt.HOLD: "gold", interrupt.RETURN: "tab:blue"}
    for ax in axes:
        for m, c in colors.items():
            for i0, i1 in metrics.runs_of(mode == m):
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


