"""``gen3jax drag --robot IP --view``: the real arm watched in the browser, on the stand-in Kortex arm.

The stand-in (tests/kortex_standin) is a SimArm behind Kortex's messages; its simulated hand pulls the tool along
+y once the controller guides. The page is read through the library (its snapshot and its drawing), as the
browser would get it, and its stop button is pressed through the handler viser calls.
"""

from __future__ import annotations

import functools
import json
import threading
import time
import urllib.request

import numpy as np
import pytest

from gen3jax.robot import kortex
from gen3jax.robot.kortex import KortexArm
from gen3jax.robot.sim_arm import SimArm

pytest.importorskip("viser", reason="the browser view needs viser (gen3jax[view])")
PULL_M = np.array([0.0, 0.1, 0.0])
"""Where the stand-in's hand pulls the tool, from where it is when guiding starts [m] (world frame)."""


def test_drag_view_serves_a_page_that_follows_the_arm_and_its_stop_stops_it(standin, model, monkeypatch, capsys):
    from gen3jax.cli import main
    from gen3jax.view import watch_page

    device = standin.Gen3Device(SimArm(model, q0="home", hand="none", seed=0), feedback_period_ms=5)
    monkeypatch.setattr(kortex, "KortexArm", functools.partial(KortexArm, clock=device.clock))
    device.before["RefreshFeedback"] = lambda event: time.sleep(0.002)  # the watcher keeps pace with the loop
    serve = watch_page.serve_watch
    pages: list = []
    monkeypatch.setattr(watch_page, "serve_watch", lambda *a, **k: pages.append(serve(*a, **k)) or pages[-1])
    seen: dict = {}

    def watcher():  # the page's side: reads snapshots, then presses stop
        deadline = time.monotonic() + 120.0
        while not pages and time.monotonic() < deadline:
            time.sleep(0.01)
        page = pages[0]
        seen["html"] = b"<html" in urllib.request.urlopen(page.url, timeout=10).read().lower()
        while not page.watch.snapshot().guiding and time.monotonic() < deadline:
            time.sleep(0.01)
        start = page.drawing.tool_position(device.sim.true_state()[0])
        device.sim.set_hand_target(start + PULL_M, True, stiffness=300.0, blend_s=0.2)
        while time.monotonic() < deadline:
            snap = page.watch.snapshot()
            q_true = device.sim.true_state()[0]
            tool = page.drawing.tool_position(snap.q)
            if tool[1] - start[1] > 0.02:  # the snapshot's tool followed the pull 2 cm
                break
            time.sleep(0.01)
        seen["q_gap_rad"] = float(np.max(np.abs(snap.q - q_true)))
        seen["moved_m"] = tool - start
        seen["prediction_error_rad"] = snap.prediction_error_rad
        time.sleep(0.2)  # a few page frames drawn while the hand pulls
        seen["force_N"] = page.last_force_N.copy()
        seen["frames"] = page.frames_sent
        page.press_stop()

    thread = threading.Thread(target=watcher, daemon=True)
    thread.start()
    code = main(["drag", "--robot", device.ip, "--skip-check", "--json", "--duration", "120", "--view",
                 "--view-port", "0"])
    thread.join(10.0)
    captured = capsys.readouterr()
    report = json.loads(captured.out)
    assert code == 1 and report["stop_reason"] == "stopped from the page", report
    assert f"watching the arm at {pages[0].url}" in captured.err
    assert seen["html"], "the page is served over HTTP"
    # the snapshot is the last feedback: the arm moves less than 0.02 rad in the cycles between it and now
    assert seen["q_gap_rad"] < 0.02, f"snapshot behind the arm by {seen['q_gap_rad']:.4f} rad"
    assert seen["moved_m"][1] > 0.02 and abs(seen["moved_m"][0]) < 0.5 * seen["moved_m"][1], seen["moved_m"]
    # the hand force estimate points along the pull (the spring is ~100 mm * 300 N/m at first: well above noise)
    force = seen["force_N"]
    assert force[1] > 5.0 and force[1] > 0.7 * np.linalg.norm(force), f"hand force estimate {force}"
    # the one-step prediction from the command (an ideal speed servo): the stand-in's servo lags it; measured
    # 0.0045 rad in the first 5 cm/s of the pull, where 0.01 rad is a prediction taking another cycle's time
    assert seen["prediction_error_rad"] < 0.01, seen["prediction_error_rad"]
    assert seen["frames"] > 0
    assert ("ApplyEmergencyStop",) not in device.events, "the page's stop is the loop's normal stop"
    assert np.all(device.speeds_deg_s == 0.0), f"the arm left moving: {device.speeds_deg_s}"


