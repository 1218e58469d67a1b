"""Kortex units and signs at the boundary: positions in degrees 0-360, speeds in deg/s, and a
measured joint torque whose sign is opposite to the actuator direction.

Inside gen3jax: radians, rad/s, and torques along the model's joint axes. Each conversion takes
``xp`` (``numpy``, the default, or ``jax.numpy``), so the real arm's client, the simulated arm
and the MJX rollout decode with the same lines.
"""

from __future__ import annotations

import numpy as np

KORTEX_TORQUE_SIGN = -1.0  # Kortex's measured torque = -(torque along the joint axis)


def kortex_deg_to_rad(q_deg, xp=np):
    """Kortex positions [deg, 0-360) to radians in (-pi, pi], shape preserved."""
    q = xp.deg2rad(xp.asarray(q_deg, dtype=float) if xp is np else xp.asarray(q_deg))
    return xp.pi - xp.mod(xp.pi - q, 2.0 * xp.pi)


def rad_to_kortex_deg(q_rad, xp=np):
    """Radians to Kortex positions [deg] in [0, 360)."""
    d = xp.mod(xp.rad2deg(xp.asarray(q_rad, dtype=float) if xp is np else xp.asarray(q_rad)), 360.0)
    return xp.where(d >= 360.0, 0.0, d)


def kortex_speed_to_rad(qd_deg_s, xp=np):
    """Kortex joint speeds [deg/s] to rad/s."""
    return xp.deg2rad(xp.asarray(qd_deg_s, dtype=float) if xp is np else xp.asarray(qd_deg_s))


def rad_to_kortex_speed(qd_rad_s, xp=np):
    """Joint speeds [rad/s] to Kortex deg/s."""
    return xp.rad2deg(xp.asarray(qd_rad_s, dtype=float) if xp is np else xp.asarray(qd_rad_s))


def kortex_torque_to_joint(tau_kortex, xp=np):
    """Kortex measured torque [N m] to torque along the model's joint axes."""
    return KORTEX_TORQUE_SIGN * (xp.asarray(tau_kortex, dtype=float) if xp is np else xp.asarray(tau_kortex))


def joint_torque_to_kortex(tau_joint, xp=np):
    """Torque along the joint axes [N m] to Kortex's measured-torque sign."""
    return KORTEX_TORQUE_SIGN * (xp.asarray(tau_joint, dtype=float) if xp is np else xp.asarray(tau_joint))
