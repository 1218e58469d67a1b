r"""Excitation trajectories for the identification: finite Fourier series (Swevers et al. 1997).

Each joint follows, about its centre :math:`q_c`, with :math:`\omega_l = 2\pi / T_p`,

.. math::

   p(t) = \sum_{k=1}^{H} \frac{a_k}{\omega_l k} \sin(\omega_l k t) - \frac{b_k}{\omega_l k} \cos(\omega_l k t),
   \qquad q(t) = q_c + w(t)\, p(t),

(:math:`a_k, b_k` [rad/s]: :math:`\dot p = \sum_k a_k \cos + b_k \sin`), with :math:`w` a quintic
smoothstep from 0 to 1 over the first ``fade_s`` and back to 0 over the last, so the motion starts and
ends at rest (q = q_c, qd = qdd = 0) and may be stopped at any time.

:func:`design_excitation` picks the coefficients that minimise the condition number of the
identification regressor (link standard parameters, armature, viscous and Coulomb friction, sensor
offset; columns scaled as at random states; projected onto the structurally identifiable subspace)
by a seeded (1+1) evolution strategy. Every candidate is scaled, joint by joint, until its tightest
position (limit - margin) or speed (``speed_fraction`` x limit) bound is just met, so the amplitudes
are the largest the bounds allow; torque (80 % of the limit) and the tool's height above the base are
penalised. :func:`check_excitation` re-checks the result on a fine grid and names the first bound broken.
Self-collision and the workspace beyond the base plane are not checked: watch the first run.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from gen3jax import kinematics
from gen3jax.calibration import regressor as regressor_model
from gen3jax.model.types import N_JOINTS, Model
from gen3jax.types import Gen3jaxError

__all__ = [
    "Excitation",
    "ExcitationError",
    "check_excitation",
    "condition_number",
    "design_excitation",
    "drive_columns",
    "excitation_trajectory",
    "identifiable_basis",
]

TORQUE_FRACTION = 0.8  # the excitation's torque stays below this share of tau_max
CONTINUOUS_ROOM_RAD = np.pi  # a continuous joint's excursion bound [rad]
FRICTION_EPS = 0.02  # [rad/s] width of the smooth sign tanh(qd / eps) of Coulomb friction


class ExcitationError(Gen3jaxError, ValueError):
    """An excitation that is malformed or leaves a bound (the message names the joint and the bound)."""


class Excitation(NamedTuple):
    """A finite Fourier excitation (module docstring); ``duration_s = n_periods * period_s``."""

    period_s: float
    """Base period T_p [s]."""
    q_center: np.ndarray
    """Centre q_c [rad], shape (7,)."""
    a: np.ndarray
    """Cosine coefficients of the speed [rad/s], shape (7, H)."""
    b: np.ndarray
    """Sine coefficients of the speed [rad/s], shape (7, H)."""
    n_periods: int = 1
    """Number of base periods in the run."""
    fade_s: float = 3.0
    """Fade-in and fade-out time [s] (each)."""

    @property
    def duration_s(self) -> float:
        """Length of the run [s]."""
        return float(self.n_periods * self.period_s)


def _validate(exc: Excitation) -> None:
    a, b, qc = (np.asarray(x, float) for x in (exc.a, exc.b, exc.q_center))
    if qc.shape != (N_JOINTS,) or a.ndim != 2 or a.shape[0] != N_JOINTS or b.shape != a.shape:
        raise ExcitationError(f"excitation: q_center must be (7,) and a, b (7, H), got {qc.shape}, {a.shape}, "
                              f"{b.shape}")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b)) and np.all(np.isfinite(qc))):
        raise ExcitationError("excitation: coefficients or centre contain NaN or inf")
    if not (np.isfinite(exc.period_s) and exc.period_s > 0 and int(exc.n_periods) >= 1):
        raise ExcitationError(f"excitation: period_s must be > 0 and n_periods >= 1, got {exc.period_s}, "
                              f"{exc.n_periods}")
    if not (0 < exc.fade_s <= 0.5 * exc.duration_s):
        raise ExcitationError(f"excitation: fade_s must be in (0, duration/2], got {exc.fade_s}")


def _window(t, fade_s: float, duration_s: float):
    """The fade w(t) and its first two derivatives, shapes (T,); quintic smoothstep at both ends."""
    def smooth(u):
        u = np.clip(u, 0.0, 1.0)
        return 10 * u**3 - 15 * u**4 + 6 * u**5, 30 * u**2 - 60 * u**3 + 30 * u**4, 60 * u - 180 * u**2 + 120 * u**3

    s_in, d_in, dd_in = smooth(t / fade_s)
    s_out, d_out, dd_out = smooth((duration_s - t) / fade_s)
    # w = s_in * s_out; the two fades never overlap (fade_s <= duration / 2), so the products are exact.
    w = s_in * s_out
    wd = (d_in * s_out - s_in * d_out) / fade_s
    wdd = (dd_in * s_out + dd_out * s_in) / fade_s**2 - 2 * d_in * d_out / fade_s**2
    return w, wd, wdd


def _fourier(exc: Excitation, t):
    """The periodic part p, p', p'' of shape (T, 7) at times t (T,)."""
    a, b = np.asarray(exc.a, float), np.asarray(exc.b, float)
    w_k = 2 * np.pi / exc.period_s * np.arange(1, a.shape[1] + 1)  # (H,)
    arg = t[:, None] * w_k  # (T, H)
    s, c = np.sin(arg), np.cos(arg)
    p = s @ (a / w_k).T - c @ (b / w_k).T
    pd = c @ a.T + s @ b.T
    pdd = -(s * w_k) @ a.T + (c * w_k) @ b.T
    return p, pd, pdd


