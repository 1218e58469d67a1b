"""Check the autodiff dynamics against finite differences, MuJoCo, Pinocchio, pyKinovaGen3 and physics.

Every check compares arrays gathered over N seeded random states and reports the largest absolute
entry error and the relative error ``max |a - b| / max |b|`` (max entry error over max |entry|
of the reference). Tolerances are for float64 (``gen3jax.verify.cli.run_verify`` switches it on)
and are bounds on the relative error unless a check says otherwise:

- vs MuJoCo and Pinocchio (exact recursive algorithms on the same numbers): 1e-10, i.e. about
  1e6 ulps, room for the M^-1 solves (cond(M) up to ~1e4 in the joint limits) and nothing else.
- vs pyKinovaGen3 (a third-party symbolic closed form of the V12 URDF, g = 9.80665): 1e-6, loose
  on purpose (its coefficients are transcribed numbers); agreement seen is ~1e-15.
- finite differences: the best step of the sweep within 1e-8 (central differences reach
  ~eps^(2/3) ~ 4e-11 at the optimal step; 1e-8 leaves a factor ~100 for the constants).
- physics: skew property 1e-12, inverse(forward) identity 1e-10, M symmetric 1e-13, passive
  energy drift (RK4, 1 ms, 2 s) 1e-4 of the largest kinetic energy reached (RK4's own error,
  seen ~6e-6 and shrinking as dt^4, which a second run at dt/2 checks).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from gen3jax import dynamics
from gen3jax.verify import reference

FD_DELTAS = tuple(10.0**-k for k in range(2, 11))
"""Finite-difference steps of the sweep, 1e-2 ... 1e-10."""

TOL = {
    "fd_best": 1e-8,
    "fd_exact": 1e-12,
    "mujoco": 1e-10,
    "pinocchio": 1e-10,
    "pykinova": 1e-6,
    "skew": 1e-12,
    "identity": 1e-10,
    "symmetric": 1e-13,
    "energy": 1e-4,
}
PYKINOVA_G = 9.80665
"""pyKinovaGen3's gravity [m/s^2]; its model is Kinova's V12 URDF."""


@dataclasses.dataclass(frozen=True)
class Check:
    """One line of the verification table."""

    section: str
    name: str
    abs_err: float | None
    """Largest absolute entry error (in the quantity's unit)."""
    rel_err: float | None
    """The checked figure: relative error, unless ``note`` says otherwise."""
    tol: float | None
    """Bound on ``rel_err``; None for an informational line."""
    passed: bool | None
    note: str = ""


def errors(a, b) -> tuple[float, float]:
    """(max |a - b|, max |a - b| / max |b|) over all entries; b is the reference."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    err = float(np.max(np.abs(a - b)))
    scale = float(np.max(np.abs(b)))
    return err, err / scale if scale > 0 else err


def check(section: str, name: str, a, b, tol: float | None, note: str = "") -> Check:
    """A :class:`Check` of ``a`` against the reference ``b``."""
    e_abs, e_rel = errors(a, b)
    return Check(section, name, e_abs, e_rel, tol, None if tol is None else bool(e_rel <= tol), note)


class States(NamedTuple):
    """N random states, arrays of shape (N, 7)."""

    q: np.ndarray
    """Joint angles within limits [rad] (continuous joints in [-pi, pi])."""
    qd: np.ndarray
    """Joint speeds within +-qd_max [rad/s]."""
    tau: np.ndarray
    """Joint torques within +-tau_max / 2 [N m]."""


def random_states(model, n: int, seed: int) -> States:
    """Seeded uniform states inside the model's limits (5% margin on finite position limits)."""
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(model.q_lower, np.float64), np.asarray(model.q_upper, np.float64)
    lo = np.where(np.isfinite(lo), 0.95 * lo, -np.pi)
    hi = np.where(np.isfinite(hi), 0.95 * hi, np.pi)
    qd_max, tau_max = np.asarray(model.qd_max, np.float64), np.asarray(model.tau_max, np.float64)
    q = rng.uniform(lo, hi, size=(n, lo.size))
    qd = rng.uniform(-qd_max, qd_max, size=(n, lo.size))
    tau = rng.uniform(-0.5 * tau_max, 0.5 * tau_max, size=(n, lo.size))
    return States(q, qd, tau)


def _quantities(model, q, qd, tau):
    """Every autodiff quantity the checks need, at one state."""
    M = dynamics.mass_matrix(model, q)
    Mdot = jax.jvp(lambda x: dynamics.mass_matrix(model, x), (q,), (qd,))[1]
    qdd = dynamics.forward_dynamics(model, q, qd, tau)
    return {
        "M": M,
        "Mdot": Mdot,
        "C": dynamics.coriolis_matrix(model, q, qd),
        "Cqd": dynamics.coriolis(model, q, qd),
        "G": dynamics.gravity(model, q),
        "qdd": qdd,
        "tau_id": dynamics.inverse_dynamics(model, q, qd, qdd),
    }


_quantities_batch = jax.jit(jax.vmap(_quantities, in_axes=(None, 0, 0, 0)))


def autodiff(model, states: States) -> dict[str, np.ndarray]:
    """The autodiff quantities at all states as float64 NumPy arrays (M, Mdot, C, Cqd, G, qdd, tau_id)."""
    out = _quantities_batch(model, states.q, states.qd, states.tau)
    return {k: np.asarray(v, np.float64) for k, v in out.items()}


def compare_fd(model, states: States, ad, deltas=FD_DELTAS) -> tuple[list[Check], list[dict]]:
    """Autodiff against the NumPy reference: exact M and Jacobian G, and the FD sweep over ``deltas``."""
    s = "finite differences"
    rows = [
        check(s, "M (Jacobians, no step)", ad["M"], reference.mass_matrix(model, states.q), TOL["fd_exact"]),
        check(s, "G (J_v^T m g, no step)", ad["G"], reference.gravity_jacobian(model, states.q), TOL["fd_exact"]),
    ]
    sweep = []
    for d in deltas:
        cyc = reference.fd_control_cycle(model, states.q, states.qd, states.tau, d)
        c_abs, c_rel = errors(cyc.Cqd, ad["Cqd"])
        g_abs, g_rel = errors(cyc.G, ad["G"])
        a_abs, a_rel = errors(cyc.qdd, ad["qdd"])
        sweep.append(
            dict(delta=d, Cqd_abs=c_abs, Cqd_rel=c_rel, G_abs=g_abs, G_rel=g_rel, qdd_abs=a_abs, qdd_rel=a_rel)
        )
    for key, label in (("Cqd", "C qd"), ("G", "G"), ("qdd", "qdd (FD cycle)")):
        best = min(sweep, key=lambda r: r[key + "_rel"])
        tol = TOL["fd_best"] if key != "qdd" else None
        passed = None if tol is None else bool(best[key + "_rel"] <= tol)
        rows.append(
            Check(
                s,
                f"{label}, best step",
                best[key + "_abs"],
                best[key + "_rel"],
                tol,
                passed,
                f"at delta = {best['delta']:.0e}",
            )
        )
    return rows, sweep


def compare_mujoco(model, states: States, ad) -> list[Check]:
    """Against CPU MuJoCo on the exported MJCF: mj_fullM, qfrc_bias (qvel = 0 and qd), qacc."""
    import mujoco

    from gen3jax.model.mjcf import to_mjmodel

    m = to_mjmodel(model, actuators=None)
    d = mujoco.MjData(m)
    n = len(states.q)
    M, G, Cqd, qdd = np.zeros((n, m.nv, m.nv)), np.zeros((n, m.nv)), np.zeros((n, m.nv)), np.zeros((n, m.nv))
    for i in range(n):
        d.qpos[:], d.qvel[:], d.qfrc_applied[:] = states.q[i], 0.0, 0.0
        mujoco.mj_forward(m, d)
        G[i] = d.qfrc_bias
        mujoco.mj_fullM(m, d, M[i])
        d.qvel[:], d.qfrc_applied[:] = states.qd[i], states.tau[i]
        mujoco.mj_forward(m, d)
        Cqd[i] = d.qfrc_bias - G[i]
        qdd[i] = d.qacc
    s, t = "MuJoCo", TOL["mujoco"]
    return [
        check(s, "M (mj_fullM)", ad["M"], M, t),
        check(s, "C qd (qfrc_bias - G)", ad["Cqd"], Cqd, t),
        check(s, "G (qfrc_bias, qvel = 0)", ad["G"], G, t),
        check(s, "qdd (qacc)", ad["qdd"], qdd, t),
    ]


def pinocchio_model(model):
    """A ``pinocchio.Model`` built programmatically from the Model's arrays (no URDF round trip).

    Seven RZ joints with placements (P_R_J, P_p_J), each link's inertia appended to its joint,
    the payload appended to the last joint at the tool frame; gravity = W_g.
    """
    import pinocchio as pin

    f = functools.partial(np.asarray, dtype=np.float64)
    pm = pin.Model()
    parent = 0
    names = model.joint_names or tuple(f"joint_{i + 1}" for i in range(len(f(model.mass))))
    for i, name in enumerate(names):
        parent = pm.addJoint(parent, pin.JointModelRZ(), pin.SE3(f(model.P_R_J[i]), f(model.P_p_J[i])), name)
        pm.appendBodyToJoint(
            parent, pin.Inertia(float(model.mass[i]), f(model.L_c[i]), f(model.L_I[i])), pin.SE3.Identity()
        )
    if float(model.payload_mass) > 0:
        pm.appendBodyToJoint(
            parent,
            pin.Inertia(float(model.payload_mass), f(model.T_c_payload), f(model.T_I_payload)),
            pin.SE3(f(model.B_R_T), f(model.B_p_T)),
        )
    pm.gravity = pin.Motion(f(model.W_g), np.zeros(3))
    return pm


def compare_pinocchio(model, states: States, ad) -> list[Check]:
    """Against Pinocchio: crba, nonLinearEffects, computeGeneralizedGravity, aba, rnea."""
    import pinocchio as pin

    pm = pinocchio_model(model)
    data = pm.createData()
    n = len(states.q)
    M, G, Cqd, qdd, tau = (np.zeros((n, 7, 7)),) + tuple(np.zeros((n, 7)) for _ in range(4))
    for i, (q, qd, t) in enumerate(zip(*states, strict=True)):
        Mu = pin.crba(pm, data, q).copy()  # upper triangle filled
        M[i] = np.triu(Mu) + np.triu(Mu, 1).T
        G[i] = pin.computeGeneralizedGravity(pm, data, q)
        Cqd[i] = pin.nonLinearEffects(pm, data, q, qd) - G[i]
        qdd[i] = pin.aba(pm, data, q, qd, t)
        tau[i] = pin.rnea(pm, data, q, qd, ad["qdd"][i])
    s, t = "Pinocchio", TOL["pinocchio"]
    return [
        check(s, "M (crba)", ad["M"], M, t),
        check(s, "C qd (nonLinearEffects - G)", ad["Cqd"], Cqd, t),
        check(s, "G (computeGeneralizedGravity)", ad["G"], G, t),
        check(s, "qdd (aba)", ad["qdd"], qdd, t),
        check(s, "tau of our qdd (rnea)", states.tau, tau, t),
    ]


def compare_pykinova(states: States, variant: str) -> list[Check]:
    """Against pyKinovaGen3's closed form (V12 parameters, g = 9.80665) on a model built to match."""
    from kinova_gen3.dynamics import coriolis, gravity, mass_matrix

    from gen3jax.model import gen3

    ad = autodiff(gen3(variant, gravity=(0.0, 0.0, -PYKINOVA_G)), states)
    M = np.array([mass_matrix.mass_matrix(q) for q in states.q])
    Cqd = np.array([coriolis.coriolis(q, qd) for q, qd in zip(states.q, states.qd, strict=True)])
    G = np.array([gravity.gravity(q) for q in states.q])
    s, t = "pyKinovaGen3", TOL["pykinova"]
    return [check(s, "M", ad["M"], M, t), check(s, "C qd", ad["Cqd"], Cqd, t), check(s, "G", ad["G"], G, t)]


def structure(model, states: States, ad) -> list[Check]:
    """Physics that must hold whatever the reference: SPD M, skew property, identities."""
    s = "structure"
    M = ad["M"]
    eig = np.linalg.eigvalsh(M)
    pd = Check(
        s,
        "M positive definite",
        float(eig[:, 0].min()),
        float((eig[:, 0] / eig[:, -1]).min()),
        None,
        bool(eig[:, 0].min() > 0),
        "abs: min eigenvalue [kg m^2]; rel: min 1/cond(M); needs > 0",
    )
    qd = states.qd
    power = np.einsum("ni,nij,nj->n", qd, ad["Mdot"] - 2.0 * ad["C"], qd)
    scale = np.abs(np.einsum("ni,nij,nj->n", qd, ad["Mdot"], qd)).max()
    skew = Check(
        s,
        "qd^T (Mdot - 2C) qd",
        float(np.abs(power).max()),
        float(np.abs(power).max() / scale),
        TOL["skew"],
        bool(np.abs(power).max() <= TOL["skew"] * scale),
        "relative to max |qd^T Mdot qd| [W]",
    )
    N = ad["Mdot"] - 2.0 * ad["C"]
    return [
        check(s, "M symmetric", M, np.swapaxes(M, -1, -2), TOL["symmetric"]),
        pd,
        skew,
        check(s, "Mdot - 2C skew-symmetric", N, -np.swapaxes(N, -1, -2), TOL["skew"], "relative to max |N|"),
        check(s, "C(q, qd) @ qd = C qd", np.einsum("nij,nj->ni", ad["C"], qd), ad["Cqd"], TOL["skew"]),
        check(s, "inverse(forward(tau)) = tau", ad["tau_id"], states.tau, TOL["identity"]),
    ]


@jax.jit
def _passive_rk4(model, q, qd, dt, steps):
    """RK4 of qdd = forward_dynamics(q, qd, 0) for ``steps`` steps of ``dt`` from every state.

    The four stages run in a ``fori_loop`` so forward_dynamics is compiled once, not four times.
    Returns (K_max, |E - E0|_max, E0), each shape (N,).
    """
    fd = jax.vmap(dynamics.forward_dynamics, in_axes=(None, 0, 0, 0))
    energy = jax.vmap(lambda x, v: jnp.stack([dynamics.kinetic_energy(model, x, v),
                                              dynamics.total_energy(model, x, v)]))
    c = jnp.array([0.0, 0.5, 0.5, 1.0], q.dtype)  # stage offsets
    w = jnp.array([1.0, 2.0, 2.0, 1.0], q.dtype) / 6.0  # stage weights
    zero = jnp.zeros_like(q)

    def step(_, carry):
        x, v, k_max, e_err, e0 = carry

        def stage(k, acc):
            kx, kv, sx, sv = acc  # previous stage's slopes, weighted sums
            xs, vs = x + c[k] * dt * kx, v + c[k] * dt * kv
            nx, nv = vs, fd(model, xs, vs, zero)
            return nx, nv, sx + w[k] * nx, sv + w[k] * nv

        _, _, sx, sv = jax.lax.fori_loop(0, 4, stage, (zero, zero, zero, zero))
        x, v = x + dt * sx, v + dt * sv
        e = energy(x, v)
        return x, v, jnp.maximum(k_max, e[:, 0]), jnp.maximum(e_err, jnp.abs(e[:, 1] - e0)), e0

    e = energy(q, qd)
    init = (q, qd, e[:, 0], jnp.zeros_like(e[:, 0]), e[:, 1])
    _, _, k_max, e_err, e0 = jax.lax.fori_loop(0, steps, step, init)  # steps traced: one compile for any length
    return k_max, e_err, e0


def energy_drift(model, states: States, duration: float = 2.0, dt: float = 1e-3, n_max: int = 8) -> list[Check]:
    """Passive motion (tau = 0) by RK4 of forward_dynamics; E = K + U must stay put up to RK4's error.

    Runs from the first ``n_max`` states, at ``dt`` and at ``dt / 2``. The drift is
    max_t |E(t) - E(0)| over max_t K(t) (the energy exchanged between U and K), worst over the
    states. RK4's energy error shrinks as dt^4, so halving dt must divide the drift by ~16
    (order log2(ratio) ~ 4; seen 2.7-4.2, the estimate is noisy because it compares maxima of an
    oscillating error along two slightly different, chaotic trajectories); a non-conservative
    error in C qd or G would leave a drift that does not shrink with dt (order ~ 0). Checks:
    drift at ``dt`` <= 1e-4 and order >= 2.
    """
    q, qd = jnp.asarray(states.q[:n_max]), jnp.asarray(states.qd[:n_max])
    drift = []
    for h in (dt, dt / 2):
        k_max, e_err, _ = _passive_rk4(model, q, qd, h, int(round(duration / h)))
        drift.append((np.asarray(e_err), np.asarray(e_err / k_max)))
    (e_abs, rel), (_, rel_half) = drift
    order = float(np.log2(rel / rel_half).min())
    name = f"energy drift, passive RK4 {duration:g} s"
    return [
        Check(
            "structure",
            f"{name} at {dt * 1e3:g} ms",
            float(e_abs.max()),
            float(rel.max()),
            TOL["energy"],
            bool(rel.max() <= TOL["energy"]),
            f"abs [J]; rel to max kinetic energy reached; {len(q)} states",
        ),
        Check(
            "structure",
            f"{name}, order in dt",
            None,
            order,
            None,
            bool(order >= 2.0),
            "rel: min log2(drift(dt) / drift(dt/2)); RK4 gives ~4, needs >= 2 (a force error gives ~0)",
        ),
    ]
