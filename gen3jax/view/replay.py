"""A run log played in 3D (``gen3jax view RUN.npz``): the arm at the logged joint angles, a time slider, the
hand force and tool speed plotted beside it. Nothing moves any arm: the page only reads the log.

:func:`replay_frames` turns a :class:`gen3jax.runtime.log.RunLog` into what the page draws (the fresh rows, finite
joint angles); :class:`ReplayPage` is the page (viser).
"""

from __future__ import annotations

import contextlib
import io
import math
import threading
import time
from typing import NamedTuple

import numpy as np
import viser

from gen3jax.model import gen3
from gen3jax.runtime.log import fresh_rows, load_log
from gen3jax.types import N_JOINTS, Gen3jaxError
from gen3jax.view.live import PIXEL_RATIO, add_arm, configure_scene, page_url
from gen3jax.view.scene import LINK_COLOR, ArmDrawing

MAX_PLOT_POINTS = 2000
"""Points of each plot (the log decimated evenly)."""


class ReplayError(Gen3jaxError, ValueError):
    """A run log the page cannot play (unreadable, not a gen3jax log, no finite joint angles)."""


class ReplayFrames(NamedTuple):
    """What the replay draws, one row per fresh, finite sample of the log (numpy, world frame)."""

    t_s: np.ndarray
    """Time from the first row [s], shape (n,)."""
    q: np.ndarray
    """Joint positions [rad], shape (n, 7)."""
    W_F_H: np.ndarray
    """Hand force [N], shape (n, 3) (NaN where the backend could not know it: the real arm)."""
    W_p_T: np.ndarray
    """Tool-flange position [m], shape (n, 3)."""
    tool_speed: np.ndarray
    """Tool speed [m/s], shape (n,) (finite differences of ``W_p_T``; 0 at the first row)."""
    stop_reason: str | None
    """Why the run stopped (the log's metadata)."""


