"""The browser twin (gen3jax.view, ``gen3jax view``): the live hand of the SimArm, the twin's settings, the arm's
drawing, the command without viser, and (slow tier) a real browser dragging the handle with the mouse.

The browser test drives Debian's chromium through Playwright (never ``playwright install``: no network). The drag
is a real mouse drag on the handle's y arrow, aimed by projecting the arrow through the page's fixed initial
camera (:data:`gen3jax.view.scene.CAMERA_POSITION_M`, ``CAMERA_LOOK_AT_M``, ``CAMERA_FOV_RAD``): the three.js
gizmo turns the pointer ray into a displacement along the axis, so the drag's length in the world is the
projected one. What the page shows is read in the page itself (a requestAnimationFrame recorder of the live
fields), so the figures do not depend on how slowly Playwright's round trips come back on a loaded machine.
"""

from __future__ import annotations

import math
import os
import pathlib
import queue
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np
import pytest

from gen3jax import kinematics
from gen3jax.model import gen3
from gen3jax.robot.sim_arm import HandTargetError, SimArm
from gen3jax.view.live import PIXEL_RATIO, page_url
from gen3jax.view.scene import ArmDrawing, capsule_mesh
from gen3jax.view.twin import TwinError, TwinSettings, check_settings, tunable_fields

ROOT = pathlib.Path(__file__).resolve().parents[1]
CHROMIUM = shutil.which("chromium") or ("/usr/bin/chromium" if os.path.exists("/usr/bin/chromium") else None)
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]


# --- the live hand of the SimArm --------------------------------------------------------------------------------
def test_set_hand_target_blends_to_the_target_and_pulls_as_a_spring_damper():
    arm = SimArm(hand="none", seed=3)
    model = arm.model
    W_p_T0 = arm.tool_position()
    W_d = np.array([0.0, 0.08, -0.02])
    k, blend_s = 1500.0, 0.05
    arm.set_hand_target(W_p_T0 + W_d, True, stiffness=k, blend_s=blend_s)
    for _ in range(25):  # half the blend: the minimum-jerk blend is exactly half way at s = 1/2
        arm.step()
    np.testing.assert_allclose(arm.hand_target(), W_p_T0 + 0.5 * W_d, atol=1e-9,
                               err_msg="hand point half way through the blend")
    for _ in range(75):
        arm.step()
    np.testing.assert_allclose(arm.hand_target(), W_p_T0 + W_d, atol=1e-12, err_msg="hand point after the blend")
    assert arm.hand_attached, "the live hand grips"
    # the force, recomputed from the spring-damper law: K (p_H - p_T) + D (0 - J_T qd), the hand at rest
    q, qd = arm.true_state()
    W_v_T = np.asarray(kinematics.tool_jacobian(model, q))[:3] @ qd
    expected = k * (arm.hand_target() - arm.tool_position()) - float(arm.hand_params.damping) * W_v_T
    # the plant computes it at the same sample in float64: agreement to rounding of ~100 N terms
    np.testing.assert_allclose(arm.hand_force, expected, atol=1e-6, err_msg="hand force of the live hand")
    assert np.linalg.norm(arm.hand_force) > 10.0, "the hand pulls (tens of newtons at 8 cm)"


def _hand_motion(rec):
    """Per-period hand-point speed [m/s] (n-1,) and acceleration [m/s^2] (n-2,) of a trace, by differences."""
    v = np.diff(rec.W_p_H, axis=0) / 1e-3
    return np.linalg.norm(v, axis=1), np.linalg.norm(np.diff(v, axis=0), axis=1) / 1e-3


