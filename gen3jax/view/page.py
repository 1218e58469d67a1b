"""The browser page of the twin (viser): the arm, the hand's handle, live figures and the controls.

:func:`serve` starts a viser server and a :class:`gen3jax.view.twin.Twin`, and returns a :class:`Page`; its
updater thread draws a :meth:`~gen3jax.view.twin.Twin.snapshot` at :data:`FPS` (never waiting on the loop). The
page's controls call the twin: the handle moves the virtual hand (:meth:`~gen3jax.view.twin.Twin.set_hand`), the
stop button asks the loop to stop (:meth:`~gen3jax.view.twin.Twin.stop`, a signal's request), "apply" and
"reset" restart it with the page's settings. viser is imported here only (``pip install "gen3jax[view]"``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import math
import pathlib
import sys
import tempfile
import threading

import numpy as np
import viser

from gen3jax.control.laws import LAWS
from gen3jax.model import gen3
from gen3jax.runtime.realtime import HelperPolicy
from gen3jax.sim.hand import STIFFNESS_RANGE
from gen3jax.view.live import (
    PIXEL_RATIO,
    ArmNodes,
    JointBars,
    LivePage,
    Sent,
    Updater,
    add_arm,
    configure_scene,
    page_url,
)
from gen3jax.view.scene import LINK_COLOR, ArmDrawing
from gen3jax.view.twin import (
    FAULTS,
    NOISE_RANGE_NM,
    RATES_HZ,
    TOOL_MASS_RANGE_KG,
    Twin,
    TwinError,
    TwinSettings,
    tunable_fields,
)

HANDLE_SCALE_M = 0.18
"""Size of the handle's arrows [m] (world units: the page's test aims at them)."""
FORCE_SCALE_M_PER_N = 0.005
"""Length of the force arrow per newton [m/N] (20 N: 10 cm)."""
SWITCH_INTERVAL_S = 2e-4
"""Python's thread switch interval while the page runs [s] (default 5 ms): the loop thread waits at most this
long for the interpreter when the page's threads hold it."""
HAND_COLOR = (235, 120, 40)
GAINS_UPLOAD_MAX_BYTES = 2**20
"""The largest gains file the page takes [bytes] (a tuned file is a few kB)."""


