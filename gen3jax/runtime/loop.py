"""The fixed-rate runner: one controller step per cycle on a monotonic clock, a watchdog, a log.

Per cycle (period :math:`T = 1/\\text{rate}`):

1. wait for the cycle's deadline (paced runs only): ``time.sleep`` until ``spin_s`` before it, then
   spin on ``time.perf_counter_ns``; asked for (``LoopConfig.realtime_priority``), the loop thread
   runs its cycles under ``SCHED_FIFO``, the watchdog thread one priority above it (threads started
   before, a robot client's included, keep their policy; a spin at real-time priority holds only the
   CPU it runs on, for ``spin_s`` of each period) (:mod:`gen3jax.runtime.realtime`);
2. ``robot.read()``; the checks of :mod:`gen3jax.runtime.checks` run on the sample;
3. ``state, command = step(gains, state, feedback)``, the step of
   :func:`gen3jax.control.step.controller_step`, the same function the simulated arm and the MJX
   rollouts run (on every sample, a repeated one included, as there), compiled to C by
   :mod:`gen3jax.native` or jitted by XLA (:func:`gen3jax.runtime.controller.make_controller`'s
   ``backend``; the log's metadata says which ran: ``backend``, ``backend_note``, ``plant_backend``);
   the command comes back as NumPy;
4. ``robot.command_velocity`` (or ``command_torque`` for a torque-output controller);
5. on a simulated arm (:class:`gen3jax.robot.base.SimulatedRobot`), ``robot.step()`` as many times as
   physics periods fit one control period (a 40 Hz controller on the 1 kHz simulation: 25 physics
   steps, the command held in between);
6. one log row (:mod:`gen3jax.runtime.log`); ``fresh`` is 0 when the sample repeats the previous
   one's time stamp (a missed frame), so a recording never takes it for a new sample.

Always inside ``with robot:``: leaving the runner, normally, on an exception or on Ctrl-C, stops the
arm. A run ends early, with ``robot.stop()`` called in the same cycle and before any further
command, when

- the feedback fails a check of :mod:`gen3jax.runtime.checks`: a flag of ``LoopConfig.stop_faults``
  (stale, NaN, arm fault; a joint at its position limit is left to the controller, which refuses
  motion outward there), NaN/inf, a wrong shape, a time stamp that has not advanced for
  ``stale_cycles`` cycles, or (``LoopConfig.plausibility``, every backend) implausible readings or
  an external-torque estimate beyond ``max_external_torque``;
- the command is not finite, or the robot refuses it (``SafetyError``);
- (paced runs) a cycle takes longer than ``max_cycle_periods`` periods: checked at the end of
  every cycle and, while a cycle is still running, by a watchdog thread that calls ``robot.stop()``
  itself (commands are sent under a lock it takes, so none follows its stop);
- a terminating signal arrives (SIGINT, SIGTERM, SIGHUP, SIGQUIT, SIGUSR1, SIGUSR2, ...:
  :data:`gen3jax.runtime.realtime.STOP_SIGNALS`; handlers installed for the run from the main thread, the
  old ones restored after): the arm stops within one period and the sessions close; a second signal
  raises KeyboardInterrupt wherever the run is and asks the robot for its fastest safe stop
  (``robot.fast_stop()``). The reason is in ``stop_reason`` (and the log's metadata). Once the robot is
  closed, signals are only recorded until ``run_loop`` returns, so the log is always complete (a command
  keeps them so while it writes it: :func:`gen3jax.runtime.realtime.hold_signals`).

The stop is owned by the main thread: the watchdog is stopped and joined before the robot closes,
and only stops the arm itself under the command lock, never after the close. A signal before the
robot opens ends the run with :class:`RunInterrupted` (nothing moved).

Not paced (``realtime=False``, a simulated arm only): simulated time advances one period per
cycle whatever the wall clock does, as fast as the machine allows; the control compute is still
timed, and a cycle counts as an overrun when that compute alone exceeds the period.

The controller's compilation happens before ``with robot:`` (a warm-up call on a synthetic sample
of the same shapes and dtypes; a native build started by ``make_controller`` is waited for there),
so no real arm waits in servoing mode for a compiler. The garbage collector is off while the cycles
run (objects alive before are frozen; what a cycle allocates is freed by reference counts), so no
collection pauses a cycle.
"""

