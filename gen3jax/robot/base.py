"""One protocol for every robot backend (simulated arm, Kortex), the feedback type, limit checks.

Units inside gen3jax are SI and radians; every backend converts at its own boundary (Kortex:
degrees 0-360, deg/s, reversed torque sign). Joint torques follow the model's joint axes: a
positive torque accelerates a joint in its positive direction.
"""

from __future__ import annotations

import abc
from typing import NamedTuple

import numpy as np

N_JOINTS = 7

# Fault flags, OR-ed together in ``Feedback.fault``.
FAULT_NONE = 0
FAULT_STALE = 1  # feedback older than the backend's staleness limit
FAULT_NAN = 2  # non-finite numbers in the feedback
FAULT_ARM = 4  # the arm itself reports a fault (Kortex fault bank, e-stop)
FAULT_LIMIT = 8  # a joint is outside its position limits


class SafetyError(RuntimeError):
    """Raised when a command or feedback is unsafe; the arm has been stopped when this is raised."""


class Feedback(NamedTuple):
    """One feedback sample from any backend (also a JAX pytree: the controller takes it as is)."""

    t: float
    """Time stamp on the monotonic clock [s]."""
    q: np.ndarray
    """Joint positions [rad], shape (7,), unwrapped to (-pi, pi] for continuous joints."""
    qd: np.ndarray
    """Joint speeds [rad/s], shape (7,)."""
    tau: np.ndarray
    """Measured joint torques [N m], shape (7,), in the model's joint-axis sign convention."""
    fault: int = FAULT_NONE
    """Bitwise OR of the FAULT_* flags."""


def feedback_fault(fb: Feedback, q_lower, q_upper) -> int:
    """Fault flags of a feedback sample: NaN/inf anywhere, or a joint outside its limits."""
    flags = int(fb.fault)
    arrays = (np.asarray(fb.q), np.asarray(fb.qd), np.asarray(fb.tau))
    if any(a.shape != (N_JOINTS,) for a in arrays) or not all(np.all(np.isfinite(a)) for a in arrays):
        return flags | FAULT_NAN
    if not np.isfinite(fb.t):
        return flags | FAULT_NAN
    if np.any(arrays[0] < np.asarray(q_lower)) or np.any(arrays[0] > np.asarray(q_upper)):
        flags |= FAULT_LIMIT
    return flags


def safe_velocity(qd_cmd, q, q_lower, q_upper, qd_max, margin: float = 0.0) -> np.ndarray:
    """Clip a joint-speed command to the speed limits and stop motion that leaves the position limits.

    Args:
      qd_cmd: commanded speeds [rad/s], shape (7,).
      q: measured positions [rad], shape (7,).
      q_lower, q_upper: position limits [rad], shape (7,) (+-inf for continuous joints).
      qd_max: speed limits [rad/s], shape (7,).
      margin: distance inside the limits [rad] where outward motion is already refused.

    Raises:
      SafetyError: on a wrong shape or a non-finite value (the caller must stop the arm).
    """
    qd_cmd = np.asarray(qd_cmd, dtype=float)
    if qd_cmd.shape != (N_JOINTS,):
        raise SafetyError(f"joint-speed command must have shape (7,), got {qd_cmd.shape}")
    if not np.all(np.isfinite(qd_cmd)):
        raise SafetyError(f"joint-speed command is not finite: {qd_cmd}")
    q = np.asarray(q, dtype=float)
    out = np.clip(qd_cmd, -np.asarray(qd_max), np.asarray(qd_max))
    at_low = (q <= np.asarray(q_lower) + margin) & (out < 0)
    at_high = (q >= np.asarray(q_upper) - margin) & (out > 0)
    out[at_low | at_high] = 0.0
    return out


def safe_torque(tau_cmd, tau_max) -> np.ndarray:
    """Clip a joint-torque command to the torque limits [N m]; SafetyError on bad shape or NaN."""
    tau_cmd = np.asarray(tau_cmd, dtype=float)
    if tau_cmd.shape != (N_JOINTS,):
        raise SafetyError(f"joint-torque command must have shape (7,), got {tau_cmd.shape}")
    if not np.all(np.isfinite(tau_cmd)):
        raise SafetyError(f"joint-torque command is not finite: {tau_cmd}")
    return np.clip(tau_cmd, -np.asarray(tau_max), np.asarray(tau_max))


class Robot(abc.ABC):
    """The protocol every backend implements.

    Use it as a context manager: on leaving the block, normally, on an exception or on Ctrl-C,
    the arm is stopped (zero speed) and put back into its safe servoing mode.

    Attributes:
      model: the :class:`gen3jax.model.Model` of this arm (limits are read from it).
      dt: the backend's native period [s] (1 ms for the simulated arm and Kortex low level).
    """

    model = None
    dt: float = 1e-3

    @abc.abstractmethod
    def read(self) -> Feedback:
        """The latest feedback sample (blocking until one is available)."""

    @abc.abstractmethod
    def command_velocity(self, qd) -> None:
        """Command joint speeds [rad/s], shape (7,); clipped to the limits, NaN raises SafetyError."""

    @abc.abstractmethod
    def command_torque(self, tau) -> None:
        """Command joint torques [N m], shape (7,) (low-level torque mode)."""

    @abc.abstractmethod
    def stop(self) -> None:
        """Zero speed now and return to the safe servoing mode; must never raise."""

    def open(self) -> Robot:
        """Connect / start; returns self."""
        return self

    def close(self) -> None:
        """Stop and release the connection."""
        self.stop()

    def __enter__(self) -> Robot:
        return self.open()

    def __exit__(self, exc_type, exc, tb) -> bool:
        self.close()
        return False
