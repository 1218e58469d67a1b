"""The runtime without the simulated arm: runner mechanics and watchdog on a test double, logs,
metrics on signals with known answers, the compilation cache.

The double (:class:`FakeArm`) integrates the commanded joint speed exactly and records every call,
so the order of read / command / stop / step in a faulty cycle can be checked; the test controller is
a plain Python proportional law (no compilation), so these tests take a few seconds.
"""

import argparse
import gc
import json
import os
import pathlib
import signal
import subprocess
import sys
import textwrap
import threading
import time
from typing import NamedTuple

import numpy as np
import pytest

from gen3jax import cli as gen3jax_cli
from gen3jax.cli import drag as drag_cli
from gen3jax.control.step import ControllerConfig
from gen3jax.model import gen3, pose
from gen3jax.robot.base import Robot, SimulatedRobot
from gen3jax.runtime import cache, metrics
from gen3jax.runtime.controller import Controller
from gen3jax.runtime.log import FIELDS, RunLog, fresh_rows, load_log, save_log
from gen3jax.runtime.loop import LoopConfig, RunInterrupted, physics_steps, run_loop
from gen3jax.sessions.drag import REQUIRED_KEYS
from gen3jax.types import FAULT_ARM, FAULT_LIMIT, FAULT_STALE, Feedback, SafetyError, safe_velocity
from gen3jax.verify import reference

MODEL = gen3()
Q0 = pose("home")
Q_TARGET = Q0 + 0.05


class ClockFreeArm(Robot):
    """Joints follow the commanded speed exactly; faults are injected at given cycles (read counts). No
    simulated clock: as an arm of hardware, it runs paced only (:class:`FakeArm` adds the clock)."""

    def __init__(self, *, nan_at=None, flag_at=None, flag=FAULT_ARM, freeze_t_at=None, refuse_at=None):
        self.model = MODEL
        self.dt = 1e-3
        self.q = Q0.copy()
        self.cmd = np.zeros(7)
        self.k = 0  # physics steps
        self.reads = 0  # reads so far
        self.calls = []
        self.step_cmds = []
        self.nan_at, self.flag_at, self.flag = nan_at, flag_at, flag
        self.freeze_t_at, self.refuse_at = freeze_t_at, refuse_at
        self._t_frozen = None

    def cycle(self):
        return self.reads - 2  # the runner's cycle index of the latest read (the init read is -1)

    def open(self):
        self.calls.append("open")
        return self

    def close(self):
        self.calls.append("close")
        self.stop()

    def read(self):
        self.calls.append("read")
        self.reads += 1
        t = self.k * self.dt
        q = self.q.copy()
        fault = 0
        c = self.cycle()
        if self.freeze_t_at is not None and c >= self.freeze_t_at:
            self._t_frozen = t if self._t_frozen is None else self._t_frozen
            t = self._t_frozen
        if c == self.nan_at:
            q[2] = np.nan
        if c == self.flag_at:
            fault = self.flag
        # small torques that change every physics step, as a sensor's noise does (frozen ones stop the loop)
        tau = 1e-3 * np.sin(0.1 * self.k + np.arange(7.0))
        return Feedback(t=t, q=q, qd=self.cmd.copy(), tau=tau, fault=fault)

    def command_velocity(self, qd):
        self.calls.append("command")
        if self.cycle() == self.refuse_at:
            self.stop()
            raise SafetyError("refused by the double")
        self.cmd = safe_velocity(qd, self.q, MODEL.q_lower, MODEL.q_upper, MODEL.qd_max)

    def command_torque(self, tau):
        raise AssertionError("the test controller commands speeds")

    def stop(self):
        self.calls.append("stop")
        self.cmd = np.zeros(7)



class FakeArm(ClockFreeArm, SimulatedRobot):
    """:class:`ClockFreeArm` with a simulated clock (``step()`` integrates the held speed over ``dt``) and no
    simulated hand: its ground truth is unknown (NaN), not zero."""

    hand_attached = False

    @property
    def hand_force(self):
        return np.full(3, np.nan)

    def hand_target(self):
        return np.full(3, np.nan)

    def tool_position(self):
        return np.full(3, np.nan)

    def step(self):
        self.calls.append("step")
        self.step_cmds.append(self.cmd.copy())
        self.q = self.q + self.cmd * self.dt
        self.k += 1


def p_controller(dt=1e-3, *, slow_at=None, slow_s=0.0, nan_at=None, raise_at=None):
    """qd = 2 (q_target - q); the state counts steps; misbehaves at a given step count."""

    def step(gains, state, fb):
        if state == slow_at:
            time.sleep(slow_s)
        if state == raise_at:
            raise KeyboardInterrupt
        cmd = 2.0 * (Q_TARGET - np.asarray(fb.q))
        if state == nan_at:
            cmd[0] = np.nan
        return state + 1, cmd

    return Controller(config=ControllerConfig(dt=dt), step=step, init=lambda gains, fb: 0)


def after_last_read(arm):
    i = len(arm.calls) - 1 - arm.calls[::-1].index("read")
    return arm.calls[i + 1 :]


# --- runner ------------------------------------------------------------------------------------


def test_runner_converges_and_logs_every_cycle():
    arm = FakeArm()
    res = run_loop(arm, p_controller(), None, LoopConfig(duration_s=2.0))
    assert res.stop_reason is None and res.stop_cycle is None
    assert len(res.log) == 2000 and arm.k == 2000
    assert arm.calls[0] == "open" and arm.calls[-2:] == ["close", "stop"]
    # exact integration of qd = 2 (q* - q): the error decays as (1 - 2 dt)^k; 2 s -> e^-4 of 0.05 rad
    err = np.abs(arm.q - Q_TARGET).max()
    assert err == pytest.approx(0.05 * (1 - 2e-3) ** 2000, rel=1e-6)
    np.testing.assert_allclose(np.diff(res.log["t"]), 1e-3, atol=1e-12)
    assert np.all(res.log["cycle_us"] > 0) and np.all(res.log["busy_us"] >= res.log["cycle_us"])
    assert res.log.meta["rate_hz"] == pytest.approx(1000.0) and res.log.meta["realtime"] is False