from __future__ import annotations

import dataclasses
import gc
import logging
import math
import time
from typing import Any, NamedTuple

import numpy as np

from gen3jax.model.types import N_JOINTS
from gen3jax.robot.base import SimulatedRobot
from gen3jax.runtime import backend as controller_backend
from gen3jax.runtime.checks import Plausibility, ZeroingMonitor, feedback_problem
from gen3jax.runtime.controller import Controller, normalize_feedback, warm_up
from gen3jax.runtime.log import RunLog
from gen3jax.runtime.realtime import (
    MAX_REALTIME_PRIORITY,
    Signals,
    StopControl,
    ThreadPolicy,
    Watchdog,
    wait_until,
)
from gen3jax.runtime.result import LoopResult, cycle_stats, fill_tool_positions
from gen3jax.types import FAULT_ARM, FAULT_NAN, FAULT_STALE, Feedback, Gen3jaxError, SafetyError

log = logging.getLogger(__name__)


class RunInterrupted(Gen3jaxError):
    """A signal (Ctrl-C, SIGTERM, SIGHUP) came before the robot was opened: the run did not start."""


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    """How the runner runs (plain numbers; ValueError at construction on bad ones)."""

    rate_hz: float = 1000.0
    """Control rate [Hz] (1 kHz: the simulated arm and Kortex low level; about 40 Hz Kortex high level)."""
    duration_s: float = 10.0
    """Run length [s] (simulated time when not paced, wall time when paced)."""
    realtime: bool = False
    """Pace cycles on the wall clock; required for a robot without a simulated clock (``step()``)."""
    physics_per_cycle: int | None = None
    """Physics steps per control cycle on a simulated arm; None: ``round(1 / (rate_hz * robot.dt))``."""
    max_cycle_periods: float = 10.0
    """Watchdog (paced runs): a cycle longer than this many periods stops the arm."""
    stale_cycles: int = 3
    """Watchdog: cycles in a row with a time stamp that has not advanced before the feedback is stale (at least
    the robot's own ``stale_timeout_s`` in cycles, where it has one)."""
    stop_faults: int = FAULT_STALE | FAULT_NAN | FAULT_ARM
    """Feedback fault flags that stop the arm."""
    spin_s: float = 2e-4
    """Last part of each wait spent spinning instead of sleeping [s] (sleep overshoots by ~0.1 ms)."""
    watchdog_thread: bool = True
    """Paced runs: also watch running cycles from a thread (stops a cycle that hangs)."""
    plausibility: bool = True
    """Stop on implausible feedback (speed beyond the limit, frozen readings, a huge external torque)."""
    max_external_torque: Any = None
    """Largest plausible external-torque estimate [N m], scalar or shape (7,); None: the model's
    ``tau_max`` (a torque the joint's actuator could not hold is no hand's push)."""
    frozen_s: float = 0.02
    """Readings repeated bit for bit for this long [s] (two samples at least) while the arm moves or is
    commanded are a dead or stuck sensor (a real sensor's noise changes every sample)."""
    speed_margin: float = 0.25
    """A measured speed beyond ``(1 + speed_margin)`` times the model's limit stops the arm."""
    realtime_priority: int | None = None
    """Paced runs: the loop thread runs its cycles under ``SCHED_FIFO`` at this priority (1-98, the
    watchdog one above; a modest one, 10-50, stays below the kernel's own real-time threads); None: the
    normal policy. Where it is not permitted (no CAP_SYS_NICE, an RLIMIT_RTPRIO below the watchdog's)
    the run goes on normally, with one note."""

    def __post_init__(self):
        for name in ("rate_hz", "duration_s", "max_cycle_periods", "frozen_s"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"LoopConfig: {name} must be a positive number, got {v!r}")
        if self.max_cycle_periods < 1:
            raise ValueError(f"LoopConfig: max_cycle_periods must be >= 1, got {self.max_cycle_periods!r}")
        if self.physics_per_cycle is not None and not (isinstance(self.physics_per_cycle, int)
                                                       and self.physics_per_cycle >= 1):
            raise ValueError(f"LoopConfig: physics_per_cycle must be a positive integer, "
                             f"got {self.physics_per_cycle!r}")
        if not (isinstance(self.stale_cycles, int) and self.stale_cycles >= 1):
            raise ValueError(f"LoopConfig: stale_cycles must be an integer >= 1, got {self.stale_cycles!r}")
        if not 0.0 <= self.spin_s < 1.0 / self.rate_hz:
            raise ValueError(f"LoopConfig: spin_s must be in [0, period), got {self.spin_s!r}")
        if not (isinstance(self.speed_margin, int | float) and 0.0 <= self.speed_margin < 10.0):
            raise ValueError(f"LoopConfig: speed_margin must be in [0, 10), got {self.speed_margin!r}")
        if self.realtime_priority is not None and not (type(self.realtime_priority) is int
                                                       and 1 <= self.realtime_priority <= MAX_REALTIME_PRIORITY):
            raise ValueError(f"LoopConfig: realtime_priority must be an integer in [1, {MAX_REALTIME_PRIORITY}] "
                             f"or None, "
                             f"got {self.realtime_priority!r}")
        if self.max_external_torque is not None:
            limit = np.asarray(self.max_external_torque, dtype=float)
            if limit.shape not in ((), (N_JOINTS,)) or not np.all(np.isfinite(limit) & (limit > 0)):
                raise ValueError(f"LoopConfig: max_external_torque must be positive [N m], a number or 7 of them, "
                                 f"got {self.max_external_torque!r}")

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz


