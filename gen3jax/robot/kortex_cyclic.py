"""Kortex messages <-> gen3jax: BaseCyclic feedback to :class:`Feedback`, the 1 kHz command frame.

Units change here and only here (through :mod:`gen3jax.units`): Kortex positions are degrees
in [0, 360), speeds deg/s, and a measured torque has the opposite sign of the actuator direction.
A commanded ``torque_joint`` is along the actuator direction, which is the model's joint axis
(Kortex positions grow along the same axis as the model's q), so it is sent without a sign change
(``gen3jax check``, :mod:`gen3jax.sessions.check`, verifies the measured sign on the arm).

The messages sent every cycle (:class:`CyclicFrame`, :class:`JointSpeedsCommand`) are built once and
changed in place: pure-Python protobuf (what kortex_api allows) costs tens of microseconds per
message built; :class:`CycleCosts` records what each phase of an exchange costs the client.
"""

from __future__ import annotations

import numpy as np

from gen3jax.types import FAULT_ARM, FAULT_NAN, FAULT_NONE, N_JOINTS, Feedback, feedback_fault
from gen3jax.units import kortex_deg_to_rad, kortex_speed_to_rad, kortex_torque_to_joint

SERVOING_FLAG = 1  # ActuatorCommand.flags: the actuator follows the cyclic command
FRAME_ID_MODULO = 65536  # frame_id and command_id wrap from 65535 back to 0


def feedback_from_kortex(raw, t: float, in_fault_state: int) -> Feedback:
    """A BaseCyclic Feedback message as a :class:`Feedback` sample (SI units, joint-axis torques).

    Args:
      raw: ``BaseCyclic_pb2.Feedback`` (``actuators[i].position/velocity/torque``, ``base.*``).
      t: receipt time [s] on the backend's clock.
      in_fault_state: the value of ``Common_pb2.ARMSTATE_IN_FAULT``.

    The ``fault`` field has FAULT_ARM when the base or an actuator reports a fault bank bit, or when
    the arm state is ARMSTATE_IN_FAULT. A message without exactly 7 actuators gives arrays of the
    wrong shape, which :func:`gen3jax.robot.base.feedback_fault` flags as FAULT_NAN.
    """
    values = np.array([(a.position, a.velocity, a.torque) for a in raw.actuators], dtype=float).reshape(-1, 3)
    pos, vel, tau = values[:, 0], values[:, 1], values[:, 2]
    fault = FAULT_NONE
    if arm_fault_text(raw, in_fault_state):
        fault |= FAULT_ARM
    return Feedback(t=t, q=kortex_deg_to_rad(pos), qd=kortex_speed_to_rad(vel), tau=kortex_torque_to_joint(tau),
                    fault=fault)


def decode_answer(raw, t: float, in_fault_state: int, q_lower, q_upper) -> tuple[Feedback, str | None]:
    """An answer's sample (:func:`feedback_from_kortex`) with every fault flag (:func:`gen3jax.types.feedback_fault`
    at the position limits ``q_lower``, ``q_upper`` [rad]), and why it stops the arm (None: it does not)."""
    fb = feedback_from_kortex(raw, t, in_fault_state)
    fb = fb._replace(fault=feedback_fault(fb, q_lower, q_upper))
    if fb.fault & FAULT_NAN:
        return fb, "feedback is not finite or does not have 7 actuators"
    if fb.fault & FAULT_ARM:
        return fb, f"the arm reports a fault: {arm_fault_text(raw, in_fault_state)}"
    return fb, None