def test_slow_controller_holds_the_command_between_physics_steps():
    arm = FakeArm()
    res = run_loop(arm, p_controller(dt=0.025), None, LoopConfig(rate_hz=40.0, duration_s=1.0))
    assert len(res.log) == 40 and arm.k == 1000
    np.testing.assert_allclose(np.diff(res.log["t"]), 0.025, atol=1e-12)
    cmds = np.array(arm.step_cmds).reshape(40, 25, 7)
    np.testing.assert_array_equal(cmds, np.broadcast_to(cmds[:, :1], cmds.shape))  # held for 25 steps
    np.testing.assert_allclose(cmds[:, 0], res.log["command"])


def test_rates_and_periods_are_checked():
    with pytest.raises(ValueError, match="does not match"):
        run_loop(FakeArm(), p_controller(dt=1e-3), None, LoopConfig(rate_hz=40.0, duration_s=0.1))
    with pytest.raises(ValueError, match="divided by an integer"):
        physics_steps(FakeArm(), LoopConfig(rate_hz=300.0))
    with pytest.raises(ValueError, match="realtime"):
        run_loop(ClockFreeArm(), p_controller(), None, LoopConfig(duration_s=0.1))
    with pytest.raises(ValueError, match="rate_hz"):
        LoopConfig(rate_hz=0.0)


@pytest.mark.parametrize(
    "arm_kwargs, reason",
    [
        (dict(nan_at=7), "NaN"),
        (dict(flag_at=7, flag=FAULT_ARM), "arm reports a fault"),
        (dict(flag_at=7, flag=FAULT_STALE), "stale"),
        (dict(refuse_at=7), "robot refused"),
    ],
)
def test_bad_feedback_stops_within_the_same_cycle(arm_kwargs, reason):
    arm = FakeArm(**arm_kwargs)
    res = run_loop(arm, p_controller(), None, LoopConfig(duration_s=1.0))
    assert res.stop_cycle == 7 and reason in res.stop_reason
    assert len(res.log) == 8 and arm.k == 7  # no physics step after the bad cycle
    rest = after_last_read(arm)
    if "refused" in reason:  # the refused command is the one call before the stop
        assert rest[0] == "command" and "command" not in rest[1:]
    else:
        assert "command" not in rest
    assert "step" not in rest and rest[0 if "refused" not in reason else 1] == "stop"
    np.testing.assert_array_equal(res.log["command"][7], 0.0)
    assert np.all(arm.cmd == 0.0)


def test_frozen_time_stamp_is_stale_after_stale_cycles():
    arm = FakeArm(freeze_t_at=5)
    res = run_loop(arm, p_controller(), None, LoopConfig(duration_s=1.0, stale_cycles=3))
    # the stamp stays at cycle 5's: cycle 6 repeats it (1), 7 (2), 8 (3): stopped in cycle 8
    assert res.stop_cycle == 8 and "not advanced" in res.stop_reason
    assert "command" not in after_last_read(arm)


def test_joint_limit_flag_alone_does_not_stop():
    arm = FakeArm(flag_at=3, flag=FAULT_LIMIT)
    res = run_loop(arm, p_controller(), None, LoopConfig(duration_s=0.05))
    assert res.stop_reason is None and len(res.log) == 50


def test_joint_limit_flag_stops_when_asked_to():
    arm = FakeArm(flag_at=3, flag=FAULT_LIMIT)
    res = run_loop(arm, p_controller(), None, LoopConfig(duration_s=0.05, stop_faults=FAULT_LIMIT | FAULT_ARM))
    assert res.stop_cycle == 3 and "0x8" in res.stop_reason and "command" not in after_last_read(arm)


def test_malformed_feedback_stops():
    class ShortArm(FakeArm):
        def read(self):
            fb = super().read()
            return fb._replace(tau=fb.tau[:6]) if self.cycle() == 2 else fb

    arm = ShortArm()
    res = run_loop(arm, p_controller(), None, LoopConfig(duration_s=0.05))
    assert res.stop_cycle == 2 and "shape" in res.stop_reason
    assert np.all(np.isnan(res.log["tau"][2])) and np.all(np.isfinite(res.log["tau"][:2]))


def test_non_finite_command_is_never_sent():
    arm = FakeArm()
    res = run_loop(arm, p_controller(nan_at=4), None, LoopConfig(duration_s=1.0))
    assert res.stop_cycle == 4 and "not finite" in res.stop_reason
    assert after_last_read(arm)[0] == "stop" and "command" not in after_last_read(arm)


def test_ctrl_c_stops_and_returns_the_log():
    arm = FakeArm()
    res = run_loop(arm, p_controller(raise_at=10), None, LoopConfig(duration_s=1.0))
    assert res.stop_cycle == 10 and "interrupted" in res.stop_reason and len(res.log) == 11
    assert arm.calls[-2:] == ["close", "stop"]


def test_an_exception_leaves_the_arm_stopped():
    def boom(gains, state, fb):
        if state == 3:
            raise RuntimeError("controller bug")
        return state + 1, np.zeros(7)

    arm = FakeArm()
    with pytest.raises(RuntimeError, match="controller bug"):
        run_loop(arm, Controller(ControllerConfig(), boom, lambda g, fb: 0), None, LoopConfig(duration_s=1.0))
    assert arm.calls[-2:] == ["close", "stop"]


def test_paced_loop_keeps_to_the_wall_clock():
    arm = FakeArm()
    t0 = time.perf_counter()
    res = run_loop(arm, p_controller(dt=2e-3), None,
                   LoopConfig(rate_hz=500.0, duration_s=0.3, realtime=True, max_cycle_periods=1000))
    wall = time.perf_counter() - t0
    assert res.stop_reason is None and len(res.log) == 150
    # cycle i starts no earlier than i periods after the first: 149 periods at least; an unpaced
    # loop would take a few ms. Upper bound only against hanging (the machine is shared).
    assert 149 * 2e-3 <= wall < 10.0
    assert np.all(res.log["late_us"] >= 0.0)