def physics_steps(robot, config: LoopConfig) -> int:
    """Physics steps per cycle: 0 for a robot without a simulated clock (not a
    :class:`~gen3jax.robot.base.SimulatedRobot`); ValueError if the rates do not divide."""
    if not isinstance(robot, SimulatedRobot):
        return 0
    if config.physics_per_cycle is not None:
        return config.physics_per_cycle
    ratio = 1.0 / (config.rate_hz * robot.dt)
    n = max(1, round(ratio))
    if abs(n - ratio) > 1e-6 * ratio:
        raise ValueError(f"rate {config.rate_hz:g} Hz is not the physics rate {1 / robot.dt:g} Hz divided by "
                         "an integer")
    return n


def check_rate(robot, rate_hz: float) -> None:
    """ValueError when a paced run's rate [Hz] is outside the robot's ``rate_range_hz``."""
    bounds = robot.rate_range_hz
    if bounds is not None and not bounds[0] * (1 - 1e-9) <= rate_hz <= bounds[1] * (1 + 1e-9):
        mode = robot.mode
        name = f"{type(robot).__name__} ({mode})" if mode else type(robot).__name__
        raise ValueError(f"rate {rate_hz:g} Hz is outside what {name} accepts: [{bounds[0]:g}, {bounds[1]:g}] Hz")


class _Timing(NamedTuple):
    """The clock of one run."""

    period_s: float
    """The cycle period [s]."""
    period_ns: int
    spin_ns: int
    """The last part of each wait spent spinning [ns]."""
    limit_s: float
    """A cycle longer than this stops the arm [s] (paced runs)."""
    n_cycles: int
    n_phys: int
    """Physics steps per cycle (0: a robot without a simulated clock)."""


def _timing(robot, controller: Controller, config: LoopConfig) -> _Timing:
    """The run's periods and counts; ValueError as :func:`run_loop` says."""
    n_phys = physics_steps(robot, config)
    if n_phys == 0 and not config.realtime:
        raise ValueError("a robot without a simulated clock (no step()) must run with realtime=True")
    period_s = n_phys * robot.dt if n_phys else config.period_s
    if abs(controller.config.dt - period_s) > 1e-9 * period_s:
        raise ValueError(f"controller dt {controller.config.dt:g} s does not match the cycle period {period_s:g} s")
    if config.realtime:
        check_rate(robot, 1.0 / period_s)
    return _Timing(period_s=period_s, period_ns=round(period_s * 1e9), spin_ns=round(config.spin_s * 1e9),
                   limit_s=config.max_cycle_periods * period_s,
                   n_cycles=max(1, round(config.duration_s / period_s)), n_phys=n_phys)


