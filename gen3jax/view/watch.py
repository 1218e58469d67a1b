"""The real arm, watched (``drag``, ``teach``, ``track``, ``replay --robot IP --view``): what a page shows of a run
of :func:`gen3jax.runtime.loop.run_loop` it does not own.

An :class:`ArmWatch` wraps the run's controller step (:meth:`ArmWatch.wrap`): after each step the loop thread
swaps in references to the cycle's measured feedback, the controller's state and its command (plain attribute
assignments: no lock, no copy, nothing the loop waits on). A page (another thread) reads :meth:`ArmWatch.snapshot`
and may only ask for a stop (:meth:`ArmWatch.stop`: :meth:`gen3jax.runtime.realtime.Signals.request` on the
run's own :class:`~gen3jax.runtime.realtime.Signals`, the request a Ctrl-C makes). Nothing here reaches the robot:
no command, no setting, no handle.

The twin's prediction beside the measured arm is the model's one-step prediction from the same command:
``q_pred[k] = q[k-1] + qd_cmd[k-1] * (t[k] - t[k-1])`` over the feedback's time stamps (joint-speed output; the
arm as an ideal speed servo), and its error against the measurement ``q[k]`` [rad]; NaN in torque output.
"""

from __future__ import annotations

import math
import time
from typing import NamedTuple

import numpy as np

from gen3jax.runtime.realtime import Signals


class WatchSnapshot(NamedTuple):
    """What the page shows of the real arm (numpy, joint space; NaN where not known yet)."""

    phase: str
    """``"starting"`` (before the first cycle), ``"running"`` or ``"stopped"``."""
    t_s: float
    """Time stamp of the last feedback [s] (the robot's monotonic clock)."""
    q: np.ndarray
    """Measured joint positions [rad], shape (7,)."""
    q_pred: np.ndarray
    """The model's prediction of ``q`` from the previous cycle's command [rad], shape (7,) (module docstring)."""
    prediction_error_rad: float
    """Largest ``|q - q_pred|`` over the joints [rad]."""
    tau_ext_nm: np.ndarray
    """The controller's external-torque estimate, its zeroing offset removed [N m], shape (7,) (NaN: the controller
    keeps none in reach, the interrupt machine of track and replay)."""
    guard_level: float
    """The oscillation guard's damping multiplier [1] (NaN: the law has none)."""
    guiding: bool
    """Whether zeroing is done and the law guides."""
    sensor_fault: int
    """The controller's sticky sensor-check code (0: none)."""
    feedback_fault: int
    """The last feedback's FAULT_* flags (0: none)."""
    step_us: float
    """The controller step of the last cycle [us]."""
    cycle_max_us: float
    """The longest interval between two cycles' steps since the last snapshot [us]."""
    cycles: int
    """Controller steps so far."""
    stop_reason: str | None
    """Why the run stopped (None: running or ran its length)."""


class _WatchProbe:
    """The controller step as the loop calls it, keeping references to the cycle's inputs and outputs."""

    def __init__(self, step):
        self.step = step
        self.feedback = self.state = self.command = self.prev_q = self.prev_qd_cmd = self.prev_t = None
        self.n, self.step_ns, self.last_ns, self.max_gap_ns = 0, 0, 0, 0

    def __call__(self, gains, state, feedback):
        t0 = time.perf_counter_ns()
        out = self.step(gains, state, feedback)
        t1 = time.perf_counter_ns()
        if self.last_ns:
            self.max_gap_ns = max(self.max_gap_ns, t0 - self.last_ns)
        if self.command is not None:  # the previous cycle's measurement and command, for the prediction
            self.prev_q, self.prev_qd_cmd, self.prev_t = self.feedback.q, self.command, self.feedback.t
        self.last_ns, self.step_ns, self.feedback, self.state, self.command = t0, t1 - t0, feedback, out[0], out[1]
        self.n += 1
        return out


class ArmWatch:
    """The watched run (module docstring): ``wrap`` its controller, pass ``signals`` to ``run_loop``.

    Args:
      dt: the control period [s].
      output: the controller output, ``"velocity"`` or ``"torque"`` (no prediction in torque output).
    """

    def __init__(self, dt: float, output: str = "velocity"):
        if not (isinstance(dt, int | float) and math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt: must be a positive period [s], got {dt!r}")
        self.dt, self.output = float(dt), output
        self.signals = Signals()
        self.stop_reason: str | None = None
        self.finished = False
        self._probe: _WatchProbe | None = None

    def wrap(self, controller):
        """The :class:`gen3jax.runtime.controller.Controller` with its step observed (same results)."""
        from gen3jax.runtime.backend import resolved

        self._probe = _WatchProbe(resolved(controller.step))
        return controller._replace(step=self._probe)

    def stop(self, reason: str = "stopped from the page") -> None:
        """Ask the loop to stop the arm (its own stop, from any thread; the loop stops within one period)."""
        self.signals.request(reason)

    def done(self, stop_reason: str | None) -> None:
        """The run has returned (the caller, once ``run_loop`` returned)."""
        self.stop_reason, self.finished = stop_reason, True

    def snapshot(self) -> WatchSnapshot:
        """What the page shows now (never blocks the loop)."""
        probe = self._probe
        fb = probe.feedback if probe is not None else None
        state = probe.state if probe is not None else None
        nan7 = np.full(7, np.nan)
        phase = "stopped" if self.finished else ("running" if fb is not None else "starting")
        if fb is None or state is None:
            return WatchSnapshot(phase, math.nan, nan7, nan7, math.nan, nan7, math.nan, False, 0, 0, math.nan,
                                 math.nan, 0, self.stop_reason or self.signals.reason)
        q = np.asarray(fb.q, dtype=float)
        prev_q, prev_cmd, prev_t = probe.prev_q, probe.prev_qd_cmd, probe.prev_t
        if self.output == "velocity" and prev_q is not None:
            q_pred = np.asarray(prev_q, dtype=float) + np.asarray(prev_cmd, dtype=float) * (float(fb.t) - prev_t)
            err = float(np.max(np.abs(q - q_pred)))
        else:
            q_pred, err = nan7, math.nan
        # a drag controller's state (a ControllerState); the interrupt machine's (track, replay) is one flat vector
        zero, law_state = getattr(state, "zero", None), getattr(state, "law_state", None)
        guard = getattr(law_state, "guard", None)
        level = float(np.exp(float(guard.log_level))) if guard is not None else math.nan
        gap, probe.max_gap_ns = probe.max_gap_ns, 0
        tau_ext = (np.asarray(state.tau_ext, dtype=float) - np.asarray(zero.offset, dtype=float) if zero is not None
                   else nan7)
        return WatchSnapshot(
            phase=phase, t_s=float(fb.t), q=q, q_pred=q_pred, prediction_error_rad=err, tau_ext_nm=tau_ext,
            guard_level=level, guiding=zero is not None and float(zero.guiding) > 0.5,
            sensor_fault=int(float(getattr(zero, "fault", 0.0))), feedback_fault=int(fb.fault),
            step_us=probe.step_ns * 1e-3, cycle_max_us=gap * 1e-3, cycles=probe.n,
            stop_reason=self.stop_reason or self.signals.reason)
