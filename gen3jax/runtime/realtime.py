"""The real-time side of the loop: the pacing wait, the thread policy, the stop signals and the watchdog.

- :func:`wait_until`: sleep until ``spin_ns`` before a deadline, then spin on ``time.perf_counter_ns``.
- :class:`ThreadPolicy`: the loop thread under ``SCHED_FIFO`` for the cycles (the watchdog one priority
  above it), restored after; where not permitted, one note and the normal policy. :class:`HelperPolicy`: the
  threads beside a paced loop that share its interpreter (a page's) one priority below it.
- :class:`Signals`: every catchable signal that would end the process (:data:`STOP_SIGNALS`: SIGINT, SIGTERM,
  SIGHUP, SIGQUIT, SIGUSR1, SIGUSR2, SIGALRM, ...; those left at their default action, or SIGINT's
  KeyboardInterrupt) for one run, installed from the main thread: the first asks for a stop, a second raises
  KeyboardInterrupt (the robot's fastest safe stop); once the robot is closed (:meth:`Signals.hold`) they
  are only recorded, so the log, the JSON and a partial recording are still written.
  SIGPIPE and SIGXFSZ are ignored by Python itself (a write fails with an error instead) and stay so.
- :func:`hold_signals`: the same signals recorded, never raised, while a command writes what a run produced.
  A command's start-up holds them too (``on_second``: a second signal ends it at once).
- :class:`StopControl`: commands and the watchdog's stop under one lock, so no command follows a stop and
  the watchdog never stops the arm once the main thread has closed it.
- :class:`Watchdog`: the thread that stops the robot when a cycle hangs.

The main thread owns the stop: it stops the arm on every exit path of the loop, and finishes the
watchdog (:meth:`Watchdog.finish`) and closes the control (:meth:`StopControl.close`) before the robot
closes.
"""

from __future__ import annotations

import logging
import os
import signal
import threading
import time

log = logging.getLogger(__name__)

STOP_SIGNALS = ("SIGINT", "SIGTERM", "SIGHUP", "SIGQUIT", "SIGUSR1", "SIGUSR2", "SIGPIPE", "SIGALRM",
                "SIGVTALRM", "SIGPROF", "SIGXCPU", "SIGXFSZ", "SIGIO", "SIGPWR", "SIGSTKFLT")
"""Signals whose default action ends the process and that a handler can catch (the faults a program's own
code raises, SIGSEGV, SIGBUS, SIGFPE, SIGILL, SIGABRT, are left to Python); each one present on this system
and not ignored is handled."""
MAX_REALTIME_PRIORITY = 98
"""Highest ``LoopConfig.realtime_priority``: the watchdog runs one above it, and SCHED_FIFO ends at 99."""
WATCHDOG_JOIN_S = 2.0  # the longest the main thread waits for a watchdog that is stopping the arm


def _handled(number) -> bool:
    """A stop signal not ignored (an ignored one, as Python's SIGPIPE, ends nothing and stays ignored)."""
    return signal.getsignal(number) is not signal.SIG_IGN


def install_stop_handlers(handler) -> dict:
    """``handler`` on every :data:`STOP_SIGNALS` present and not ignored (main thread only; none elsewhere);
    returns ``{signal number: the old handler}`` for :func:`restore_handlers`."""
    old_handlers: dict = {}
    if threading.current_thread() is not threading.main_thread():
        return old_handlers
    for name in STOP_SIGNALS:
        number = getattr(signal, name, None)
        if number is None or not _handled(number):
            continue
        try:
            old = signal.signal(number, handler)
        except (ValueError, OSError):  # not settable here
            continue
        old_handlers[number] = signal.SIG_DFL if old is None else old
    return old_handlers


def restore_handlers(old_handlers: dict) -> None:
    """Put back the handlers :func:`install_stop_handlers` replaced."""
    for number, old in old_handlers.items():
        signal.signal(number, old)