@pytest.mark.parametrize("thread", [True, False])
def test_a_cycle_longer_than_n_periods_stops_the_arm(thread):
    arm = FakeArm()
    # limit 75 periods = 150 ms, well above the hiccups of a loaded shared machine; the slow cycle takes 1 s
    ctrl = p_controller(dt=2e-3, slow_at=5, slow_s=1.0)
    cfg = LoopConfig(rate_hz=500.0, duration_s=1.0, realtime=True, max_cycle_periods=75, watchdog_thread=thread)
    res = run_loop(arm, ctrl, None, cfg)
    assert res.stop_cycle == 5 and "watchdog" in res.stop_reason
    rest = after_last_read(arm)
    if thread:  # stopped while the cycle still ran: its late command is never sent
        assert rest[0] == "stop" and "command" not in rest
    else:  # detected at the end of the cycle (its 2 physics steps done), before the next one
        assert rest[:4] == ["command", "step", "step", "stop"] and "command" not in rest[1:]


def test_tool_positions_come_from_kinematics_without_a_simulated_hand():
    res = run_loop(FakeArm(), p_controller(), None, LoopConfig(duration_s=0.02))
    i = 13
    W_R_L, W_p_L = reference.link_frames(MODEL, res.log["q"][i])  # the NumPy FK, independent of JAX
    expected = W_p_L[-1] + W_R_L[-1] @ np.asarray(MODEL.B_p_T)
    np.testing.assert_allclose(res.log["tool_position"][i], expected, atol=1e-12)
    assert np.all(np.isnan(res.log["hand_force"]))  # unknown on this backend, not zero


# --- safe on every exit, signal and sensor fault -------------------------------------------------


class ThreadedArm(FakeArm):
    """FakeArm recording which thread calls, with a slow close (a real arm's disconnect takes ~1 s)."""

    def __init__(self, close_s=0.0, **kw):
        super().__init__(**kw)
        self.close_s = close_s
        self.threads = []

    def close(self):
        self.calls.append("close")
        self.threads.append(threading.current_thread().name)
        self.stop()
        time.sleep(self.close_s)
        self.calls.append("closed")
        self.threads.append(threading.current_thread().name)

    def stop(self):
        super().stop()
        self.threads.append(threading.current_thread().name)

    def fast_stop(self):
        self.calls.append("fast_stop")
        self.stop()


def test_the_watchdog_is_joined_before_the_arm_closes():
    arm = ThreadedArm(close_s=0.3)  # closing takes 6 watchdog limits
    cfg = LoopConfig(rate_hz=500.0, duration_s=0.05, realtime=True, max_cycle_periods=25)  # 50 ms
    res = run_loop(arm, p_controller(dt=2e-3), None, cfg)
    time.sleep(0.1)
    assert res.stop_reason is None
    assert arm.calls[-3:] == ["close", "stop", "closed"]
    assert set(arm.threads) == {threading.main_thread().name}  # the watchdog never acted


def signal_at(step, *names):
    def step_fn(gains, state, fb):
        if state == step:
            for name in names:
                os.kill(os.getpid(), getattr(signal, name))
        return state + 1, 2.0 * (Q_TARGET - np.asarray(fb.q))

    return Controller(config=ControllerConfig(), step=step_fn, init=lambda gains, fb: 0)


@pytest.mark.parametrize("name, reason", [("SIGTERM", "stopped by SIGTERM"), ("SIGHUP", "stopped by SIGHUP"),
                                          ("SIGINT", "interrupted (Ctrl-C, SIGINT)")])
def test_a_signal_stops_the_arm_in_the_same_cycle(signal_guard, name, reason):
    arm = FakeArm()
    res = run_loop(arm, signal_at(6, name), None, LoopConfig(duration_s=1.0))
    assert res.stop_reason == reason and res.stop_cycle == 6 and res.log.meta["stop_reason"] == reason
    assert "command" not in after_last_read(arm) and arm.calls[-2:] == ["close", "stop"]
    assert signal.getsignal(signal.SIGTERM) is signal_guard


@pytest.fixture
def more_signals_guard():
    """The other terminating signals raise here instead of ending the test process (as signal_guard does)."""
    def guard(number, frame):
        raise RuntimeError(signal.Signals(number).name)

    names = [n for n in ("SIGQUIT", "SIGUSR1", "SIGUSR2", "SIGALRM", "SIGVTALRM", "SIGPROF", "SIGXCPU", "SIGIO",
                         "SIGPWR") if hasattr(signal, n)]
    old = {n: signal.signal(getattr(signal, n), guard) for n in names}
    yield guard
    for n, handler in old.items():
        signal.signal(getattr(signal, n), handler)


@pytest.mark.parametrize("name", ["SIGQUIT", "SIGUSR1", "SIGUSR2", "SIGALRM", "SIGXCPU", "SIGPWR"])
def test_every_terminating_signal_stops_the_arm_and_the_log_is_written(signal_guard, more_signals_guard, tmp_path,
                                                                       name):
    arm = FakeArm()
    res = run_loop(arm, signal_at(6, name), None, LoopConfig(duration_s=1.0))
    assert res.stop_reason == f"stopped by {name}" and res.stop_cycle == 6
    assert "command" not in after_last_read(arm) and arm.calls[-2:] == ["close", "stop"]
    assert signal.getsignal(getattr(signal, name)) is more_signals_guard  # restored after the run
    save_log(tmp_path / "run.npz", res.log)
    assert load_log(tmp_path / "run.npz").meta["stop_reason"] == f"stopped by {name}"