class FrameIds:
    """The frame ids of the answers in one servoing mode: an answer that repeats the previous answer's id
    (and not the one just sent) carries old data.

    Only once the arm has shown changing frame ids in this mode: an arm that leaves the field constant
    is judged by its data alone (the loop's frozen-feedback check).
    """

    def __init__(self):
        self.reset()

    def reset(self) -> None:
        """A new servoing mode: no id seen."""
        self.last: int | None = None
        self.advance = False

    def repeats(self, frame_id: int, sent: int | None) -> bool:
        """Whether the answer of ``frame_id`` repeats old data (``sent``: the id of the frame sent, or None)."""
        previous, self.last = self.last, frame_id
        if previous is not None and frame_id != previous:
            self.advance = True
        return self.advance and frame_id == previous and frame_id != sent


def arm_fault_text(raw, in_fault_state: int) -> str:
    """What the arm reports as faulted in a BaseCyclic Feedback ("" when nothing)."""
    parts = []
    base = raw.base
    if base.fault_bank_a or base.fault_bank_b:
        parts.append(f"base fault banks a=0x{base.fault_bank_a:x} b=0x{base.fault_bank_b:x}")
    if base.active_state == in_fault_state:
        parts.append("arm state ARMSTATE_IN_FAULT")
    for i, a in enumerate(raw.actuators):
        if a.fault_bank_a or a.fault_bank_b:
            parts.append(f"actuator {i + 1} fault banks a=0x{a.fault_bank_a:x} b=0x{a.fault_bank_b:x}")
    return "; ".join(parts)


class CyclicFrame:
    """The BaseCyclic Command sent every cycle in low-level servoing.

    Every frame mirrors the measured positions into ``actuators[i].position`` (the actuators check
    the command against their position and stop on a following error, and they hold that position
    when switched back to POSITION mode, so the arm does not jump), increments ``frame_id`` and sets
    every ``command_id`` to it, wrapping at 65535.
    """

    def __init__(self, BaseCyclic_pb2, raw_feedback, torque_hold: np.ndarray | None = None):
        self.command = BaseCyclic_pb2.Command()
        for i, a in enumerate(raw_feedback.actuators):
            cmd = self.command.actuators.add()
            cmd.flags = SERVOING_FLAG
            cmd.position = float(a.position)
            cmd.velocity = 0.0
            cmd.torque_joint = 0.0 if torque_hold is None else float(torque_hold[i])
        if len(self.command.actuators) != N_JOINTS:
            raise ValueError(f"the arm reports {len(self.command.actuators)} actuators, expected {N_JOINTS}")

    def next(self, raw_feedback, velocity_deg_s=None, torque_joint=None):
        """The next frame, changed in place: positions from ``raw_feedback``, new ids, speeds [deg/s]
        and/or torques [N m] (shape (7,); None keeps the previous values)."""
        cmd = self.command
        cmd.frame_id = (cmd.frame_id + 1) % FRAME_ID_MODULO
        for i, (act, meas) in enumerate(zip(cmd.actuators, raw_feedback.actuators, strict=True)):
            act.position = float(meas.position)
            act.command_id = cmd.frame_id
            if velocity_deg_s is not None:
                act.velocity = float(velocity_deg_s[i])
            if torque_joint is not None:
                act.torque_joint = float(torque_joint[i])
        return cmd


class JointSpeedsCommand:
    """The ``Base_pb2.JointSpeeds`` message of ``SendJointSpeedsCommand``, built once, changed in place.

    Joint identifiers 0..6, duration 0 (each speed holds until the next command).
    """

    def __init__(self, Base_pb2):
        self.message = Base_pb2.JointSpeeds()
        for i in range(N_JOINTS):
            s = self.message.joint_speeds.add()
            s.joint_identifier, s.value, s.duration = i, 0.0, 0

    def set(self, deg_s):
        """The message with speeds ``deg_s`` [deg/s], shape (7,)."""
        for entry, value in zip(self.message.joint_speeds, deg_s, strict=True):
            entry.value = float(value)
        return self.message


def measured_joint_torque(raw_feedback) -> np.ndarray:
    """The measured torques of a BaseCyclic Feedback along the joint axes [N m], shape (7,)."""
    return kortex_torque_to_joint([a.torque for a in raw_feedback.actuators])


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