class _Cycle:
    """The body of one cycle, with what it needs from the run (kept out of ``run_loop`` for reading)."""

    def __init__(self, robot, controller, gains, config, log, signals, n_phys, period_s):
        self.robot, self.controller, self.gains, self.config = robot, controller, gains, config
        # a robot that judges staleness itself (KortexArm: stale_timeout_s) is not stopped sooner by the count
        own = getattr(robot, "stale_timeout_s", None)
        self.stale_cycles = max(config.stale_cycles, math.ceil(own / period_s - 1e-9) if own else 0)
        self.A, self.A_meta, self.n_phys = log.arrays, log.meta, n_phys
        send = robot.command_torque if controller.config.output == "torque" else robot.command_velocity
        self.signals = signals
        self.control_lock = StopControl(robot, send, signals)
        model = robot.model
        self.q_lower, self.q_upper = np.asarray(model.q_lower, float), np.asarray(model.q_upper, float)
        self.checks = Plausibility(model, period_s, controller.config.output, enabled=config.plausibility,
                                   frozen_s=config.frozen_s, speed_margin=config.speed_margin,
                                   max_external_torque=config.max_external_torque)
        self.zeroing = ZeroingMonitor.of(controller.config, period_s)  # the line while zeroing waits
        self.simulated = isinstance(robot, SimulatedRobot)
        self.watchdog: Watchdog | None = None
        self.step = controller.step
        self.state = None
        self.last_t = -math.inf
        self.same_t = 0
        self.last_command = np.zeros(N_JOINTS)

    def control(self) -> tuple[Feedback | None, np.ndarray, str | None, bool]:
        """Read, check, step, command: (feedback, command sent, reason to stop or None, sample is new)."""
        command = np.zeros(N_JOINTS)
        fb, new = None, True
        try:
            fb = normalize_feedback(self.robot.read())
            new = not (math.isfinite(fb.t) and fb.t <= self.last_t)
            self.same_t = self.same_t + 1 if not fb.t > self.last_t else 0
            if math.isfinite(fb.t):
                self.last_t = max(self.last_t, fb.t)
            if self.signals.reason is not None:
                return fb, command, self.signals.reason, new
            reason = feedback_problem(fb, self.config.stop_faults, self.stale_cycles, self.q_lower,
                                      self.q_upper, self.same_t)
            if reason is None and new and self.checks.enabled:
                reason = self.checks.feedback(fb, self.last_command)
            if reason is not None:
                return fb, command, reason, new
            state, cmd = self.step(self.gains, self.state, fb)
            cmd = np.asarray(cmd, dtype=np.float64)
            if not np.all(np.isfinite(cmd)):
                return fb, command, "controller command is not finite", new
            self.zeroing.update(state)
            if self.checks.enabled:
                reason = self.checks.estimate(state)
                if reason is not None:
                    return fb, command, reason, new
            reason = self.control_lock.send(cmd)
            if reason is not None:
                return fb, command, reason, new
            self.state, self.last_command = state, cmd
            return fb, cmd, None, new
        except SafetyError as err:
            return fb, command, f"robot refused: {err}", new
        except KeyboardInterrupt:
            return fb, command, self.signals.escalated or "interrupted (Ctrl-C)", new

    def record(self, i: int, fb: Feedback | None, command, new: bool) -> None:
        A = self.A
        A["command"][i] = command
        A["fresh"][i] = 1.0 if new else 0.0
        if fb is not None:
            A["t"][i], A["fault"][i] = fb.t, fb.fault
            for name in ("q", "qd", "tau"):
                value = getattr(fb, name)
                if value.shape == (N_JOINTS,):  # a malformed sample stays NaN in the log
                    A[name][i] = value
        if self.simulated:
            A["hand_force"][i] = self.robot.hand_force
            A["hand_position"][i] = self.robot.hand_target()
            A["hand_attached"][i] = float(self.robot.hand_attached)
            A["tool_position"][i] = self.robot.tool_position()

    def stop(self) -> None:
        """Stop the robot now: its fastest safe stop after a second signal."""
        (self.robot.fast_stop if self.signals.escalated is not None else self.robot.stop)()