def test_a_late_caller_cannot_step_the_live_hand():
    """The flake's cause: the hand's move was built from the time and hand point read when the page's thread
    called, and took effect when that thread got the interpreter back, tens of periods later in simulated time
    (the 1 kHz loop at SCHED_FIFO ran on): the hand jumped to where the move would be by then (10 mm in one
    period, 31 N, a "torque sensor fault"). Now the stepping thread starts each move when it takes it. A thread
    posts a 10 cm mouse drag (1 cm events) while this one steps the arm as fast as it can, the interpreter
    switching threads every 0.1 ms: the hand stays within its speed and acceleration bounds, whatever the
    interleaving."""
    from gen3jax.view.twin import HAND_ACCEL_M_S2, HAND_SPEED_M_S

    arm = SimArm(hand="none", seed=5, trace=True)
    W_p_T0 = arm.tool_position()
    kwargs = dict(stiffness=1000.0, blend_s=0.02, max_speed_m_s=HAND_SPEED_M_S, max_accel_m_s2=HAND_ACCEL_M_S2)
    arm.set_hand_target(W_p_T0, True, **kwargs)
    done = threading.Event()

    def mouse():
        rng = np.random.default_rng(0)
        for k in range(1, 11):
            time.sleep(float(rng.uniform(0.0, 0.004)))
            arm.set_hand_target(W_p_T0 + [0.0, 0.01 * k, 0.0], True, **kwargs)
            sum(i * i for i in range(int(rng.integers(1000, 20000))))  # the page's own Python work
        done.set()

    switch = sys.getswitchinterval()
    sys.setswitchinterval(1e-4)
    try:
        poster = threading.Thread(target=mouse)
        poster.start()
        while not done.is_set():
            arm.step()
        poster.join()
    finally:
        sys.setswitchinterval(switch)
    for _ in range(1500):  # the rest of the moves (at most ~0.6 s for 10 cm at 0.5 m/s) and a hold
        arm.step()
    speed, accel = _hand_motion(arm.trace())
    # a minimum-jerk move peaks at the bound exactly when the speed bound sets its length: 1e-9 is rounding
    assert speed.max() <= HAND_SPEED_M_S * (1 + 1e-9), f"hand speed {speed.max():.3f} m/s in one period"
    # second differences of a quintic sampled at 1 ms: within 0.2 % of its peak acceleration
    assert accel.max() <= HAND_ACCEL_M_S2 * 1.002, f"hand acceleration {accel.max():.1f} m/s^2"
    np.testing.assert_allclose(arm.hand_target(), W_p_T0 + [0.0, 0.1, 0.0], atol=1e-12,
                               err_msg="the hand ends at the last target")


def test_live_hand_moves_start_and_end_at_rest_and_a_new_stiffness_keeps_the_force():
    arm = SimArm(hand="none", seed=4)
    W_p_T0 = arm.tool_position()
    arm.set_hand_target(W_p_T0 + [0.0, 0.02, 0.0], True, stiffness=1000.0, blend_s=0.1)
    arm.step()
    # the grip takes hold at the tool: the spring starts at zero (only the damper, the arm at rest: ~0)
    assert np.linalg.norm(arm.hand_force) < 0.5, arm.hand_force
    for _ in range(49):
        arm.step()
    arm.set_hand_target(W_p_T0 + [0.0, 0.04, 0.0], True, blend_s=0.1)  # mid-move: taken when the move ends
    for _ in range(50):
        arm.step()
    np.testing.assert_allclose(arm.hand_target(), W_p_T0 + [0.0, 0.02, 0.0], atol=1e-12,
                               err_msg="the first move ends where it was going, at its own time")
    for _ in range(120):
        arm.step()
    np.testing.assert_allclose(arm.hand_target(), W_p_T0 + [0.0, 0.04, 0.0], atol=1e-12,
                               err_msg="then the second target")
    F0 = arm.hand_force
    arm.set_hand_target(W_p_T0 + [0.0, 0.04, 0.0], True, stiffness=4000.0)
    arm.step()
    # four times the spring at a point 4x nearer the tool: the same force, up to one period of the arm's motion
    # under a ~40 N pull (the tool moves < 0.05 mm in 1 ms here: 4000 N/m x 0.05 mm = 0.2 N)
    assert np.linalg.norm(arm.hand_force - F0) < 0.5, (F0, arm.hand_force)
    assert np.linalg.norm(F0) > 5.0, "the spring pulls before the change"


def test_set_hand_target_refuses_bad_input_and_keeps_the_hand():
    arm = SimArm(hand="none")
    before = arm.hand_params
    for target, kwargs, words in (([np.nan, 0.0, 0.0], {}, "finite 3-vector"), ([0.1, 0.2], {}, "finite 3-vector"),
                                  ([0.4, 0.0, 0.4], {"stiffness": 10.0}, "stiffness"),
                                  ([0.4, 0.0, 0.4], {"blend_s": 0.0}, "blend_s")):
        with pytest.raises(HandTargetError, match=words):
            arm.set_hand_target(target, True, **kwargs)
        assert arm.hand_params is before, f"a refused target ({words}) leaves the hand as it was"


def _wait(condition, timeout_s: float, what: str, twin=None) -> None:
    """Poll ``condition`` until it holds; fails at ``timeout_s``, or at once when ``twin``'s loop thread has stopped
    on its own (an error or a stop that holds: it would wait for the page), with the twin's own words."""
    end = time.perf_counter() + timeout_s
    while not condition():
        said = "" if twin is None else (f" (twin: phase {twin.phase}, stop {twin.stop_reason!r}, "
                                        f"message {twin.message!r}, loop thread alive {twin._thread.is_alive()})")
        assert time.perf_counter() < end, f"no {what} within {timeout_s:g} s{said}"
        assert twin is None or not (twin.phase == "error" or not twin._resume.is_set()), f"no {what}{said}"
        time.sleep(0.02)