def excitation_trajectory(exc: Excitation, t):
    """q [rad], qd [rad/s], qdd [rad/s^2] of the excitation at times t [s] (T,), each (T, 7).

    Before 0 and after ``duration_s`` the arm rests at ``q_center``.
    """
    _validate(exc)
    t = np.clip(np.asarray(t, float).ravel(), 0.0, exc.duration_s)
    w, wd, wdd = (x[:, None] for x in _window(t, exc.fade_s, exc.duration_s))
    p, pd, pdd = _fourier(exc, t)
    q = np.asarray(exc.q_center, float) + w * p
    return q, wd * p + w * pd, wdd * p + 2 * wd * pd + w * pdd


def drive_columns(qd, qdd, eps: float = FRICTION_EPS) -> np.ndarray:
    """Regressor columns of the drive per joint: armature qdd, viscous qd, Coulomb tanh(qd/eps), shape (T, 7, 21).

    Column 3 j + 0, 1, 2 are joint j's armature [kg m^2], viscous [N m s/rad] and Coulomb [N m] parameters.
    """
    qd, qdd = np.asarray(qd, float), np.asarray(qdd, float)
    cols = np.stack([qdd, qd, np.tanh(qd / eps)], axis=-1)  # (T, 7, 3)
    out = np.zeros(qd.shape + (3 * N_JOINTS,))
    for j in range(N_JOINTS):
        out[:, j, 3 * j: 3 * j + 3] = cols[:, j]
    return out


def _full_regressor(model: Model, q, qd, qdd) -> tuple[np.ndarray, np.ndarray]:
    """[links (70) | drive (21) | offsets (7)] columns, (T, 7, 98), and the URDF torque (T, 7) [N m]."""
    Y, tau_tool = regressor_model.regressor(model, q, qd, qdd)
    offsets = np.broadcast_to(np.eye(N_JOINTS), (q.shape[0], N_JOINTS, N_JOINTS))
    tau = np.einsum("tjp,p->tj", Y, regressor_model.standard_parameters(model).ravel()) + tau_tool
    return np.concatenate([Y, drive_columns(qd, qdd), offsets], axis=-1), tau


