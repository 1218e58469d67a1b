"""The page of a watched real arm (viser): the measured arm, the model's prediction beside it, live figures, a
stop button and nothing that moves the arm.

:func:`serve_watch` binds the server (before any motion: a page that cannot be served fails the command first)
and starts an updater thread that draws :meth:`gen3jax.view.watch.ArmWatch.snapshot` at
:data:`gen3jax.view.page.FPS`. The one control is "stop" (:meth:`~gen3jax.view.watch.ArmWatch.stop`, the loop's
own stop request). viser is imported here only.
"""

from __future__ import annotations

import contextlib
import io
import math
import socket
import threading
import time

import mujoco
import numpy as np
import viser

from gen3jax.model import gen3
from gen3jax.view.page import FORCE_SCALE_M_PER_N, FPS
from gen3jax.view.scene import CAMERA_FOV_RAD, CAMERA_LOOK_AT_M, CAMERA_POSITION_M, LINK_COLOR, ArmDrawing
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


class WatchPage:
    """The running page of an :class:`ArmWatch`; ``close()`` ends the updater and the server (never the arm)."""

    def __init__(self, server: viser.ViserServer, watch: ArmWatch, url: str):
        self.server, self.watch, self.url = server, watch, url
        model = gen3()
        self.drawing = ArmDrawing(model)
        self.q_lower, self.q_upper = np.asarray(model.q_lower, dtype=float), np.asarray(model.q_upper, dtype=float)
        self.frames_sent, self.fps = 0, math.nan
        self.last_force_N = np.full(3, np.nan)
        self._done = threading.Event()
        self._build()
        self._thread = threading.Thread(target=self._update_forever, name="gen3jax-watch-page", daemon=True)

    def _build(self) -> None:
        scene, gui = self.server.scene, self.server.gui
        scene.set_up_direction("+z")
        camera = self.server.initial_camera
        camera.position, camera.look_at, camera.fov = CAMERA_POSITION_M, CAMERA_LOOK_AT_M, CAMERA_FOV_RAD
        camera.up = (0.0, 0.0, 1.0)
        scene.add_grid("/ground", width=2.0, height=2.0, cell_size=0.1, section_size=0.5)
        self.link_frames, self.pred_frames = [], []
        for link in self.drawing.links:
            self.link_frames.append(scene.add_frame(f"/arm/{link.name}", show_axes=False))
            scene.add_mesh_simple(f"/arm/{link.name}/mesh", link.vertices, link.faces, color=LINK_COLOR,
                                  side="double")
            self.pred_frames.append(scene.add_frame(f"/predicted/{link.name}", show_axes=False))
            scene.add_mesh_simple(f"/predicted/{link.name}/mesh", link.vertices, link.faces,
                                  color=PREDICTION_COLOR, opacity=PREDICTION_OPACITY, side="double")
        self.tool_marker = scene.add_icosphere("/tool", radius=0.012, color=(40, 120, 230))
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
        self.joint_bars = [gui.add_progress_bar(50.0, animated=False) for _ in range(7)]
        gui.add_markdown("joints 1-7 above: measured position within its limits (0-100 %; a continuous joint: "
                         "angle)")

    def press_stop(self) -> None:
        """The stop button (viser's thread): the loop's stop request."""
        self.watch.stop("stopped from the page")

    def start(self) -> WatchPage:
        self._thread.start()
        return self

    def _update_forever(self) -> None:
        period = 1.0 / FPS
        next_t = window_t = time.perf_counter()
        window_n = 0
        while not self._done.is_set():
            try:
                self.draw()
            except Exception as err:  # noqa: BLE001 (a page that fails never touches the arm: one line)
                self.t_state.value = f"page error: {type(err).__name__}: {err}".splitlines()[0]
            window_n += 1
            now = time.perf_counter()
            if now - window_t >= 1.0:
                self.fps, window_t, window_n = window_n / (now - window_t), now, 0
            next_t = max(next_t + period, now)
            self._done.wait(max(0.0, next_t - time.perf_counter()))

    def draw(self) -> None:
        """One page update from the watch's snapshot."""
        snap = self.watch.snapshot()
        with self.server.atomic():
            if np.all(np.isfinite(snap.q)):
                if np.all(np.isfinite(snap.q_pred)):
                    for frame, p, wxyz in zip(self.pred_frames, *self.drawing.link_poses(snap.q_pred), strict=True):
                        frame.position, frame.wxyz = p, wxyz
                positions, quats = self.drawing.link_poses(snap.q)
                for frame, p, wxyz in zip(self.link_frames, positions, quats, strict=True):
                    frame.position, frame.wxyz = p, wxyz
                for bar, q, a, b in zip(self.joint_bars, snap.q, self.q_lower, self.q_upper, strict=True):
                    frac = (q - a) / (b - a) if np.isfinite(b - a) else (math.remainder(q, 2 * math.pi) / math.tau
                                                                         + 0.5)
                    bar.value = float(np.clip(100.0 * frac, 0.0, 100.0))
                    bar.color = "red" if np.isfinite(b - a) and not 0.03 < frac < 0.97 else "blue"
                tool = self.drawing.tool_position(snap.q)
                force = tool_force_N(self.drawing, snap.q, np.nan_to_num(snap.tau_ext_nm))
                self.last_force_N = force
                self.tool_marker.position = tool
                self.force_arrow.points = np.stack([tool, tool + FORCE_SCALE_M_PER_N * force])[None]
                self.t_tool.value = " ".join(f"{v:+.4f}" for v in tool)
                self.t_force.value = f"{np.linalg.norm(force):.2f}  ({' '.join(f'{v:+.1f}' for v in force)})"
                self.t_pred.value = f"{math.degrees(snap.prediction_error_rad):.3f}"
            zeroing = "guiding" if snap.guiding else "zeroing (keep still)"
            faults = "".join(f", {what} {code}" for what, code in (("sensor fault", snap.sensor_fault),
                                                                   ("feedback fault", snap.feedback_fault)) if code)
            self.t_state.value = f"{snap.phase}, {zeroing}{faults}, t = {snap.t_s:.1f} s, {snap.cycles} cycles"
            self.t_guard.value = "n/a" if not math.isfinite(snap.guard_level) else f"{snap.guard_level:.2f}x damping"
            self.t_cycle.value = f"step {snap.step_us:.0f}, longest gap {snap.cycle_max_us:.0f}"
            self.t_fps.value = f"{self.fps:.1f}"
            self.t_stop.value = snap.stop_reason or ""
        self.frames_sent += 1

    def close(self) -> None:
        """End the updater and the server (the arm is the loop's: this never stops or starts it)."""
        self._done.set()
        if self._thread.is_alive():
            self._thread.join(2.0)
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
        return WatchPage(server, watch, f"http://{host}:{server.get_port()}").start()
    except Exception:
        with contextlib.redirect_stdout(io.StringIO()):
            server.stop()
        raise
