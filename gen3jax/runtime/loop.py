"""The fixed-rate runner: one controller step per cycle on a monotonic clock, a watchdog, a log.

Per cycle (period :math:`T = 1/\\text{rate}`):

1. wait for the cycle's deadline (paced runs only): ``time.sleep`` until ``spin_s`` before it, then
   spin on ``time.perf_counter_ns``;
2. ``robot.read()``; the watchdog checks the sample (below);
3. ``state, command = step(gains, state, feedback)``, the jitted step of
   :func:`gen3jax.control.admittance.make_step`, the same function the simulated arm and the MJX
   rollouts run; the command comes back as NumPy;
4. ``robot.command_velocity`` (or ``command_torque`` for a torque-output controller);
5. on the simulated arm, ``robot.step()`` as many times as physics periods fit one control period
   (a 40 Hz controller on the 1 kHz simulation: 25 physics steps, the command held in between);
6. one log row (:mod:`gen3jax.runtime.log`).

Always inside ``with robot:``: leaving the runner, normally, on an exception or on Ctrl-C, stops the
arm. A run ends early, with ``robot.stop()`` called in the same cycle and before any further
command, when

- the feedback carries a flag of ``LoopConfig.stop_faults`` (stale, NaN, arm fault; a joint at its
  position limit is left to the controller, which refuses motion outward there);
- the feedback has NaN/inf, a wrong shape, or its time stamp has not advanced for
  ``stale_cycles`` cycles;
- the command is not finite, or the robot refuses it (``SafetyError``);
- (paced runs) a cycle takes longer than ``max_cycle_periods`` periods: checked at the end of
  every cycle and, while a cycle is still running, by a watchdog thread that calls ``robot.stop()``
  itself (commands are sent under a lock it takes, so none follows its stop).

Not paced (``realtime=False``, the simulated arm only): simulated time advances one period per
cycle whatever the wall clock does, as fast as the machine allows; the control compute is still
timed, and a cycle counts as an overrun when that compute alone exceeds the period.

The controller's compilation happens before ``with robot:`` (a warm-up call on a synthetic sample
of the same shapes and dtypes), so no real arm waits in servoing mode for a compiler.
"""

from __future__ import annotations

import dataclasses
import gc
import math
import threading
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import numpy as np

from gen3jax import kinematics
from gen3jax.control.admittance import ControllerConfig, init_state, make_step
from gen3jax.model.types import N_JOINTS, Model
from gen3jax.runtime import metrics
from gen3jax.runtime.log import RunLog
from gen3jax.types import FAULT_ARM, FAULT_LIMIT, FAULT_NAN, FAULT_STALE, Feedback, SafetyError, feedback_fault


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
    """Watchdog: cycles in a row with a time stamp that has not advanced before the feedback is stale."""
    stop_faults: int = FAULT_STALE | FAULT_NAN | FAULT_ARM
    """Feedback fault flags that stop the arm."""
    spin_s: float = 2e-4
    """Last part of each wait spent spinning instead of sleeping [s] (sleep overshoots by ~0.1 ms)."""
    watchdog_thread: bool = True
    """Paced runs: also watch running cycles from a thread (stops a cycle that hangs)."""

    def __post_init__(self):
        for name in ("rate_hz", "duration_s", "max_cycle_periods"):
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

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz


class Controller(NamedTuple):
    """A controller as the runner calls it."""

    config: ControllerConfig
    step: Callable
    """Jitted ``step(gains, state, feedback) -> (state, command)`` (:func:`make_step`)."""
    init: Callable
    """``init(gains, feedback) -> state``."""


def make_controller(model: Model, config: ControllerConfig) -> Controller:
    """The :class:`Controller` of :func:`gen3jax.control.admittance.make_step` for this arm and config."""
    step = make_step(model, config)
    # jitted: one compilation (and one persistent-cache entry) instead of an op-by-op first call
    init = jax.jit(lambda gains, fb: init_state(config, gains, model, fb))
    return Controller(config=config, step=step, init=init)


class CycleStats(NamedTuple):
    """Timing of a run's cycles (control compute: read, controller step, command)."""

    median_us: float
    p99_us: float
    max_us: float
    n_cycles: int
    overruns: int
    """Cycles that missed their deadline (:func:`gen3jax.runtime.metrics.overruns`)."""
    overrun_pct: float


