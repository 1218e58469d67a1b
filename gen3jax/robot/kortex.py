"""The real Kinova Gen3 through Kinova's ``kortex_api``: :class:`KortexArm`.

Three modes:

* ``"high_level"``: joint speeds through ``Base.SendJointSpeedsCommand`` (about 40 Hz) in
  SINGLE_LEVEL_SERVOING; feedback from ``BaseCyclic.RefreshFeedback`` on each :meth:`read`.
* ``"low_level_velocity"`` / ``"low_level_torque"``: 1 kHz cyclic control in LOW_LEVEL_SERVOING with
  every actuator in VELOCITY or TORQUE control mode; each :meth:`command_velocity` /
  :meth:`command_torque` call is one cycle (one ``BaseCyclic.Refresh``, 3 ms timeout) and
  :meth:`read` returns the feedback of the last cycle.

Every call to the arm has an explicit timeout (the stubs' default is 10 s): in the loop at most a few
control periods (:attr:`KortexArm.timeouts_ms`), in the stop sequence 50 ms per call and
:data:`STOP_BUDGET_S` for the whole sequence, before servoing starts :data:`SETUP_TIMEOUT_MS`.

Safety: speed commands are clipped to :attr:`KortexArm.speed_bounds`, just inside the arm's own
joint speed limits (read from ``ControlConfig``; 80 / 70 deg/s exactly if it cannot be read), and
pass :func:`safe_velocity` / :func:`safe_torque`. A bad command (NaN, wrong shape, wrong mode), an
exception from the API, no fresh feedback for ``stale_timeout_s``, or a fault reported by the arm
stops the arm (zero speed, actuators back to POSITION mode, SINGLE_LEVEL_SERVOING) and every later
command raises :class:`SafetyError` until :meth:`resume`; an unanswered ``SendJointSpeedsCommand`` is
tolerated as a missed frame is, until none has been answered for ``stale_timeout_s``. A feedback that
repeats the previous answer's frame id (old data) is not fresh. In torque mode every held torque, at
the start and in the stop, is the model's gravity torque at the measured pose, never the measured
torque (which holds the push of whoever touches the arm). Leaving the ``with`` block, normally, on an exception or on
Ctrl-C, runs the same sequence, then closes the sessions and disconnects the transports.

Threads: every call to the arm, the stop sequence included, runs under one lock, so a watchdog
thread may call :meth:`stop` while the loop runs; after :meth:`close` it does nothing.
"""

from __future__ import annotations

import functools
import logging
import math
import threading
import time
from collections.abc import Callable

import numpy as np

from gen3jax.robot.base import Robot
from gen3jax.robot.kortex_cyclic import CyclicFrame, JointSpeedsCommand, arm_fault_text, feedback_from_kortex
from gen3jax.robot.kortex_session import SETUP_TIMEOUT_MS, KortexConnection, import_kortex_api, send_options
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
from gen3jax.units import kortex_deg_to_rad, rad_to_kortex_speed

log = logging.getLogger(__name__)

MODES = ("high_level", "low_level_velocity", "low_level_torque")
DEFAULT_IP = "192.168.1.10"
CYCLIC_TIMEOUT_MS = 3  # Refresh at 1 kHz: a late answer is a missed frame (3 periods)
FEEDBACK_TIMEOUT_MS = 20  # RefreshFeedback in high-level mode (at most 0.8 period)
COMMAND_TIMEOUT_MS = 50  # SendJointSpeedsCommand (at most 2 periods)
MODE_TIMEOUT_MS = 100  # SetServoingMode / SetControlMode while (re)starting servoing
STOP_CALL_TIMEOUT_MS = 50  # each call of the stop sequence
FAST_STOP_TIMEOUT_MS = 10  # each call once a second Ctrl-C / signal asks for the fastest stop
STOP_BUDGET_S = 0.5  # the whole stop sequence never waits longer on a hung link
STALE_TIMEOUT_S = {"high_level": 0.1, "low_level_velocity": 0.02, "low_level_torque": 0.02}
ARM_SPEED_LIMIT_DEG_S = (80.0, 80.0, 80.0, 80.0, 70.0, 70.0, 70.0)
"""A Gen3's joint speed limits [deg/s] (big, small actuators), used when ControlConfig cannot be read."""
SPEED_MARGIN = 0.01
"""Command bounds are this fraction inside the arm's limits (80 -> 79.2 deg/s): float32 rounding and
the arm's own checks never see a speed at the limit."""
LIMIT_MARGIN_RAD = float(np.deg2rad(2.0))
RATE_RANGE_HZ = {"high_level": (10.0, 100.0), "low_level_velocity": (500.0, 1000.0),
                 "low_level_torque": (500.0, 1000.0)}