def identifiable_basis(model: Model, *, n_states: int = 400, seed: int = 0, rtol: float = 1e-8):
    """The column scales (98,) and an orthonormal basis (98, r) of the structurally identifiable subspace.

    From the regressor at ``n_states`` random states (positions within limits, speeds and accelerations
    of the order of the limits); columns are scaled to unit norm there (those at rounding level to 0), and
    the basis holds the right singular vectors with singular values above ``rtol`` times the largest.
    """
    rng = np.random.default_rng(seed)
    lo = np.where(np.isfinite(model.q_lower), np.asarray(model.q_lower), -np.pi)
    hi = np.where(np.isfinite(model.q_upper), np.asarray(model.q_upper), np.pi)
    q = rng.uniform(lo, hi, (n_states, N_JOINTS))
    qd = rng.uniform(-1, 1, (n_states, N_JOINTS)) * np.asarray(model.qd_max)
    qdd = rng.normal(size=(n_states, N_JOINTS))
    W, _ = _full_regressor(model, q, qd, qdd)
    W = W.reshape(-1, W.shape[-1])
    norms = np.linalg.norm(W, axis=0)
    seen = norms > 1e-9 * norms.max()  # a column at rounding level (link 1's Ixx, Iyy, Ixy) is a zero column
    scale = np.where(seen, 1.0 / np.where(seen, norms, 1.0), 0.0)
    _, s, Vt = np.linalg.svd(np.linalg.qr(W * scale, mode="r"))  # R's SVD is W's: a square one is quicker
    return scale, Vt[s > rtol * s[0]].T


def condition_number(model: Model, exc: Excitation, basis=None, *, n_samples: int = 64) -> float:
    """Condition number of the scaled regressor of one steady period of ``exc`` on the identifiable subspace.

    ``basis`` is :func:`identifiable_basis`'s (scale, V); computed when None.
    """
    scale, V = identifiable_basis(model) if basis is None else basis
    t = np.arange(n_samples) * exc.period_s / n_samples
    p, pd, pdd = _fourier(exc, t)
    W, _ = _full_regressor(model, np.asarray(exc.q_center) + p, pd, pdd)
    return _cond(W, scale, V)


def _cond(W, scale, V) -> float:
    """sigma_max / sigma_min of (W scale) V, from the eigenvalues of its Gram matrix (r, r): the condition numbers
    here are below 1e6, so squaring them loses nothing that matters, and it is ~40x quicker than an SVD of W."""
    A = (W.reshape(-1, W.shape[-1]) * scale) @ V
    eig = np.linalg.eigvalsh(A.T @ A)
    return float(np.sqrt(eig[-1] / eig[0])) if eig[0] > 0 else float("inf")


@jax.jit
def _heights(model: Model, q):
    """Height of the wrist (link 6's origin) and of the tool flange above the base, against gravity [m], (T, 2)."""
    up = -model.W_g / jnp.linalg.norm(model.W_g)

    def one(x):
        _, W_p_L = kinematics.link_poses(model, x)
        _, W_p_T = kinematics.tool_pose(model, x)
        return jnp.stack([W_p_L[5] @ up, W_p_T @ up])

    return jax.vmap(one)(q)


def _with_tool(model: Model, tool_kg: float) -> Model:
    if tool_kg < 0 or not np.isfinite(tool_kg):
        raise ExcitationError(f"tool_kg: must be >= 0, got {tool_kg}")
    if tool_kg == 0:
        return model
    return dataclasses.replace(model, payload_mass=jnp.asarray(tool_kg, model.dtype))


def _bounds(model: Model, q_center, speed_fraction: float, margin_rad: float):
    """Per joint: room below and above q_center [rad] (7,) each, speed bound [rad/s] (7,)."""
    lo, hi = np.asarray(model.q_lower, float), np.asarray(model.q_upper, float)
    room_lo = np.where(np.isfinite(lo), q_center - (lo + margin_rad), CONTINUOUS_ROOM_RAD)
    room_hi = np.where(np.isfinite(hi), (hi - margin_rad) - q_center, CONTINUOUS_ROOM_RAD)
    return room_lo, room_hi, speed_fraction * np.asarray(model.qd_max, float)