class LoopResult(NamedTuple):
    """What a run returns."""

    log: RunLog
    """One row per cycle run (the stopping cycle included)."""
    stats: CycleStats
    stop_reason: str | None
    """Why the watchdog stopped the run early; None when it ran its full duration."""
    stop_cycle: int | None
    """Index of the cycle in which the arm was stopped (None: not stopped early)."""
    state: Any
    """The controller state after the last cycle."""


def normalize_feedback(fb: Feedback) -> Feedback:
    """The sample as the jitted step always sees it: float t, float64 arrays, int flags (no retrace)."""
    return Feedback(
        t=float(fb.t),
        q=np.asarray(fb.q, dtype=np.float64),
        qd=np.asarray(fb.qd, dtype=np.float64),
        tau=np.asarray(fb.tau, dtype=np.float64),
        fault=int(fb.fault),
    )


def warm_up(controller: Controller, gains, model: Model) -> None:
    """Compile the step on a synthetic sample at rest (shapes and dtypes of a real one)."""
    q = np.clip(np.zeros(N_JOINTS), np.asarray(model.q_lower, float), np.asarray(model.q_upper, float))
    fb = normalize_feedback(Feedback(0.0, q, np.zeros(N_JOINTS), np.zeros(N_JOINTS), 0))
    state = controller.init(gains, fb)
    jax.block_until_ready(controller.step(gains, state, fb))


def physics_steps(robot, config: LoopConfig) -> int:
    """Physics steps per cycle: 0 for a robot without ``step()``; ValueError if the rates do not divide."""
    if not callable(getattr(robot, "step", None)):
        return 0
    if config.physics_per_cycle is not None:
        return config.physics_per_cycle
    ratio = 1.0 / (config.rate_hz * robot.dt)
    n = max(1, round(ratio))
    if abs(n - ratio) > 1e-6 * ratio:
        raise ValueError(f"rate {config.rate_hz:g} Hz is not the physics rate {1 / robot.dt:g} Hz divided by "
                         "an integer")
    return n


class _Watchdog(threading.Thread):
    """Stops the robot when no cycle has started for ``limit_s`` (a cycle hangs)."""

    def __init__(self, robot, lock: threading.Lock, limit_s: float):
        super().__init__(name="gen3jax-watchdog", daemon=True)
        self.robot, self.lock, self.limit_s = robot, lock, limit_s
        self.last = time.perf_counter()
        self.reason: str | None = None
        self.done = threading.Event()

    def beat(self) -> None:
        self.last = time.perf_counter()

    def run(self) -> None:
        check = max(self.limit_s / 4.0, 1e-3)
        while not self.done.wait(check):
            idle = time.perf_counter() - self.last
            if idle > self.limit_s:
                got = self.lock.acquire(timeout=self.limit_s)
                try:
                    self.reason = f"watchdog: a cycle ran for more than {idle * 1e3:.1f} ms"
                    self.robot.stop()
                finally:
                    if got:
                        self.lock.release()
                return


def _wait_until(deadline_ns: int, spin_ns: int) -> None:
    remaining = deadline_ns - time.perf_counter_ns()
    if remaining > spin_ns:
        time.sleep((remaining - spin_ns) * 1e-9)
    while time.perf_counter_ns() < deadline_ns:
        pass


def _feedback_problem(fb: Feedback, config: LoopConfig, q_lower, q_upper, same_t: int) -> str | None:
    """Why ``fb`` must stop the arm, or None. Kept cheap: it runs in every cycle (a few us)."""
    if fb.q.shape != (N_JOINTS,) or fb.qd.shape != (N_JOINTS,) or fb.tau.shape != (N_JOINTS,):
        return "feedback has a wrong shape"
    # a NaN or inf anywhere makes the sum non-finite (finite values overflow only near 1e308: a stop too)
    total = fb.t + np.add.reduce(fb.q) + np.add.reduce(fb.qd) + np.add.reduce(fb.tau)
    flags = fb.fault if math.isfinite(total) else fb.fault | FAULT_NAN
    if config.stop_faults & FAULT_LIMIT and not flags & FAULT_NAN:
        flags = feedback_fault(fb, q_lower, q_upper)
    if flags & FAULT_NAN:
        return "feedback has NaN/inf"
    if flags & config.stop_faults & FAULT_STALE:
        return "feedback flagged stale"
    if flags & config.stop_faults & FAULT_ARM:
        return "the arm reports a fault"
    if flags & config.stop_faults:
        return f"feedback fault flags {flags:#x}"
    if same_t >= config.stale_cycles:
        return f"feedback time stamp has not advanced for {same_t} cycles"
    return None