def test_an_ignored_signal_stays_ignored():
    assert signal.getsignal(signal.SIGPIPE) is signal.SIG_IGN  # Python's own: a write fails with EPIPE instead
    seen = []
    ctrl = Controller(config=ControllerConfig(), init=lambda gains, fb: 0,
                      step=lambda g, s, fb: (seen.append(signal.getsignal(signal.SIGPIPE)) or s + 1, np.zeros(7)))
    run_loop(FakeArm(), ctrl, None, LoopConfig(duration_s=0.005))
    assert seen and set(seen) == {signal.SIG_IGN}


def test_signals_after_the_robot_closed_wait_for_the_log(monkeypatch, signal_guard):
    import gen3jax.runtime.loop as loop_module

    fill = loop_module.fill_tool_positions

    def fill_after_two_ctrl_c(log_, model):  # a double Ctrl-C while the log is completed
        os.kill(os.getpid(), signal.SIGINT)
        os.kill(os.getpid(), signal.SIGINT)
        return fill(log_, model)

    monkeypatch.setattr(loop_module, "fill_tool_positions", fill_after_two_ctrl_c)
    arm = FakeArm()
    res = run_loop(arm, p_controller(), None, LoopConfig(duration_s=0.05))
    assert res.stop_reason is None and len(res.log) == 50 and "stats" in res.log.meta  # whole, nothing raised
    assert arm.calls[-2:] == ["close", "stop"]