class Page(LivePage):
    """The running page: its server, twin and updater thread. ``close()`` stops the arm, then the server."""

    def __init__(self, server: viser.ViserServer, twin: Twin, url: str, server_threads=()):
        self.server, self.twin, self.url = server, twin, url
        self.server_threads = list(server_threads)
        self.thread_policy: HelperPolicy | None = None
        model = gen3()
        self.drawing = ArmDrawing(model)
        self.q_lower, self.q_upper = np.asarray(model.q_lower, dtype=float), np.asarray(model.q_upper, dtype=float)
        self.sent = Sent()
        self.gains_path = twin.settings.gains_path
        self._upload_dir = tempfile.TemporaryDirectory(prefix="gen3jax-view-")
        self._gripping = False
        self._gain_sliders: dict = {}
        self._build_scene()
        self._build_gui()
        self.error_field = self.t_message
        self.updater = Updater(self.draw, "gen3jax-view-page", on_error=self.page_error)

    # --- the scene and the controls -------------------------------------------------------------------
    def _build_scene(self) -> None:
        scene = self.server.scene
        configure_scene(self.server)
        self.arm_nodes = ArmNodes(self.drawing, add_arm(scene, self.drawing, "/arm", LINK_COLOR))
        self.tool_marker = scene.add_icosphere("/tool", radius=0.012, color=(40, 120, 230), subdivisions=2,
                                               cast_shadow=False, receive_shadow=False)
        self.hand_marker = scene.add_icosphere("/hand", radius=0.015, color=HAND_COLOR, subdivisions=2,
                                               cast_shadow=False, receive_shadow=False)
        self.force_arrow = scene.add_line_segments("/hand_force", np.zeros((1, 2, 3)), (220, 40, 40),
                                                   thickness=0.008)
        self.handle = scene.add_transform_controls("/handle", scale=HANDLE_SCALE_M, disable_rotations=True,
                                                   translation_limits=((-1.2, 1.2), (-1.2, 1.2), (-0.1, 1.4)),
                                                   depth_test=False)
        self.handle.on_drag_start(lambda _event: self._grip(True))
        self.handle.on_update(lambda event: self._hand_moved(np.asarray(event.target.position, dtype=float)))

    def _build_gui(self) -> None:
        gui, s = self.server.gui, self.twin.settings
        gui.add_markdown("**gen3jax twin**: drag the orange handle; the virtual hand pulls the tool toward it.")
        live = gui.add_folder("Live")
        with live:
            self.t_force = gui.add_text("hand force [N]", "0.0", disabled=True)
            self.t_tool = gui.add_text("tool [m]", "", disabled=True)
            self.t_hand = gui.add_text("hand [m]", "", disabled=True)
            self.t_state = gui.add_text("state", "building", disabled=True)
            self.t_guard = gui.add_text("guard level", "", disabled=True)
            self.t_cycle = gui.add_text("cycle [us]", "", disabled=True)
            self.t_fps = gui.add_text("page [fps]", "", disabled=True)
            self.t_stop = gui.add_text("stop reason", "", disabled=True)
            self.joint_bars = JointBars(gui, self.q_lower, self.q_upper)
            gui.add_markdown("joints 1-7 above: position within its limits (0-100 %; a continuous joint: angle)")
        with gui.add_folder("Hand"):
            self.c_stiffness = gui.add_slider("stiffness [N/m]", STIFFNESS_RANGE[0], STIFFNESS_RANGE[1], 50.0,
                                              s.hand_stiffness)
            self.c_stiffness.on_update(lambda _e: self._stiffness())
            self.c_grip = gui.add_checkbox("gripping", False)
            self.c_grip.on_update(lambda _e: self._grip(bool(self.c_grip.value)))
        with gui.add_folder("Controller"):
            self.c_law = gui.add_dropdown("law", tuple(LAWS), initial_value=s.law)
            self.c_law.on_update(lambda _e: self._law_changed())
            self.c_rate = gui.add_dropdown("rate [Hz]", tuple(f"{r:g}" for r in RATES_HZ),
                                           initial_value=f"{s.rate_hz:g}")
            # a gains file comes from the browser (an upload), never from a path of the server: the page may be
            # served to a lab network (--host 0.0.0.0); the command line's --gains is the operator's
            self.c_gains_file = gui.add_text("gains file", s.gains_path or "(defaults)", disabled=True)
            self.c_gains_upload = gui.add_upload_button("upload a gains file (JSON)", mime_type="application/json")
            self.c_gains_upload.on_upload(lambda _e: self._gains_uploaded())
            self.b_gains_default = gui.add_button("default gains")
            self.b_gains_default.on_click(lambda _e: self._gains_cleared())
            self.gains_folder = gui.add_folder("gains (times the default)")
            self._make_gain_sliders(s.law)
        with gui.add_folder("Arm"):
            self.c_tool = gui.add_slider("tool mass [kg]", TOOL_MASS_RANGE_KG[0], TOOL_MASS_RANGE_KG[1], 0.05,
                                         s.tool_mass_kg)
            self.c_declared = gui.add_checkbox("tool declared", s.tool_declared)
            self.c_noise = gui.add_slider("sensor noise [N m]", NOISE_RANGE_NM[0], NOISE_RANGE_NM[1], 0.05,
                                          s.sensor_noise_nm)
            self.c_fault = gui.add_dropdown("sensor fault", tuple(FAULTS), initial_value=s.fault)
        with gui.add_folder("Teach, replay, track"):
            gui.add_markdown("**record** a motion you drag, then **replay** it; **track** a task. Replay and "
                             "track yield to the hand (drag the handle to push), hold, and return.")
            self.b_record = gui.add_button("record")
            self.b_record.on_click(lambda _e: self._twin_call(self.twin.start_recording, "recording: drag the arm"))
            self.b_record_stop = gui.add_button("stop recording")
            self.b_record_stop.on_click(lambda _e: self._twin_call(self.twin.stop_recording, "saving the recording"))
            self.b_replay = gui.add_button("replay the recording")
            self.b_replay.on_click(lambda _e: self._twin_call(lambda: self.twin.start_session("replay"),
                                                              "replay: approaching its first point"))
            self.b_track = gui.add_button("track the task")
            self.b_track.on_click(lambda _e: self._twin_call(lambda: self.twin.start_session("track"),
                                                             "track: approaching the task's start"))
            self.b_drag = gui.add_button("drag (end the task)")
            self.b_drag.on_click(lambda _e: self._twin_call(lambda: self.twin.start_session("drag"), "dragged"))
        self.b_apply = gui.add_button("apply")
        self.b_apply.on_click(lambda _e: self._apply(reset=False))
        self.b_reset = gui.add_button("reset")
        self.b_reset.on_click(lambda _e: self._apply(reset=True))
        self.b_stop = gui.add_button("stop", color="red")
        self.b_stop.on_click(lambda _e: self.twin.stop())
        self.b_resume = gui.add_button("resume")
        self.b_resume.on_click(lambda _e: self.twin.resume())
        self.t_message = gui.add_text("message", "", disabled=True)

    def _make_gain_sliders(self, law: str) -> None:
        for slider in self._gain_sliders.values():
            slider.remove()
        self._gain_sliders = {}
        with self.gains_folder:
            for field, (lo, hi) in tunable_fields(law).items():
                self._gain_sliders[field] = self.server.gui.add_slider(field, round(lo, 2), round(hi, 2), 0.05,
                                                                       min(max(1.0, lo), hi))

    # --- the controls' callbacks (viser's threads) -----------------------------------------------------
    def _hand_moved(self, W_p_H) -> None:
        if not self._gripping:
            self._grip(True)
        self._send_hand(W_p_H)

    def _send_hand(self, W_p_H) -> None:
        try:
            self.twin.set_hand(W_p_H, self._gripping)
        except ValueError as err:
            self.t_message.value = str(err)

    def _grip(self, on: bool) -> None:
        self._gripping = on
        if self.c_grip.value != on:
            self.c_grip.value = on
        self._send_hand(np.asarray(self.handle.position if on else self.twin.snapshot().W_p_T, dtype=float))

    def _stiffness(self) -> None:
        self.twin.settings = dataclasses.replace(self.twin.settings, hand_stiffness=float(self.c_stiffness.value))
        self._send_hand(np.asarray(self.handle.position, dtype=float) if self._gripping
                        else self.twin.snapshot().W_p_T)

    def _twin_call(self, call, note: str) -> None:
        try:
            call()
            self.t_message.value = note
        except TwinError as err:
            self.t_message.value = str(err)

    def _gains_uploaded(self) -> None:
        upload = self.c_gains_upload.value
        try:
            self.gains_path = str(save_gains_upload(self._upload_dir.name, upload.name, upload.content,
                                                    self.c_law.value, float(self.c_rate.value)))
        except TwinError as err:
            self.t_message.value = str(err)
            return
        self.c_gains_file.value = upload.name
        self.t_message.value = f"gains file {upload.name}: read; apply to run with it"

    def _gains_cleared(self) -> None:
        self.gains_path = None
        self.c_gains_file.value = "(defaults)"
        self.t_message.value = "default gains: apply to run with them"

    def _law_changed(self) -> None:
        self._make_gain_sliders(self.c_law.value)

    def _apply(self, reset: bool) -> None:
        s = self.twin.settings
        factors = tuple((f, float(sl.value)) for f, sl in self._gain_sliders.items() if float(sl.value) != 1.0)
        new = dataclasses.replace(
            s, law=self.c_law.value, rate_hz=float(self.c_rate.value), factors=factors,
            gains_path=self.gains_path, tool_mass_kg=float(self.c_tool.value),
            tool_declared=bool(self.c_declared.value), sensor_noise_nm=float(self.c_noise.value),
            fault=self.c_fault.value, hand_stiffness=float(self.c_stiffness.value))
        try:
            self.twin.configure(new, reset=reset)
            self.t_message.value = "reset: a new arm at home" if reset else "applied"
        except ValueError as err:
            self.t_message.value = str(err)
        if reset:
            self._grip(False)

    # --- the updater thread ----------------------------------------------------------------------------
    def start(self) -> Page:
        """The twin's loop thread, then the updater; with a real-time loop (``realtime_priority``) the updater and
        the server's threads run one priority below it (:class:`gen3jax.runtime.realtime.HelperPolicy`: they hold
        the interpreter the loop needs, and must not lose their CPU to the browser meanwhile)."""
        self.twin.start()
        self.updater.start()
        priority = self.twin.settings.realtime_priority
        if priority is not None:
            threads = [*self.server_threads, self.updater.thread]
            self.thread_policy = HelperPolicy([t.native_id for t in threads if t.native_id is not None],
                                              max(1, priority - 1)).__enter__()
            if self.thread_policy.note:
                self.twin.notify(self.thread_policy.note)
        return self

    def draw(self, gui: bool = True) -> None:
        """One page update from the twin's snapshot: the scene where it moved, the text and bars too if ``gui``."""
        snap = self.twin.snapshot()
        sent = self.sent
        hand = snap.W_p_H if self._gripping else snap.W_p_T
        force = np.nan_to_num(snap.W_F_H)
        with self.server.atomic():
            self.arm_nodes.show(snap.q)
            if sent.moved("tool", snap.W_p_T, 1e-4):
                self.tool_marker.position = snap.W_p_T
                if not self._gripping:
                    self.handle.position = snap.W_p_T
            if sent.moved("hand", hand, 1e-4):
                self.hand_marker.position = hand
            arrow = np.stack([snap.W_p_T, snap.W_p_T + FORCE_SCALE_M_PER_N * force])[None]
            if sent.moved("arrow", arrow, 1e-4):
                self.force_arrow.points = arrow
            if gui:
                self._draw_gui(snap, hand, force)

    def _draw_gui(self, snap, hand, force) -> None:
        text = self.sent.text
        self.joint_bars.show(snap.q)
        if np.all(np.isfinite(snap.W_p_T)):
            text(self.t_tool, " ".join(f"{v:+.4f}" for v in snap.W_p_T))
            text(self.t_hand, " ".join(f"{v:+.4f}" for v in hand))
        text(self.t_force, f"{float(np.linalg.norm(force)):.2f}  ({' '.join(f'{v:+.1f}' for v in force)})")
        zeroing = "guiding" if snap.guiding else "zeroing (keep still)"
        fault = f", sensor fault {snap.sensor_fault}" if snap.sensor_fault else ""
        doing = f"{snap.session}, recording" if snap.recording else snap.session
        text(self.t_state, f"{snap.phase}, {doing}, {zeroing}{fault}, t = {snap.t_s:.1f} s")
        text(self.t_guard, "n/a" if not math.isfinite(snap.guard_level) else f"{snap.guard_level:.2f}x damping")
        text(self.t_cycle, f"step {snap.step_us:.0f}, longest gap {snap.cycle_max_us:.0f}; last run overruns "
                           f"{snap.overrun_pct:.2f} %")
        text(self.t_fps, f"{self.fps:.1f}")
        text(self.t_stop, snap.stop_reason or "")
        if snap.message:
            text(self.t_message, snap.message)

    def close(self) -> None:
        """The page's threads back to their policy, then stop the arm (the loop's stop), the updater and the
        server."""
        if self.thread_policy is not None:
            self.thread_policy.__exit__()
        self.twin.close()
        self.updater.close()
        with contextlib.redirect_stdout(io.StringIO()):  # viser's "Server stopped" line
            self.server.stop()
        self._upload_dir.cleanup()


