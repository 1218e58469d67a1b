"""What every layer shares: the feedback sample, its fault flags, the exception types, the boundary.

Units inside gen3jax are SI and radians; every backend converts at its own boundary (Kortex:
degrees 0-360, deg/s, reversed torque sign). Joint torques follow the model's joint axes: a
positive torque accelerates a joint in its positive direction.

The boundary of a simulated or real arm is written once here, over an array namespace ``xp``
(``numpy`` or ``jax.numpy``), so that the CPU simulated arm runs it in NumPy (no JAX dispatch per
period) and the MJX rollout in jnp, traced into its scan:

- feedback delivery, :func:`kortex_feedback`: a sample in Kortex units to a :class:`Feedback`
  (continuous joints wrapped to (-pi, pi]) with its NaN/limit flags (:func:`fault_flags`);
- command safety, :func:`limit_velocity` and :func:`limit_torque`: speeds clipped to qd_max and
  stopped outward at a position limit, torques clipped to tau_max; a non-finite or wrong-shape
  command is refused: the command to hold becomes zero and the ``refused`` flag is set (a robot
  then stops and raises :class:`SafetyError`; an MJX rollout holds zero speed).

:func:`feedback_fault`, :func:`safe_velocity` and :func:`safe_torque` are their NumPy forms for
backends that raise (the Kortex arm).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from gen3jax import units

N_JOINTS = 7

# Fault flags, OR-ed together in ``Feedback.fault``.
FAULT_NONE = 0
FAULT_STALE = 1  # feedback older than the backend's staleness limit
FAULT_NAN = 2  # non-finite numbers in the feedback
FAULT_ARM = 4  # the arm itself reports a fault (Kortex fault bank, e-stop)
FAULT_LIMIT = 8  # a joint is outside its position limits


class Gen3jaxError(Exception):
    """The base of every error gen3jax raises on purpose (bad input, unsafe command, refused file)."""


class SafetyError(Gen3jaxError, RuntimeError):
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


def kortex_feedback(t, q_deg, qd_deg_s, tau_kortex, fault, q_lower, q_upper, xp=np) -> Feedback:
    """The sample a robot delivers, from Kortex units: decoded, wrapped and flagged.

    Args:
      t: time stamp [s], shape ().
      q_deg: joint positions [deg] in [0, 360), shape (7,).
      qd_deg_s: joint speeds [deg/s], shape (7,).
      tau_kortex: measured joint torques in Kortex's reversed sign [N m], shape (7,).
      fault: FAULT_* flags set on the way (stale, arm fault), an integer (or a float holding one).
      q_lower, q_upper: position limits [rad], shape (7,) (+-inf for continuous joints).
      xp: ``numpy`` or ``jax.numpy``.

    Returns:
      :class:`Feedback` in radians (continuous joints in (-pi, pi]), rad/s and joint-axis torques;
      ``fault`` = ``fault`` | :func:`fault_flags` (an int array of ``xp``).
    """
    fb = Feedback(
        t=t,
        q=units.kortex_deg_to_rad(q_deg, xp),
        qd=units.kortex_speed_to_rad(qd_deg_s, xp),
        tau=units.kortex_torque_to_joint(tau_kortex, xp),
        fault=fault,
    )
    return fb._replace(fault=fault_flags(fb, q_lower, q_upper, xp))


def fault_flags(fb: Feedback, q_lower, q_upper, xp=np):
    """``fb.fault`` OR-ed with FAULT_NAN (NaN/inf anywhere, or a wrong shape) or else FAULT_LIMIT (a
    joint outside [q_lower, q_upper] [rad], shape (7,)): an int array of ``xp``, shape ()."""
    arrays = (xp.asarray(fb.q), xp.asarray(fb.qd), xp.asarray(fb.tau))
    flags = xp.asarray(fb.fault).astype(xp.int32)
    if any(a.shape != (N_JOINTS,) for a in arrays):  # static under jit
        return flags | FAULT_NAN
    finite = xp.all(xp.isfinite(arrays[0]) & xp.isfinite(arrays[1]) & xp.isfinite(arrays[2])) & xp.isfinite(fb.t)
    outside = xp.any((arrays[0] < xp.asarray(q_lower)) | (arrays[0] > xp.asarray(q_upper)))
    return flags | xp.where(finite, xp.where(outside, FAULT_LIMIT, FAULT_NONE), FAULT_NAN)


def _screen(cmd, xp):
    """(command with a refused one replaced by zeros, refused flag): refused = wrong shape or non-finite."""
    cmd = xp.asarray(cmd)
    if cmd.shape != (N_JOINTS,):  # static under jit
        return xp.zeros(N_JOINTS), xp.asarray(True)
    refused = ~xp.all(xp.isfinite(cmd))
    return xp.where(refused, 0.0, cmd), refused


def limit_velocity(qd_cmd, q, q_lower, q_upper, qd_max, margin=0.0, xp=np):
    """The joint-speed command an arm may hold, and whether the command was refused.

    Args:
      qd_cmd: commanded speeds [rad/s], shape (7,).
      q: measured positions [rad], shape (7,).
      q_lower, q_upper: position limits [rad], shape (7,) (+-inf for continuous joints).
      qd_max: speed limits [rad/s], shape (7,).
      margin: distance inside the limits [rad] where outward motion is already refused.
      xp: ``numpy`` or ``jax.numpy``.

    Returns:
      qd: ``qd_cmd`` clipped to +-qd_max, zero on joints at a limit moving outward, shape (7,);
        all zero when refused.
      refused: bool, shape (): ``qd_cmd`` has a wrong shape or a NaN/inf.
    """
    qd_cmd, refused = _screen(qd_cmd, xp)
    q, qd_max = xp.asarray(q), xp.asarray(qd_max)
    out = xp.clip(qd_cmd, -qd_max, qd_max)
    at_low = (q <= xp.asarray(q_lower) + margin) & (out < 0)
    at_high = (q >= xp.asarray(q_upper) - margin) & (out > 0)
    return xp.where(at_low | at_high, 0.0, out), refused


def limit_torque(tau_cmd, tau_max, xp=np):
    """The joint-torque command [N m] clipped to +-tau_max, shape (7,), and the refused flag (a wrong
    shape or a NaN/inf: the torque is then all zero, and a robot goes back to zero speed)."""
    tau_cmd, refused = _screen(tau_cmd, xp)
    tau_max = xp.asarray(tau_max)
    return xp.clip(tau_cmd, -tau_max, tau_max), refused


def refusal(kind: str, cmd) -> str:
    """Why a refused command (``kind``: "joint-speed" or "joint-torque") was refused, one line."""
    cmd = np.asarray(cmd, dtype=float)
    if cmd.shape != (N_JOINTS,):
        return f"{kind} command must have shape ({N_JOINTS},), got {cmd.shape}"
    return f"{kind} command is not finite: {cmd}"


def feedback_fault(fb: Feedback, q_lower, q_upper) -> int:
    """Fault flags of a feedback sample (NumPy): NaN/inf anywhere, or a joint outside its limits."""
    return int(fault_flags(fb, q_lower, q_upper))


def safe_velocity(qd_cmd, q, q_lower, q_upper, qd_max, margin: float = 0.0) -> np.ndarray:
    """:func:`limit_velocity` in NumPy, raising on a refused command (arguments as there).

    Raises:
      SafetyError: on a wrong shape or a non-finite value (the caller must stop the arm).
    """
    qd_cmd = np.asarray(qd_cmd, dtype=float)
    out, refused = limit_velocity(qd_cmd, np.asarray(q, dtype=float), q_lower, q_upper, qd_max, margin)
    if refused:
        raise SafetyError(refusal("joint-speed", qd_cmd))
    return out


def safe_torque(tau_cmd, tau_max) -> np.ndarray:
    """:func:`limit_torque` in NumPy [N m], raising SafetyError on a wrong shape or NaN/inf."""
    tau_cmd = np.asarray(tau_cmd, dtype=float)
    out, refused = limit_torque(tau_cmd, tau_max)
    if refused:
        raise SafetyError(refusal("joint-torque", tau_cmd))
    return out