def run_loop(robot, controller: Controller, gains, config: LoopConfig = LoopConfig(), *,  # noqa: B008 (frozen)
             meta: dict | None = None, signals: Signals | None = None) -> LoopResult:
    """Run ``controller`` on ``robot`` at ``config.rate_hz`` for ``config.duration_s`` (module docstring).

    Args:
      robot: a :class:`gen3jax.robot.base.Robot` (entered with ``with`` here).
      controller: from :func:`gen3jax.runtime.controller.make_controller`; its ``config.dt`` must equal the
        cycle period.
      gains: the controller's gains pytree.
      config: :class:`LoopConfig`.
      meta: extra metadata for the log.
      signals: the run's stop requests (default a new :class:`gen3jax.runtime.realtime.Signals`); a caller on
        another thread keeps it to stop the run with :meth:`~gen3jax.runtime.realtime.Signals.request` (its
        handlers are installed from the main thread only).

    Returns:
      :class:`LoopResult`; a stop (watchdog, checks, signal, Ctrl-C) is reported in ``stop_reason``,
      not raised.

    Raises:
      ValueError: a period that does not match the controller's ``dt`` or the simulation's rate, a
        paced rate outside the robot's ``rate_range_hz``, or an unpaced run on a robot without a
        simulated clock.
      RunInterrupted: a signal came before the robot was opened (nothing moved).
    """
    model = robot.model
    timing = _timing(robot, controller, config)
    period_s = timing.period_s
    log_ = RunLog.empty(timing.n_cycles, {
        "robot": type(robot).__name__, "mode": controller.config.mode, "output": controller.config.output,
        "inertia": controller.config.inertia, "observer": controller.config.observer,
        "rate_hz": 1.0 / period_s, "period_s": period_s, "physics_per_cycle": timing.n_phys,
        "realtime": bool(config.realtime), "duration_s": config.duration_s, **(meta or {}),
    })
    with (Signals() if signals is None else signals) as signals:
        cyc = _Cycle(robot, controller, gains, config, log_, signals, timing.n_phys, period_s)
        _prepare(robot, controller, gains, log_, signals, period_s)
        stop_reason, stop_cycle, i = _run_open(robot, controller, gains, config, cyc, timing)
        signals.hold()  # the robot is closed: a signal now only waits for the log to be complete
        if stop_reason is None and signals.reason is not None:  # came after the last cycle's checks
            stop_reason, stop_cycle = signals.reason, i
        if stop_reason is not None:
            log.warning("run_loop: stopped in cycle %s: %s", stop_cycle, stop_reason)
        log_ = log_.truncated(i + 1)
        fill_tool_positions(log_, model)
        log_.meta.update(zeroing_lines=cyc.zeroing.lines, guiding_s=cyc.zeroing.guiding_s)
        log_.meta.update(stop_reason=stop_reason, stop_cycle=stop_cycle,
                         repeated_samples=int(np.sum(log_.arrays["fresh"] == 0.0)))
        stats = cycle_stats(log_, period_s * 1e6, config.realtime)
        log_.meta["stats"] = stats._asdict()
    if signals.later:
        log.warning("run_loop: %s after the robot closed: the run's log is kept", ", ".join(signals.later))
    return LoopResult(log=log_, stats=stats, stop_reason=stop_reason, stop_cycle=stop_cycle, state=cyc.state)


def _prepare(robot, controller: Controller, gains, log_: RunLog, signals: Signals, period_s: float) -> None:
    """Before the robot opens: the controller compiled (or its build waited for), the robot told the period;
    RunInterrupted when a signal came meanwhile."""
    try:
        warm_up(controller, gains, robot.model)  # waits for a native build in progress
        log_.meta.update(backend=controller.backend, backend_note=controller.note, plant_backend=robot.backend)
        robot.set_control_period(period_s)
        gc.collect()
    except KeyboardInterrupt as err:
        raise RunInterrupted(f"interrupted before the robot was opened ({signals.escalated or 'Ctrl-C'}): "
                             "nothing moved") from err
    if signals.reason is not None:
        raise RunInterrupted(f"{signals.reason} before the robot was opened: nothing moved")