CANDLE_TOL_RAD = float(np.deg2rad(2.0))
START_ATTEMPTS = 3  # RefreshFeedback (or first Refresh) calls before giving up on starting


class TorqueOffsetError(RuntimeError):
    """Torque-offset zeroing refused (the arm is not still in the candle pose, or is servoing)."""


@functools.lru_cache(maxsize=1)
def _jitted_gravity():
    import jax

    from gen3jax import dynamics

    return jax.jit(lambda model, q: dynamics.gravity(model, q))


def model_gravity(model, q) -> np.ndarray:
    """G(q) of ``model`` [N m], shape (7,), as NumPy (one compilation per process)."""
    return np.asarray(_jitted_gravity()(model, np.asarray(q, dtype=float)), dtype=float)


def command_speed_bounds(arm_limits_deg_s, qd_model) -> np.ndarray:
    """The speed bounds commands are clipped to [rad/s], shape (7,): :data:`SPEED_MARGIN` inside the
    arm's limits ``arm_limits_deg_s`` [deg/s] and never above the model's ``qd_model`` [rad/s]."""
    inside = np.deg2rad(np.asarray(arm_limits_deg_s, dtype=float) * (1.0 - SPEED_MARGIN))
    return np.minimum(np.asarray(qd_model, dtype=float), inside)


class CycleCosts:
    """Client-side time of each phase of the calls to the arm [us], one list per phase.

    ``command``: checks and unit conversion of a command; ``build``: the message changed in place;
    ``send_receive``: the RPC (Refresh, RefreshFeedback, SendJointSpeedsCommand); ``parse``: the
    feedback decoded and checked. Low level: one of each per cycle; high level: two ``send_receive``.
    """

    PHASES = ("command", "build", "send_receive", "parse")

    def __init__(self):
        self.us: dict[str, list[float]] = {p: [] for p in self.PHASES}

    def add(self, phase: str, ns: int) -> None:
        self.us[phase].append(ns * 1e-3)