class Signals:
    """Handlers of :data:`STOP_SIGNALS` for one run (main thread only; the old ones restored after).

    The first signal only records a request (``reason``): the loop stops the arm at its next check,
    within one period, and closes normally. A second one raises KeyboardInterrupt (``escalated``).
    Once :meth:`hold` was called (the robot is closed) every signal is only recorded (``later``).
    """

    def __init__(self):
        self.reason: str | None = None
        self.escalated: str | None = None
        self.later: list[str] = []
        self.holding = False
        self._old: dict = {}

    def __enter__(self) -> Signals:
        self._old = install_stop_handlers(self._handle)
        return self

    def request(self, reason: str) -> None:
        """Ask for a stop as a first signal does, from any thread (a page's stop button): the loop stops the
        arm at its next check, within one period, and closes normally."""
        if self.reason is None and not self.holding:
            self.reason = reason

    def hold(self) -> None:
        """From now on a signal is only recorded: the robot is closed, what the run produced is being kept."""
        self.holding = True

    def __exit__(self, *exc) -> bool:
        restore_handlers(self._old)
        self._old = {}
        return False

    def _handle(self, number, frame) -> None:
        name = signal.Signals(number).name
        if self.holding:  # the robot is closed: nothing to stop, the log is being completed
            self.later.append(name)
            return
        if self.reason is None:
            self.reason = "interrupted (Ctrl-C, SIGINT)" if name == "SIGINT" else f"stopped by {name}"
            return
        self.escalated = f"second signal ({name}): fastest safe stop"
        raise KeyboardInterrupt(self.escalated)


class _Hold:
    """The handlers of :func:`hold_signals`."""

    def __init__(self, on_second=None, note: bool = True):
        self.received: list[str] = []
        self.on_second, self.note = on_second, note
        self._old: dict = {}

    def __enter__(self) -> _Hold:
        self._old = install_stop_handlers(self._handle)
        return self

    def __exit__(self, *exc) -> bool:
        restore_handlers(self._old)
        self._old = {}
        if self.received and self.note:
            log.warning("%s while saving: saved first", ", ".join(self.received))
        return False

    def _handle(self, number, frame) -> None:
        self.received.append(signal.Signals(number).name)
        if self.on_second is not None and len(self.received) >= 2:
            self.on_second(self.received)


def hold_signals(on_second=None, note: bool = True) -> _Hold:
    """``with hold_signals():`` every stop signal is recorded (``.received``), never raised, until the block ends:
    the block that writes a run's log, JSON and recording finishes whatever Ctrl-C comes.

    ``on_second``: called (from the handler) on the second signal instead of recording it, e.g. to end a
    start-up that nothing can be lost in at once (a KeyboardInterrupt raised inside an extension module's
    import, as JAX's, can abort the process). ``note``: log one line for the signals received, at the end."""
    return _Hold(on_second, note)


class StopControl:
    """Commands and the watchdog's stop under one lock; once ``closed`` the watchdog does nothing."""

    def __init__(self, robot, send, signals: Signals):
        self.robot, self._send, self.signals = robot, send, signals
        self.lock = threading.Lock()
        self.reason: str | None = None  # the watchdog's
        self.closed = False

    def send(self, command) -> str | None:
        """Send ``command`` unless a stop was asked for (its reason is returned then)."""
        with self.lock:
            if self.reason is not None:
                return self.reason
            if self.signals.reason is not None:
                return self.signals.reason
            self._send(command)
        return None

    def watchdog_stop(self, reason: str, wait_s: float) -> None:
        """The watchdog's stop: waits ``wait_s`` for a command in flight (then stops anyway), never after close."""
        got = self.lock.acquire(timeout=wait_s)
        try:
            if self.closed:
                return
            self.reason = reason
            self.robot.stop()
        finally:
            if got:
                self.lock.release()

    def close(self) -> None:
        with self.lock:
            self.closed = True


class Watchdog(threading.Thread):
    """Stops the robot when no cycle has started for ``limit_s`` (a cycle hangs)."""

    def __init__(self, control: StopControl, limit_s: float):
        super().__init__(name="gen3jax-watchdog", daemon=True)
        self.control, self.limit_s = control, limit_s
        self.last = time.perf_counter()
        self.done = threading.Event()

    def beat(self) -> None:
        self.last = time.perf_counter()

    def run(self) -> None:
        check = min(max(self.limit_s / 10.0, 5e-4), 0.05)
        while not self.done.wait(check):
            idle = time.perf_counter() - self.last
            if idle > self.limit_s:
                self.control.watchdog_stop(f"watchdog: a cycle ran for more than {idle * 1e3:.1f} ms",
                                           0.5 * self.limit_s)
                return

    def finish(self) -> None:
        """Stop watching and wait for a stop in progress (bounded: the robot's stop is)."""
        self.done.set()
        if self.is_alive():
            self.join(WATCHDOG_JOIN_S)


