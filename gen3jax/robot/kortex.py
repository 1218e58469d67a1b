"""The real Kinova Gen3 through Kinova's ``kortex_api``: :class:`KortexArm`.

Three modes:

* ``"high_level"``: joint speeds through ``Base.SendJointSpeedsCommand`` (about 40 Hz) in
  SINGLE_LEVEL_SERVOING; feedback from ``BaseCyclic.RefreshFeedback`` on each :meth:`read`.
* ``"low_level_velocity"`` / ``"low_level_torque"``: 1 kHz cyclic control in LOW_LEVEL_SERVOING with
  every actuator in VELOCITY or TORQUE control mode; each :meth:`command_velocity` /
  :meth:`command_torque` call is one cycle (one ``BaseCyclic.Refresh``, 3 ms timeout) and
  :meth:`read` returns the feedback of the last cycle.

Safety: commands pass :func:`safe_velocity` / :func:`safe_torque`. A bad command (NaN, wrong
shape, wrong mode), an exception from the API, no fresh feedback for ``stale_timeout_s``, or a fault
reported by the arm stops the arm (zero speed, actuators back to POSITION mode, SINGLE_LEVEL_SERVOING)
and every later command raises :class:`SafetyError` until :meth:`resume`. Leaving the ``with`` block,
normally, on an exception or on Ctrl-C, runs the same sequence, then closes the sessions and
disconnects the transports.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

import numpy as np

from gen3jax.robot.base import Robot
from gen3jax.robot.kortex_cyclic import CyclicFrame, arm_fault_text, feedback_from_kortex, measured_joint_torque
from gen3jax.robot.kortex_session import KortexConnection, import_kortex_api, send_options
from gen3jax.types import (
    FAULT_ARM,
    FAULT_NAN,
    FAULT_STALE,
    Feedback,
    SafetyError,
    feedback_fault,
    safe_torque,
    safe_velocity,
)
from gen3jax.units import rad_to_kortex_speed

log = logging.getLogger(__name__)

MODES = ("high_level", "low_level_velocity", "low_level_torque")
DEFAULT_IP = "192.168.1.10"
CYCLIC_TIMEOUT_MS = 3  # Refresh at 1 kHz: a late answer is a missed frame
FEEDBACK_TIMEOUT_MS = 20  # RefreshFeedback in high-level mode
STALE_TIMEOUT_S = {"high_level": 0.1, "low_level_velocity": 0.02, "low_level_torque": 0.02}
CANDLE_TOL_RAD = float(np.deg2rad(2.0))
START_ATTEMPTS = 3  # RefreshFeedback calls before giving up on starting


class TorqueOffsetError(RuntimeError):
    """Torque-offset zeroing refused (the arm is not still in the candle pose, or is servoing)."""


class KortexArm(Robot):
    """A Gen3 arm on the network (see the module docstring for modes and safety).

    Args:
      model: the :class:`gen3jax.model.Model` whose limits are enforced (default ``gen3()``).
      ip, username, password: the arm's address and credentials.
      mode: ``"high_level"``, ``"low_level_velocity"`` or ``"low_level_torque"``.
      stale_timeout_s: longest time without fresh feedback [s] (default 0.1 high level, 0.02 low level).
      clock: monotonic clock [s] for time stamps and staleness.
      limit_margin: distance inside the position limits [rad] where outward speeds are refused.
    """

    def __init__(self, model=None, ip: str = DEFAULT_IP, username: str = "admin", password: str = "admin",
                 mode: str = "high_level", stale_timeout_s: float | None = None, *,
                 clock: Callable[[], float] = time.monotonic, limit_margin: float = 0.0):
        if mode not in MODES:
            raise ValueError(f"mode: unknown {mode!r}; choose one of {MODES}")
        stale = STALE_TIMEOUT_S[mode] if stale_timeout_s is None else float(stale_timeout_s)
        if not stale > 0.0:
            raise ValueError(f"stale_timeout_s must be positive, got {stale_timeout_s}")
        if model is None:
            from gen3jax.model import gen3

            model = gen3()
        self.model = model
        self._q_lower, self._q_upper = np.asarray(model.q_lower, float), np.asarray(model.q_upper, float)
        self._qd_max, self._tau_max = np.asarray(model.qd_max, float), np.asarray(model.tau_max, float)
        self.ip, self._credentials, self.mode = ip, (username, password), mode
        self.low_level = mode != "high_level"
        self.dt = 1e-3 if self.low_level else 0.025
        self.stale_timeout_s, self._clock, self._margin = stale, clock, float(limit_margin)
        self.stop_reason: str | None = "not open"
        """Why the arm is stopped (None while commands are accepted)."""
        self.missed_frames = 0
        """Refresh / RefreshFeedback calls that failed or timed out since open()."""
        self._api = self._conn = self._frame = self._raw = self._fb = self._t_fresh = None
        self._device_ids: list[int] = []
        self._low_level_active = False  # the arm is in LOW_LEVEL_SERVOING with actuators switched by us
        self._stopping = False

    # ----------------------------------------------------------------------------------------- session
    def open(self) -> KortexArm:
        """Connect, create the sessions and enter the servoing mode; undo everything on failure."""
        if self._conn is not None:
            return self
        self._api = import_kortex_api()
        self._conn = KortexConnection(self._api, self.ip, *self._credentials).open()
        try:
            self._device_ids = self._conn.actuator_device_ids()
            if len(self._device_ids) != 7:
                raise RuntimeError(f"the arm at {self.ip} has {len(self._device_ids)} actuators, expected 7")
            self._opts_cyclic = send_options(self._api, CYCLIC_TIMEOUT_MS)
            self._opts_feedback = send_options(self._api, FEEDBACK_TIMEOUT_MS)
            self.resume()
        except BaseException:
            self.close()
            raise
        return self

    def close(self) -> None:
        """The safe exit: stop (zero speed, POSITION modes, SINGLE_LEVEL_SERVOING), close, disconnect."""
        if self._conn is None:
            return
        try:
            self._halt("closed", logging.INFO)
        finally:
            self._conn.close()
            self._conn = None

    def resume(self) -> None:
        """Enter the servoing mode again after a stop; SafetyError if the arm reports a fault."""
        self._require_open()
        pb = self._api.Base_pb2
        self.stop_reason, self._t_fresh, self._fb = None, self._clock(), None
        for _ in range(START_ATTEMPTS):
            self._poll_feedback()
            if self._fb is not None or self.stop_reason is not None:
                break
        else:
            self._halt_once(f"no feedback from the arm ({START_ATTEMPTS} RefreshFeedback calls failed)")
        if self.stop_reason is not None:
            raise SafetyError(f"cannot start servoing: {self.stop_reason}")
        if not self.low_level:
            self._set_servoing(pb.SINGLE_LEVEL_SERVOING)
            return
        hold = None
        if self.mode == "low_level_torque":
            hold = np.clip(measured_joint_torque(self._raw), -self._tau_max, self._tau_max)
        self._frame = CyclicFrame(self._api.BaseCyclic_pb2, self._raw, hold)
        self._set_servoing(pb.LOW_LEVEL_SERVOING)
        self._low_level_active = True
        self._exchange(self._frame.command)  # the first frame equals the measurement: no jump
        control = self._api.ActuatorConfig_pb2.ControlMode.Value(
            "TORQUE" if self.mode == "low_level_torque" else "VELOCITY")
        for device_id in self._device_ids:
            self._set_control_mode(control, device_id)
        self._exchange(self._frame.next(self._raw, np.zeros(7), hold))  # fresh feedback after the switch
        if self.stop_reason is not None:
            raise SafetyError(f"cannot start servoing: {self.stop_reason}")

    # ------------------------------------------------------------------------------------------ public
    def read(self) -> Feedback:
        """The latest feedback (high level: fetched now; low level: from the last cycle).

        FAULT_STALE is set (and the arm stopped) when no fresh feedback came for ``stale_timeout_s``.
        """
        self._require_open()
        if not (self._low_level_active and self.stop_reason is None):
            self._poll_feedback()
        fb = self._fb
        if fb is None:
            raise SafetyError(f"no feedback from the arm ({self.stop_reason})")
        if self._is_stale():
            self._halt_once(self._stale_text())
            fb = fb._replace(fault=fb.fault | FAULT_STALE)
        return fb

    def command_velocity(self, qd) -> None:
        """Joint speeds [rad/s], shape (7,) (high level, or low level in velocity mode)."""
        self._check_command("command_velocity", "low_level_torque")
        try:
            qd = safe_velocity(qd, self._fb.q, self._q_lower, self._q_upper, self._qd_max, self._margin)
        except SafetyError as e:
            self._halt_raise(f"command_velocity refused: {e}")
        deg_s = rad_to_kortex_speed(qd)
        if self.low_level:
            self._cycle(velocity_deg_s=deg_s)
            return
        try:
            self._send_joint_speeds(deg_s)
        except Exception as e:
            self._halt_raise(f"SendJointSpeedsCommand failed: {e!r}", e)

    def command_torque(self, tau) -> None:
        """Joint torques [N m] along the joint axes, shape (7,) (``mode="low_level_torque"`` only)."""
        self._check_command("command_torque", "high_level", "low_level_velocity")
        try:
            tau = safe_torque(tau, self._tau_max)
        except SafetyError as e:
            self._halt_raise(f"command_torque refused: {e}")
        self._cycle(torque_joint=tau)

    def stop(self) -> None:
        """Zero speed, actuators to POSITION mode, SINGLE_LEVEL_SERVOING; never raises (but Ctrl-C).

        Commands are refused afterwards until :meth:`resume`.
        """
        if self._conn is not None:
            self._halt("stop() called", logging.INFO)

    def emergency_stop(self) -> None:
        """``Base.ApplyEmergencyStop``, then the stop sequence; :meth:`clear_faults` to recover."""
        self._require_open()
        try:
            self._conn.base.ApplyEmergencyStop()
        finally:
            self._halt("emergency_stop() called")

    def clear_faults(self) -> None:
        """``Base.ClearFaults``: the arm may move again; call :meth:`resume` to command it."""
        self._require_open()
        self._conn.base.ClearFaults()

    def zero_torque_offsets(self, tol_rad: float = CANDLE_TOL_RAD, qd_tol: float = 0.02) -> None:
        """Zero every actuator's torque sensor (``ActuatorConfig.SetTorqueOffset``) in the candle pose.

        Refused (:class:`TorqueOffsetError`) unless every joint is within ``tol_rad`` of the candle
        pose (all zeros), moves slower than ``qd_tol`` [rad/s], and the arm is not low-level servoing:
        there the gravity torque on every joint is (nearly) zero, so the reading is the sensor offset.
        """
        from gen3jax.model import pose

        self._require_open()
        if self._low_level_active:
            raise TorqueOffsetError("torque offsets cannot be set while low-level servoing: call stop() first")
        self._poll_feedback()
        fb = self._fb
        if fb is None or self._is_stale() or fb.fault & (FAULT_ARM | FAULT_NAN):
            raise TorqueOffsetError(f"torque offsets refused: no valid feedback ({self.stop_reason})")
        err = np.angle(np.exp(1j * (fb.q - pose("candle"))))  # wrapped to (-pi, pi]
        bad = (np.abs(err) > tol_rad) | (np.abs(fb.qd) > qd_tol)
        if bad.any():
            joints = ", ".join(f"joint {i + 1}: {np.rad2deg(err[i]):+.1f} deg, {fb.qd[i]:+.3f} rad/s"
                               for i in np.flatnonzero(bad))
            raise TorqueOffsetError(f"torque offsets refused: the arm is not still in the candle pose "
                                    f"(tolerance {np.rad2deg(tol_rad):.1f} deg, {qd_tol} rad/s): {joints}")
        offset = self._api.ActuatorConfig_pb2.TorqueOffset()
        offset.torque_offset = 0.0
        for device_id in self._device_ids:
            self._conn.actuator_config.SetTorqueOffset(offset, device_id)

    # ---------------------------------------------------------------------------------------- internals
    def _require_open(self) -> None:
        if self._conn is None:
            raise RuntimeError("KortexArm is not open: use `with KortexArm(...) as arm:` (or open())")

    def _check_command(self, name: str, *wrong_modes: str) -> None:
        self._require_open()
        if self.stop_reason is not None:
            raise SafetyError(f"{name} refused: the arm is stopped ({self.stop_reason}); call resume()")
        if self.mode in wrong_modes:
            self._halt_raise(f"{name} is not available in mode {self.mode!r}")
        if self._is_stale():
            self._halt_raise(f"{name} refused: {self._stale_text()}")

    def _is_stale(self) -> bool:
        return self._t_fresh is None or self._clock() - self._t_fresh > self.stale_timeout_s

    def _stale_text(self) -> str:
        age = self._clock() - self._t_fresh
        return (f"stale feedback: none for {age * 1e3:.1f} ms (limit {self.stale_timeout_s * 1e3:.1f} ms, "
                f"{self.missed_frames} missed frames)")

    def _poll_feedback(self) -> None:
        try:
            raw = self._conn.base_cyclic.RefreshFeedback(0, self._opts_feedback)
        except Exception as e:  # timeouts and Kortex errors count as missed feedback
            self._missed(e)
        else:
            self._accept(raw)

    def _exchange(self, command) -> None:
        try:
            raw = self._conn.base_cyclic.Refresh(command, 0, self._opts_cyclic)
        except Exception as e:
            self._missed(e)
        else:
            self._accept(raw)

    def _cycle(self, velocity_deg_s=None, torque_joint=None) -> None:
        self._exchange(self._frame.next(self._raw, velocity_deg_s, torque_joint))
        if self.stop_reason is not None:
            raise SafetyError(self.stop_reason)

    def _accept(self, raw) -> None:
        fb = feedback_from_kortex(raw, self._clock(), self._api.Common_pb2.ARMSTATE_IN_FAULT)
        fb = fb._replace(fault=feedback_fault(fb, self._q_lower, self._q_upper))
        self._fb = fb
        if fb.fault & FAULT_NAN:  # not fresh: the stop frame mirrors the last good positions
            self._halt_once("feedback is not finite or does not have 7 actuators")
            return
        self._raw, self._t_fresh = raw, fb.t
        if fb.fault & FAULT_ARM:
            self._halt_once(f"the arm reports a fault: {arm_fault_text(raw, self._api.Common_pb2.ARMSTATE_IN_FAULT)}")

    def _missed(self, error: Exception) -> None:
        self.missed_frames += 1
        log.debug("kortex: missed feedback (%r)", error)
        if self._is_stale():
            self._halt_once(f"{self._stale_text()}; last error {error!r}")

    def _send_joint_speeds(self, deg_s) -> None:
        speeds = self._api.Base_pb2.JointSpeeds()
        for i, value in enumerate(deg_s):
            s = speeds.joint_speeds.add()
            s.joint_identifier, s.value, s.duration = i, float(value), 0
        self._conn.base.SendJointSpeedsCommand(speeds)

    def _set_servoing(self, servoing_mode: int) -> None:
        info = self._api.Base_pb2.ServoingModeInformation()
        info.servoing_mode = servoing_mode
        self._conn.base.SetServoingMode(info)

    def _set_control_mode(self, control_mode: int, device_id: int) -> None:
        info = self._api.ActuatorConfig_pb2.ControlModeInformation()
        info.control_mode = control_mode
        self._conn.actuator_config.SetControlMode(info, device_id)

    def _halt_raise(self, reason: str, cause: BaseException | None = None):
        self._halt_once(reason)
        raise SafetyError(reason) from cause

    def _halt_once(self, reason: str) -> None:
        if self.stop_reason is None:
            self._halt(reason)

    def _halt(self, reason: str, level: int = logging.ERROR) -> None:
        """Record why and run the stop sequence; every step runs even if one fails or Ctrl-C comes."""
        if self.stop_reason in (None, "not open"):
            log.log(level, "kortex: stopping the arm: %s", reason)
            self.stop_reason = reason
        if self._stopping:
            return
        self._stopping, interrupted, failed = True, None, []
        steps = [("zero speed", self._send_zero)]
        if not self._low_level_active:
            steps.append(("Base.Stop", lambda: self._conn.base.Stop()))
        else:
            steps += [(f"POSITION mode, device {d}", lambda d=d: self._set_control_mode(
                self._api.ActuatorConfig_pb2.ControlMode.Value("POSITION"), d)) for d in self._device_ids]
        steps.append(("SINGLE_LEVEL_SERVOING", lambda: self._set_servoing(self._api.Base_pb2.SINGLE_LEVEL_SERVOING)))
        try:
            for name, step in steps:
                try:
                    step()
                except KeyboardInterrupt as e:  # finish the sequence first, re-raise after
                    interrupted = e
                    failed.append(name)
                except Exception as e:
                    failed.append(name)
                    log.error("kortex stop sequence: %s failed: %r", name, e)
        finally:
            self._stopping = False
        if not failed:
            self._low_level_active = False
        if interrupted is not None:
            raise interrupted

    def _send_zero(self) -> None:
        if not self._low_level_active:
            self._send_joint_speeds(np.zeros(7))
        elif self._raw is not None:
            hold = np.clip(measured_joint_torque(self._raw), -self._tau_max, self._tau_max)
            torque = hold if self.mode == "low_level_torque" else None
            self._exchange(self._frame.next(self._raw, np.zeros(7), torque))
