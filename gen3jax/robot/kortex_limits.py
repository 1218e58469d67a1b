"""The limits a :class:`~gen3jax.robot.kortex.KortexArm` command is held to, and the rates it runs at.

Speed commands are clipped to bounds just inside the arm's own joint speed limits, read from its
``ControlConfig`` (the hard limits and, on the high-level path, the soft limits of ANGULAR_JOYSTICK);
where they cannot be read, a Gen3's 80 / 70 deg/s. Outward speeds are refused within
:data:`LIMIT_MARGIN_RAD` of a position limit (:func:`gen3jax.types.safe_velocity`).
"""

from __future__ import annotations

import logging

import numpy as np

log = logging.getLogger(__name__)

ARM_SPEED_LIMIT_DEG_S = (80.0, 80.0, 80.0, 80.0, 70.0, 70.0, 70.0)
"""A Gen3's joint speed limits [deg/s] (big, small actuators), used when ControlConfig cannot be read."""
SPEED_MARGIN = 0.01
"""Command bounds are this fraction inside the arm's limits (80 -> 79.2 deg/s): float32 rounding and
the arm's own checks never see a speed at the limit."""
LIMIT_MARGIN_RAD = float(np.deg2rad(2.0))
"""Outward speeds are refused this close to a position limit [rad] (default of ``KortexArm``)."""
RATE_RANGE_HZ = {"high_level": (10.0, 100.0), "low_level_velocity": (500.0, 1000.0),
                 "low_level_torque": (500.0, 1000.0)}
"""The control rates [Hz] each Kortex mode accepts in a paced run."""


def command_speed_bounds(arm_limits_deg_s, qd_model) -> np.ndarray:
    """The speed bounds commands are clipped to [rad/s], shape (7,): :data:`SPEED_MARGIN` inside the
    arm's limits ``arm_limits_deg_s`` [deg/s] and never above the model's ``qd_model`` [rad/s]."""
    inside = np.deg2rad(np.asarray(arm_limits_deg_s, dtype=float) * (1.0 - SPEED_MARGIN))
    return np.minimum(np.asarray(qd_model, dtype=float), inside)


def read_speed_limits(control_config, pb, options, low_level: bool) -> tuple[np.ndarray, str]:
    """The arm's joint speed limits [deg/s], shape (7,), and where they came from (one line).

    The lowest of ControlConfig's hard limits, at high level the soft limits of ANGULAR_JOYSTICK (joint
    speeds), and :data:`ARM_SPEED_LIMIT_DEG_S`; a limit that cannot be read or is unusable is left out
    with one warning.

    Args:
      control_config: the ``ControlConfigClient`` of an open connection.
      pb: ``ControlConfig_pb2``.
      options: the RPC options of each call (its timeout).
      low_level: the low-level path (no joystick soft limits apply).
    """
    read = [np.array(ARM_SPEED_LIMIT_DEG_S)]
    sources = []
    calls = [("hard", lambda: control_config.GetKinematicHardLimits(0, options))]
    if not low_level:
        info = pb.ControlModeInformation()
        info.control_mode = pb.ControlMode.Value("ANGULAR_JOYSTICK")
        calls.append(("soft", lambda: control_config.GetKinematicSoftLimits(info, 0, options)))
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
    return np.min(read, axis=0), f"ControlConfig ({', '.join(sources)})" if sources else "defaults"
