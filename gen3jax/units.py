"""Kortex units and signs at the boundary: positions in degrees 0-360, speeds in deg/s, and a
measured joint torque whose sign is opposite to the actuator direction.

Inside gen3jax: radians, rad/s, and torques along the model's joint axes.
"""

from __future__ import annotations

import numpy as np

KORTEX_TORQUE_SIGN = -1.0  # Kortex's measured torque = -(torque along the joint axis)


def kortex_deg_to_rad(q_deg) -> np.ndarray:
    """Kortex positions [deg, 0-360) to radians in (-pi, pi], shape preserved."""
    q = np.deg2rad(np.asarray(q_deg, dtype=float))
    return np.pi - np.mod(np.pi - q, 2.0 * np.pi)


def rad_to_kortex_deg(q_rad) -> np.ndarray:
    """Radians to Kortex positions [deg] in [0, 360)."""
    d = np.mod(np.rad2deg(np.asarray(q_rad, dtype=float)), 360.0)
    return np.where(d >= 360.0, 0.0, d)


def kortex_speed_to_rad(qd_deg_s) -> np.ndarray:
    """Kortex joint speeds [deg/s] to rad/s."""
    return np.deg2rad(np.asarray(qd_deg_s, dtype=float))


def rad_to_kortex_speed(qd_rad_s) -> np.ndarray:
    """Joint speeds [rad/s] to Kortex deg/s."""
    return np.rad2deg(np.asarray(qd_rad_s, dtype=float))


def kortex_torque_to_joint(tau_kortex) -> np.ndarray:
    """Kortex measured torque [N m] to torque along the model's joint axes."""
    return KORTEX_TORQUE_SIGN * np.asarray(tau_kortex, dtype=float)


def joint_torque_to_kortex(tau_joint) -> np.ndarray:
    """Torque along the joint axes [N m] to Kortex's measured-torque sign."""
    return KORTEX_TORQUE_SIGN * np.asarray(tau_joint, dtype=float)
