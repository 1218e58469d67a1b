r"""Joint-space trajectories as piecewise quintics, planned within speed and acceleration limits, and tracked.

A :class:`Trajectory` is a table of knots :math:`(t_k, q_k, \dot q_k, \ddot q_k)` joined by quintic
Hermite segments, so position, speed and acceleration are continuous. On segment
:math:`[t_k, t_{k+1}]`, :math:`h = t_{k+1} - t_k`, :math:`s = (t - t_k)/h`,
:math:`\Delta = q_{k+1} - q_k`:

.. math::

   q(t) &= c_0 + c_1 s + c_2 s^2 + c_3 s^3 + c_4 s^4 + c_5 s^5, \qquad
   \dot q = \tfrac1h \textstyle\sum_i i\, c_i s^{i-1}, \quad \ddot q = \tfrac1{h^2} \sum_i i(i-1)\, c_i s^{i-2} \\
   c_0 &= q_k, \quad c_1 = h \dot q_k, \quad c_2 = \tfrac12 h^2 \ddot q_k \\
   c_3 &= 10\Delta - h(6\dot q_k + 4\dot q_{k+1}) - \tfrac12 h^2 (3\ddot q_k - \ddot q_{k+1}) \\
   c_4 &= -15\Delta + h(8\dot q_k + 7\dot q_{k+1}) + \tfrac12 h^2 (3\ddot q_k - 2\ddot q_{k+1}) \\
   c_5 &= 6\Delta - 3h(\dot q_k + \dot q_{k+1}) - \tfrac12 h^2 (\ddot q_k - \ddot q_{k+1})

Waypoints (:func:`from_waypoints`) are joined rest to rest: every segment is the synchronised
minimum-jerk blend :math:`q = q_k + \Delta\,(10s^3 - 15s^4 + 6s^5)`, whose peaks are
:math:`|\dot q| = \tfrac{15}{8}|\Delta|/h` and :math:`|\ddot q| = \tfrac{10}{\sqrt3}|\Delta|/h^2`; the
duration is that of the slowest joint,

.. math::

   h = \max_j \max\Big(\tfrac{15}{8}\,\frac{|\Delta_j|}{\bar v_j},\;
       \sqrt{\tfrac{10}{\sqrt3}\,\frac{|\Delta_j|}{\bar a_j}}\Big),

so every joint stays within its limits and all arrive together along the straight joint-space line
(inside the position limits when both ends are). The continuous acceleration (no steps, unlike a
trapezoid) keeps the Kortex speed servo's rate limiter out of play.

:func:`plan_move` starts a rest-ending move at a non-zero speed :math:`v_0` (a return after a push):
:math:`\dot q = \Delta B'(s)/h + v_0 H_1'(s)` with :math:`\max|H_1'| = 1` and
:math:`\max|H_1''| = 3.9404`, so :math:`h` is the smallest duration with
:math:`\tfrac{15}{8}|\Delta|/h + |v_0| \le \bar v` and
:math:`\tfrac{10}{\sqrt3}|\Delta|/h^2 + 3.9404\,|v_0|/h \le \bar a` per joint.

Tracking (both command paths), with the reference evaluated at trajectory time :math:`s` advancing at
rate :math:`\sigma \in [0, 1]` (time scaling, used for a smooth restart):

.. math::

   \dot q_{cmd} &= \sigma\,\dot q_r + T_{lead}\,\sigma^2 \ddot q_r + K_p\,(q_r \ominus q)
       && \text{speed path: feed-forward and P on position} \\
   \tau_{cmd} &= C\dot q + G + (M(q) + B)\big(\sigma^2 \ddot q_r + K_d(\sigma \dot q_r - \dot q)
       + K_p K_d (q_r \ominus q)\big)
       && \text{torque path: computed torque}

(:math:`\ominus` wraps the difference to :math:`(-\pi, \pi]` on continuous joints; the reference is taken
at :math:`s`. The lead term inverts a first-order lag :math:`T_{lead}` of the arm's speed servo,
:math:`u = v + T\dot v`; it vanishes where the reference starts or ends with zero acceleration, so it
never makes a command jump there. :math:`B` is the diagonal reflected rotor inertia: the motor
torque accelerates the rotor too, and on the simulated arm leaving it out multiplies the wrist joints'
tracking error by ~1000.) Every function here is pure ``jnp`` and
jit-/vmap-able; trajectories are pytrees with concrete knot counts.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from gen3jax.control.shaping import anchor_offset as joint_offset
from gen3jax.model.types import N_JOINTS, Model

QDD_MAX = 5.0
"""Joint acceleration limit of the Gen3 in joint-speed mode as gen3jax models it [rad/s^2]
(the simulated servo's ``gen3jax.sim.servo.QDD_MAX``; ``tests/test_trajectory.py`` checks they agree)."""
MJ_V = 15.0 / 8.0  # peak of d/ds (10 s^3 - 15 s^4 + 6 s^5)
MJ_A = 10.0 / math.sqrt(3.0)  # peak |d^2/ds^2| of the same blend
H1_A = 3.9404  # max |H1''(s)|, H1 = s - 6 s^3 + 8 s^4 - 3 s^5 (at s = 0.2427), rounded up
MIN_SEGMENT = 1e-2  # s, floor of a segment's duration (a zero-length move still has a knot pair)

__all__ = [
    "QDD_MAX", "Limits", "Trajectory", "TrackGains", "duration", "evaluate", "from_samples", "from_waypoints",
    "joint_offset", "limits", "move_duration", "peaks", "plan_move", "time_scale", "track_gains",
    "track_torque", "track_velocity",
]


class Limits(NamedTuple):
    """Speed and acceleration limits of planned motion (shapes (7,))."""

    qd_max: Any
    """Joint speed limit [rad/s], shape (7,)."""
    qdd_max: Any
    """Joint acceleration limit [rad/s^2], shape (7,)."""


class Trajectory(NamedTuple):
    """Knots of a piecewise-quintic joint trajectory (N >= 2 knots)."""

    t: Any
    """Knot times [s], shape (N,), strictly increasing, t[0] = 0."""
    q: Any
    """Positions at the knots [rad], shape (N, 7)."""
    qd: Any
    """Speeds at the knots [rad/s], shape (N, 7)."""
    qdd: Any
    """Accelerations at the knots [rad/s^2], shape (N, 7)."""


class TrackGains(NamedTuple):
    """Gains of :func:`track_velocity` and :func:`track_torque` (shape (7,) or ())."""

    kp: Any
    """Position gain [1/s] (speed path) / position bandwidth [1/s] (torque path), shape (7,)."""
    kd: Any
    """Speed-error gain of the torque path [1/s], shape (7,)."""
    lead: Any
    """Time constant of the speed servo's lag that the feed-forward inverts [s], shape () (0: none)."""
    rotor_inertia: Any
    """Reflected rotor inertia the torque path accelerates besides the links [kg m^2], shape (7,)
    (the simulated arm's is ``gen3jax.robot.sim_arm.ARMATURE``; 0: none)."""


def limits(model: Model, speed: float = 0.5, accel: float = 0.5, qdd_max=QDD_MAX) -> Limits:
    """Planning limits as fractions of the arm's: ``speed * model.qd_max``, ``accel * qdd_max``.

    Raises:
      ValueError: a fraction outside (0, 1].
    """
    for name, v in (("speed", speed), ("accel", accel)):
        if not (math.isfinite(v) and 0.0 < v <= 1.0):
            raise ValueError(f"limits: {name} must be a fraction in (0, 1] of the arm's limit, got {v!r}")
    dtype = model.dtype
    qdd = jnp.broadcast_to(jnp.asarray(qdd_max, dtype), (N_JOINTS,))
    return Limits(qd_max=speed * jnp.asarray(model.qd_max, dtype), qdd_max=accel * qdd)


def track_gains(model: Model, kp: float = 10.0, kd: float = 40.0, lead: float = 0.025,
                rotor_inertia=0.0) -> TrackGains:
    """Tracking gains in the model's dtype. ``lead`` defaults to the simulated servo's 25 ms lag.

    Raises:
      ValueError: kp or kd not positive, a negative lead, or a rotor inertia that is not a non-negative
        scalar or (7,) array.
    """
    if not (kp > 0 and kd > 0 and lead >= 0):
        raise ValueError(f"track_gains: need kp > 0, kd > 0, lead >= 0; got kp={kp}, kd={kd}, lead={lead}")
    B = np.broadcast_to(np.asarray(rotor_inertia, dtype=float), (N_JOINTS,))
    if not (np.all(np.isfinite(B)) and np.all(B >= 0)):
        raise ValueError(f"track_gains: rotor_inertia must be >= 0 [kg m^2], got {rotor_inertia!r}")
    dtype = model.dtype
    return TrackGains(jnp.full(N_JOINTS, kp, dtype), jnp.full(N_JOINTS, kd, dtype), jnp.asarray(lead, dtype),
                      jnp.asarray(B, dtype))


def _coefficients(traj: Trajectory, i, h):
    q0, q1 = traj.q[i], traj.q[i + 1]
    v0, v1 = h * traj.qd[i], h * traj.qd[i + 1]
    a0, a1 = h * h * traj.qdd[i], h * h * traj.qdd[i + 1]
    d = q1 - q0
    c3 = 10.0 * d - 6.0 * v0 - 4.0 * v1 - 0.5 * (3.0 * a0 - a1)
    c4 = -15.0 * d + 8.0 * v0 + 7.0 * v1 + 0.5 * (3.0 * a0 - 2.0 * a1)
    c5 = 6.0 * d - 3.0 * (v0 + v1) - 0.5 * (a0 - a1)
    return q0, v0, 0.5 * a0, c3, c4, c5


def evaluate(traj: Trajectory, t):
    """Reference at time t [s], shape (): ``(q [rad], qd [rad/s], qdd [rad/s^2])``, each shape (7,).

    Before ``t[0]`` and after the last knot it holds the end pose (speed and acceleration 0).
    """
    tk = traj.t
    n = tk.shape[-1]
    i = jnp.clip(jnp.searchsorted(tk, t, side="right") - 1, 0, n - 2)
    h = jnp.maximum(tk[i + 1] - tk[i], 1e-9)
    s = jnp.clip((t - tk[i]) / h, 0.0, 1.0)
    c0, c1, c2, c3, c4, c5 = _coefficients(traj, i, h)
    q = c0 + s * (c1 + s * (c2 + s * (c3 + s * (c4 + s * c5))))
    qd = (c1 + s * (2.0 * c2 + s * (3.0 * c3 + s * (4.0 * c4 + s * 5.0 * c5)))) / h
    qdd = (2.0 * c2 + s * (6.0 * c3 + s * (12.0 * c4 + s * 20.0 * c5))) / (h * h)
    inside = (t >= tk[0]) & (t <= tk[-1])
    return q, jnp.where(inside, qd, 0.0), jnp.where(inside, qdd, 0.0)


def duration(traj: Trajectory):
    """Total duration [s], shape ()."""
    return traj.t[-1] - traj.t[0]


def move_duration(dq, v0, lim: Limits):
    """Shortest duration [s] of a :func:`plan_move` of ``dq`` [rad] from speed ``v0`` [rad/s] to rest.

    Per joint (module docstring) and the slowest joint wins; at least :data:`MIN_SEGMENT`. A start
    speed at or above a limit leaves a tenth of the limit as margin for the move itself.
    """
    d, v = jnp.abs(dq), jnp.abs(v0)
    t_v = MJ_V * d / jnp.maximum(lim.qd_max - v, 0.1 * lim.qd_max)
    b, c = H1_A * v, MJ_A * d
    t_a = (b + jnp.sqrt(b * b + 4.0 * lim.qdd_max * c)) / (2.0 * lim.qdd_max)
    return jnp.maximum(jnp.max(jnp.maximum(t_v, t_a)), MIN_SEGMENT)


def plan_move(model: Model, q0, v0, q1, lim: Limits) -> Trajectory:
    """A 2-knot trajectory from (q0, v0) to rest at q1 within ``lim`` (jit-able).

    ``q1`` is reached modulo 2 pi on continuous joints (the shorter way round).
    """
    dq = joint_offset(model, q1, q0)
    T = move_duration(dq, v0, lim)
    zero = jnp.zeros_like(q0)
    return Trajectory(
        t=jnp.stack([jnp.zeros_like(T), T]),
        q=jnp.stack([q0, q0 + dq]),
        qd=jnp.stack([v0, zero]),
        qdd=jnp.stack([zero, zero]),
    )


def _check_positions(model: Model, q, what: str) -> None:
    lo, hi = np.asarray(model.q_lower, float), np.asarray(model.q_upper, float)
    if q.ndim != 2 or q.shape[1] != N_JOINTS:
        raise ValueError(f"{what}: must have shape (N, {N_JOINTS}), got {q.shape}")
    if not np.all(np.isfinite(q)):
        k, j = np.argwhere(~np.isfinite(q))[0]
        raise ValueError(f"{what}: point {k}, joint {j + 1} is not finite")
    bad = (q < lo) | (q > hi)
    if bad.any():
        k, j = np.argwhere(bad)[0]
        raise ValueError(
            f"{what}: point {k}, joint {j + 1} = {q[k, j]:.4f} rad is outside its limits [{lo[j]:.4f}, {hi[j]:.4f}]"
        )


def from_waypoints(model: Model, waypoints, lim: Limits) -> Trajectory:
    """Rest-to-rest minimum-jerk segments through ``waypoints`` [rad], shape (K, 7), K >= 2.

    Continuous joints take the shorter way between consecutive waypoints. Raises ValueError for a
    wrong shape, a non-finite waypoint or one outside the position limits (naming point and joint).
    """
    w = np.asarray(waypoints, dtype=float)
    _check_positions(model, w, "waypoints")
    if w.shape[0] < 2:
        raise ValueError(f"waypoints: need at least 2 points, got {w.shape[0]}")
    dtype = model.dtype
    q = [jnp.asarray(w[0], dtype)]
    t = [0.0]
    zero = jnp.zeros(N_JOINTS, dtype)
    for k in range(1, w.shape[0]):
        dq = joint_offset(model, jnp.asarray(w[k], dtype), q[-1])
        q.append(q[-1] + dq)
        t.append(t[-1] + float(move_duration(dq, zero, lim)))
    q = jnp.stack(q)
    return Trajectory(t=jnp.asarray(t, dtype), q=q, qd=jnp.zeros_like(q), qdd=jnp.zeros_like(q))


def from_samples(t, q, qd, qdd, dtype=None) -> Trajectory:
    """A trajectory through dense samples (e.g. a processed recording); arrays as :class:`Trajectory`.

    Raises ValueError on mismatched shapes, non-finite values or times that do not increase.
    """
    t, q, qd, qdd = (np.asarray(a, dtype=float) for a in (t, q, qd, qdd))
    n = t.shape[0] if t.ndim == 1 else -1
    if n < 2 or any(a.shape != (n, N_JOINTS) for a in (q, qd, qdd)):
        raise ValueError(f"from_samples: need t (N,) and q, qd, qdd (N, 7) with N >= 2; got {t.shape}, {q.shape}")
    if not all(np.all(np.isfinite(a)) for a in (t, q, qd, qdd)):
        raise ValueError("from_samples: samples contain NaN or inf")
    if np.any(np.diff(t) <= 0):
        raise ValueError("from_samples: times must be strictly increasing")
    dtype = jnp.zeros(()).dtype if dtype is None else dtype
    return Trajectory(*(jnp.asarray(a, dtype) for a in (t - t[0], q, qd, qdd)))


def time_scale(traj: Trajectory, k) -> Trajectory:
    """The same path ``k`` times slower (k > 1) or faster: t * k, qd / k, qdd / k^2."""
    return Trajectory(t=traj.t * k, q=traj.q, qd=traj.qd / k, qdd=traj.qdd / (k * k))


def peaks(traj: Trajectory, n_per_segment: int = 16):
    """Peak |qd| [rad/s] and |qdd| [rad/s^2] per joint, shape (7,) each, on a dense grid.

    The grid holds ``n_per_segment`` points per segment, the knots and the points where a rest-to-rest
    minimum-jerk segment peaks (speed at s = 1/2, acceleration at s = 1/2 -+ sqrt(3)/6): exact for
    those, a close lower bound for other segments.
    """
    t = np.asarray(traj.t)
    u = np.union1d(np.linspace(0.0, 1.0, n_per_segment + 1), 0.5 + np.array([-1.0, 0.0, 1.0]) * math.sqrt(3) / 6)
    grid = (t[:-1, None] + np.diff(t)[:, None] * u[None, :]).ravel()
    _, qd, qdd = jax.vmap(lambda x: evaluate(traj, x))(jnp.asarray(grid, traj.t.dtype))
    return jnp.max(jnp.abs(qd), axis=0), jnp.max(jnp.abs(qdd), axis=0)


def track_velocity(model: Model, traj: Trajectory, gains: TrackGains, s, sigma, q):
    """Joint-speed command [rad/s], shape (7,), tracking ``traj`` at time ``s`` with rate ``sigma``.

    Args:
      model: the arm (continuous joints wrap the position error).
      traj: the reference; gains: :class:`TrackGains`.
      s: trajectory time [s], shape (); sigma: time-scaling rate ds/dt in [0, 1], shape ().
      q: measured positions [rad], shape (7,).
    """
    q_r, qd_r, qdd_r = evaluate(traj, s)
    return sigma * qd_r + gains.lead * sigma * sigma * qdd_r + gains.kp * joint_offset(model, q_r, q)


def track_torque(model: Model, traj: Trajectory, gains: TrackGains, s, sigma, q, qd, terms):
    """Joint-torque command [N m], shape (7,): computed torque on the time-scaled reference.

    ``terms`` are :func:`gen3jax.control.observer.dynamics_terms` at (q, qd) with ``bias`` and ``M``;
    the rotor inertia ``gains.rotor_inertia`` is added to M's diagonal. ``sigma`` is taken constant (its
    derivative term is left out: it only acts during a restart ramp).
    """
    q_r, qd_r, qdd_r = evaluate(traj, s)
    e = joint_offset(model, q_r, q)
    a = sigma * sigma * qdd_r + gains.kd * (sigma * qd_r - qd) + gains.kp * gains.kd * e
    return terms.bias + terms.M @ a + gains.rotor_inertia * a
