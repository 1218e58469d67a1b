"""The control cycle written again outside JAX, for ``gen3jax bench cycle`` to time beside the jitted step.

- :class:`PinocchioCycle`: the default admittance law in NumPy on Pinocchio's ``crba`` (M, so p = M qd),
  ``computeCoriolisMatrix`` (C^T qd of the momentum observer) and ``computeGeneralizedGravity``, on a
  Pinocchio model built from ``gen3jax.model.to_urdf``; its command equals the JAX step's to rounding
  (``tests/test_bench_cycle.py``), so like is timed against like;
- :class:`FDPaperCycle`: the report's method, :func:`gen3jax.verify.reference.fd_control_cycle` (M from
  Jacobians, C qd and G by central differences), then Algorithm 1 in NumPy.

Both take one :class:`gen3jax.types.Feedback` sample per call and return the joint-speed command [rad/s],
shape (7,).
"""

from __future__ import annotations

import math

import numpy as np

# --- the admittance law in NumPy (mirrors gen3jax.control.joint, written again) ----------


def _deadband(x, d, w):
    def g(y):
        return (np.clip(y, -w, w) + w) ** 2 / (4.0 * w) + np.maximum(y - w, 0.0)

    return g(x - d) - g(-x - d)


def _soft_clip(x, limit, knee=0.8):
    c, b = (1.0 - knee) * limit, knee * limit

    def phi(e):
        return e - c * np.tanh(e / c)

    return x - phi(np.maximum(x - b, 0.0)) + phi(np.maximum(-x - b, 0.0))