def check_excitation(model: Model, exc: Excitation, *, speed_fraction: float = 0.4, margin_rad: float = 0.15,
                     tool_kg: float = 0.0, min_height_m: float = 0.1, dt: float = 0.01) -> None:
    """Raise :class:`ExcitationError` naming the joint and the bound unless ``exc`` keeps every bound.

    Checked on a grid of ``dt`` [s]: positions within limits - ``margin_rad`` [rad], speeds within
    ``speed_fraction`` x qd_max, the URDF model's torque (with a point-mass tool of ``tool_kg`` [kg] at
    the flange, if > 0) below 80 % of tau_max (the drive's own torque, armature x qdd, is a few
    hundredths of a N m here and left out), the wrist and flange at least ``min_height_m`` above the base.
    """
    _validate(exc)
    qc = np.asarray(exc.q_center, float)
    names = model.joint_names or tuple(f"joint_{j + 1}" for j in range(N_JOINTS))
    room_lo, room_hi, qd_bound = _bounds(model, qc, speed_fraction, margin_rad)
    if np.any(room_lo < 0) or np.any(room_hi < 0):
        j = int(np.argmin(np.minimum(room_lo, room_hi)))
        raise ExcitationError(f"{names[j]}: centre {qc[j]:.3f} rad is within {margin_rad} rad of a position limit")
    t = np.arange(0.0, exc.duration_s + dt / 2, dt)
    q, qd, qdd = excitation_trajectory(exc, t)
    dev = q - qc
    tau = _full_regressor(_with_tool(model, tool_kg), q, qd, qdd)[1]
    tau_bound = TORQUE_FRACTION * np.asarray(model.tau_max, float)
    checks = (
        (-dev - room_lo, "position below its lower limit + margin", dev + qc, "rad"),
        (dev - room_hi, "position above its upper limit - margin", dev + qc, "rad"),
        (np.abs(qd) - qd_bound, f"speed above {speed_fraction:g} x its limit", qd, "rad/s"),
        (np.abs(tau) - tau_bound, f"torque above {TORQUE_FRACTION:g} x its limit", tau, "N m"),
    )
    for excess, what, value, unit in checks:
        if np.any(excess > 1e-9):
            k, j = np.unravel_index(int(np.argmax(excess)), excess.shape)
            raise ExcitationError(f"{names[j]}: {what} ({value[k, j]:.3f} {unit}) at t = {t[k]:.2f} s")
    h = np.asarray(_heights(model, jnp.asarray(q, model.dtype)))
    if np.any(h < min_height_m):
        k, which = np.unravel_index(int(np.argmin(h)), h.shape)
        raise ExcitationError(f"{('wrist', 'tool flange')[which]}: {h[k, which]:.3f} m above the base, under "
                              f"{min_height_m} m, at t = {t[k]:.2f} s")
    for end, row in (("start", 0), ("end", -1)):
        if np.abs(qd[row]).max() > 1e-9 or np.abs(q[row] - qc).max() > 1e-9:
            raise ExcitationError(f"excitation: does not {end} at rest at q_center")


def _fit_amplitudes(model, exc, room_lo, room_hi, qd_bound, t_grid):
    """exc with each joint's coefficients scaled so its tightest position or speed bound is just met."""
    q, qd, _ = excitation_trajectory(exc, t_grid)
    dev = q - np.asarray(exc.q_center)
    with np.errstate(divide="ignore"):
        gain = np.min(np.stack([room_hi / np.maximum(dev.max(0), 0), room_lo / np.maximum(-dev.min(0), 0),
                                qd_bound / np.abs(qd).max(0)]), axis=0)
    gain = 0.98 * np.where(np.isfinite(gain), gain, 1.0)  # 2 % for peaks between grid points
    return exc._replace(a=exc.a * gain[:, None], b=exc.b * gain[:, None])


