r"""Identification of the arm's dynamics from measured joint torques, physically consistent.

The sensor of joint j reads

.. math::

   \hat\tau_j = s_j \big( Y_j(q, \dot q, \ddot q)\, p(\theta) + \tau_{tool,j}
       + [\text{drive seen}]\,(B_j \ddot q_j + f_{v,j} \dot q_j + f_{c,j} \tanh(\dot q_j/\epsilon)) \big) + o_j ,

with :math:`Y` the regressor (:mod:`gen3jax.calibration.regressor`, autodiff of the kinematics in the
Lagrangian of :mod:`gen3jax.dynamics`), :math:`p(\theta)` the links' standard parameters of their
log-Cholesky coordinates (:mod:`gen3jax.calibration.inertial`: every value is a physical body),
armature B, viscous and Coulomb friction, sensor scale s and offset o. The fit minimises

.. math::

   \sum_{t, j} \Big(\frac{\hat\tau_j(t) - \tau_j(t)}{\sigma_n}\Big)^2
   + w \sum_k \Big(\frac{\vartheta_k - \vartheta_{0,k}}{\sigma_k}\Big)^2

by Levenberg-Marquardt with the Jacobian from ``jax.jacfwd`` (one compile per data size), float64.
The prior (:data:`PRIOR_STD`, URDF inertials, the given drive values, offset 0, scale 1) is a
Bayesian one at ``prior_weight = 1``: its standard deviations are what is believed before the run.
With thousands of samples at the sensor's noise the data outweigh it on every combination the
excitation sees; it decides only those it does not see (the split of link 1's I_zz and armature 1,
the common scale of sensors and inertials). That common scale is exactly unseen without a known
reference: :math:`s \cdot (Y p + D d) = (s/k)(Y\, k p + D\, k d)`. A tool fixed to the flange for the
whole run does not anchor it either: its pseudo-inertia adds to the last link's, which is fitted
(:math:`p_7 \to k p_7 + (k-1) p_{tool}` absorbs it). A known tool on for part of the data and off for
the rest does (``tool_on``: two runs, the tool's torque the only difference); otherwise the URDF prior
decides the common scale and the report lists it as unseen.

Uncertainty: the Gauss-Newton covariance :math:`(J^\top J)^{-1}` (prior included) mapped to each
physical parameter. What the excitation could not see: the singular vectors of the prior-free,
noise-whitened Jacobian in the normalised parameters (:func:`parameter_names`,
:func:`normalized_parameters`) whose standard error is above ``seen_std``, in words. Those no motion
can see (a standard error over :data:`STRUCTURAL_STD`) are rotated to reduced row-echelon form, so
each line reads as one parameter and what it trades against: ``"link_1.m: not seen at all"``,
``"not seen: link_1.Izz - 0.14 armature_1"`` (a change along this combination, in normalised units,
leaves every torque unchanged: only link 1's I_zz plus armature 1 is seen); the rest are
``"poorly seen (std ...)"`` with the largest components of their direction.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from gen3jax.calibration import excitation, inertial
from gen3jax.calibration import regressor as regressor_model
from gen3jax.model.types import N_JOINTS, Model
from gen3jax.types import Gen3jaxError

__all__ = [
    "PRIOR_STD",
    "CalibrationDataError",
    "DynamicsFit",
    "estimate_acceleration",
    "fit_dynamics",
    "model_with_fit",
    "normalized_parameters",
    "parameter_names",
    "predict_torque",
]

NOISE_STD = 0.2  # [N m] white noise of a Gen3 torque reading (as gen3jax.sim.sensors.NOISE_STD)
PRIOR_STD = {
    "log_mass": 0.25,  # alpha = log(m) / 2: the mass known to about +-65 %
    "log_extent": 0.25,  # d_i: log of the body's principal extents, +-28 %
    "shear_m": 0.05,  # s_ij [m]: off-diagonal of the body's extent
    "com_m": 0.05,  # t_i = CoM [m], +-5 cm
    "armature": 0.1,  # [kg m^2]
    "viscous": 1.0,  # [N m s/rad]
    "coulomb": 1.0,  # [N m]
    "offset": 1.0,  # [N m]
    "scale": 0.05,  # [1]
}
"""Prior standard deviations of the fitted parameters (log-Cholesky coordinates, drive, sensor)."""
CONVERGED_CHI2 = 1e-2  # an accepted step that lowers chi^2 by less than this ends the fit (~0.1 std moves)
LENGTH_M = 0.1  # characteristic length of a link [m], for the normalised parameters
N_DRIVE = 3 * N_JOINTS
N_PARAMS = regressor_model.N_STANDARD + N_DRIVE + 2 * N_JOINTS  # 105


class CalibrationDataError(Gen3jaxError, ValueError):
    """Data that cannot be fitted (shape, NaN, time stamps, too few samples); the message says which."""


class DynamicsFit(NamedTuple):
    """The fitted dynamics; ``*_std`` are standard errors of the same shape; arrays are numpy float64."""

    mass: np.ndarray
    """Link masses [kg], (7,)."""
    L_c: np.ndarray
    """Link CoMs in link frames [m], (7, 3)."""
    L_I: np.ndarray
    """Link inertias about their CoMs, link axes [kg m^2], (7, 3, 3)."""
    viscous: np.ndarray
    """Viscous friction [N m s/rad], (7,)."""
    coulomb: np.ndarray
    """Coulomb friction [N m], (7,), with the smooth sign tanh(qd / friction_eps)."""
    armature: np.ndarray
    """Reflected rotor inertia [kg m^2], (7,)."""
    sensor_offset: np.ndarray
    """Torque-sensor offsets [N m], (7,)."""
    sensor_scale: np.ndarray
    """Torque-sensor scales [1], (7,): reading = scale x torque + offset."""
    mass_std: np.ndarray
    L_c_std: np.ndarray
    L_I_std: np.ndarray
    viscous_std: np.ndarray
    coulomb_std: np.ndarray
    armature_std: np.ndarray
    sensor_offset_std: np.ndarray
    sensor_scale_std: np.ndarray
    unidentified: tuple
    """The parameter combinations the data did not see, in words (tuple of str)."""
    residual_rms: np.ndarray
    """RMS of measured minus predicted torque on the fitted data [N m], (7,)."""
    seen_directions: np.ndarray
    """Orthonormal basis of the seen combinations of :func:`normalized_parameters`, (105, r)."""
    friction_eps: float = excitation.FRICTION_EPS
    """Width of the smooth sign of Coulomb friction [rad/s]."""
    drive_seen: bool = True
    """Whether the torque includes the drive (armature, friction): see :func:`fit_dynamics`."""
    iterations: int = 0
    """Levenberg-Marquardt iterations taken."""


def parameter_names(model: Model) -> tuple:
    """Names of the 105 normalised parameters: ``link_i.<standard>``, ``armature_j``, ``viscous_j``,
    ``coulomb_j``, ``offset_j``, ``scale_j`` (link and joint numbers from 1)."""
    names = [f"link_{i + 1}.{n}" for i in range(N_JOINTS) for n in inertial.STANDARD_NAMES]
    names += [f"{kind}_{j + 1}" for j in range(N_JOINTS) for kind in ("armature", "viscous", "coulomb")]
    names += [f"offset_{j + 1}" for j in range(N_JOINTS)] + [f"scale_{j + 1}" for j in range(N_JOINTS)]
    return tuple(names)


def _normalisation(model: Model) -> np.ndarray:
    """Characteristic size of each normalised parameter (105,): link i's m_i, m_i L, m_i L^2 (URDF); drive
    and offsets their prior std; scale 1."""
    m = np.asarray(model.mass, float)[:, None]
    link = np.concatenate([m, np.repeat(m * LENGTH_M, 3, 1), np.repeat(m * LENGTH_M**2, 6, 1)], axis=1)
    drive = np.tile([PRIOR_STD["armature"], PRIOR_STD["viscous"], PRIOR_STD["coulomb"]], N_JOINTS)
    return np.concatenate([link.ravel(), drive, np.full(N_JOINTS, PRIOR_STD["offset"]), np.ones(N_JOINTS)])


def normalized_parameters(model: Model, fit: DynamicsFit) -> np.ndarray:
    """The fit as the 105 linear physical parameters of :func:`parameter_names`, each over its size, (105,)."""
    J = inertial.pseudo_from_inertials(fit.mass, fit.L_c, fit.L_I, xp=np)
    drive = np.stack([fit.armature, fit.viscous, fit.coulomb], axis=1).ravel()
    pi = np.concatenate([np.asarray(inertial.standard_from_pseudo(J, xp=np)).ravel(), drive,
                         fit.sensor_offset, fit.sensor_scale])
    return pi / _normalisation(model)


def estimate_acceleration(t, qd, cutoff_hz: float = 5.0) -> np.ndarray:
    """qdd [rad/s^2] (T, 7): central differences of qd [rad/s] (T, 7) smoothed by a zero-phase Gaussian.

    The Gaussian's -3 dB frequency is ``cutoff_hz`` (sigma = 0.1325 / cutoff_hz [s]); ends padded by the edge value.
    """
    t, qd = np.asarray(t, float), np.asarray(qd, float)
    dt = float(np.median(np.diff(t)))
    sigma = 0.1325 / cutoff_hz / dt  # samples
    half = max(int(np.ceil(4 * sigma)), 1)
    kernel = np.exp(-0.5 * (np.arange(-half, half + 1) / sigma) ** 2)
    kernel /= kernel.sum()
    padded = np.pad(qd, ((half, half), (0, 0)), mode="edge")
    smooth = np.stack([np.convolve(padded[:, j], kernel, mode="valid") for j in range(qd.shape[1])], axis=1)
    return np.gradient(smooth, t, axis=0)


def _check_data(t, q, qd, tau) -> tuple:
    t = np.asarray(t, float)
    arrays = {"q": q, "qd": qd, "tau": tau}
    if t.ndim != 1 or t.size < 50:
        raise CalibrationDataError(f"t: must be (T,) with T >= 50 samples, got shape {t.shape}")
    out = [t]
    for name, x in arrays.items():
        x = np.asarray(x, float)
        if x.shape != (t.size, N_JOINTS):
            raise CalibrationDataError(f"{name}: must have shape ({t.size}, {N_JOINTS}), got {x.shape}")
        if not np.all(np.isfinite(x)):
            raise CalibrationDataError(f"{name}: contains NaN or inf (row {int(np.argwhere(~np.isfinite(x))[0, 0])})")
        out.append(x)
    if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
        raise CalibrationDataError("t: time stamps must be finite and strictly increasing")
    dt = np.diff(t)
    if dt.max() > 2.0 * np.median(dt):
        raise CalibrationDataError(f"t: a gap of {dt.max():.4f} s in samples {np.median(dt):.4f} s apart "
                                   "(the acceleration needs evenly spaced samples)")
    return tuple(out)


def _unpack(theta):
    """(log-Cholesky (7, 10), drive (7, 3) [armature, viscous, coulomb], offset (7,), scale (7,))."""
    n = regressor_model.N_STANDARD
    return (theta[:n].reshape(N_JOINTS, 10), theta[n:n + N_DRIVE].reshape(N_JOINTS, 3),
            theta[n + N_DRIVE:n + N_DRIVE + N_JOINTS], theta[n + N_DRIVE + N_JOINTS:])


def _physical(theta):
    """The 105 linear physical parameters (standard, drive, offset, scale) of theta; differentiable."""
    lc, drive, offset, scale = _unpack(theta)
    p = inertial.standard_from_pseudo(inertial.pseudo_from_log_cholesky(lc))
    return jnp.concatenate([p.ravel(), drive.ravel(), offset, scale])


def _gram(Y, tau_tool, D, tau) -> np.ndarray:
    """Per joint j the Gram matrix Z_j^T Z_j of Z_j = [Y_j | D_j | tau_tool_j | 1 | tau_j] (N, 94), shape (7, 94, 94).

    The squared residual of joint j is u_j^T Z_j^T Z_j u_j with u_j = [s_j pi (91), s_j, o_j, -1]
    (:func:`_stacked`), so the fit needs the data only through these seven matrices.
    """
    n = Y.shape[0]
    Z = np.concatenate([Y, D, tau_tool[..., None], np.ones((n, N_JOINTS, 1)), tau[..., None]], axis=-1)
    return np.einsum("tja,tjb->jab", Z, Z)


def _stacked(pi):
    """u_j = [s_j pi_links_drive (91), s_j, o_j, -1] of the linear physical parameters pi (105,), shape (7, 94)."""
    m = regressor_model.N_STANDARD + N_DRIVE
    offset, scale = pi[m:m + N_JOINTS], pi[m + N_JOINTS:]
    return jnp.concatenate([scale[:, None] * pi[None, :m], scale[:, None], offset[:, None],
                            -jnp.ones((N_JOINTS, 1), pi.dtype)], axis=1)


@jax.jit
def _normal_equations(theta, theta0, prior_sqrt_w, gram, noise_std):
    """(J^T J, J^T r, cost) of the whitened data residual plus the prior at theta, from the Gram matrices."""
    u = _stacked(_physical(theta))
    J_u = jax.jacfwd(lambda th: _stacked(_physical(th)))(theta)  # (7, 94, 105)
    G_u = jnp.einsum("jab,jbk->jak", gram, J_u) / noise_std**2
    r_prior = prior_sqrt_w * (theta - theta0)
    A = jnp.einsum("jak,jal->kl", J_u, G_u) + jnp.diag(prior_sqrt_w**2)
    g = jnp.einsum("jak,ja->k", G_u, u) + prior_sqrt_w * r_prior
    cost = jnp.einsum("ja,jab,jb->", u, gram, u) / noise_std**2 + r_prior @ r_prior
    return A, g, cost


def _physical_jacobian(pi, Y, tau_tool, D, noise_std) -> np.ndarray:
    """Prior-free, whitened d(residual)/d(linear physical parameters) at pi (105,), shape (N 7, 105)."""
    n, m = regressor_model.N_STANDARD, regressor_model.N_STANDARD + N_DRIVE
    scale = pi[m + N_JOINTS:]
    tau_model = np.einsum("tjp,p->tj", Y, pi[:n]) + np.einsum("tjp,p->tj", D, pi[n:m]) + tau_tool
    eye = np.broadcast_to(np.eye(N_JOINTS), (Y.shape[0], N_JOINTS, N_JOINTS))
    cols = [scale[:, None] * Y, scale[:, None] * D, eye, eye * tau_model[:, :, None]]
    return np.concatenate(cols, axis=-1).reshape(-1, N_PARAMS) / noise_std


def _initial_theta(model: Model, armature, viscous, coulomb) -> np.ndarray:
    J = inertial.pseudo_from_inertials(np.asarray(model.mass, float), np.asarray(model.L_c, float),
                                       np.asarray(model.L_I, float), xp=np)
    lc = inertial.log_cholesky_from_pseudo(J)
    drive = np.stack([np.broadcast_to(np.asarray(x, float), (N_JOINTS,)) for x in (armature, viscous, coulomb)], 1)
    return np.concatenate([lc.ravel(), drive.ravel(), np.zeros(N_JOINTS), np.ones(N_JOINTS)])


def _prior_std() -> np.ndarray:
    s = PRIOR_STD
    link = [s["log_mass"]] + [s["log_extent"]] * 3 + [s["shear_m"]] * 3 + [s["com_m"]] * 3
    drive = [s["armature"], s["viscous"], s["coulomb"]]
    return np.concatenate([np.tile(link, N_JOINTS), np.tile(drive, N_JOINTS), np.full(N_JOINTS, s["offset"]),
                           np.full(N_JOINTS, s["scale"])])


STRUCTURAL_STD = 1e6  # a combination with a larger standard error (normalised) is invisible to any motion


def _sparse_basis(N) -> np.ndarray:
    """A basis of span(N) (P, k) in reduced row-echelon form: each vector is 1 on its own pivot parameter and 0
    on the others' (Gauss-Jordan on N^T with the largest pivot first), so each reads as one parameter and what
    it trades against."""
    R = np.array(N.T, float)
    pivots = []
    for r in range(R.shape[0]):
        masked = np.abs(R[r:]).copy()
        masked[:, pivots] = 0.0
        i, c = np.unravel_index(int(np.argmax(masked)), masked.shape)
        R[[r, r + i]] = R[[r + i, r]]
        R[r] /= R[r, c]
        others = np.arange(R.shape[0]) != r
        R[others] -= np.outer(R[others, c], R[r])
        pivots.append(c)
    R[np.abs(R) < 1e-9] = 0.0
    return R.T


def _terms(v, names, limit: int = 6) -> str:
    """The largest components of v as text, ``a name + b name ...`` (at most ``limit``, |v_k| >= 0.01 max)."""
    order = [k for k in np.argsort(-np.abs(v), kind="stable") if abs(v[k]) >= 0.01 * np.abs(v).max()]
    text = " ".join(f"{'-' if v[k] < 0 else '+'} {abs(v[k]):.2g} {names[k]}" for k in order[:limit])
    more = f" (and {len(order) - limit} smaller terms)" if len(order) > limit else ""
    return text.lstrip("+ ") + more


def _describe_unseen(V, std, names) -> tuple:
    """Words for the unseen directions V (P, k) with standard errors std (k,) [normalised units]."""
    structural = std > STRUCTURAL_STD
    out = []
    for v in _sparse_basis(V[:, structural]).T:
        pivot = int(np.argmax(v == 1.0))
        if np.count_nonzero(v) == 1:
            out.append(f"{names[pivot]}: not seen at all")
        else:
            out.append(f"not seen: {_terms(v, names)}")
    for v, s in sorted(zip(V[:, ~structural].T, std[~structural], strict=True), key=lambda x: -x[1]):
        out.append(f"poorly seen (std {s:.2g}, normalised units): {_terms(v, names)}")
    return tuple(out)


def fit_dynamics(model: Model, t, q, qd, tau, *, prior_weight: float = 1.0, noise_std: float = NOISE_STD,
                 drive_seen: bool = True, armature=0.0, viscous=0.0, coulomb=0.0,
                 friction_eps: float = excitation.FRICTION_EPS, qdd_cutoff_hz: float = 5.0,
                 max_samples: int = 3000, max_iterations: int = 50, seen_std: float = 0.02,
                 tool_on=None) -> DynamicsFit:
    """Fit the dynamics (module docstring) to a logged motion.

    Args:
      model: the URDF model (prior of the inertials; its payload is a known tool and is not fitted).
      t: time stamps [s] (T,), evenly spaced; q [rad], qd [rad/s]: (T, 7) measured.
      tau: measured joint torque [N m] (T, 7), as ``types.Feedback.tau`` gives it.
      prior_weight: w, the weight of the prior (1: Bayesian, its std as believed; 0 is refused, the
        unseen combinations would be free).
      noise_std: the sensor's white noise [N m] (weights the residual; gives the covariance its scale).
      drive_seen: True when tau includes the drive's rotor inertia and friction (a torque on the motor
        side: from the motor current, or a sensor before the gearbox); False for a link-side joint
        sensor, as ``gen3jax.sim.sensors`` models the Gen3's: then the drive's terms stay at their
        priors and are listed in ``unidentified``.
      armature [kg m^2], viscous [N m s/rad], coulomb [N m]: prior means, scalars or (7,).
      friction_eps: smooth-sign width [rad/s]; qdd_cutoff_hz: see :func:`estimate_acceleration`.
      max_samples: the data are thinned evenly to at most this many samples (after qdd is estimated).
      max_iterations: Levenberg-Marquardt iterations; seen_std: a combination is seen when its
        standard error, in normalised units (:func:`normalized_parameters`), is below this.
      tool_on: (T,) bool, the samples taken with the model's payload on the flange (default: all); the
        payload's torque is left out of the others. Runs with and without a known tool anchor the sensor
        scale (module docstring).

    Returns:
      a :class:`DynamicsFit`.
    """
    t, q, qd, tau = _check_data(t, q, qd, tau)
    tool_on = np.ones(t.size, bool) if tool_on is None else np.asarray(tool_on)
    if tool_on.shape != t.shape or tool_on.dtype != bool:
        raise CalibrationDataError(f"tool_on: must be a bool array of shape {t.shape}, got {tool_on.dtype} "
                                   f"{tool_on.shape}")
    if not (np.isfinite(prior_weight) and prior_weight > 0) or not (np.isfinite(noise_std) and noise_std > 0):
        raise CalibrationDataError(f"prior_weight and noise_std must be > 0, got {prior_weight}, {noise_std}")
    qdd = estimate_acceleration(t, qd, qdd_cutoff_hz)
    keep = np.unique(np.linspace(0, t.size - 1, min(max_samples, t.size)).round().astype(int))
    q, qd, qdd, tau = q[keep], qd[keep], qdd[keep], tau[keep]
    Y, tau_tool = regressor_model.regressor(model, q, qd, qdd)
    tau_tool = tau_tool * tool_on[keep, None]
    D = excitation.drive_columns(qd, qdd, friction_eps) * (1.0 if drive_seen else 0.0)
    theta0 = _initial_theta(model, armature, viscous, coulomb)
    sqrt_w = np.sqrt(prior_weight) / _prior_std()
    gram = jnp.asarray(_gram(Y, tau_tool, D, tau))
    args = (jnp.asarray(theta0), jnp.asarray(sqrt_w), gram, jnp.asarray(noise_std))

    theta, lam, iterations = jnp.asarray(theta0), 1e-3, 0
    A, g, cost = _normal_equations(theta, *args)
    while iterations < max_iterations:
        iterations += 1
        diag = jnp.diag(jnp.diag(A))
        step = -jnp.linalg.solve(A + lam * diag, g)
        A_new, g_new, cost_new = _normal_equations(theta + step, *args)
        if cost_new < cost:
            done = (cost - cost_new) < CONVERGED_CHI2
            theta, A, g, cost, lam = theta + step, A_new, g_new, cost_new, max(lam / 10, 1e-9)
            if done:
                break
        else:
            lam *= 10
            if lam > 1e8:
                break
    theta = np.asarray(theta)
    u = _stacked(_physical(theta))
    residual_sq = np.asarray(jnp.einsum("ja,jab,jb->j", u, gram, u))
    A_pi = _physical_jacobian(np.asarray(_physical(theta)), Y, tau_tool, D, noise_std)
    return _summarise(model, theta, np.asarray(A), A_pi, np.sqrt(np.maximum(residual_sq, 0) / len(keep)),
                      drive_seen, friction_eps, seen_std, iterations)


def _summarise(model, theta, A, A_pi, residual_rms, drive_seen, friction_eps, seen_std,
               iterations) -> DynamicsFit:
    """The DynamicsFit of the solution theta: physical values, standard errors, unseen combinations, residual."""
    cov = np.linalg.inv(A)

    def physical(th):
        lc, drive, offset, scale = _unpack(th)
        mass, c, I_c = inertial.inertials_from_pseudo(inertial.pseudo_from_log_cholesky(lc))
        return (mass, c, I_c, drive[:, 1], drive[:, 2], drive[:, 0], offset, scale)

    values = [np.asarray(v) for v in physical(jnp.asarray(theta))]
    jac = jax.jacfwd(lambda th: jnp.concatenate([v.ravel() for v in physical(th)]))(jnp.asarray(theta))
    std_flat = np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", jac, cov, jac), 0.0))
    stds, start = [], 0
    for v in values:
        stds.append(std_flat[start:start + v.size].reshape(v.shape))
        start += v.size
    # The seen combinations: right singular vectors of the prior-free Jacobian in the normalised parameters.
    _, sv, Vt = np.linalg.svd(np.linalg.qr(A_pi * _normalisation(model), mode="r"))  # R's SVD is A_pi's
    std_dir = 1.0 / np.maximum(sv, 1e-300)
    seen = std_dir <= seen_std
    vec = Vt.T
    names = parameter_names(model)
    unseen = _describe_unseen(vec[:, ~seen], std_dir[~seen], names)
    return DynamicsFit(*values, *stds, unidentified=unseen, residual_rms=residual_rms,
                       seen_directions=vec[:, seen], friction_eps=float(friction_eps), drive_seen=bool(drive_seen),
                       iterations=int(iterations))


def predict_torque(model: Model, fit: DynamicsFit, q, qd, qdd) -> np.ndarray:
    """What the sensors read under the fitted dynamics [N m], (T, 7), for q [rad], qd [rad/s], qdd [rad/s^2] (T, 7).

    ``model`` gives the kinematics and the tool (its payload); its inertials are replaced by the fit's.
    """
    q, qd, qdd = (np.asarray(x, float).reshape(-1, N_JOINTS) for x in (q, qd, qdd))
    Y, tau_tool = regressor_model.regressor(model, q, qd, qdd)
    J = inertial.pseudo_from_inertials(fit.mass, fit.L_c, fit.L_I, xp=np)
    p = np.asarray(inertial.standard_from_pseudo(J, xp=np)).ravel()
    tau = np.einsum("tjp,p->tj", Y, p) + tau_tool
    if fit.drive_seen:
        tau = tau + fit.armature * qdd + fit.viscous * qd + fit.coulomb * np.tanh(qd / fit.friction_eps)
    return fit.sensor_scale * tau + fit.sensor_offset


def model_with_fit(model: Model, fit: DynamicsFit) -> Model:
    """``model`` with the links' mass, CoM and inertia of the fit (validated; kinematics, limits and tool kept)."""
    return model.replace(mass=jnp.asarray(fit.mass, model.dtype), L_c=jnp.asarray(fit.L_c, model.dtype),
                         L_I=jnp.asarray(fit.L_I, model.dtype))