class PinocchioCycle:
    """The default admittance cycle on Pinocchio dynamics and NumPy arithmetic.

    Args:
      model: the gen3jax model (exported with ``to_urdf``; gravity set from ``model.W_g``).
      gains: :class:`gen3jax.control.joint.AdmittanceGains`.
      dt: control period [s].
    """

    def __init__(self, model, gains, dt: float = 1e-3):
        import pinocchio as pin

        from gen3jax.control.shaping import LIMITED_JOINTS
        from gen3jax.model import to_urdf

        self.pin = pin
        self.m = pin.buildModelFromXML(to_urdf(model))
        self.m.gravity.linear = np.asarray(model.W_g, dtype=float)
        self.d = self.m.createData()
        self.dt = dt
        # continuous joints have (cos, sin) in Pinocchio's configuration vector
        self._idx = [(self.m.joints[j].idx_q, self.m.joints[j].nq) for j in range(1, self.m.njoints)]
        g = {k: np.asarray(v, dtype=float) for k, v in gains._asdict().items()}
        self.g = g
        self.lim = np.array(LIMITED_JOINTS)
        self.q_lo = np.asarray(model.q_lower, float)[self.lim]
        self.q_up = np.asarray(model.q_upper, float)[self.lim]
        self.continuous = np.isinf(np.asarray(model.q_upper, float))
        self.v_max = g["speed_fraction"] * np.asarray(model.qd_max, float)
        self.a_obs = np.exp(-g["observer_gain"] * dt)
        self.alpha = 1.0 - np.exp(-2.0 * np.pi * g["cutoff_hz"] * dt)
        self.denominator = g["inertia"] + dt * g["damping"] + dt * dt * g["stiffness"]
        self._qp = np.zeros(self.m.nq)

    def q_pin(self, q) -> np.ndarray:
        qp = self._qp
        for (i, n), x in zip(self._idx, q, strict=True):
            if n == 2:
                qp[i], qp[i + 1] = math.cos(x), math.sin(x)
            else:
                qp[i] = x
        return qp

    def terms(self, q, qd):
        """(p = M qd, dL/dq = C^T qd - G, C qd + G) from Pinocchio."""
        pin, m, d = self.pin, self.m, self.d
        qp = self.q_pin(q)
        M = pin.crba(m, d, qp)
        M = np.triu(M) + np.triu(M, 1).T  # crba fills the upper triangle
        C = pin.computeCoriolisMatrix(m, d, qp, qd)
        G = pin.computeGeneralizedGravity(m, d, qp)
        return M @ qd, C.T @ qd - G, C @ qd + G

    def init(self, fb) -> None:
        """The state at the first sample (as :func:`gen3jax.control.step.init_state`)."""
        q, qd, tau = (np.asarray(x, float) for x in (fb.q, fb.qd, fb.tau))
        p, dL, bias = self.terms(q, qd)
        self.p, self.u, self.r = p, tau + dL, bias - tau
        self.tau_f = np.zeros(7)
        self.v = np.zeros(7)
        self.q_anchor = q.copy()

    def __call__(self, fb) -> np.ndarray:
        """One cycle: feedback in, joint-speed command [rad/s] out."""
        g, dt = self.g, self.dt
        q, qd, tau = (np.asarray(x, float) for x in (fb.q, fb.qd, fb.tau))
        if fb.fault & ~8 or not (np.isfinite(q).all() and np.isfinite(qd).all() and np.isfinite(tau).all()):
            self.v = np.zeros(7)
            return self.v
        p, dL, _ = self.terms(q, qd)
        u = tau + dL
        self.r = self.a_obs * self.r + (1.0 - self.a_obs) * ((p - self.p) / dt - 0.5 * (u + self.u))
        self.p, self.u = p, u
        self.tau_f = self.tau_f + self.alpha * (_deadband(self.r, g["deadband"], g["deadband_width"]) - self.tau_f)
        ql = q[self.lim]
        d_lo, d_up = ql - self.q_lo, self.q_up - ql
        zone = g["repulsion_zone"]
        dq = q - self.q_anchor
        dq = np.where(self.continuous, np.arctan2(np.sin(dq), np.cos(dq)), dq)
        force = self.tau_f - g["stiffness"] * dq
        v0 = self.v
        v_free = (g["inertia"] * v0 + dt * force) / self.denominator
        # the limit repulsion only brakes motion into a limit, and at most to zero speed
        repulsion = np.zeros(7)
        repulsion[self.lim] = g["repulsion_gain"] * (np.maximum(zone - d_lo, 0.0) - np.maximum(zone - d_up, 0.0))
        into = repulsion * v_free < 0.0
        v_braked = v_free + dt * np.where(into, repulsion, 0.0) / self.denominator
        v_star = np.where(into, np.where(v_free < 0.0, np.minimum(v_braked, 0.0), np.maximum(v_braked, 0.0)),
                          v_braked)
        s_lo, s_up = np.ones(7), np.ones(7)
        s_lo[self.lim], s_up[self.lim] = _smoothstep(d_lo / zone), _smoothstep(d_up / zone)
        v = np.clip(v0 + dt * _soft_clip((v_star - v0) / dt, g["accel_max"]), -self.v_max * s_lo, self.v_max * s_up)
        self.v = v
        return v


def _smoothstep(u):
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


class FDPaperCycle:
    """The report's cycle: finite-difference dynamics (:mod:`gen3jax.verify.reference`) and Algorithm 1."""

    def __init__(self, model, gains, dt: float = 1e-3):
        from gen3jax.verify import reference

        self.ref, self.model, self.dt = reference, model, dt
        self.body = reference.bodies(model)
        self.k = float(np.asarray(gains.k))
        self.threshold = np.asarray(gains.threshold, float)

    def __call__(self, fb) -> np.ndarray:
        q, qd, tau = (np.asarray(x, float) for x in (fb.q, fb.qd, fb.tau))
        tau_th = np.where(np.abs(tau) < self.threshold, 0.0, tau)
        cyc = self.ref.fd_control_cycle(self.model, q, qd, tau_th, body=self.body)
        qdd = -cyc.qdd  # M^-1 (G + C qd - tau_th): the hand torque's acceleration, joint-axis signs
        qd_d = qd + qdd * self.dt
        q_d = q + qd_d * self.dt + 0.5 * qdd * self.dt**2
        return -self.k * (q - q_d)