def save_gains_upload(folder, name: str, content: bytes, law: str, rate_hz: float) -> pathlib.Path:
    """A gains file uploaded from the browser, checked and kept in ``folder`` (the page's own temporary folder,
    under a fixed name: the uploaded name is shown, never used as a path); returns its path.

    ``content``: the file's bytes (at most :data:`GAINS_UPLOAD_MAX_BYTES`); it must hold gains of ``law`` for the
    control rate ``rate_hz`` [Hz] (:func:`gen3jax.sessions.drag.drag_gains`, the strict JSON reader).

    Raises:
      TwinError: one line naming the uploaded file (empty, too large, not JSON, not gains of the law, other rates).
    """
    from gen3jax.files import write_atomic
    from gen3jax.sessions.drag import drag_gains

    shown = repr(name) if name else "(no name)"
    if not content:
        raise TwinError(f"gains file {shown}: empty")
    if len(content) > GAINS_UPLOAD_MAX_BYTES:
        raise TwinError(f"gains file {shown}: {len(content)} bytes, more than {GAINS_UPLOAD_MAX_BYTES} for gains")
    path = pathlib.Path(folder) / "uploaded-gains.json"
    candidate = pathlib.Path(folder) / "candidate-gains.json"
    write_atomic(candidate, lambda f: f.write(content))
    try:
        drag_gains(gen3(), law, candidate, 1.0 / rate_hz)
    except (OSError, ValueError) as err:
        candidate.unlink(missing_ok=True)
        line = str(err).replace(str(candidate), shown).splitlines()[0]
        raise TwinError(f"gains file {shown}: {line}" if shown not in line else line) from None
    candidate.replace(path)
    return path