def test_twin_stop_is_the_loops_stop_and_holds():
    from gen3jax.view.twin import Twin

    twin = Twin(TwinSettings(seed=1)).start()
    try:
        _wait(lambda: twin.snapshot().guiding, 120.0, "guiding (zeroing done)")
        snap = twin.snapshot()
        twin.set_hand(snap.W_p_T + [0.0, 0.02, 0.0], True)
        _wait(lambda: twin.snapshot().W_p_T[1] > snap.W_p_T[1] + 0.005, 30.0, "motion toward the hand")
        twin.stop()
        _wait(lambda: twin.phase == "stopped", 10.0, "stop")
        assert twin.stop_reason == "stopped from the page", twin.stop_reason
        np.testing.assert_array_equal(twin.arm.held_command, np.zeros(7), err_msg="the loop's stop: zero speed")
        t_stop = twin.snapshot().t_s
        time.sleep(0.3)
        assert twin.snapshot().t_s == t_stop, "no cycle runs after the stop until resume"
        assert twin.results and twin.results[-1][1].n_cycles > 100, "the run's stats are kept"
    finally:
        twin.close()
    assert not twin._thread.is_alive(), "close() ends the loop thread"


def test_requests_while_a_run_starts_up_are_taken_as_after_a_run(monkeypatch):
    """A request that comes while a run starts up (the loop's warm-up, before the arm opens: ``RunInterrupted``)
    is taken as one after a run: new settings start the next run, a stop from the page holds until resume. (New
    settings in that window once left the twin in "error", waiting for a resume nobody gave: replay, track or an
    apply clicked just after a recording froze the page.) Each warm-up here waits for the test's word."""
    import dataclasses

    from gen3jax.runtime import loop as loop_module
    from gen3jax.view.twin import Twin

    starting, gate, warm_up = threading.Event(), threading.Semaphore(0), loop_module.warm_up

    def gated_warm_up(*args, **kwargs):
        starting.set()
        assert gate.acquire(timeout=120.0), "the test let the warm-up go on"
        return warm_up(*args, **kwargs)

    monkeypatch.setattr(loop_module, "warm_up", gated_warm_up)
    twin = Twin(TwinSettings(seed=3)).start()
    try:
        _wait(starting.is_set, 120.0, "the first run's start-up")
        starting.clear()
        twin.configure(dataclasses.replace(twin.settings, hand_stiffness=800.0))
        gate.release()  # the warm-up ends after the request: the run is interrupted before the arm opened
        _wait(starting.is_set, 60.0, "the next run's start-up, with the new settings", twin)
        assert twin.settings.hand_stiffness == 800.0 and twin.phase != "error", (twin.phase, twin.message)
        starting.clear()
        twin.stop()
        gate.release()
        _wait(lambda: twin.phase == "stopped", 60.0, "the stop")
        assert twin.stop_reason == "stopped from the page", twin.stop_reason
        time.sleep(0.3)
        assert not starting.is_set(), "a stop holds: no run starts until resume"
        twin.resume()
        _wait(starting.is_set, 60.0, "the run after resume")
        gate.release()
        _wait(lambda: twin.snapshot().guiding, 120.0, "guiding after resume", twin)
    finally:
        for _ in range(3):
            gate.release()
        twin.close()
    assert not twin._thread.is_alive(), "close() ends the loop thread"


def test_the_pages_threads_run_one_priority_below_a_realtime_loop(monkeypatch):
    """With a real-time loop (SCHED_FIFO, the twin's realtime_priority), the page's updater and the server's event
    loop thread run one priority below it while the page serves (they hold the interpreter the loop waits for),
    and are put back when it closes. The kernel calls are a spy's (no real-time policy in the suite)."""
    pytest.importorskip("viser", reason="viser not installed (pip install 'gen3jax[view]')")
    from gen3jax.view.page import serve

    policy = {}
    monkeypatch.setattr(os, "sched_getscheduler", lambda tid: policy.get(tid, (os.SCHED_OTHER, 0))[0])
    monkeypatch.setattr(os, "sched_getparam", lambda tid: os.sched_param(policy.get(tid, (os.SCHED_OTHER, 0))[1]))
    monkeypatch.setattr(os, "sched_setscheduler", lambda tid, p, param: policy.__setitem__(
        tid or threading.get_native_id(), (p & ~getattr(os, "SCHED_RESET_ON_FORK", 0), param.sched_priority)))
    page = serve(TwinSettings(seed=4, realtime_priority=10), port=_free_port())
    try:
        helpers = [t.native_id for t in (*page.server_threads, page.updater.thread)]
        assert len(helpers) >= 2 and page.thread_policy.applied == f"SCHED_FIFO 9 ({len(helpers)} threads)"
        assert all(policy[tid] == (os.SCHED_FIFO, 9) for tid in helpers), policy
    finally:
        page.close()
    assert all(policy[tid] == (os.SCHED_OTHER, 0) for tid in helpers), "put back at close"