@pytest.mark.parametrize("name, times", [("SIGINT", 1), ("SIGTERM", 1), ("SIGQUIT", 1), ("SIGINT", 2)])
def test_ctrl_c_during_the_start_up_imports_is_one_line(name, times):
    env = {**os.environ, "PYTHONPATH": str(pathlib.Path(__file__).resolve().parents[1])}
    proc = subprocess.Popen([sys.executable, "-c", "import sys; from gen3jax.cli import main; sys.exit(main())", "demo",
                             "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    time.sleep(0.5)  # importing JAX takes seconds: the Ctrl-C comes while it imports
    for _ in range(times):  # a second one ends the start-up at once
        proc.send_signal(getattr(signal, name))
        time.sleep(0.05)
    out, err = proc.communicate(timeout=60)
    lines = err.strip().splitlines()
    assert proc.returncode == 130 and len(lines) == 1 and "interrupted" in lines[0] and "Traceback" not in err, err
    assert json.loads(out)["status"] == 130  # --json: one document, even now


def test_hold_signals_records_and_never_raises(signal_guard):
    from gen3jax.runtime.realtime import hold_signals

    old_int = signal.getsignal(signal.SIGINT)
    with hold_signals() as held:
        os.kill(os.getpid(), signal.SIGINT)
        os.kill(os.getpid(), signal.SIGINT)
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.01)
    assert held.received == ["SIGINT", "SIGINT", "SIGTERM"]
    assert signal.getsignal(signal.SIGINT) is old_int and signal.getsignal(signal.SIGTERM) is signal_guard


def test_a_signal_during_the_wait_stops_the_arm_within_one_period(signal_guard):
    class TimedArm(FakeArm):
        def stop(self):
            super().stop()
            stopped.append(time.perf_counter())

    period, sent, stopped, timers = 0.02, [], [], []

    def send():
        sent.append(time.perf_counter())
        os.kill(os.getpid(), signal.SIGTERM)

    def step(gains, state, fb):
        if state == 3:  # a signal from another thread 0.2 periods later: while the loop waits
            timers.append(threading.Timer(0.2 * period, send))
            timers[0].start()
        return state + 1, np.zeros(7)

    ctrl = Controller(config=ControllerConfig(dt=period), step=step, init=lambda gains, fb: 0)
    res = run_loop(TimedArm(), ctrl, None, LoopConfig(rate_hz=1 / period, duration_s=2.0, realtime=True))
    timers[0].join()
    assert res.stop_reason == "stopped by SIGTERM" and res.stop_cycle in (4, 5)  # 5: the timer woke late
    assert stopped[0] - sent[0] <= period + 0.01  # within one period (+ a loaded machine's wake-up)


def test_a_second_signal_asks_for_the_fastest_stop(signal_guard):
    arm = ThreadedArm()
    res = run_loop(arm, signal_at(4, "SIGTERM", "SIGTERM"), None, LoopConfig(duration_s=1.0))
    assert "second signal (SIGTERM)" in res.stop_reason and res.stop_cycle == 4
    assert "fast_stop" in after_last_read(arm) and "command" not in after_last_read(arm)


def test_ctrl_c_during_start_up_is_never_swallowed():
    # JAX's gc callback swallowed a KeyboardInterrupt raised inside gc.collect(): the run went on
    sent = []

    def ctrl_c_in_gc(phase, info):
        if phase == "start" and not sent:
            sent.append(1)
            os.kill(os.getpid(), signal.SIGINT)

    arm = FakeArm()
    gc.callbacks.append(ctrl_c_in_gc)
    try:
        with pytest.raises(RunInterrupted, match="nothing moved"):
            run_loop(arm, p_controller(), None, LoopConfig(duration_s=0.1))
    finally:
        gc.callbacks.remove(ctrl_c_in_gc)
    assert sent and "open" not in arm.calls


def test_ctrl_c_while_closing_still_returns_the_run():
    class InterruptedClose(FakeArm):
        def close(self):
            super().close()
            raise KeyboardInterrupt

    arm = InterruptedClose()
    res = run_loop(arm, p_controller(), None, LoopConfig(duration_s=0.05))
    assert "while closing" in res.stop_reason and len(res.log) == 50 and arm.calls[-2:] == ["close", "stop"]


class SensorArm(FakeArm):
    """FakeArm whose sensors fail from cycle ``at``: torques (dead or stuck), speed spikes, frozen state."""

    def __init__(self, at, fault, **kw):
        super().__init__(**kw)
        self.at, self.fault, self._held = at, fault, None

    def read(self):
        fb = super().read()
        if self.cycle() < self.at:
            return fb
        if self.fault == "dead":
            return fb._replace(tau=np.zeros(7))
        if self.fault == "stuck":
            self._held = fb.tau if self._held is None else self._held
            return fb._replace(tau=self._held)
        if self.fault == "overspeed":
            return fb._replace(qd=3.0 * np.asarray(MODEL.qd_max))
        self._held = fb if self._held is None else self._held  # "frozen": old data under new stamps
        return self._held._replace(t=fb.t, tau=fb.tau)


@pytest.mark.parametrize("fault, within, reason", [
    ("dead", 20, "torques repeated bit for bit"),
    ("stuck", 20, "torques repeated bit for bit"),
    ("overspeed", 0, "beyond its limit"),
    ("frozen", 20, "positions and speeds repeated bit for bit"),
])
def test_implausible_feedback_stops_the_arm_within_50_ms(fault, within, reason):
    arm = SensorArm(100, fault)
    res = run_loop(arm, p_controller(), None, LoopConfig(duration_s=1.0))  # 1 kHz: 20 ms = 20 cycles
    assert reason in res.stop_reason and res.stop_cycle == 100 + within
    assert (res.stop_cycle - 100) * 1e-3 <= 0.05 and "command" not in after_last_read(arm)


def test_frozen_readings_of_an_arm_at_rest_do_not_stop():
    arm = SensorArm(0, "frozen")
    hold = Controller(config=ControllerConfig(), step=lambda g, s, fb: (s, np.zeros(7)), init=lambda g, fb: 0)
    res = run_loop(arm, hold, None, LoopConfig(duration_s=0.2))
    assert res.stop_reason is None


class EstimateState(NamedTuple):
    tau_ext: np.ndarray


@pytest.mark.parametrize("limit, stops", [(None, True), (600.0, False)])
def test_an_external_torque_estimate_no_hand_gives_stops_the_arm(limit, stops):
    # from cycle 30 the controller estimates 500 N m on joint 2 (beyond 300 N at the arm's full reach)
    def step(gains, state, fb):
        k = state.tau_ext[0] + 1
        tau_ext = np.array([k, 500.0 if k > 30 else 1.0, 0, 0, 0, 0, 0])
        return EstimateState(tau_ext), np.zeros(7)

    ctrl = Controller(config=ControllerConfig(), step=step, init=lambda g, fb: EstimateState(np.zeros(7)))
    res = run_loop(FakeArm(), ctrl, None, LoopConfig(duration_s=0.1, max_external_torque=limit))
    if stops:
        assert "implausible external torque: joint 2" in res.stop_reason and res.stop_cycle == 30
    else:
        assert res.stop_reason is None


def test_a_repeated_sample_is_logged_as_not_fresh():
    class OneMiss(FakeArm):
        def read(self):
            fb = super().read()
            if self.cycle() == 10:  # the sample of cycle 9 again (a missed frame)
                return fb._replace(t=fb.t - self.dt)
            return fb

    res = run_loop(OneMiss(), p_controller(), None, LoopConfig(duration_s=0.05))
    assert res.stop_reason is None and len(res.log) == 50
    assert list(np.flatnonzero(res.log["fresh"] == 0)) == [10] and res.log.meta["repeated_samples"] == 1
    rows = fresh_rows(res.log)
    assert np.all(np.diff(res.log["t"][rows]) > 0)


def test_paced_rates_outside_the_robots_range_are_refused():
    arm = ClockFreeArm()
    arm.rate_range_hz = (10.0, 100.0)
    with pytest.raises(ValueError, match=r"\[10, 100\] Hz"):
        run_loop(arm, p_controller(dt=1.0), None, LoopConfig(rate_hz=1.0, duration_s=1.0, realtime=True))
    assert "open" not in arm.calls


# --- logs --------------------------------------------------------------------------------------


def test_log_round_trip_is_exact_and_atomic(tmp_path):
    res = run_loop(FakeArm(), p_controller(), None, LoopConfig(duration_s=0.05), meta={"note": "x", "bad": np.nan})
    path = save_log(tmp_path / "runs" / "a.npz", res.log)
    back = load_log(path)
    assert set(back.arrays) == set(FIELDS)
    for name in FIELDS:
        np.testing.assert_array_equal(back[name], res.log[name])
    assert back.meta["note"] == "x" and back.meta["bad"] is None  # NaN stored as null
    assert back.meta["stats"]["n_cycles"] == 50
    assert os.listdir(path.parent) == ["a.npz"]  # no temporary left behind
    before = path.read_bytes()
    with pytest.raises(ValueError, match="JSON"):
        save_log(path, RunLog(res.log.arrays, {"obj": object()}))
    assert path.read_bytes() == before and os.listdir(path.parent) == ["a.npz"]


def test_load_log_rejects_foreign_files(tmp_path):
    np.savez(tmp_path / "x.npz", t=np.zeros(3))
    with pytest.raises(ValueError, match="not a gen3jax run log"):
        load_log(tmp_path / "x.npz")
    np.savez(tmp_path / "y.npz", t=np.zeros(3), meta_json=np.array(json.dumps({"format": "gen3jax.runlog",
                                                                                "version": 99})))
    with pytest.raises(ValueError, match="unsupported version"):
        load_log(tmp_path / "y.npz")


# --- metrics on signals with known answers -----------------------------------------------------

FS = 1000.0
T = np.arange(0, 4.0, 1 / FS)


def test_effort_peak_and_tracking():
    F = np.tile([3.0, 4.0, 0.0], (len(T), 1))  # |F| = 5 N for 3.999 s
    assert metrics.effort_Ns(T, F) == pytest.approx(5.0 * T[-1], rel=1e-12)
    F2 = F.copy()
    F2[100] = [0.0, 0.0, 12.0]
    assert metrics.peak_force_N(F2) == 12.0
    p_H = np.zeros((len(T), 3))
    p_T = p_H + [0.0, 0.003, 0.004]  # 5 mm away while gripping
    grip = (T > 1.0) & (T < 2.0)
    p_T[~grip] += 1.0  # far away while released: must not count
    assert metrics.tracking_rms_m(p_T, p_H, grip) == pytest.approx(0.005, rel=1e-12)
    assert np.isnan(metrics.tracking_rms_m(p_T, p_H, np.zeros(len(T))))


def test_drift_and_stop_time():
    grip = T < 1.0
    p = np.zeros((len(T), 3))
    # after release at t = 1: coasts 2 cm over 0.2 s (left out by the 0.5 s settle), then creeps 1 mm/s
    coast = np.clip((T - 1.0) / 0.2, 0, 1) * 0.02
    creep = np.clip(T - 1.5, 0, None) * 1e-3
    p[:, 0] = np.where(grip, 0.0, coast + creep)
    assert metrics.drift_m(T, p, grip) == pytest.approx(1e-3 * (T[-1] - 1.5), abs=2e-6)
    # untouched from the start: measured from t = 0, no settle
    assert metrics.drift_m(T, p, np.zeros(len(T))) == pytest.approx(p[-1, 0], rel=1e-12)
    # stop time: the coast moves at 0.1 m/s until t = 1.2, then 1 mm/s < 5 mm/s
    assert metrics.stop_time_s(T, p, grip) == pytest.approx(0.2, abs=2e-3)
    assert np.isnan(metrics.stop_time_s(T, p, np.ones(len(T))))  # never released


def test_oscillation_index_known_signals():
    sine5 = np.sin(2 * np.pi * 5.0 * T)
    assert metrics.oscillation_index(sine5, FS) > 0.99
    assert metrics.oscillation_index(3.0 * T + 1.0, FS) == 0.0  # a ramp: nothing left after the detrend
    slow = 0.05 * T + np.sin(2 * np.pi * 0.5 * T)  # a push-like motion
    assert metrics.oscillation_index(slow, FS) < 0.02
    assert metrics.oscillation_index(np.sin(2 * np.pi * 40.0 * T), FS) < 0.01  # above the band
    # equal power in and out of the band; the Hann window's leakage and the detrend move a few % (0.484)
    half = np.sin(2 * np.pi * 1.0 * T) + np.sin(2 * np.pi * 6.0 * T)
    assert metrics.oscillation_index(half, FS) == pytest.approx(0.5, abs=0.03)
    # channels add: a still channel does not dilute an oscillating one
    both = np.stack([sine5, np.zeros_like(T)], axis=1)
    assert metrics.oscillation_index(both, FS) > 0.99
    rng = np.random.default_rng(0)  # white noise: the band's share of 0-500 Hz is (10 - 2) / 500
    assert metrics.oscillation_index(rng.normal(size=len(T)), FS) == pytest.approx(8 / 500, abs=0.01)


def test_limit_violations_count_samples():
    n = 10
    q = np.tile(Q0, (n, 1))
    qd = np.zeros((n, 7))
    tau = np.zeros((n, 7))
    qd[2, 0] = float(MODEL.qd_max[0]) * 1.01
    q[4, 1] = float(MODEL.q_upper[1]) + 1e-3
    tau[6, 6] = -float(MODEL.tau_max[6]) * 1.5
    tau[4, 0] = float(MODEL.tau_max[0]) * 2  # same sample as the position: counted once
    qd[8, 3] = float(MODEL.qd_max[3])  # at the limit is not beyond it
    lim = (MODEL.q_lower, MODEL.q_upper, MODEL.qd_max, MODEL.tau_max)
    assert metrics.limit_violations(q, qd, tau, *lim) == 3
    assert metrics.limit_counts(q, qd, tau, *lim) == {"speed": 1, "position": 1, "torque": 2, "any": 3}


def test_overruns_and_cycle_statistics():
    cycle = np.array([100.0, 200.0, 1500.0, 300.0])
    busy = cycle + 500.0
    late = np.array([0.0, 0.0, 0.0, 600.0])
    assert metrics.overruns(cycle, busy, late, 1000.0, realtime=False) == 1  # compute alone > 1 ms
    assert metrics.overruns(cycle, busy, late, 1000.0, realtime=True) == 2  # 2000 us and 1400 us
    assert metrics.cycle_median_us(cycle) == 250.0
    assert metrics.cycle_p99_us(np.arange(101.0)) == pytest.approx(99.0)


# --- compilation cache -------------------------------------------------------------------------


def test_cache_dir_resolution(monkeypatch, tmp_path):
    monkeypatch.setenv(cache.ENV_VAR, str(tmp_path / "c"))
    assert cache.cache_dir() == (tmp_path / "c").resolve()
    assert cache.cache_dir(tmp_path / "d") == (tmp_path / "d").resolve()
    monkeypatch.delenv(cache.ENV_VAR)
    assert cache.cache_dir() == pathlib.Path("~/.cache/gen3jax/jax").expanduser().resolve()


def test_compilation_cache_writes_entries(tmp_path):
    # In a child process: the cache is process-wide state that this test session must not change.
    code = textwrap.dedent(
        """
        import sys, jax
        from gen3jax.runtime.cache import enable_compilation_cache
        d = enable_compilation_cache()
        assert jax.config.jax_persistent_cache_min_compile_time_secs == 0
        print(d)
        jax.jit(lambda x: x * 2.0 + 1.0)(1.0).block_until_ready()
        """
    )
    env = dict(os.environ, GEN3JAX_CACHE_DIR=str(tmp_path / "jaxcache"), JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert pathlib.Path(out.stdout.strip()) == (tmp_path / "jaxcache").resolve()
    assert len(list((tmp_path / "jaxcache").iterdir())) >= 1  # a tiny, fast compile is cached too


# --- command line ------------------------------------------------------------------------------


def test_commands_are_registered():
    parser = gen3jax_cli.build_parser()
    args = parser.parse_args(["demo", "--json"])
    assert args.func is drag_cli.run_demo and args.out == "runs/demo.png" and args.duration == 7.0
    args = parser.parse_args(["drag", "--robot", "192.168.1.10", "--kortex-mode", "low_level_torque", "--rate", "500",
                              "--mode", "admittance", "--gains", "g.json", "--hand-path", "circle", "--realtime"])
    assert args.func is drag_cli.run_drag and args.robot == "192.168.1.10" and args.rate == 500.0
    with pytest.raises(SystemExit):
        parser.parse_args(["drag", "--mode", "pid"])


def test_json_output_is_one_object_with_the_required_keys(tmp_path, capsys):
    res = run_loop(FakeArm(), p_controller(), None, LoopConfig(duration_s=0.3))
    summary = metrics.summarize(res.log, MODEL)
    args = argparse.Namespace(command="drag", json=True, log=str(tmp_path / "r.npz"), out=str(tmp_path / "r.png"))
    assert drag_cli._finish(args, res, summary, MODEL) == 0
    report = json.loads(capsys.readouterr().out)  # exactly one JSON document on stdout
    assert set(REQUIRED_KEYS) <= set(report)
    assert report["tracking_rms_m"] is None  # no hand on this backend: NaN is written as null
    assert report["limit_violations"] == 0 and isinstance(report["overruns"], int)
    assert (tmp_path / "r.png").stat().st_size > 20_000
    assert load_log(tmp_path / "r.npz").meta["summary"]["n_cycles"] == 300


def test_synchronous_cpu_dispatch_in_a_fresh_process():
    """The switch exists in the pinned JAX and a process that sets it first computes as usual."""
    import subprocess
    import sys

    code = ("from gen3jax.runtime.dispatch import synchronous_cpu_dispatch as s; ok = s(); import jax; "
            "import jax.numpy as jnp; "
            "print(ok, jax.config.values['jax_cpu_enable_async_dispatch'], float(jnp.arange(4.0).sum()))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.split() == ["True", "False", "6.0"]


def test_bench_dispatch_runs_both_modes(capsys):
    """Two short fresh processes, one per mode; figures are positive and the ratio is theirs."""
    import json

    from gen3jax.cli import main

    assert main(["bench", "dispatch", "--rounds", "1", "--calls", "5", "--warmup", "1", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert [r["mode"] for r in out["rows"]] == ["async", "sync"]
    a, s = (r["median_us"] for r in out["rows"])
    assert a > 0 and s > 0 and out["async_over_sync_median"] == [a / s]


@pytest.mark.parametrize("value", [0, 99, 10.0, True])  # 99: the watchdog runs one above the loop
def test_a_bad_realtime_priority_is_refused(value):
    with pytest.raises(ValueError, match="LoopConfig: realtime_priority must be an integer in"):
        LoopConfig(realtime_priority=value)


class PolicySpy:
    """os.sched_* of a pretend kernel: a (policy, priority) per thread id (0: the caller)."""

    def __init__(self, monkeypatch, refuse=False):
        self.main = threading.get_native_id()
        self.policy, self.refuse = {}, refuse
        normal = (os.SCHED_OTHER, 0)
        monkeypatch.setattr(os, "sched_getscheduler", lambda tid: self.policy.get(self.tid(tid), normal)[0])
        monkeypatch.setattr(os, "sched_getparam", lambda tid: os.sched_param(self.policy.get(self.tid(tid), normal)[1]))
        monkeypatch.setattr(os, "sched_setscheduler", self.set_policy)

    def tid(self, tid):
        return threading.get_native_id() if tid == 0 else tid

    def set_policy(self, tid, policy, param):
        reset = getattr(os, "SCHED_RESET_ON_FORK", 0)
        if policy & ~reset == os.SCHED_FIFO:  # threads the loop starts must not inherit a real-time policy
            assert policy & reset == reset
        policy &= ~reset
        if self.refuse and policy == os.SCHED_FIFO and self.tid(tid) == self.main:
            raise PermissionError(1, "Operation not permitted")
        self.policy[self.tid(tid)] = (policy, param.sched_priority)


def test_a_realtime_policy_holds_for_the_cycles_only(monkeypatch):
    """Asked for, the loop thread runs its cycles under SCHED_FIFO, the watchdog one priority above (so a
    loop that hangs at real-time priority cannot keep it off the CPU); both are restored after."""
    spy = PolicySpy(monkeypatch)
    seen = []

    class PolicyArm(FakeArm):
        def read(self):
            watchdog = [t.native_id for t in threading.enumerate() if t.name == "gen3jax-watchdog"]
            seen.append((spy.policy.get(spy.main), *(spy.policy.get(w) for w in watchdog)))
            return super().read()

    res = run_loop(PolicyArm(), p_controller(dt=2e-3), None, LoopConfig(
        rate_hz=500.0, duration_s=0.02, realtime=True, realtime_priority=12))
    assert res.stop_reason is None and res.log.meta["thread_policy"] == "SCHED_FIFO 12"
    assert res.log.meta["thread_policy_note"] is None
    assert seen[0] == (None,)  # the first read (before the cycles, no watchdog yet): as it was
    assert len(seen) == 11 and set(seen[1:]) == {((os.SCHED_FIFO, 12), (os.SCHED_FIFO, 13))}
    assert spy.policy[spy.main] == (os.SCHED_OTHER, 0)  # restored
    unpaced = run_loop(FakeArm(), p_controller(), None, LoopConfig(duration_s=0.01, realtime_priority=12))
    assert unpaced.log.meta["thread_policy"] is None  # paced runs only


def test_a_realtime_policy_not_permitted_is_one_note(monkeypatch, caplog):
    """The loop's own change refused (the watchdog's went through): one note, the watchdog put back, the run as
    without it."""
    spy = PolicySpy(monkeypatch, refuse=True)
    res = run_loop(FakeArm(), p_controller(dt=2e-3), None, LoopConfig(
        rate_hz=500.0, duration_s=0.02, realtime=True, realtime_priority=10))
    note = res.log.meta["thread_policy_note"]
    assert res.stop_reason is None and res.log.meta["thread_policy"] is None and len(res.log) == 10
    assert "SCHED_FIFO 10 not permitted here (Operation not permitted)" in note and "\n" not in note
    assert [r.getMessage() for r in caplog.records if "not permitted" in r.getMessage()] == [note]
    assert spy.policy.get(spy.main) is None
    assert {v for tid, v in spy.policy.items() if tid != spy.main} == {(os.SCHED_OTHER, 0)}  # the watchdog's undone


def test_helper_threads_run_below_the_loop_and_are_restored(monkeypatch, caplog):
    """HelperPolicy (a page's threads beside the loop): each named thread under SCHED_FIFO at its priority, reset
    on fork (a thread it starts is normal), all put back on exit; one refused: one note, none changed."""
    from gen3jax.runtime.realtime import HelperPolicy

    spy = PolicySpy(monkeypatch)
    with HelperPolicy([101, 102], 9) as policy:
        assert spy.policy == {101: (os.SCHED_FIFO, 9), 102: (os.SCHED_FIFO, 9)}
        assert policy.applied == "SCHED_FIFO 9 (2 threads)" and policy.note is None
    assert spy.policy == {101: (os.SCHED_OTHER, 0), 102: (os.SCHED_OTHER, 0)}

    refused = PolicySpy(monkeypatch)
    real_set = refused.set_policy

    def refuse_102(tid, policy, param):
        if tid == 102 and policy & os.SCHED_FIFO:
            raise PermissionError(1, "Operation not permitted")
        real_set(tid, policy, param)

    monkeypatch.setattr(os, "sched_setscheduler", refuse_102)
    with HelperPolicy([101, 102], 9) as policy:
        assert policy.applied is None and "\n" not in policy.note
        assert "SCHED_FIFO 9 for 2 helper threads not permitted here (Operation not permitted)" in policy.note
        assert refused.policy == {101: (os.SCHED_OTHER, 0)}  # the first one put back at once
    assert [r.getMessage() for r in caplog.records if "helper threads" in r.getMessage()] == [policy.note]


def test_a_realtime_policy_for_real_where_permitted():
    """The real system calls (skipped where SCHED_FIFO is not permitted): the loop thread's policy in its
    cycles, the normal one after."""
    def permitted():
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
            return True
        except (OSError, AttributeError):
            return False

    box = []
    probe = threading.Thread(target=lambda: box.append(permitted()))  # never the test's own thread
    probe.start()
    probe.join()
    if not box[0]:
        pytest.skip("SCHED_FIFO not permitted here")
    policies, started = [], []

    def own_policy(out):
        out.append(os.sched_getscheduler(0))

    class PolicyArm(FakeArm):
        def read(self):
            policies.append((os.sched_getscheduler(0), os.sched_getparam(0).sched_priority))
            thread = threading.Thread(target=own_policy, args=(started,))  # as a client library might
            thread.start()
            thread.join()
            return super().read()

    before = os.sched_getscheduler(0)
    res = run_loop(PolicyArm(), p_controller(dt=2e-3), None, LoopConfig(
        rate_hz=500.0, duration_s=0.02, realtime=True, realtime_priority=10))
    assert res.stop_reason is None and res.log.meta["thread_policy"] == "SCHED_FIFO 10"
    fifo = os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0)  # threads it starts: the normal policy
    assert policies[0] == (before, 0) and set(policies[1:]) == {(fifo, 10)}
    assert set(started) == {os.SCHED_OTHER}
    assert os.sched_getscheduler(0) == before


class _ZeroingState(NamedTuple):
    guiding: float
    fault: float = 0.0
    fault_joint: float = 0.0
    fault_value: float = 0.0
    payload: float = 0.0
    moving: float = 0.0
    spread: np.ndarray = np.zeros(7)
    spread_limit: np.ndarray = np.zeros(7)


class ZeroingEstimateState(NamedTuple):
    tau_ext: np.ndarray
    zero: _ZeroingState


@pytest.mark.parametrize("guiding, stops", [(0.0, False), (1.0, True)])
def test_a_hand_on_the_arm_while_zeroing_is_not_blamed_on_the_sensor(guiding, stops):
    # 500 N m on joint 2 (a hand pulling on an arm that zeroing holds at rest): while zeroing the command is zero
    # and the estimate is a hand, not a sensor fault; once guiding, the same estimate stops the arm
    def step(gains, state, fb):
        return ZeroingEstimateState(np.array([0, 500.0, 0, 0, 0, 0, 0]), _ZeroingState(guiding)), np.zeros(7)

    init = lambda g, fb: ZeroingEstimateState(np.zeros(7), _ZeroingState(guiding))  # noqa: E731
    ctrl = Controller(config=ControllerConfig(), step=step, init=init)
    res = run_loop(FakeArm(), ctrl, None, LoopConfig(duration_s=0.05))
    assert (res.stop_reason is not None and "implausible external torque: joint 2" in res.stop_reason) == stops
    assert res.log.meta["guiding_s"] == (0.0 if guiding else None)


def test_a_fault_the_controller_raised_stops_the_arm_in_its_cycle():
    # the controller's own checks (state.zero.fault) set an encoder fault in cycle 20: the loop stops there, with
    # the controller's reason, before the cycle's command
    def step(gains, state, fb):
        k = state.tau_ext[0] + 1
        fault = 5.0 if k >= 20 else 0.0  # gen3jax.control.detect.FAULT_ENCODER
        zero = _ZeroingState(1.0, fault=fault, fault_joint=3.0, fault_value=0.05)
        return ZeroingEstimateState(np.array([k, 0, 0, 0, 0, 0, 0]), zero), np.full(7, 0.01)

    init = lambda g, fb: ZeroingEstimateState(np.zeros(7), _ZeroingState(1.0))  # noqa: E731
    res = run_loop(FakeArm(), Controller(config=ControllerConfig(), step=step, init=init), None,
                   LoopConfig(duration_s=0.1))
    assert res.stop_cycle == 19 and res.stop_reason.startswith("encoder fault: joint 4 jumped by +0.050 rad")
    assert np.all(res.log.arrays["command"][19] == 0.0)