def _stats(log: RunLog, period_us: float, realtime: bool) -> CycleStats:
    a = log.arrays
    n = len(log)
    over = metrics.overruns(a["cycle_us"], a["busy_us"], a["late_us"], period_us, realtime)
    c = a["cycle_us"][np.isfinite(a["cycle_us"])]
    return CycleStats(
        median_us=metrics.cycle_median_us(c),
        p99_us=metrics.cycle_p99_us(c),
        max_us=float(c.max()) if len(c) else math.nan,
        n_cycles=n,
        overruns=over,
        overrun_pct=100.0 * over / n if n else 0.0,
    )


@jax.jit
def _tool_positions(model: Model, q):
    return jax.vmap(lambda x: kinematics.tool_pose(model, x)[1])(q)


def _fill_tool_positions(log: RunLog, model: Model) -> None:
    """Tool positions from the logged joint angles where the backend gave none (real arm)."""
    tool = log.arrays["tool_position"]
    q = log.arrays["q"]
    missing = ~np.isfinite(tool).all(axis=1) & np.isfinite(q).all(axis=1)
    if missing.any():
        n = len(q)
        rows = max(4096, 1 << max(n - 1, 1).bit_length())  # 4096 or a power of two: few compilations
        padded = np.zeros((rows, N_JOINTS))
        padded[:n] = np.where(np.isfinite(q), q, 0.0)
        tool[missing] = np.asarray(_tool_positions(model, padded))[:n][missing]


class _Cycle:
    """The body of one cycle, with what it needs from the run (kept out of ``run_loop`` for reading)."""

    def __init__(self, robot, controller, gains, config, log, lock, n_phys):
        self.robot, self.controller, self.gains, self.config = robot, controller, gains, config
        self.A, self.lock, self.n_phys = log.arrays, lock, n_phys
        self.send = robot.command_torque if controller.config.output == "torque" else robot.command_velocity
        model = robot.model
        self.q_lower, self.q_upper = np.asarray(model.q_lower, float), np.asarray(model.q_upper, float)
        self.sim_extras = all(hasattr(robot, a) for a in ("hand_force", "hand_target", "hand_attached",
                                                          "tool_position"))
        self.watchdog = None
        self.state = None
        self.last_t = -math.inf
        self.same_t = 0

    def control(self) -> tuple[Feedback | None, np.ndarray, str | None]:
        """Read, check, step, command: (feedback, command sent, reason to stop or None)."""
        command = np.zeros(N_JOINTS)
        fb = None
        try:
            fb = normalize_feedback(self.robot.read())
            self.same_t = self.same_t + 1 if not fb.t > self.last_t else 0
            if math.isfinite(fb.t):
                self.last_t = max(self.last_t, fb.t)
            reason = _feedback_problem(fb, self.config, self.q_lower, self.q_upper, self.same_t)
            if reason is not None:
                return fb, command, reason
            state, cmd = self.controller.step(self.gains, self.state, fb)
            cmd = np.asarray(cmd, dtype=np.float64)
            if not np.all(np.isfinite(cmd)):
                return fb, command, "controller command is not finite"
            with self.lock:
                if self.watchdog is not None and self.watchdog.reason is not None:
                    return fb, command, self.watchdog.reason
                self.send(cmd)
            self.state = state
            return fb, cmd, None
        except SafetyError as err:
            return fb, command, f"robot refused: {err}"
        except KeyboardInterrupt:
            return fb, command, "interrupted (Ctrl-C)"

    def record(self, i: int, fb: Feedback | None, command) -> None:
        A = self.A
        A["command"][i] = command
        if fb is not None:
            A["t"][i], A["fault"][i] = fb.t, fb.fault
            for name in ("q", "qd", "tau"):
                value = getattr(fb, name)
                if value.shape == (N_JOINTS,):  # a malformed sample stays NaN in the log
                    A[name][i] = value
        if self.sim_extras:
            A["hand_force"][i] = self.robot.hand_force
            A["hand_position"][i] = self.robot.hand_target()
            A["hand_attached"][i] = float(self.robot.hand_attached)
            A["tool_position"][i] = self.robot.tool_position()