def _run_open(robot, controller: Controller, gains, config: LoopConfig, cyc: _Cycle, timing: _Timing):
    """The cycles inside ``with robot:``, the garbage collector off: (stop reason, stop cycle, index of the
    last cycle run); RunInterrupted when a second signal came while the robot opened."""
    stop_reason, stop_cycle, i = None, None, 0
    gc.freeze()  # objects alive now never need scanning again
    collecting = gc.isenabled()
    gc.disable()  # no collection pauses in the cycles (what a cycle allocates is freed by reference counts)
    opened = False
    try:
        with robot:
            opened = True
            try:
                stop_reason, stop_cycle, i = _cycles(robot, controller, gains, config, cyc, timing)
            finally:
                if cyc.watchdog is not None:
                    cyc.watchdog.finish()  # joined before the robot closes
                cyc.control_lock.close()
    except KeyboardInterrupt as err:  # a second signal or Ctrl-C while the robot opened or closed
        if not opened:
            raise RunInterrupted(f"interrupted while the robot opened ({err}): it was stopped and closed") from err
        if stop_reason is None:
            stop_reason, stop_cycle = f"interrupted while closing the robot ({err or 'Ctrl-C'})", i
    finally:
        if collecting:
            gc.enable()
        gc.unfreeze()
    return stop_reason, stop_cycle, i


def _cycles(robot, controller: Controller, gains, config: LoopConfig, cyc: _Cycle, timing: _Timing):
    """The cycles of an open robot: (stop reason, stop cycle, index of the last cycle run)."""
    cyc.step = controller_backend.resolved(controller.step)  # built by now (warm_up): no wrapper per call
    fb = normalize_feedback(robot.read())
    cyc.state = controller.init(gains, fb)
    cyc.last_t = fb.t - timing.period_s
    if config.realtime and config.watchdog_thread:
        cyc.watchdog = Watchdog(cyc.control_lock, timing.limit_s)
        cyc.watchdog.start()  # before the policy below, which raises it one priority above the loop
    guard = cyc.watchdog.native_id if cyc.watchdog is not None else None
    with ThreadPolicy(config.realtime_priority if config.realtime else None, guard) as policy:
        cyc.A_meta.update(thread_policy=policy.applied, thread_policy_note=policy.note)
        return _paced_cycles(robot, config, cyc, timing)


def _paced_cycles(robot, config: LoopConfig, cyc: _Cycle, timing: _Timing):
    """The cycle loop of :func:`_cycles` (module docstring)."""
    A = cyc.A
    period_ns, spin_ns, limit_s, n_phys = timing.period_ns, timing.spin_ns, timing.limit_s, timing.n_phys
    deadline = time.perf_counter_ns()
    i = 0
    try:
        for i in range(timing.n_cycles):  # noqa: B007 (i is read after the loop)
            if config.realtime:
                wait_until(deadline, spin_ns)
            t0 = time.perf_counter_ns()
            if cyc.watchdog is not None:
                cyc.watchdog.beat()
            fb, command, reason, new = cyc.control()
            t1 = time.perf_counter_ns()
            if reason is not None:
                cyc.stop()  # in the same cycle, before anything else
            cyc.record(i, fb, command, new)
            if reason is None:
                for _ in range(n_phys):
                    robot.step()
            t2 = time.perf_counter_ns()
            A["cycle_us"][i], A["busy_us"][i] = (t1 - t0) * 1e-3, (t2 - t0) * 1e-3
            A["late_us"][i] = (t0 - deadline) * 1e-3 if config.realtime else 0.0
            if reason is None and config.realtime and (t2 - t0) * 1e-9 > limit_s:
                reason = (f"watchdog: cycle took {(t2 - t0) * 1e-6:.1f} ms "
                          f"(> {config.max_cycle_periods:g} periods)")
                cyc.stop()
            if reason is None and cyc.control_lock.reason is not None:
                reason = cyc.control_lock.reason
            if reason is not None:
                return reason, i, i
            deadline += period_ns
            now = time.perf_counter_ns()
            if config.realtime and now > deadline:  # missed slots are dropped, not caught up
                deadline += -(-(now - deadline) // period_ns) * period_ns
    except KeyboardInterrupt:  # Ctrl-C (a second signal) while waiting or stepping the physics
        cyc.stop()
        return cyc.signals.escalated or "interrupted (Ctrl-C)", i, i
    return None, None, i
