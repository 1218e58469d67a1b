"""What the two live pages (the twin's, :mod:`gen3jax.view.page`; the watched arm's, :mod:`gen3jax.view.watch_page`)
share: a scene cheap to draw, the arm's links, the joint bars, text fields that send only changes, and the updater.

The page is made cheap by design, for a browser drawing in software (no GPU: SwiftShader) on a small machine, and
for the loop that shares the interpreter with the page's threads:

- the scene: default lights without shadows, no environment map, a grid without its shadow plane, plain
  (non-physical) materials: the few triangles of the capsules are cheap, the pixels are what costs;
- what is sent: the scene at :data:`FPS` in one batched message (``server.atomic()``), and only when the arm moved
  (:data:`MOVED_RAD`): a still arm sends nothing and the browser, drawing on demand, draws nothing; the text and
  the bars at :data:`GUI_FPS`, each only when its text or value changed;
- what the browser draws: the pixels. A frame's cost in a software rasterizer grows with the 3D view's pixels
  (measured with a scratch script in headless Chromium, SwiftShader, on the 2-core machine at load 10-11,
  2026-12-25: 204 ms of CPU a drawn frame with the panel floating over a 900x600 view, 100 ms with the panel docked
  beside it (576x600), 41 ms docked at half the pixel ratio; single runs, noisy), so the control panel is docked
  at the right (:func:`configure_scene`: the view is only the part left of it, and nothing is blended over it)
  and the page's address asks for :data:`PIXEL_RATIO` (:func:`page_url`).

viser is imported here only through the pages (this module needs a server handle, never imports viser itself).
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np

from gen3jax.types import N_JOINTS
from gen3jax.view.scene import CAMERA_FOV_RAD, CAMERA_LOOK_AT_M, CAMERA_POSITION_M, ArmDrawing

FPS = 30.0
"""Scene updates per second the updater aims at [1/s] (the page's target frame rate)."""
GUI_FPS = 5.0
"""Updates per second of the text fields and the joint bars [1/s] (read by a person: 5 a second is plenty, and
each one re-lays out the panel in the browser)."""
MOVED_RAD = 1e-4
"""The arm is drawn again once a joint moved this much since it was last sent [rad] (0.1 mm at 1 m)."""
BAR_STEP_PCT = 0.5
"""A joint bar is sent again once its value changed this much [%]."""
NEAR_LIMIT = 0.03
"""A joint bar turns red within this fraction of its range from a limit [1]."""
PIXEL_RATIO = 0.5
"""Drawn pixels per CSS pixel of the 3D view [1] (viser's ``fixedDpr``; 1: full resolution on a plain screen, 2 on
a high-density one): 0.5 draws a quarter of the pixels, for a browser without a GPU (module docstring)."""
PIXEL_RATIO_RANGE = (0.25, 4.0)
"""The pixel ratios a page takes [1]."""


def page_url(host: str, port: int, pixel_ratio: float = PIXEL_RATIO) -> str:
    """The address of a page served on ``host:port``, asking the browser to draw at ``pixel_ratio`` [1]
    (:data:`PIXEL_RATIO_RANGE`; viser's ``fixedDpr``, which also turns its adaptive resolution off).

    Raises:
      ValueError: ``pixel_ratio`` outside :data:`PIXEL_RATIO_RANGE` or not finite.
    """
    lo, hi = PIXEL_RATIO_RANGE
    if not (math.isfinite(pixel_ratio) and lo <= pixel_ratio <= hi):
        raise ValueError(f"pixel ratio: need a number in [{lo:g}, {hi:g}], got {pixel_ratio!r}")
    return f"http://{host}:{port}/?fixedDpr={pixel_ratio:g}"


def configure_scene(server) -> None:
    """The camera, the lights (no shadows, no environment map), the ground and the control panel (docked at the
    right, beside the 3D view) of a page."""
    scene = server.scene
    scene.set_up_direction("+z")
    camera = server.initial_camera
    camera.position, camera.look_at, camera.fov = CAMERA_POSITION_M, CAMERA_LOOK_AT_M, CAMERA_FOV_RAD
    camera.up = (0.0, 0.0, 1.0)
    scene.configure_default_lights(enabled=True, cast_shadow=False)
    scene.configure_environment_map(None, environment_intensity=0.0)
    scene.add_grid("/ground", width=2.0, height=2.0, cell_size=0.1, section_size=0.5, shadow_opacity=0.0)
    server.gui.main_panel.dock_right()


def add_arm(scene, drawing: ArmDrawing, prefix: str, color, opacity: float | None = None) -> list:
    """The links of ``drawing`` under ``prefix`` (e.g. ``"/arm"``), flat-shaded, casting no shadows; returns their
    frames (pose them with :class:`ArmNodes`)."""
    frames = []
    for link in drawing.links:
        frames.append(scene.add_frame(f"{prefix}/{link.name}", show_axes=False))
        scene.add_mesh_simple(f"{prefix}/{link.name}/mesh", link.vertices, link.faces, color=color, opacity=opacity,
                              material="toon3", side="double", cast_shadow=False, receive_shadow=False)
    return frames


class ArmNodes:
    """The link frames of one drawn arm, posed from joint angles only when they moved (:data:`MOVED_RAD`)."""

    def __init__(self, drawing: ArmDrawing, frames: list):
        self.drawing, self.frames = drawing, frames
        self.q_sent = np.full(N_JOINTS, np.nan)

    def show(self, q) -> bool:
        """Pose the links at ``q`` [rad], shape (7,), if finite and moved; whether anything was sent."""
        q = np.asarray(q, dtype=float)
        if not np.all(np.isfinite(q)) or np.all(np.abs(q - self.q_sent) < MOVED_RAD):
            return False
        positions, quats = self.drawing.link_poses(q)
        for frame, p, wxyz in zip(self.frames, positions, quats, strict=True):
            frame.position, frame.wxyz = p, wxyz
        self.q_sent = q
        return True


def joint_fractions(q, q_lower, q_upper) -> tuple[np.ndarray, np.ndarray]:
    """Where each joint stands in its range: ``(fraction [1] (7,), near a limit (7,) bool)``.

    ``q``, ``q_lower``, ``q_upper`` [rad], shape (7,); a continuous joint (infinite limits) shows its angle,
    -pi..pi as 0..1, and is never near a limit. Fractions are clipped to [0, 1]."""
    q, lo, hi = (np.asarray(x, dtype=float) for x in (q, q_lower, q_upper))
    bounded = np.isfinite(hi - lo)
    span = np.where(bounded, hi - lo, 1.0)
    angle = np.remainder(q + math.pi, 2 * math.pi) / (2 * math.pi)
    frac = np.where(bounded, (q - np.where(bounded, lo, 0.0)) / span, angle)
    near = bounded & ~((frac > NEAR_LIMIT) & (frac < 1.0 - NEAR_LIMIT))
    return np.clip(frac, 0.0, 1.0), near


class JointBars:
    """Seven progress bars, a joint's position within its limits (red near one), sent only when changed."""

    def __init__(self, gui, q_lower, q_upper):
        self.q_lower, self.q_upper = np.asarray(q_lower, dtype=float), np.asarray(q_upper, dtype=float)
        self.bars = [gui.add_progress_bar(50.0, animated=False) for _ in range(len(self.q_lower))]
        self.sent = [(50.0, None)] * len(self.bars)

    def show(self, q) -> None:
        """The bars at ``q`` [rad], shape (7,) (nothing for non-finite ``q``)."""
        if not np.all(np.isfinite(q)):
            return
        frac, near = joint_fractions(q, self.q_lower, self.q_upper)
        for j, (bar, f, n) in enumerate(zip(self.bars, frac, near, strict=True)):
            value, color = float(100.0 * f), "red" if n else "blue"
            last_value, last_color = self.sent[j]
            if color != last_color:
                bar.color = color
            if abs(value - last_value) >= BAR_STEP_PCT or color != last_color:
                bar.value = value
            self.sent[j] = (value if abs(value - last_value) >= BAR_STEP_PCT else last_value, color)


class Sent:
    """What a page last sent, per handle: text fields and scene nodes get a value only when it changed."""

    def __init__(self):
        self.sent: dict = {}

    def text(self, handle, text: str) -> None:
        """``handle.value = text`` unless that is what it shows."""
        if self.sent.get(id(handle)) != text:
            handle.value = text
            self.sent[id(handle)] = text

    def moved(self, key: str, x, tol: float) -> bool:
        """Whether ``x`` (an array) moved more than ``tol`` from what was last sent under ``key`` (then it is
        taken as sent); a non-finite ``x`` is never sent."""
        x = np.asarray(x, dtype=float)
        last = self.sent.get(key)
        if not np.all(np.isfinite(x)) or (last is not None and np.all(np.abs(x - last) <= tol)):
            return False
        self.sent[key] = x.copy()
        return True


class LivePage:
    """What the two live pages share: an :class:`Updater` (``self.updater``) and a text field for the page's own
    errors (``self.error_field``); both set by the page before it starts."""

    updater: Updater
    error_field: object

    @property
    def frames_sent(self) -> int:
        """Page updates drawn so far."""
        return self.updater.frames

    @property
    def fps(self) -> float:
        """Scene updates the updater kept over the last second [1/s]."""
        return self.updater.fps

    def page_error(self, err: Exception) -> None:
        """Show what a page update raised, in one line (the updater thread goes on; the arm is never touched)."""
        self.error_field.value = f"page error: {type(err).__name__}: {err}".splitlines()[0]


class Updater:
    """The page's updater thread: ``draw(gui)`` at :data:`FPS` (``gui`` True every :data:`FPS` / :data:`GUI_FPS`
    frames: the text and bars then too), never faster, never catching up missed frames; ``fps`` the rate it kept
    over the last second [1/s]. ``on_error(err)`` gets what ``draw`` raised (the thread goes on)."""

    def __init__(self, draw, name: str, on_error=None):
        self.draw, self.on_error = draw, on_error
        self.fps, self.frames = math.nan, 0
        self.gui_every = max(1, round(FPS / GUI_FPS))
        self._done = threading.Event()
        self.thread = threading.Thread(target=self._run, name=name, daemon=True)
        """The updater's thread (started by :meth:`start`)."""

    def start(self) -> Updater:
        self.thread.start()
        return self

    def _run(self) -> None:
        period = 1.0 / FPS
        next_t = window_t = time.perf_counter()
        window_n = 0
        while not self._done.is_set():
            try:
                self.draw(self.frames % self.gui_every == 0)
            except Exception as err:  # noqa: BLE001 (a page that fails never touches the arm: one line)
                if self.on_error is None:
                    raise
                self.on_error(err)
            self.frames += 1
            window_n += 1
            now = time.perf_counter()
            if now - window_t >= 1.0:
                self.fps, window_t, window_n = window_n / (now - window_t), now, 0
            next_t = max(next_t + period, now)
            self._done.wait(max(0.0, next_t - time.perf_counter()))

    def close(self, timeout_s: float = 2.0) -> None:
        """End the thread (after the frame it is drawing) and wait for it."""
        self._done.set()
        if self.thread.is_alive():
            self.thread.join(timeout_s)