def replay_frames(path) -> ReplayFrames:
    """The frames of the run log at ``path`` (``.npz`` of :func:`gen3jax.runtime.log.save_log`).

    Raises:
      ReplayError: an unreadable file, not a run log, or no row with finite joint angles (one line).
    """
    try:
        log = load_log(path)
    except (OSError, ValueError, KeyError) as err:
        raise ReplayError(f"{path}: {err}") from None
    a = log.arrays
    rows = fresh_rows(log)
    q = np.asarray(a.get("q", np.zeros((0, N_JOINTS))), dtype=float)[rows]
    keep = rows[np.all(np.isfinite(q), axis=1)] if q.ndim == 2 and q.shape[1:] == (N_JOINTS,) else rows[:0]
    if len(keep) == 0:
        raise ReplayError(f"{path}: no sample with finite joint angles to play")
    t = np.asarray(a["t"], dtype=float)[keep]
    t = t - t[0]
    W_p_T = np.asarray(a["tool_position"], dtype=float)[keep]
    dt = np.diff(t, prepend=t[0])
    step = np.linalg.norm(np.diff(W_p_T, axis=0, prepend=W_p_T[:1]), axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        speed = np.where(dt > 0, step / np.where(dt > 0, dt, 1.0), 0.0)
    return ReplayFrames(t_s=t, q=np.asarray(a["q"], dtype=float)[keep],
                        W_F_H=np.asarray(a["hand_force"], dtype=float)[keep], W_p_T=W_p_T, tool_speed=speed,
                        stop_reason=log.meta.get("stop_reason"))


class ReplayPage:
    """The replay page on ``server`` (:func:`replay_frames` of ``path``); ``close()`` ends it."""

    def __init__(self, server: viser.ViserServer, frames: ReplayFrames, url: str):
        self.server, self.frames, self.url = server, frames, url
        self.drawing = ArmDrawing(gen3())
        scene, gui = server.scene, server.gui
        configure_scene(server)
        self.link_frames = add_arm(scene, self.drawing, "/arm", LINK_COLOR)
        self.force_arrow = scene.add_line_segments("/hand_force", np.zeros((1, 2, 3)), (220, 40, 40), thickness=0.008)
        t = frames.t_s
        gui.add_markdown(f"**run log replay**: {len(t)} samples, {t[-1]:.2f} s"
                         + (f"; stopped: {frames.stop_reason}" if frames.stop_reason else ""))
        self.slider = gui.add_slider("time [s]", 0.0, float(max(t[-1], 1e-3)), float(max(t[-1] / 1000, 1e-3)), 0.0)
        self.slider.on_update(lambda _e: self.show(float(self.slider.value)))
        self.playing = gui.add_checkbox("play", False)
        self.t_force = gui.add_text("hand force [N]", "", disabled=True)
        self.t_speed = gui.add_text("tool speed [m/s]", "", disabled=True)
        pick = np.unique(np.linspace(0, len(t) - 1, min(len(t), MAX_PLOT_POINTS)).astype(int))
        force = np.nan_to_num(np.linalg.norm(frames.W_F_H[pick], axis=1))
        gui.add_uplot((t[pick], force), ({"label": "t [s]"}, {"label": "hand force [N]", "stroke": "red"}),
                      title="hand force [N]", aspect=2.0, scales={"x": {"time": False}})
        gui.add_uplot((t[pick], frames.tool_speed[pick]), ({"label": "t [s]"},
                                                           {"label": "tool speed [m/s]", "stroke": "blue"}),
                      title="tool speed [m/s]", aspect=2.0, scales={"x": {"time": False}})
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._play, name="gen3jax-view-replay", daemon=True)
        self.show(0.0)

    def start(self) -> ReplayPage:
        self._thread.start()
        return self

    def show(self, t_s: float) -> None:
        """Draw the sample at time ``t_s`` [s] (the last one at or before it)."""
        f = self.frames
        i = int(np.clip(np.searchsorted(f.t_s, t_s, side="right") - 1, 0, len(f.t_s) - 1))
        positions, quats = self.drawing.link_poses(f.q[i])
        tool = self.drawing.tool_position(f.q[i])
        with self.server.atomic():
            for frame, p, wxyz in zip(self.link_frames, positions, quats, strict=True):
                frame.position, frame.wxyz = p, wxyz
            force = np.nan_to_num(f.W_F_H[i])
            self.force_arrow.points = np.stack([tool, tool + 0.005 * force])[None]
            norm = np.linalg.norm(f.W_F_H[i])
            self.t_force.value = "unknown (real arm)" if not math.isfinite(norm) else f"{norm:.2f}"
            self.t_speed.value = f"{f.tool_speed[i]:.3f}"

    def _play(self) -> None:
        last = time.perf_counter()
        while not self._done.wait(1 / 30):
            now = time.perf_counter()
            if self.playing.value:
                t = float(self.slider.value) + (now - last)
                if t > self.frames.t_s[-1]:
                    t, self.playing.value = float(self.frames.t_s[-1]), False
                self.slider.value = t
                self.show(t)
            last = now

    def close(self) -> None:
        self._done.set()
        if self._thread.is_alive():
            self._thread.join(2.0)
        with contextlib.redirect_stdout(io.StringIO()):  # viser's "Server stopped" line
            self.server.stop()


def serve_replay(path, *, host: str = "127.0.0.1", port: int = 8080, pixel_ratio: float = PIXEL_RATIO) -> ReplayPage:
    """The replay page of the run log at ``path`` on ``host:port``, started (its address asks for ``pixel_ratio``:
    :func:`gen3jax.view.live.page_url`).

    Raises:
      ReplayError: a log it cannot play (before the server starts); ValueError: ``pixel_ratio`` out of range;
        OSError: the port cannot be bound.
    """
    page_url(host, port, pixel_ratio)  # a bad ratio fails before the server starts
    frames = replay_frames(path)
    with contextlib.redirect_stdout(io.StringIO()):  # viser prints its own banner: the command prints one line
        server = viser.ViserServer(host=host, port=port, verbose=False)
    return ReplayPage(server, frames, page_url(host, server.get_port(), pixel_ratio)).start()