def run_loop(robot, controller: Controller, gains, config: LoopConfig = LoopConfig(), *,  # noqa: B008 (frozen)
             meta: dict | None = None) -> LoopResult:
    """Run ``controller`` on ``robot`` at ``config.rate_hz`` for ``config.duration_s`` (module docstring).

    Args:
      robot: a :class:`gen3jax.robot.base.Robot` (entered with ``with`` here).
      controller: from :func:`make_controller`; its ``config.dt`` must equal the cycle period.
      gains: the controller's gains pytree.
      config: :class:`LoopConfig`.
      meta: extra metadata for the log.

    Returns:
      :class:`LoopResult`; a watchdog stop (or Ctrl-C) is reported in ``stop_reason``, not raised.

    Raises:
      ValueError: a period that does not match the controller's ``dt`` or the simulation's rate, or
        an unpaced run on a robot without a simulated clock.
    """
    model = robot.model
    n_phys = physics_steps(robot, config)
    if n_phys == 0 and not config.realtime:
        raise ValueError("a robot without a simulated clock (no step()) must run with realtime=True")
    period_s = n_phys * robot.dt if n_phys else config.period_s
    if abs(controller.config.dt - period_s) > 1e-9 * period_s:
        raise ValueError(f"controller dt {controller.config.dt:g} s does not match the cycle period {period_s:g} s")
    period_ns = round(period_s * 1e9)
    spin_ns = round(config.spin_s * 1e9)
    limit_s = config.max_cycle_periods * period_s
    n_cycles = max(1, round(config.duration_s / period_s))
    log = RunLog.empty(n_cycles, {
        "robot": type(robot).__name__, "mode": controller.config.mode, "output": controller.config.output,
        "inertia": controller.config.inertia, "observer": controller.config.observer,
        "rate_hz": 1.0 / period_s, "period_s": period_s, "physics_per_cycle": n_phys,
        "realtime": bool(config.realtime), "duration_s": config.duration_s, **(meta or {}),
    })
    A = log.arrays
    warm_up(controller, gains, model)
    lock = threading.Lock()
    cyc = _Cycle(robot, controller, gains, config, log, lock, n_phys)
    stop_reason, stop_cycle, i = None, None, 0
    gc.collect()
    gc.freeze()  # objects alive now never need scanning again: shorter collections in the loop
    try:
        with robot:
            fb = normalize_feedback(robot.read())
            cyc.state = controller.init(gains, fb)
            cyc.last_t = fb.t - period_s
            if config.realtime and config.watchdog_thread:
                cyc.watchdog = _Watchdog(robot, lock, limit_s)
                cyc.watchdog.start()
            deadline = time.perf_counter_ns()
            try:
                for i in range(n_cycles):  # noqa: B007 (i is read after the loop)
                    if config.realtime:
                        _wait_until(deadline, spin_ns)
                    t0 = time.perf_counter_ns()
                    if cyc.watchdog is not None:
                        cyc.watchdog.beat()
                    fb, command, reason = cyc.control()
                    t1 = time.perf_counter_ns()
                    if reason is not None:
                        robot.stop()  # in the same cycle, before anything else
                    cyc.record(i, fb, command)
                    if reason is None:
                        for _ in range(n_phys):
                            robot.step()
                    t2 = time.perf_counter_ns()
                    A["cycle_us"][i], A["busy_us"][i] = (t1 - t0) * 1e-3, (t2 - t0) * 1e-3
                    A["late_us"][i] = (t0 - deadline) * 1e-3 if config.realtime else 0.0
                    if reason is None and config.realtime and (t2 - t0) * 1e-9 > limit_s:
                        reason = (f"watchdog: cycle took {(t2 - t0) * 1e-6:.1f} ms "
                                  f"(> {config.max_cycle_periods:g} periods)")
                        robot.stop()
                    if reason is None and cyc.watchdog is not None and cyc.watchdog.reason is not None:
                        reason = cyc.watchdog.reason
                    if reason is not None:
                        stop_reason, stop_cycle = reason, i
                        break
                    deadline += period_ns
                    now = time.perf_counter_ns()
                    if config.realtime and now > deadline:  # missed slots are dropped, not caught up
                        deadline += -(-(now - deadline) // period_ns) * period_ns
            except KeyboardInterrupt:  # Ctrl-C while waiting or stepping the physics
                robot.stop()
                stop_reason, stop_cycle = "interrupted (Ctrl-C)", i
    finally:
        if cyc.watchdog is not None:
            cyc.watchdog.done.set()
        gc.unfreeze()
    log = log.truncated(i + 1)
    _fill_tool_positions(log, model)
    log.meta.update(stop_reason=stop_reason, stop_cycle=stop_cycle)
    stats = _stats(log, period_s * 1e6, config.realtime)
    log.meta["stats"] = stats._asdict()
    return LoopResult(log=log, stats=stats, stop_reason=stop_reason, stop_cycle=stop_cycle, state=cyc.state)