class KortexArm(Robot):
    """A Gen3 arm on the network (see the module docstring for modes and safety).

    Args:
      model: the :class:`gen3jax.model.Model` whose limits are enforced (default ``gen3()``).
      ip, username, password: the arm's address and credentials.
      mode: ``"high_level"``, ``"low_level_velocity"`` or ``"low_level_torque"``.
      stale_timeout_s: longest time without fresh feedback [s] (default 0.1 high level, 0.02 low level).
      clock: monotonic clock [s] for time stamps and staleness.
      limit_margin: distance inside the position limits [rad] where outward speeds are refused
        (default 2 deg).
      ports: the arm's (TCP, UDP) ports.
      profile: record the client-side cost of every call in :attr:`cycle_costs`.
    """

    def __init__(self, model=None, ip: str = DEFAULT_IP, username: str = "admin", password: str = "admin",
                 mode: str = "high_level", stale_timeout_s: float | None = None, *,
                 clock: Callable[[], float] = time.monotonic, limit_margin: float = LIMIT_MARGIN_RAD,
                 ports: tuple[int, int] = (10000, 10001), profile: bool = False):
        if mode not in MODES:
            raise ValueError(f"mode: unknown {mode!r}; choose one of {MODES}")
        stale = STALE_TIMEOUT_S[mode] if stale_timeout_s is None else float(stale_timeout_s)
        if not stale > 0.0:
            raise ValueError(f"stale_timeout_s must be positive, got {stale_timeout_s}")
        if not (math.isfinite(limit_margin) and limit_margin >= 0.0):
            raise ValueError(f"limit_margin must be a finite distance >= 0 [rad], got {limit_margin}")
        if model is None:
            from gen3jax.model import gen3

            model = gen3()
        self.model = model
        self._q_lower, self._q_upper = np.asarray(model.q_lower, float), np.asarray(model.q_upper, float)
        self._qd_model, self._tau_max = np.asarray(model.qd_max, float), np.asarray(model.tau_max, float)
        self.ip, self._credentials, self.mode, self.ports = ip, (username, password), mode, tuple(ports)
        self.low_level = mode != "high_level"
        self.dt = 1e-3 if self.low_level else 0.025
        self.rate_range_hz = RATE_RANGE_HZ[mode]
        self.stale_timeout_s, self._clock, self._margin = stale, clock, float(limit_margin)
        self.limit_margin = self._margin
        """Outward speeds are refused this close to a position limit [rad]."""
        self.arm_speed_limits_deg_s = np.array(ARM_SPEED_LIMIT_DEG_S)
        """The arm's joint speed limits [deg/s], shape (7,) (read from ControlConfig by :meth:`open`)."""
        self.speed_limits_source = "defaults (not read yet)"
        self.speed_bounds = command_speed_bounds(self.arm_speed_limits_deg_s, self._qd_model)
        """Speed commands are clipped to these [rad/s], shape (7,)."""
        self.stop_reason: str | None = "not open"
        """Why the arm is stopped (None while commands are accepted)."""
        self.missed_frames = 0
        """Refresh / RefreshFeedback calls that failed, timed out or repeated old data since open()."""
        self.missed_commands = 0
        """SendJointSpeedsCommand calls left unanswered in time since open() (the arm stops once no command
        has been answered for ``stale_timeout_s``)."""
        self.cycle_costs = CycleCosts() if profile else None
        self._api = self._conn = self._frame = self._speeds = self._raw = self._fb = self._t_fresh = None
        self._t_command = None  # when the arm last answered a SendJointSpeedsCommand
        self._device_ids: list[int] = []
        self._low_level_active = False  # the arm is in LOW_LEVEL_SERVOING with actuators switched by us
        self._stopping = False
        self._lock = threading.RLock()
        self._period_s = self.dt
        self._last_frame_id: int | None = None
        self._frame_ids_advance = False  # the arm has answered with changing frame ids in this mode

    # ----------------------------------------------------------------------------------------- session
    def set_control_period(self, period_s: float) -> None:
        """The loop's period [s]: the calls made in the loop time out within a few of them."""
        self._period_s = float(period_s)
        if self._api is not None:
            self._make_options()

    @property
    def timeouts_ms(self) -> dict:
        """The timeout of each kind of call [ms]: the loop's (cyclic or feedback and command), the stop's."""
        period_ms = 1e3 * self._period_s
        feedback = FEEDBACK_TIMEOUT_MS if self.low_level else min(FEEDBACK_TIMEOUT_MS, 0.8 * period_ms)
        return {"cyclic": CYCLIC_TIMEOUT_MS, "feedback": feedback,
                "command": min(COMMAND_TIMEOUT_MS, 2.0 * period_ms), "stop_call": STOP_CALL_TIMEOUT_MS,
                "stop_budget": 1e3 * STOP_BUDGET_S, "setup": SETUP_TIMEOUT_MS}

    def _make_options(self) -> None:
        t = self.timeouts_ms
        self._opts_cyclic = send_options(self._api, t["cyclic"])
        self._opts_feedback = send_options(self._api, t["feedback"])
        self._opts_command = send_options(self._api, t["command"])
        self._opts_mode = send_options(self._api, MODE_TIMEOUT_MS)
        self._opts_setup = send_options(self._api, SETUP_TIMEOUT_MS)

    def open(self) -> KortexArm:
        """Connect, create the sessions, read the speed limits and enter the servoing mode; undo all on failure."""
        with self._lock:
            if self._conn is not None:
                return self
            self._api = import_kortex_api()
            self._make_options()
            self._speeds = JointSpeedsCommand(self._api.Base_pb2)
            self._conn = KortexConnection(self._api, self.ip, *self._credentials, ports=self.ports).open()
            try:
                self._device_ids = self._conn.actuator_device_ids()
                if len(self._device_ids) != 7:
                    raise RuntimeError(f"the arm at {self.ip} has {len(self._device_ids)} actuators, expected 7")
                self._read_speed_limits()
                if self.mode == "low_level_torque":
                    model_gravity(self.model, np.zeros(7))  # compiled now, before anything servoes
                self.resume()
            except BaseException:
                self.close()
                raise
        return self

    def close(self) -> None:
        """The safe exit: stop (zero speed, POSITION modes, SINGLE_LEVEL_SERVOING), close, disconnect.

        A KeyboardInterrupt on the way is re-raised once the sessions are closed and the links down.
        """
        with self._lock:
            if self._conn is None:
                return
            interrupted = None
            try:
                self._halt("closed", logging.INFO)
            except KeyboardInterrupt as e:
                interrupted = e
            finally:
                conn, self._conn = self._conn, None  # from here on stop() does nothing
                try:
                    conn.close()
                except KeyboardInterrupt as e:
                    interrupted = interrupted or e
            if interrupted is not None:
                raise interrupted

    def resume(self) -> None:
        """Enter the servoing mode again after a stop; SafetyError if the arm reports a fault.

        Low level: the first cyclic frame mirrors the measurement (and, in torque mode, holds the
        model's gravity torque); the actuators switch to VELOCITY / TORQUE only once the arm has
        answered it. Any stop on the way (a fault, a missed answer, a failed call) ends the start.
        """
        with self._lock:
            self._require_open()
            pb = self._api.Base_pb2
            self.stop_reason, self._fb = None, None
            self._t_fresh = self._t_command = self._clock()
            self._last_frame_id, self._frame_ids_advance = None, False
            for _ in range(START_ATTEMPTS):
                self._poll_feedback()
                if self._fb is not None or self.stop_reason is not None:
                    break
            else:
                self._halt_once(f"no feedback from the arm ({START_ATTEMPTS} RefreshFeedback calls failed)")
            self._require_running("cannot start servoing")
            if not self.low_level:
                self._mode_call("SetServoingMode(SINGLE_LEVEL_SERVOING)",
                                lambda: self._set_servoing(pb.SINGLE_LEVEL_SERVOING, self._opts_mode))
                return
            hold = self._hold_torque(self._raw) if self.mode == "low_level_torque" else None
            self._frame = CyclicFrame(self._api.BaseCyclic_pb2, self._raw, hold)
            self._mode_call("SetServoingMode(LOW_LEVEL_SERVOING)",
                            lambda: self._set_servoing(pb.LOW_LEVEL_SERVOING, self._opts_mode))
            self._low_level_active = True
            self._t_fresh = self._clock()  # the stale clock starts once the base servoes at low level
            self._last_frame_id, self._frame_ids_advance = None, False
            answered = self._exchange(self._frame.command)  # the first frame equals the measurement: no jump
            for _ in range(START_ATTEMPTS - 1):
                if answered or self.stop_reason is not None:
                    break
                answered = self._exchange(self._frame.next(self._raw, np.zeros(7), hold))
            if not answered:
                self._halt_once(f"no answer to the first cyclic frame ({START_ATTEMPTS} Refresh calls)")
            control = self._api.ActuatorConfig_pb2.ControlMode.Value(
                "TORQUE" if self.mode == "low_level_torque" else "VELOCITY")
            for device_id in self._device_ids:
                self._require_running("cannot start servoing")  # never on after its own stop
                self._mode_call(f"SetControlMode(device {device_id})",
                                lambda d=device_id: self._set_control_mode(control, d, self._opts_mode))
            self._require_running("cannot start servoing")
            hold = self._hold_torque(self._raw) if hold is not None else None
            self._exchange(self._frame.next(self._raw, np.zeros(7), hold))  # fresh feedback after the switch
            self._require_running("cannot start servoing")

    # ------------------------------------------------------------------------------------------ public
    def read(self) -> Feedback:
        """The latest feedback (high level: fetched now; low level: from the last cycle).

        After a missed answer this is the previous sample again, with its own time stamp. FAULT_STALE
        is set (and the arm stopped) when no fresh feedback came for ``stale_timeout_s``.
        """
        with self._lock:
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
        with self._lock:
            t0 = time.perf_counter_ns()
            self._check_command("command_velocity", "low_level_torque")
            try:
                qd = safe_velocity(qd, self._fb.q, self._q_lower, self._q_upper, self.speed_bounds, self._margin)
            except SafetyError as e:
                self._halt_raise(f"command_velocity refused: {e}")
            deg_s = rad_to_kortex_speed(qd)
            self._cost("command", t0)
            if self.low_level:
                self._cycle(velocity_deg_s=deg_s)
                return
            t1 = time.perf_counter_ns()
            message = self._speeds.set(deg_s)
            t2 = self._cost("build", t1)
            try:
                self._conn.base.SendJointSpeedsCommand(message, 0, self._opts_command)
            except TimeoutError as e:  # no answer in time: the speed may or may not have been applied
                self.missed_commands += 1
                if self._clock() - self._t_command > self.stale_timeout_s:
                    self._halt_raise(f"SendJointSpeedsCommand failed: no answer for "
                                     f"{(self._clock() - self._t_command) * 1e3:.0f} ms (limit "
                                     f"{self.stale_timeout_s * 1e3:.0f} ms, {self.missed_commands} missed): {e!r}", e)
                log.debug("kortex: SendJointSpeedsCommand unanswered (%r)", e)
            except Exception as e:  # the arm refused it (or the link is down)
                self._halt_raise(f"SendJointSpeedsCommand failed: {e!r}", e)
            else:
                self._t_command = self._clock()
            self._cost("send_receive", t2)

    def command_torque(self, tau) -> None:
        """Joint torques [N m] along the joint axes, shape (7,) (``mode="low_level_torque"`` only)."""
        with self._lock:
            t0 = time.perf_counter_ns()
            self._check_command("command_torque", "high_level", "low_level_velocity")
            try:
                tau = safe_torque(tau, self._tau_max)
            except SafetyError as e:
                self._halt_raise(f"command_torque refused: {e}")
            self._cost("command", t0)
            self._cycle(torque_joint=tau)

    def stop(self) -> None:
        """Zero speed, actuators to POSITION mode, SINGLE_LEVEL_SERVOING; never raises (but Ctrl-C).

        Safe from another thread (it waits for the call in flight, bounded by its timeout); does
        nothing once the arm is closed. Commands are refused afterwards until :meth:`resume`.
        """
        with self._lock:
            if self._conn is not None:
                self._halt("stop() called", logging.INFO)

    def fast_stop(self) -> None:
        """The fastest safe stop (a second Ctrl-C or signal): ``Base.ApplyEmergencyStop``, then the
        stop sequence with 10 ms calls; :meth:`clear_faults` and :meth:`resume` to go on."""
        with self._lock:
            if self._conn is None:
                return
            try:
                self._conn.base.ApplyEmergencyStop(0, send_options(self._api, STOP_CALL_TIMEOUT_MS))
            except Exception as e:
                log.error("kortex fast stop: ApplyEmergencyStop failed: %r", e)
            finally:
                self._halt("fast stop (emergency stop)", fast=True)

    def emergency_stop(self) -> None:
        """``Base.ApplyEmergencyStop``, then the stop sequence; :meth:`clear_faults` to recover."""
        with self._lock:
            self._require_open()
            try:
                self._conn.base.ApplyEmergencyStop(0, send_options(self._api, STOP_CALL_TIMEOUT_MS))
            finally:
                self._halt("emergency_stop() called")

    def clear_faults(self) -> None:
        """``Base.ClearFaults``: the arm may move again; call :meth:`resume` to command it."""
        with self._lock:
            self._require_open()
            self._conn.base.ClearFaults(0, self._opts_setup)

    def device_info(self) -> dict:
        """What the arm says about itself: firmware version, serial number, servoing mode (None where refused)."""
        with self._lock:
            self._require_open()
            info = {"ip": self.ip, "firmware": None, "serial": None, "servoing_mode": None,
                    "speed_limits_source": self.speed_limits_source}
            try:
                v = int(self._conn.device_config.GetFirmwareVersion(0, self._opts_setup).firmware_version)
                info["firmware"] = f"{v >> 16 & 0xFF}.{v >> 8 & 0xFF}.{v & 0xFF}"
            except Exception as e:
                log.warning("kortex: GetFirmwareVersion failed: %r", e)
            try:
                info["serial"] = str(self._conn.device_config.GetSerialNumber(0, self._opts_setup).serial_number)
            except Exception as e:
                log.warning("kortex: GetSerialNumber failed: %r", e)
            try:
                mode = self._conn.base.GetServoingMode(0, self._opts_setup).servoing_mode
                info["servoing_mode"] = self._api.Base_pb2.ServoingMode.Name(mode)
            except Exception as e:
                log.warning("kortex: GetServoingMode failed: %r", e)
            return info

    def zero_torque_offsets(self, tol_rad: float = CANDLE_TOL_RAD, qd_tol: float = 0.02) -> None:
        """Zero every actuator's torque sensor (``ActuatorConfig.SetTorqueOffset``) in the candle pose.

        Refused (:class:`TorqueOffsetError`) unless every joint is within ``tol_rad`` of the candle
        pose (all zeros), moves slower than ``qd_tol`` [rad/s], and the arm is not low-level servoing:
        there the gravity torque on every joint is (nearly) zero, so the reading is the sensor offset.
        """
        from gen3jax.model import pose

        with self._lock:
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
                self._conn.actuator_config.SetTorqueOffset(offset, device_id, self._opts_setup)

    # ---------------------------------------------------------------------------------------- internals
    def _require_open(self) -> None:
        if self._conn is None:
            raise RuntimeError("KortexArm is not open: use `with KortexArm(...) as arm:` (or open())")

    def _require_running(self, what: str) -> None:
        if self.stop_reason is not None:
            raise SafetyError(f"{what}: {self.stop_reason}")

    def _mode_call(self, name: str, call) -> None:
        try:
            call()
        except Exception as e:
            self._halt_raise(f"cannot start servoing: {name} failed: {e!r}", e)

    def _cost(self, phase: str, t0: int) -> int:
        t = time.perf_counter_ns()
        if self.cycle_costs is not None:
            self.cycle_costs.add(phase, t - t0)
        return t

    def _read_speed_limits(self) -> None:
        """The arm's joint speed limits: ControlConfig's hard limits and, at high level, the soft limits of
        ANGULAR_JOYSTICK (joint speeds); the lowest of these and :data:`ARM_SPEED_LIMIT_DEG_S`."""
        read = [np.array(ARM_SPEED_LIMIT_DEG_S)]
        sources = []
        pb = self._api.ControlConfig_pb2
        calls = [("hard", lambda: self._conn.control_config.GetKinematicHardLimits(0, self._opts_setup))]
        if not self.low_level:
            info = pb.ControlModeInformation()
            info.control_mode = pb.ControlMode.Value("ANGULAR_JOYSTICK")
            calls.append(("soft", lambda: self._conn.control_config.GetKinematicSoftLimits(info, 0, self._opts_setup)))
        for name, call in calls:
            try:
                limits = np.array(list(call().joint_speed_limits), dtype=float)
            except Exception as e:
                log.warning("kortex: the arm's %s joint speed limits could not be read (%r); using %s deg/s",
                            name, e, ARM_SPEED_LIMIT_DEG_S)
                continue
            if limits.shape == (7,) and np.all(np.isfinite(limits)) and np.all(limits > 0):
                read.append(limits)
                sources.append(name)
            else:
                log.warning("kortex: the arm's %s joint speed limits are unusable: %s", name, limits)
        self.arm_speed_limits_deg_s = np.min(read, axis=0)
        self.speed_limits_source = f"ControlConfig ({', '.join(sources)})" if sources else "defaults"
        self.speed_bounds = command_speed_bounds(self.arm_speed_limits_deg_s, self._qd_model)

    def _hold_torque(self, raw) -> np.ndarray:
        """The torque that holds the arm still at the measured pose [N m]: the model's gravity, clipped."""
        q = kortex_deg_to_rad([a.position for a in raw.actuators])
        return np.clip(model_gravity(self.model, q), -self._tau_max, self._tau_max)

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

    def _poll_feedback(self) -> bool:
        t0 = time.perf_counter_ns()
        try:
            raw = self._conn.base_cyclic.RefreshFeedback(0, self._opts_feedback)
        except Exception as e:  # timeouts and Kortex errors count as missed feedback
            self._missed(e)
            return False
        t1 = self._cost("send_receive", t0)
        fresh = self._accept(raw, None)
        self._cost("parse", t1)
        return fresh

    def _exchange(self, command, options=None) -> bool:
        """One Refresh; True when a fresh answer was accepted."""
        t0 = time.perf_counter_ns()
        try:
            raw = self._conn.base_cyclic.Refresh(command, 0, options or self._opts_cyclic)
        except Exception as e:
            self._missed(e)
            return False
        t1 = self._cost("send_receive", t0)
        fresh = self._accept(raw, command.frame_id)
        self._cost("parse", t1)
        return fresh

    def _cycle(self, velocity_deg_s=None, torque_joint=None) -> None:
        t0 = time.perf_counter_ns()
        command = self._frame.next(self._raw, velocity_deg_s, torque_joint)
        self._cost("build", t0)
        self._exchange(command)
        if self.stop_reason is not None:
            raise SafetyError(self.stop_reason)

    def _repeats_old_frame(self, frame_id: int, sent: int | None) -> bool:
        """An answer with the previous answer's frame id (and not the one just sent) carries old data.

        Only once this arm has shown changing frame ids in this servoing mode: an arm that leaves the
        field constant is judged by its data alone (the loop's frozen-feedback check).
        """
        previous, self._last_frame_id = self._last_frame_id, frame_id
        if previous is not None and frame_id != previous:
            self._frame_ids_advance = True
        return self._frame_ids_advance and frame_id == previous and frame_id != sent

    def _accept(self, raw, sent_frame_id: int | None) -> bool:
        """Decode an answer; True when it is a fresh, finite sample (the stale clock restarts)."""
        if self._repeats_old_frame(int(raw.frame_id), sent_frame_id):
            self._missed(RuntimeError(f"the answer repeats frame id {raw.frame_id} (old data)"))
            return False
        fb = feedback_from_kortex(raw, self._clock(), self._api.Common_pb2.ARMSTATE_IN_FAULT)
        fb = fb._replace(fault=feedback_fault(fb, self._q_lower, self._q_upper))
        self._fb = fb
        if fb.fault & FAULT_NAN:  # not fresh: the stop frame mirrors the last good positions
            self._halt_once("feedback is not finite or does not have 7 actuators")
            return False
        self._raw, self._t_fresh = raw, fb.t
        if fb.fault & FAULT_ARM:
            self._halt_once(f"the arm reports a fault: {arm_fault_text(raw, self._api.Common_pb2.ARMSTATE_IN_FAULT)}")
        return True

    def _missed(self, error: Exception) -> None:
        self.missed_frames += 1
        log.debug("kortex: missed feedback (%r)", error)
        if self._is_stale():
            self._halt_once(f"{self._stale_text()}; last error {error!r}")

    def _set_servoing(self, servoing_mode: int, options) -> None:
        info = self._api.Base_pb2.ServoingModeInformation()
        info.servoing_mode = servoing_mode
        self._conn.base.SetServoingMode(info, 0, options)

    def _set_control_mode(self, control_mode: int, device_id: int, options) -> None:
        info = self._api.ActuatorConfig_pb2.ControlModeInformation()
        info.control_mode = control_mode
        self._conn.actuator_config.SetControlMode(info, device_id, options)

    def _halt_raise(self, reason: str, cause: BaseException | None = None):
        self._halt_once(reason)
        raise SafetyError(reason) from cause

    def _halt_once(self, reason: str) -> None:
        if self.stop_reason is None:
            self._halt(reason)

    def _halt(self, reason: str, level: int = logging.ERROR, fast: bool = False) -> None:
        """Record why and run the stop sequence (under the lock); every step runs even if one fails or
        Ctrl-C comes (after which the rest runs with the fast timeouts), within :data:`STOP_BUDGET_S`."""
        with self._lock:
            if self.stop_reason in (None, "not open"):
                log.log(level, "kortex: stopping the arm: %s", reason)
                self.stop_reason = reason
            if self._stopping:
                return
            self._stopping, interrupted, failed = True, None, []
            deadline = time.monotonic() + STOP_BUDGET_S
            call_ms = FAST_STOP_TIMEOUT_MS if fast else STOP_CALL_TIMEOUT_MS
            position = self._api.ActuatorConfig_pb2.ControlMode.Value("POSITION")
            steps = [("zero speed", self._send_zero)]
            if not self._low_level_active:
                steps.append(("Base.Stop", lambda o: self._conn.base.Stop(0, o)))
            else:
                steps += [(f"POSITION mode, device {d}", lambda o, d=d: self._set_control_mode(position, d, o))
                          for d in self._device_ids]
            steps.append(("SINGLE_LEVEL_SERVOING",
                          lambda o: self._set_servoing(self._api.Base_pb2.SINGLE_LEVEL_SERVOING, o)))
            try:
                for name, step in steps:
                    remaining_ms = 1e3 * (deadline - time.monotonic())
                    if remaining_ms < 1.0:
                        failed.append(name)
                        log.error("kortex stop sequence: %s skipped (the %.0f ms budget is spent)", name,
                                  1e3 * STOP_BUDGET_S)
                        continue
                    try:
                        step(send_options(self._api, min(call_ms, remaining_ms)))
                    except KeyboardInterrupt as e:  # finish the sequence first (fast), re-raise after
                        interrupted, call_ms = e, FAST_STOP_TIMEOUT_MS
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

    def _send_zero(self, options) -> None:
        if not self._low_level_active:
            self._conn.base.SendJointSpeedsCommand(self._speeds.set(np.zeros(7)), 0, options)
        elif self._raw is not None:
            torque = self._hold_torque(self._raw) if self.mode == "low_level_torque" else None
            self._exchange(self._frame.next(self._raw, np.zeros(7), torque))