@pytest.mark.slow
def test_twin_records_a_dragged_motion_replays_it_and_tracks_the_task(tmp_path, monkeypatch):
    """The page's teach, replay and track (the library's save_recording and interrupt machine on the twin's arm):
    a recording of a 6 cm drag is saved and replayed (the arm goes back along it), track moves the arm and ends
    in drag again. Slow: it compiles the interrupt machine."""
    from gen3jax.control.teach import load_teach
    from gen3jax.view import twin as twin_module
    from gen3jax.view.twin import Twin

    monkeypatch.setattr(twin_module, "TEACH_FILE", str(tmp_path / "teach.npz"))
    monkeypatch.setattr(twin_module, "SESSION_TAIL_S", 1.0)
    twin = Twin(TwinSettings(seed=2)).start()
    try:
        _wait(lambda: twin.snapshot().guiding, 120.0, "guiding (zeroing done)", twin)
        before = twin._probe
        twin.start_recording()
        # the recording is a new run of the loop: it zeroes again first
        _wait(lambda: twin._probe is not before and twin.snapshot().recording and twin.snapshot().guiding, 60.0,
              "the recording run, guiding", twin)
        W_p_T0 = twin.snapshot().W_p_T
        twin.set_hand(W_p_T0 + [0.0, 0.06, 0.0], True)
        _wait(lambda: twin.snapshot().W_p_T[1] > W_p_T0[1] + 0.05, 30.0, "the drag", twin)
        twin.set_hand(twin.snapshot().W_p_T, False)  # let go
        time.sleep(0.5)
        twin.stop_recording()
        _wait(lambda: not twin.snapshot().recording and twin.settings.replay_path is not None, 60.0, "the save", twin)
        assert twin.snapshot().message.startswith("recorded"), twin.snapshot().message
        traj, _, _ = load_teach(twin.settings.replay_path, gen3())
        end = twin.snapshot().W_p_T
        twin.start_session("replay")
        # the first session of the interrupt machine compiles it under XLA: minutes on a loaded 2-core machine
        # (over 300 s in a fresh-clone CI beside two benchmarks); a liveness bound, not a timing
        _wait(lambda: twin.snapshot().session.startswith("replay:"), 1200.0, "the replay's first cycles", twin)
        # the replay approaches its first point (where the drag began, 6 cm back along -y), then replays the drag
        _wait(lambda: twin.snapshot().W_p_T[1] < end[1] - 0.04, 60.0, "the approach back to the recording's start",
              twin)
        _wait(lambda: twin.snapshot().session == "drag" and twin.snapshot().phase == "running", 60.0,
              "the replay's end, then drag again", twin)
        assert abs(twin.snapshot().W_p_T[1] - end[1]) < 0.01, "the replay ends where the recording ended (1 cm)"
        twin.start_session("track")
        _wait(lambda: twin.snapshot().session.startswith("track:"), 1200.0, "the track's first cycles", twin)
        q0 = twin.snapshot().q
        _wait(lambda: np.max(np.abs(twin.snapshot().q - q0)) > 0.1, 60.0, "the task moving the arm")
        stats = [st for s, st in twin.results if s.session != "drag"]
        assert all(st.n_cycles > 0 for st in stats), "the sessions ran in the loop"
    finally:
        twin.close()


# --- the twin's settings and the drawing -------------------------------------------------------------------------
@pytest.mark.parametrize("change, words", [
    ({"law": "pid"}, "law: must be one of"), ({"rate_hz": 500.0}, "rate: must be one of"),
    ({"hand_stiffness": 6000.0}, "hand stiffness: must be in"), ({"tool_mass_kg": -0.1}, "tool mass"),
    ({"sensor_noise_nm": math.nan}, "sensor noise"), ({"fault": "gremlins"}, "fault: must be one of"),
    ({"factors": (("mass", 10.0),)}, "gain mass: factor must be in"),
    ({"law": "paper", "factors": (("mass", 1.0),)}, "the paper law tunes nothing"),
])
def test_twin_settings_out_of_range_are_one_line_errors(change, words):
    with pytest.raises(TwinError, match=words) as err:
        check_settings(TwinSettings(**change))
    assert "\n" not in str(err.value)