class HelperPolicy:
    """Other threads (their native ids ``tids``) under ``SCHED_FIFO`` at ``priority``, restored on exit; not
    permitted, the reason is ``note`` (logged once) and nothing changes. Threads they start later get the normal
    policy (reset-on-fork).

    For the threads that share the interpreter with a paced loop (a page's): holding the GIL, a thread of the
    normal policy can lose its CPU to any other program (a browser drawing in software), and the loop then waits
    for the interpreter until it gets it back; one priority below the loop's, it keeps its CPU for the
    microseconds it holds the GIL, and the loop still runs first.
    """

    def __init__(self, tids, priority: int):
        self.tids, self.priority = tuple(tids), priority
        self.applied: str | None = None
        self.note: str | None = None
        self._policy = ThreadPolicy(None)

    def __enter__(self) -> HelperPolicy:
        try:
            for tid in self.tids:
                self._policy._set(tid, self.priority)
            self.applied = f"SCHED_FIFO {self.priority} ({len(self.tids)} threads)"
        except (OSError, AttributeError) as err:
            self.__exit__()
            self.note = (f"SCHED_FIFO {self.priority} for {len(self.tids)} helper threads not permitted here "
                         f"({getattr(err, 'strerror', None) or err}); they keep the normal policy")
            log.warning("%s", self.note)
        return self

    def __exit__(self, *exc) -> bool:
        return self._policy.__exit__()


class ThreadPolicy:
    """The calling thread under ``SCHED_FIFO`` at ``priority`` (None: left as it is), restored on exit; not
    permitted, the reason is ``note`` (logged once) and nothing changes.

    ``guard``: the native id of the watchdog thread, raised to ``SCHED_FIFO`` ``priority + 1`` with the
    loop (a real-time loop that hangs in a spin would otherwise keep a normal-policy watchdog off its CPU).
    """

    def __init__(self, priority: int | None, guard: int | None = None):
        self.priority, self.guard = priority, guard
        self.applied: str | None = None
        self.note: str | None = None
        self._restore: list = []  # (thread id, 0 for this one; old policy, old param)

    def _set(self, tid: int, priority: int) -> None:
        old = (os.sched_getscheduler(tid), os.sched_getparam(tid))
        # 0: this thread (Linux); reset-on-fork: threads and processes it starts get the normal policy
        policy = os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0)
        os.sched_setscheduler(tid, policy, os.sched_param(priority))
        self._restore.append((tid, *old))

    def __enter__(self) -> ThreadPolicy:
        if self.priority is None:
            return self
        asked = self.priority
        try:
            if self.guard is not None:
                asked = self.priority + 1  # the watchdog's
                self._set(self.guard, asked)
            asked = self.priority
            self._set(0, asked)
            self.applied = f"SCHED_FIFO {self.priority}"
        except (OSError, AttributeError) as err:
            self.__exit__()
            who = "the watchdog's " if asked != self.priority else ""
            self.note = (f"run_loop: {who}SCHED_FIFO {asked} not permitted here "
                         f"({getattr(err, 'strerror', None) or err}); running with the normal policy")
            log.warning("%s", self.note)
        return self

    def __exit__(self, *exc) -> bool:
        for tid, policy, param in reversed(self._restore):
            try:
                os.sched_setscheduler(tid, policy, param)
            except OSError as err:  # a thread that ended meanwhile
                log.debug("run_loop: could not restore the policy of thread %s: %s", tid, err)
        self._restore = []
        return False


def wait_until(deadline_ns: int, spin_ns: int) -> None:
    """Return at ``deadline_ns`` (``time.perf_counter_ns``): sleep until ``spin_ns`` [ns] before it, then spin."""
    remaining = deadline_ns - time.perf_counter_ns()
    if remaining > spin_ns:
        time.sleep((remaining - spin_ns) * 1e-9)
    while time.perf_counter_ns() < deadline_ns:
        pass
