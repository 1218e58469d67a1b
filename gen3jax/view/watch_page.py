"""The page of a watched real arm (viser): the measured arm, the model's prediction beside it, live figures, a
stop button and nothing that moves the arm.

:func:`serve_watch` binds the server (before any motion: a page that cannot be served fails the command first)
and starts an updater thread that draws :meth:`gen3jax.view.watch.ArmWatch.snapshot` at
:data:`gen3jax.view.live.FPS` (:mod:`gen3jax.view.live`: the scene, bars and updater it shares with the
twin's). The one control is "stop" (:meth:`~gen3jax.view.watch.ArmWatch.stop`, the loop's own stop request).
viser is imported here only.
"""

from __future__ import annotations

import contextlib
import io
import math
import socket

import mujoco
import numpy as np
import viser

from gen3jax.model import gen3
from gen3jax.view.live import ArmNodes, JointBars, LivePage, Sent, Updater, add_arm, configure_scene, page_url
from gen3jax.view.page import FORCE_SCALE_M_PER_N
from gen3jax.view.scene import LINK_COLOR, ArmDrawing
from gen3jax.view.watch import ArmWatch

PREDICTION_COLOR = (90, 200, 120)
PREDICTION_OPACITY = 0.35
"""The predicted arm: a translucent green second arm [1]."""


def tool_force_N(drawing: ArmDrawing, q, tau_ext_nm) -> np.ndarray:
    """The force at the tool flange [N], world frame, shape (3,), that explains the external joint torques
    ``tau_ext_nm`` [N m] (7,) at ``q`` [rad] (7,) best in least squares (``J_v(q)^T F = tau``; no moment)."""
    drawing.link_poses(q)
    mujoco.mj_comPos(drawing.mj_model, drawing.mj_data)  # the joint axes mj_jacSite reads
    jac_v = np.zeros((3, drawing.mj_model.nv))
    mujoco.mj_jacSite(drawing.mj_model, drawing.mj_data, jac_v, None, drawing.tool_site)
    force, *_ = np.linalg.lstsq(jac_v.T, np.asarray(tau_ext_nm, dtype=float), rcond=None)
    return force