def test_gain_factors_stay_within_the_laws_bounds():
    from gen3jax.control.laws import get_law

    for law in ("cartesian", "admittance"):
        rec = get_law(law)
        gains = rec.default_gains(gen3(), 1e-3)
        fields = tunable_fields(law)
        assert fields, f"{law}: some tunable fields"
        for field, (lo, hi) in fields.items():
            v = np.abs(np.asarray(getattr(gains, field), dtype=float))
            bound = rec.bounds[field]
            assert bound.lo <= lo * v.min() and hi * v.max() <= bound.hi + 1e-9, f"{law}.{field} within {bound}"
            rec.validate(gains._replace(**{field: np.asarray(getattr(gains, field)) * hi}))  # raises if not


def test_capsule_mesh_is_closed_and_the_drawing_matches_mujoco():
    r, h = 0.04, 0.1
    v, f = capsule_mesh(r, h)
    assert np.all(np.hypot(v[:, 0], v[:, 1]) <= r + 1e-6) and np.isclose(np.abs(v[:, 2]).max(), h + r)
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    # a closed surface: every edge has two triangles
    assert np.all(counts == 2), "every edge of the capsule is shared by two triangles"
    drawing = ArmDrawing(gen3())
    q = np.random.default_rng(0).uniform(-1.0, 1.0, 7)
    np.testing.assert_allclose(drawing.tool_position(q), np.asarray(kinematics.tool_pose(gen3(), q)[1]), atol=1e-9,
                               err_msg="the drawn tool where the model's kinematics puts it")


def test_the_pages_gains_file_is_an_upload_checked_in_one_line(tmp_path):
    """The page never reads a path of the server: a gains file comes as the browser's bytes, kept under a fixed name
    in the page's folder and read by the strict gains reader; a bad one is one line naming the uploaded file."""
    pytest.importorskip("viser", reason="viser not installed (pip install 'gen3jax[view]')")
    from gen3jax.control.gains import save_gains
    from gen3jax.control.laws import get_law
    from gen3jax.view.page import GAINS_UPLOAD_MAX_BYTES, save_gains_upload

    good = get_law("cartesian").default_gains(gen3(), 1e-3)
    save_gains(tmp_path / "mine.json", good._replace(mass=np.asarray(good.mass) * 1.5))
    content = (tmp_path / "mine.json").read_bytes()
    folder = tmp_path / "page"
    path = save_gains_upload(folder, "../../etc/mine.json", content, "cartesian", 1000.0)
    assert path == folder / "uploaded-gains.json", "a fixed name in the page's folder, never the uploaded one"
    from gen3jax.sessions.drag import drag_gains

    np.testing.assert_allclose(np.asarray(drag_gains(gen3(), "cartesian", path, 1e-3).mass),
                               1.5 * np.asarray(good.mass), err_msg="the uploaded gains are read back")
    admittance = get_law("admittance").default_gains(gen3(), 1e-3)
    save_gains(tmp_path / "joint.json", admittance)
    for content, words in ((b"", "empty"), (b"{" * 10, "mine.json"), (b"{\"a\": NaN}", "mine.json"),
                           (b" " * (GAINS_UPLOAD_MAX_BYTES + 1), "more than"),
                           ((tmp_path / "joint.json").read_bytes(), "not gains for --mode cartesian")):
        with pytest.raises(TwinError, match=words) as err:
            save_gains_upload(folder, "mine.json", content, "cartesian", 1000.0)
        assert "\n" not in str(err.value) and "candidate" not in str(err.value), str(err.value)
    np.testing.assert_allclose(np.asarray(drag_gains(gen3(), "cartesian", path, 1e-3).mass),
                               1.5 * np.asarray(good.mass), err_msg="a refused upload leaves the last good one")