def serve(settings: TwinSettings = TwinSettings(), *, host: str = "127.0.0.1", port: int = 8080,  # noqa: B008
          notify=None, pixel_ratio: float = PIXEL_RATIO) -> Page:
    """Start the page on ``host:port`` and the twin behind it; returns the running :class:`Page` (its ``url``,
    which asks the browser to draw at ``pixel_ratio``: :func:`gen3jax.view.live.page_url`).

    Raises:
      TwinError: a setting out of range; ValueError: ``pixel_ratio`` out of range; OSError: the port cannot be bound.
    """
    page_url(host, port, pixel_ratio)  # a bad ratio fails before anything starts
    before = set(threading.enumerate())
    with contextlib.redirect_stdout(io.StringIO()):  # viser prints its own banner: the command prints one line
        server = viser.ViserServer(host=host, port=port, verbose=False)
    server_threads = [t for t in threading.enumerate() if t not in before]  # its event loop's
    twin = Twin(settings, notify=notify)
    return Page(server, twin, page_url(host, server.get_port(), pixel_ratio), server_threads).start()


def run_page(settings: TwinSettings = TwinSettings(), *, host: str = "127.0.0.1", port: int = 8080,  # noqa: B008
             ready=None, notify=None, replay=None, pixel_ratio: float = PIXEL_RATIO) -> dict:
    """Serve the page until a stop signal (Ctrl-C, SIGTERM, ...: the loop stops the arm, then the page closes).

    ``replay``: a run log (``.npz``) to play instead of the live twin (:mod:`gen3jax.view.replay`; no arm runs).
    ``pixel_ratio``: the drawn pixels per CSS pixel the page's address asks for (:func:`gen3jax.view.live.page_url`).

    ``ready(url)`` is called once the page is served (the command prints its one line there); ``notify(line)``
    gets the twin's stops and errors. Returns what ran: ``{"url", "runs": [{"law", "rate_hz", "cycles",
    "overrun_pct", "p99_us"}...], "page_fps", "signal"}``.

    Raises:
      TwinError: a setting out of range; ValueError: ``pixel_ratio`` out of range; OSError: the port cannot be
        bound.
    """
    from gen3jax.runtime.realtime import install_stop_handlers, restore_handlers

    received: list[str] = []
    done = threading.Event()

    def on_signal(number, frame):
        import signal

        received.append(signal.Signals(number).name)
        done.set()

    old = install_stop_handlers(on_signal)
    switch = sys.getswitchinterval()
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    try:
        if replay is not None:
            from gen3jax.view.replay import serve_replay

            page = serve_replay(replay, host=host, port=port, pixel_ratio=pixel_ratio)
        else:
            page = serve(settings, host=host, port=port, notify=notify, pixel_ratio=pixel_ratio)
        try:
            if ready is not None:
                ready(page.url)
            done.wait()
        finally:
            page.close()
    finally:
        sys.setswitchinterval(switch)
        restore_handlers(old)
    results = page.twin.results if isinstance(page, Page) else []
    runs = [{"law": s.law, "rate_hz": s.rate_hz, "cycles": st.n_cycles, "overrun_pct": st.overrun_pct,
             "p99_us": st.p99_us} for s, st in results]
    return {"url": page.url, "runs": runs, "signal": received[0] if received else None}