@pytest.mark.parametrize("command", [["drag"], ["teach", "--out", "runs/never-written.npz"]])
def test_view_without_a_robot_or_a_free_address_never_starts_the_arm(command, standin, model, monkeypatch, capsys):
    from gen3jax.cli import main

    assert main([*command, "--view", "--duration", "1"]) == 2
    assert capsys.readouterr().err.strip().endswith("--view watches the real arm (--robot IP); the simulated one: "
                                                    "gen3jax view")
    device = standin.Gen3Device(SimArm(model, q0="home", hand="none", seed=0), feedback_period_ms=5)
    monkeypatch.setattr(kortex, "KortexArm", functools.partial(KortexArm, clock=device.clock))
    code = main([*command, "--robot", device.ip, "--skip-check", "--duration", "1", "--view", "--view-host",
                 "192.0.2.1"])  # TEST-NET: not an address of this machine
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and err[-1].startswith(f"gen3jax {command[0]}: --view: cannot serve on 192.0.2.1:8080"), err
    assert device.events == [], "nothing was sent to the arm"


def _angle_gap(a, b) -> np.ndarray:
    """|a - b| [rad] of joint angles, (7,), modulo a turn (feedback wraps continuous joints, MuJoCo does not)."""
    return np.abs(np.remainder(np.asarray(a) - np.asarray(b) + np.pi, 2 * np.pi) - np.pi)


@pytest.mark.slow  # it compiles the interrupt machine
def test_track_view_watches_the_interrupt_machine_and_its_stop_stops_it(standin, model, monkeypatch, capsys):
    """``track --robot IP --view``: the page around the interrupt machine (a flat state, no force estimate): its
    snapshot follows the arm along the task, the force shows as unknown, and its stop is the loop's stop."""
    from gen3jax.cli import main
    from gen3jax.view import watch_page

    device = standin.Gen3Device(SimArm(model, q0="home", hand="none", seed=0), feedback_period_ms=5)
    monkeypatch.setattr(kortex, "KortexArm", functools.partial(KortexArm, clock=device.clock))
    device.before["RefreshFeedback"] = lambda event: time.sleep(0.002)
    serve = watch_page.serve_watch
    pages: list = []
    monkeypatch.setattr(watch_page, "serve_watch", lambda *a, **k: pages.append(serve(*a, **k)) or pages[-1])
    seen: dict = {}

    def watcher():
        deadline = time.monotonic() + 180.0
        while not pages and time.monotonic() < deadline:
            time.sleep(0.01)
        page = pages[0]
        while page.watch.snapshot().cycles < 50 and time.monotonic() < deadline:
            time.sleep(0.01)
        q0 = page.watch.snapshot().q
        while time.monotonic() < deadline:  # the task moves the arm: wait for 0.05 rad on some joint
            snap = page.watch.snapshot()
            if np.max(_angle_gap(snap.q, q0)) > 0.05:
                break
            time.sleep(0.01)
        seen["moved_rad"] = float(np.max(_angle_gap(snap.q, q0)))
        seen["q_gap_rad"] = float(np.max(_angle_gap(snap.q, device.sim.true_state()[0])))
        seen["prediction_error_rad"] = snap.prediction_error_rad
        time.sleep(0.3)  # page frames drawn while it moves
        seen["force_text"] = page.t_force.value
        page.press_stop()

    thread = threading.Thread(target=watcher, daemon=True)
    thread.start()
    code = main(["track", "--robot", device.ip, "--skip-check", "--json", "--view", "--view-port", "0"])
    thread.join(10.0)
    captured = capsys.readouterr()
    report = json.loads(captured.out)
    assert code == 1 and report["stop_reason"] == "stopped from the page", report
    assert f"watching the arm at {pages[0].url}" in captured.err
    assert seen["moved_rad"] > 0.05, f"the task moved the arm {seen['moved_rad']:.3f} rad while watched"
    # the snapshot is the last feedback, behind the arm by a few 5 ms feedback periods of a slow task motion
    assert seen["q_gap_rad"] < 0.02, f"snapshot behind the arm by {seen['q_gap_rad']:.4f} rad"
    # one-step prediction from the machine's own command (an ideal speed servo): as for drag, < 0.01 rad
    assert seen["prediction_error_rad"] < 0.01, seen["prediction_error_rad"]
    assert seen["force_text"].startswith("n/a"), f"the machine keeps no force estimate: {seen['force_text']!r}"
    assert ("ApplyEmergencyStop",) not in device.events, "the page's stop is the loop's normal stop"
    assert np.all(device.speeds_deg_s == 0.0), f"the arm left moving: {device.speeds_deg_s}"