def design_excitation(model: Model, *, period_s: float = 12.0, harmonics: int = 4, speed_fraction: float = 0.4,
                      margin_rad: float = 0.15, q_center=None, seed: int = 0, tool_kg: float = 0.0,
                      n_periods: int = 1, fade_s: float | None = None, iterations: int = 150,
                      min_height_m: float = 0.1) -> Excitation:
    """The excitation of least regressor condition number within the bounds (module docstring).

    Args:
      model: the arm (URDF inertials: they decide the torque bound).
      period_s: base period [s]; harmonics: H, the number of harmonics per joint.
      speed_fraction: speeds stay within this share of qd_max; margin_rad: distance kept from position limits [rad].
      q_center: centre pose [rad] (7,); default the candle (all zeros), the pose with the most room.
      seed: the random start and search; tool_kg: a point-mass tool at the flange [kg] for the torque bound.
      n_periods: periods in the run; fade_s: fade time [s] (default a quarter period).
      iterations: evaluations of the (1+1) evolution strategy (each one ~20 ms).
      min_height_m: the wrist and flange stay this high above the base [m].

    Returns:
      an :class:`Excitation` that :func:`check_excitation` accepts (it is called; ExcitationError if not).
    """
    if harmonics < 1 or period_s <= 0 or not 0 < speed_fraction <= 1 or margin_rad < 0 or iterations < 1:
        raise ExcitationError("design_excitation: needs harmonics >= 1, period_s > 0, 0 < speed_fraction <= 1, "
                              "margin_rad >= 0, iterations >= 1")
    qc = np.zeros(N_JOINTS) if q_center is None else np.asarray(q_center, float)
    fade_s = 0.25 * period_s if fade_s is None else float(fade_s)
    tool_model = _with_tool(model, tool_kg)
    room_lo, room_hi, qd_bound = _bounds(model, qc, speed_fraction, margin_rad)
    if np.any(room_lo <= 0) or np.any(room_hi <= 0):
        j = int(np.argmin(np.minimum(room_lo, room_hi)))
        raise ExcitationError(f"joint {j + 1}: q_center {qc[j]:.3f} rad leaves no room within its limits - margin")
    basis = identifiable_basis(model)
    rng = np.random.default_rng(seed)
    t_grid = np.linspace(0.0, n_periods * period_s, 60 * n_periods * harmonics + 1)
    tau_bound = TORQUE_FRACTION * np.asarray(model.tau_max, float)

    def make(x):
        exc = Excitation(float(period_s), qc, x[0], x[1], int(n_periods), fade_s)
        return _fit_amplitudes(model, exc, room_lo, room_hi, qd_bound, t_grid)

    def cost(exc):
        t = np.arange(64) * period_s / 64
        p, pd, pdd = _fourier(exc, t)
        W, tau = _full_regressor(tool_model, qc + p, pd, pdd)
        h = np.asarray(_heights(model, jnp.asarray(qc + p, model.dtype)))
        excess = np.maximum(np.abs(tau) / tau_bound - 1, 0).sum() + np.maximum(min_height_m - h, 0).sum() * 10
        return np.log(_cond(W, *basis)) + 100.0 * excess

    x = rng.normal(size=(2, N_JOINTS, harmonics))
    best, f_best = make(x), None
    f_best = cost(best)
    step = 0.5
    for _ in range(iterations - 1):
        x_new = x + step * rng.normal(size=x.shape)
        cand = make(x_new)
        f = cost(cand)
        if f < f_best:
            x, best, f_best, step = x_new, cand, f, step * 1.5
        else:
            step *= 1.5 ** (-0.25)  # the 1/5 success rule
    check_excitation(model, best, speed_fraction=speed_fraction, margin_rad=margin_rad, tool_kg=tool_kg,
                     min_height_m=min_height_m)
    return best