def test_view_without_viser_says_how_to_install(monkeypatch, capsys):
    from gen3jax.cli import main

    monkeypatch.setitem(sys.modules, "viser", None)  # import viser raises ImportError
    assert main(["view", "--port", "8999"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ['gen3jax view: the browser view needs viser: pip install "gen3jax[view]"'], err


def test_the_pages_address_asks_for_its_pixel_ratio_and_a_bad_one_is_one_line(monkeypatch, capsys):
    from gen3jax.cli import main

    assert page_url("127.0.0.1", 8080) == f"http://127.0.0.1:8080/?fixedDpr={PIXEL_RATIO:g}"
    assert page_url("0.0.0.0", 9000, 1.25) == "http://0.0.0.0:9000/?fixedDpr=1.25"
    for bad in (0.1, 5.0, math.nan, math.inf):
        with pytest.raises(ValueError, match=r"pixel ratio: need a number in \[0.25, 4\]"):
            page_url("127.0.0.1", 8080, bad)
    pytest.importorskip("viser", reason="viser not installed (pip install 'gen3jax[view]')")
    import gen3jax.view.page

    monkeypatch.setattr(gen3jax.view.page, "run_page", lambda *a, **k: pytest.fail("the page started"))
    for bad in ("0.1", "nan"):
        assert main(["view", "--port", "8999", "--pixel-ratio", bad]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert err == [f"gen3jax view: --pixel-ratio: pixel ratio: need a number in [0.25, 4], got {float(bad)!r}"], err


def test_replay_frames_of_a_run_log(tmp_path):
    pytest.importorskip("viser", reason="viser not installed (pip install 'gen3jax[view]')")
    from gen3jax.runtime.log import RunLog, save_log
    from gen3jax.view.replay import ReplayError, replay_frames

    n = 50
    log = RunLog.empty(n, {"stop_reason": "stopped from the page"})
    a = log.arrays
    a["t"][:] = 10.0 + 1e-3 * np.arange(n)
    a["fresh"][:] = 1.0
    a["fresh"][7] = 0.0  # a repeated sample is not played
    a["q"][:] = np.linspace(0.0, 0.5, n)[:, None]
    a["q"][3, 2] = np.nan  # nor one without finite angles
    a["tool_position"][:] = np.outer(0.2 * a["t"], [0.0, 1.0, 0.0])  # 0.2 m/s along y
    a["hand_force"][:] = [0.0, 5.0, 0.0]
    path = save_log(tmp_path / "run.npz", log)
    f = replay_frames(path)
    assert len(f.t_s) == n - 2 and f.t_s[0] == 0.0 and f.stop_reason == "stopped from the page"
    np.testing.assert_allclose(f.tool_speed[1:], 0.2, rtol=1e-9, err_msg="tool speed by finite differences")
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(ReplayError, match="bad.npz"):
        replay_frames(tmp_path / "bad.npz")


# --- a real browser ---------------------------------------------------------------------------------------------
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _pixel(W_p, rect):
    """Page pixel (x, y) of a world point [m] seen by the page's initial camera in the 3D view at ``rect`` (left,
    top, width, height) [CSS px] (:data:`VIEW_RECT`: the control panel is docked beside the view)."""
    from gen3jax.view.scene import CAMERA_FOV_RAD, CAMERA_LOOK_AT_M, CAMERA_POSITION_M

    C, L = np.asarray(CAMERA_POSITION_M), np.asarray(CAMERA_LOOK_AT_M)
    f = (L - C) / np.linalg.norm(L - C)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    d = np.asarray(W_p) - C
    z, t = d @ f, math.tan(CAMERA_FOV_RAD / 2)
    left, top, w, h = rect
    return left + ((d @ r) / (z * t * w / h) + 1) / 2 * w, top + (1 - (d @ u) / (z * t)) / 2 * h


VIEW_RECT = """() => { const c = [...document.querySelectorAll('canvas')].sort((a, b) =>
  b.clientWidth * b.clientHeight - a.clientWidth * a.clientHeight)[0];
  const r = c.getBoundingClientRect(); return [r.left, r.top, r.width, r.height]; }"""
"""The 3D view's canvas (the page's largest) on the page: left, top, width, height [CSS px]."""


RECORDER = """() => {
  const field = (name) => { const l = [...document.querySelectorAll('label')].find(e => e.textContent === name);
                            return l ? l.closest('.mantine-Flex-root').querySelector('input') : null; };
  const names = ['tool [m]', 'hand [m]', 'hand force [N]', 'state', 'stop reason'];
  window.rec = []; let last = '';
  const frame = () => { const v = names.map(n => { const e = field(n); return e ? e.value : ''; });
                        const key = v.join('|'); if (key !== last) { window.rec.push([performance.now(), ...v]);
                        last = key; } requestAnimationFrame(frame); };
  requestAnimationFrame(frame);
}"""


FRAME_COUNTER = """(() => {
  window.frameTimes = []; window.drawTimes = [];
  const tick = (t) => { window.frameTimes.push(t); requestAnimationFrame(tick); };
  requestAnimationFrame(tick);
  for (const C of [WebGLRenderingContext, WebGL2RenderingContext]) {
    const clear = C.prototype.clear;
    C.prototype.clear = function (mask) {
      if (this.canvas.width > 64) window.drawTimes.push(performance.now());
      return clear.call(this, mask); };
  }
})()"""
"""Every requestAnimationFrame callback's time stamp [ms] (``frameTimes``: the browser's frames, drawn or not),
and every clear of the 3D view (``drawTimes``: three.js clears once a frame it draws; viser draws on demand)."""
FPS_WINDOW_S = float(os.environ.get("GEN3JAX_VIEW_FPS_S", "6"))
"""How long the browser test moves the handle to count the page's frames [s] (>= 5; the median of 1 s windows)."""


def _median_fps(times_ms, t0_ms: float, t1_ms: float) -> tuple[float, list]:
    """Median frames per second over the whole 1 s windows of [t0, t1] [ms], and the per-window counts."""
    t = np.asarray(times_ms, dtype=float)
    starts = np.arange(t0_ms, t1_ms - 1000.0 + 1e-9, 1000.0)
    counts = [int(np.sum((t >= a) & (t < a + 1000.0))) for a in starts]
    return float(np.median(counts)) if counts else math.nan, counts


def _parse(rows):
    """(wall [s], sim t [s], tool (n, 3), hand (n, 3), force [N], states, stop reasons) of the recorder's rows."""
    wall, t, tool, hand, force, states, reasons = [], [], [], [], [], [], []
    for ms, tool_s, hand_s, force_s, state, reason in rows:
        m = re.search(r"t = ([0-9.]+) s", state)
        if not (m and tool_s and hand_s and force_s):
            continue
        wall.append(ms * 1e-3)
        t.append(float(m.group(1)))
        tool.append([float(x) for x in tool_s.split()])
        hand.append([float(x) for x in hand_s.split()])
        force.append(float(force_s.split()[0]))
        states.append(state)
        reasons.append(reason)
    return np.array(wall), np.array(t), np.array(tool), np.array(hand), np.array(force), states, reasons


@pytest.mark.slow
@pytest.mark.skipif(CHROMIUM is None, reason="no chromium installed (apt-get install chromium)")
def test_browser_drag_moves_the_twin_and_the_stop_button_stops_it():
    pytest.importorskip("viser", reason="viser not installed (pip install 'gen3jax[view]')")
    playwright = pytest.importorskip("playwright.sync_api", reason="playwright not installed")
    from gen3jax.view.page import HANDLE_SCALE_M

    port = _free_port()
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    t_start = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-c", "import sys; from gen3jax.cli import main; sys.exit(main())",
                             "view", "--port", str(port)], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    lines: queue.Queue = queue.Queue()
    reader = threading.Thread(target=lambda: [lines.put(x) for x in proc.stdout], daemon=True)
    reader.start()
    try:
        first = lines.get(timeout=120)
        start_s = time.perf_counter() - t_start
        assert first.strip() == f"gen3jax view: {page_url('127.0.0.1', port)} (Ctrl-C to stop)", first
        size = (900, 600)
        with playwright.sync_playwright() as p, tempfile.TemporaryDirectory() as profile:
            browser = p.chromium.launch_persistent_context(profile, executable_path=CHROMIUM, headless=True,
                                                           args=CHROMIUM_ARGS,
                                                           viewport={"width": size[0], "height": size[1]})
            page = browser.new_page()
            page.add_init_script(FRAME_COUNTER)
            page.goto(first.split()[2])  # the address the command printed (its pixel ratio)
            page.evaluate(RECORDER)
            page.wait_for_function("() => window.rec.length && window.rec.at(-1)[4].includes('guiding')",
                                   timeout=120_000)
            _, _, tool0, _, force0, _, _ = _parse(page.evaluate("window.rec"))
            W_p_T0 = tool0[-1]
            rect = page.evaluate(VIEW_RECT)
            assert rect[2] < size[0] - 100 and rect[3] == size[1], f"the panel is docked beside the view: {rect}"
            grab = W_p_T0 + [0.0, 0.6 * HANDLE_SCALE_M, 0.0]  # on the y arrow, past the plane handles
            (x0, y0), (x1, y1) = _pixel(grab, rect), _pixel(grab + [0.0, 0.1, 0.0], rect)
            page.mouse.move(x0, y0)
            page.mouse.down()
            for k in range(1, 11):
                page.mouse.move(x0 + (x1 - x0) * k / 10, y0 + (y1 - y0) * k / 10)
            try:
                page.wait_for_function(f"() => parseFloat(window.rec.at(-1)[1].split(' ')[1]) > {W_p_T0[1] + 0.07}",
                                       timeout=120_000)
            except playwright.TimeoutError:
                (ROOT / "runs").mkdir(exist_ok=True)
                page.screenshot(path=str(ROOT / "runs" / "view_test_failed.png"))
                pytest.fail(f"the tool did not follow the drag from {W_p_T0} (pixels {x0:.0f},{y0:.0f} -> "
                            f"{x1:.0f},{y1:.0f}); the page shows {page.evaluate('window.rec.at(-1)')}")
            # the page's frame rate, the scene moving: the handle swept +-3 cm about +10 cm for FPS_WINDOW_S
            t0_ms, t_end = page.evaluate("performance.now()"), time.perf_counter() + FPS_WINDOW_S
            while time.perf_counter() < t_end:
                dy = 0.1 + 0.03 * math.sin(2 * math.pi * 0.5 * (t_end - time.perf_counter()))
                page.mouse.move(*_pixel(grab + [0.0, dy, 0.0], rect))
                page.wait_for_timeout(40)
            t1_ms = page.evaluate("performance.now()")
            fps_median, fps_windows = _median_fps(page.evaluate("window.frameTimes"), t0_ms, t1_ms)
            draws_median, draws_windows = _median_fps(page.evaluate("window.drawTimes"), t0_ms, t1_ms)
            page.mouse.move(x1, y1)
            page.wait_for_function(f"() => Math.abs(parseFloat(window.rec.at(-1)[2].split(' ')[1]) - "
                                   f"{W_p_T0[1] + 0.1}) < 0.01", timeout=60_000)
            page.mouse.up()  # the hand keeps its grip at the handle (the page's "gripping" stays on)
            page.wait_for_timeout(1500)
            (ROOT / "runs").mkdir(exist_ok=True)
            page.screenshot(path=str(ROOT / "runs" / "view_test.png"))
            page.get_by_role("button", name="stop", exact=True).click()
            page.wait_for_function("() => window.rec.at(-1)[5] === 'stopped from the page'", timeout=60_000)
            page.wait_for_timeout(1500)
            wall, t, tool, hand, force, states, reasons = _parse(page.evaluate("window.rec"))
            browser.close()
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=60)
        reader.join(10)
        err = proc.stderr.read()
    assert proc.returncode == 0, err
    out = "".join(lines.get() for _ in range(lines.qsize()))  # what came after the address line

    stopped = np.array([r == "stopped from the page" for r in reasons])
    live = ~stopped
    dy_hand = hand[live, 1] - W_p_T0[1]
    dy_tool = tool[:, 1] - W_p_T0[1]
    moved = float(np.median(dy_hand[-5:]))
    assert 0.08 <= moved <= 0.12, f"the mouse drag moved the hand {moved * 100:.1f} cm along y (aimed 10 cm)"
    arrived = int(np.flatnonzero(live)[np.argmax(dy_hand >= 0.98 * moved)])  # the hand's arrival (a row of all)
    near = live & (np.abs(dy_tool - moved) <= 0.1 * moved) & (t >= t[arrived])
    assert near.any(), f"the tool never came within 10 % of the hand's {moved * 100:.1f} cm"
    follow_s = float(t[np.argmax(near)] - t[arrived])
    assert follow_s <= 0.5, f"the tool came within 10 % of the hand {follow_s:.2f} s (simulated) after it arrived"
    assert force[live].max() > force0[-1] + 2.0, "the force display showed the hand's pull"
    # stopped: the loop ended (the simulated clock stands, the page says why) and the tool no longer creeps (the
    # hand still pulls: running, it drifted ~3 mm/s here)
    assert stopped.sum() >= 1, "the page showed the stop reason"
    first_stop = int(np.argmax(stopped))
    assert t[-1] - t[first_stop] < 0.01, f"the simulated arm ran on {t[-1] - t[first_stop]:.2f} s after the stop"
    assert np.linalg.norm(tool[-1] - tool[first_stop]) < 1e-3, "the arm stays where the stop left it"
    assert any(s.startswith("stopped") for s in np.array(states)[stopped]), "the page says stopped"
    running = np.flatnonzero(live)
    fps = (len(running) - 1) / (wall[running[-1]] - wall[running[0]])  # distinct page states shown per second
    ran = [line for line in out.splitlines() if "ran cartesian at 1000 Hz" in line]
    assert ran, out
    print(f"\nview: address after {start_s:.1f} s; page {fps:.1f} updates/s shown; browser {fps_median:g} frames/s "
          f"(median of {len(fps_windows)} 1 s windows {fps_windows}, the handle moving), of which "
          f"{draws_median:g} drew the 3D view ({draws_windows}); tool within 10 % "
          f"{follow_s:.2f} s after the hand; " + "; ".join(line.removeprefix("gen3jax view: ") for line in ran))