class WatchPage(LivePage):
    """The running page of an :class:`ArmWatch`; ``close()`` ends the updater and the server (never the arm)."""

    def __init__(self, server: viser.ViserServer, watch: ArmWatch, url: str):
        self.server, self.watch, self.url = server, watch, url
        model = gen3()
        self.drawing = ArmDrawing(model)
        self.q_lower, self.q_upper = np.asarray(model.q_lower, dtype=float), np.asarray(model.q_upper, dtype=float)
        self.last_force_N = np.full(3, np.nan)
        self.sent = Sent()
        self._build()
        self.error_field = self.t_state
        self.updater = Updater(self.draw, "gen3jax-watch-page", on_error=self.page_error)

    def _build(self) -> None:
        scene, gui = self.server.scene, self.server.gui
        configure_scene(self.server)
        self.arm_nodes = ArmNodes(self.drawing, add_arm(scene, self.drawing, "/arm", LINK_COLOR))
        self.pred_nodes = ArmNodes(self.drawing, add_arm(scene, self.drawing, "/predicted", PREDICTION_COLOR,
                                                         PREDICTION_OPACITY))
        self.tool_marker = scene.add_icosphere("/tool", radius=0.012, color=(40, 120, 230), subdivisions=2,
                                               cast_shadow=False, receive_shadow=False)
        self.force_arrow = scene.add_line_segments("/hand_force", np.zeros((1, 2, 3)), (220, 40, 40),
                                                   thickness=0.008)
        gui.add_markdown("**gen3jax: the real arm, watched.** Grey: measured; green: the model's prediction "
                         "from the same command. This page can stop the arm, never move it.")
        self.b_stop = gui.add_button("stop the arm", color="red")
        self.b_stop.on_click(lambda _e: self.press_stop())
        self.t_force = gui.add_text("hand force estimate [N]", "", disabled=True)
        self.t_tool = gui.add_text("tool [m]", "", disabled=True)
        self.t_pred = gui.add_text("prediction error [deg]", "", disabled=True)
        self.t_state = gui.add_text("state", "starting", disabled=True)
        self.t_guard = gui.add_text("guard level", "", disabled=True)
        self.t_cycle = gui.add_text("cycle [us]", "", disabled=True)
        self.t_fps = gui.add_text("page [fps]", "", disabled=True)
        self.t_stop = gui.add_text("stop reason", "", disabled=True)
        self.joint_bars = JointBars(gui, self.q_lower, self.q_upper)
        gui.add_markdown("joints 1-7 above: measured position within its limits (0-100 %; a continuous joint: "
                         "angle)")

    def press_stop(self) -> None:
        """The stop button (viser's thread): the loop's stop request."""
        self.watch.stop("stopped from the page")

    def start(self) -> WatchPage:
        self.updater.start()
        return self

    def draw(self, gui: bool = True) -> None:
        """One page update from the watch's snapshot: the scene where it moved, the text and bars too if ``gui``."""
        snap = self.watch.snapshot()
        text = self.sent.text
        with self.server.atomic():
            self.pred_nodes.show(snap.q_pred)
            if self.arm_nodes.show(snap.q) or (gui and np.all(np.isfinite(snap.q))):
                tool = self.drawing.tool_position(snap.q)
                force = (tool_force_N(self.drawing, snap.q, snap.tau_ext_nm) if np.all(np.isfinite(snap.tau_ext_nm))
                         else np.full(3, np.nan))  # the interrupt machine (track, replay) gives no estimate
                self.last_force_N = force
                if self.sent.moved("tool", tool, 1e-4):
                    self.tool_marker.position = tool
                arrow = np.stack([tool, tool + FORCE_SCALE_M_PER_N * force])[None]
                if self.sent.moved("arrow", arrow, 1e-4):
                    self.force_arrow.points = arrow
                if gui:
                    text(self.t_tool, " ".join(f"{v:+.4f}" for v in tool))
                    text(self.t_force, f"{np.linalg.norm(force):.2f}  ({' '.join(f'{v:+.1f}' for v in force)})"
                         if np.all(np.isfinite(force)) else "n/a (this controller has no estimate)")
                    text(self.t_pred, f"{math.degrees(snap.prediction_error_rad):.3f}")
            if not gui:
                return
            self.joint_bars.show(snap.q)
            zeroing = "guiding" if snap.guiding else "zeroing (keep still)"
            faults = "".join(f", {what} {code}" for what, code in (("sensor fault", snap.sensor_fault),
                                                                   ("feedback fault", snap.feedback_fault)) if code)
            text(self.t_state, f"{snap.phase}, {zeroing}{faults}, t = {snap.t_s:.1f} s, {snap.cycles} cycles")
            text(self.t_guard, "n/a" if not math.isfinite(snap.guard_level) else f"{snap.guard_level:.2f}x damping")
            text(self.t_cycle, f"step {snap.step_us:.0f}, longest gap {snap.cycle_max_us:.0f}")
            text(self.t_fps, f"{self.fps:.1f}")
            text(self.t_stop, snap.stop_reason or "")

    def close(self) -> None:
        """End the updater and the server (the arm is the loop's: this never stops or starts it)."""
        self.updater.close()
        with contextlib.redirect_stdout(io.StringIO()):  # viser's "Server stopped" line
            self.server.stop()


def _check_host(host: str) -> None:
    """OSError where ``host`` is not an address of this machine (a socket bound to it on any free port)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as probe:
        probe.bind((host, 0))


def serve_watch(watch: ArmWatch, *, host: str = "127.0.0.1", port: int = 8080) -> WatchPage:
    """Serve the page of ``watch`` on ``host:port`` (the next free port where it is taken); returns the running
    :class:`WatchPage` (its ``url``).

    Raises:
      OSError: the address cannot be bound (checked first: viser would try port after port).
    """
    _check_host(host)
    with contextlib.redirect_stdout(io.StringIO()):  # viser prints its own banner: the command prints one line
        server = viser.ViserServer(host=host, port=port, verbose=False)
    try:
        return WatchPage(server, watch, page_url(host, server.get_port())).start()
    except Exception:
        with contextlib.redirect_stdout(io.StringIO()):
            server.stop()
        raise
