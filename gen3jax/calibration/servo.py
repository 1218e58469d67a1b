r"""The speed servo as the controller sees it: commanded against measured joint speeds, per joint.

From the controller's side the Kortex speed servo (reference lag, rate limit, PI loop with model
feed-forward, :mod:`gen3jax.sim.servo`) and the feedback path (transport, the feedback's delay) act on
a small speed step as one first-order lag with a dead time, per joint:

.. math::

   T_j\, \dot y_j(t) + y_j(t) = g_j\, u_j(t - D_j),

:math:`u` the commanded speed [rad/s] (held over each control period), :math:`y` the measured one,
:math:`T` the lag [s], :math:`D` the dead time [s] (command to delivered sample) and :math:`g` the gain
[1]. :func:`fit_servo` fits it on a fine grid (1 ms, the commands held, exact zero-order-hold
discretisation :math:`y_{i+1} = a y_i + (1 - a) g u_{i - d}`, :math:`a = e^{-\delta / T}`): for every dead
time on the grid the lag by a bounded scalar search, gain and initial speed by least squares, the best
dead time kept. The steps must be small enough that the reference's rate limit stays out of it
(:func:`servo_steps`: amplitude :math:`A < \ddot q_{max} T`).

What the speeds cannot tell apart: with the servo's feed-forward right, the PI gains (and so the
integral stiffness under load) leave the speed response unchanged; they need a load the servo does not
feed forward. :func:`fit_stiffness` takes them from a hold under a changing external load (a push on the
tool, then the release): the servo is taken as the PI speed loop of :mod:`gen3jax.sim.servo`,

.. math::

   \tau_{sensor} - \tau_{ff} = K_v\, e + K_i\, s - B\, \ddot q + c, \qquad
   e = \dot q_{ref} - \dot q, \qquad s = \int e\, dt = q_{ref} - q,

:math:`\dot q_{ref}` the command through the fitted lag and dead time, :math:`q_{ref}` its integral,
:math:`\tau_{ff}` what the servo feeds forward (gravity through the calibrated model; at a hold the
reference does not accelerate), :math:`B` the drive's inertia the link-side sensor does not see,
:math:`c` what is constant over the hold (offsets, a feed-forward error at the pose). Linear least
squares per joint give :math:`K_v` (all samples) and :math:`K_i` (the still ones, where the equation is
:math:`K_i s + c`); their standard errors come from a jackknife over contiguous blocks (the residual is
not white). Under a steady external torque the servo holds the joint
:math:`\tau_{ext} / K_i` beyond its reference (:func:`servo_deflection`) and gives it back when the load
goes (:func:`release_motion`): the spring-back at a limit.

:func:`servo_kwargs` maps the fit onto :func:`gen3jax.sim.servo.servo_params` (the lag, and the gains of
the joints whose stiffness the hold saw, :func:`stiffness_seen`, or of their actuator size,
:func:`servo_gains`) and :func:`feedback_latency` the dead time onto the simulated feedback's latency, so
that the SimArm and the MJX plant run the measured servo.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from gen3jax.types import N_JOINTS, Gen3jaxError

FINE_DT = 1e-3
"""Grid of the fit and of the dead time [s] (the Kortex servo period)."""
MAX_DELAY_S = 0.12
"""Longest dead time searched [s]."""
LAG_BOUNDS_S = (1e-3, 0.5)
"""Range of the lag searched [s]."""
COARSE = 6
"""Dead times are searched every COARSE ms, then every 1 ms around the best."""
MIN_LOAD_NM = 0.5
"""The least change of load torque [N m] a joint must see during the hold for its stiffness to count."""
MAX_RELATIVE_STD = 0.05
"""The largest standard error of a counted stiffness, relative to it [1]."""
ACTUATORS = ((0, 1, 2, 3), (4, 5, 6))
"""The Gen3's joints by actuator size (0-based: large, small)."""
STILL_FRACTION = 0.02
"""Samples of a joint whose speed is within this fraction of its largest during the hold are still: K_i is
fitted on them (the plateaus under and without the load)."""
JACKKNIFE_BLOCKS = 8
"""Contiguous blocks of the jackknife of :func:`fit_stiffness`."""
TRANSPORT_S = 0.0
"""The simulated arm's own dead time besides its feedback latency [s], as :func:`fit_servo` sees it (measured on
``SimArm`` at 1 kHz and 100 Hz: 0-1 ms with no latency, 5 ms with 5 periods of latency)."""


class ServoFitError(Gen3jaxError, ValueError):
    """Speed data a servo fit cannot use (shapes, non-finite values, no step in a joint)."""


class ServoFit(NamedTuple):
    """The equivalent servo, per joint (module docstring); every field shape (7,)."""

    lag_s: np.ndarray
    """First-order time constant T [s]."""
    delay_s: np.ndarray
    """Dead time D from command to delivered sample [s] (multiple of 1 ms)."""
    gain: np.ndarray
    """Steady-state gain g [1]."""
    rms_rad_s: np.ndarray
    """RMS of the fit's speed residual [rad/s]."""
    amplitude_rad_s: np.ndarray
    """RMS of the commanded speed the fit saw [rad/s] (the size of its steps)."""
    kv: np.ndarray | None = None
    """Proportional speed gain K_v [N m s/rad] (:func:`fit_stiffness`; None: not measured)."""
    ki: np.ndarray | None = None
    """Integral stiffness K_i [N m/rad] (None: not measured)."""
    kv_std: np.ndarray | None = None
    """Standard error of ``kv`` [N m s/rad]."""
    ki_std: np.ndarray | None = None
    """Standard error of ``ki`` [N m/rad]."""
    load_nm: np.ndarray | None = None
    """Span of the load torque the hold put on each joint [N m] (what the stiffness was seen with: the 5-95 %
    percentiles of its 50 ms average)."""


def _check_log(t, qd_cmd, qd_measured):
    t = np.asarray(t, float)
    u = np.asarray(qd_cmd, float)
    y = np.asarray(qd_measured, float)
    if t.ndim != 1 or t.size < 10 or u.shape != (t.size, N_JOINTS) or y.shape != u.shape:
        raise ServoFitError(f"fit_servo: need t (T,), T >= 10, and speeds (T, {N_JOINTS}); got {t.shape}, "
                            f"{u.shape}, {y.shape}")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(u)) and np.all(np.isfinite(y))):
        raise ServoFitError("fit_servo: times and speeds must be finite")
    h = np.diff(t)
    if np.any(h <= 0) or np.ptp(h) > 1e-6 + 1e-3 * np.median(h):
        raise ServoFitError("fit_servo: the samples must be evenly spaced (one per control period)")
    return t, u, y, float(np.median(h))


def _fine(u, n):
    """The commands held over ``n`` fine periods each: (T n, 7)."""
    return np.repeat(u, n, axis=0)


def _lag_filter(x, a):
    """``y_{i+1} = a y_i + (1 - a) x_i`` from y_0 = 0, along axis 0, per column (a: (7,) or ())."""
    from scipy.signal import lfilter

    a = np.broadcast_to(np.asarray(a, float), (x.shape[1],))
    out = np.empty((x.shape[0] + 1, x.shape[1]))
    for j in range(x.shape[1]):
        out[1:, j] = lfilter([1.0 - a[j]], [1.0, -a[j]], x[:, j])
    out[0] = 0.0
    return out


def _fit_joint(u_fine, y, n, max_d):
    """(T, D, g, rms) of one joint: u_fine (N n,), y (N,) measured at the fine indices 0, n, 2n, ..."""
    from scipy.optimize import minimize_scalar

    idx = np.arange(y.size) * n

    def solve(T, d):
        a = np.exp(-FINE_DT / T)
        x = np.concatenate([np.zeros(d), u_fine[:u_fine.size - d]]) if d else u_fine
        resp = _lag_filter(x[:, None], a)[idx, 0]  # from rest, unit gain
        free = a ** idx  # the initial speed decaying
        A = np.stack([resp, free], axis=1)
        coef, *_ = np.linalg.lstsq(A, y, rcond=None)
        r = y - A @ coef
        return float(r @ r), float(coef[0])

    fits = {}

    def at(d):  # (sse, T) of the best lag at dead time d
        if d not in fits:
            res = minimize_scalar(lambda logT: solve(np.exp(logT), d)[0], bounds=np.log(LAG_BOUNDS_S),
                                  method="bounded", options={"xatol": 1e-4})
            fits[d] = (float(res.fun), float(np.exp(res.x)))
        return fits[d]

    coarse = min(range(0, max_d + 1, COARSE), key=lambda d: at(d)[0])  # then every 1 ms around the best
    d = min(range(max(0, coarse - COARSE), min(max_d, coarse + COARSE) + 1), key=lambda d: at(d)[0])
    sse, T = at(d)
    _, g = solve(T, d)
    return T, d * FINE_DT, g, float(np.sqrt(sse / y.size))


def fit_servo(t, qd_cmd, qd_measured, *, max_delay_s: float = MAX_DELAY_S) -> ServoFit:
    """The equivalent first-order servo with dead time of each joint (module docstring).

    Args:
      t: sample times [s], shape (T,), evenly spaced (one per control period, a multiple of 1 ms).
      qd_cmd: commanded joint speeds [rad/s], shape (T, 7): row k given at t[k] and held to t[k + 1].
      qd_measured: measured joint speeds [rad/s], shape (T, 7) (the sample read at t[k]).
      max_delay_s: longest dead time searched [s].

    Returns:
      :class:`ServoFit`.

    Raises:
      ServoFitError: bad shapes, non-finite or unevenly spaced data, a control period that is no
        multiple of 1 ms, or a joint that was never commanded to move.
    """
    t, u, y, h = _check_log(t, qd_cmd, qd_measured)
    n = int(round(h / FINE_DT))
    if n < 1 or abs(n * FINE_DT - h) > 1e-6:
        raise ServoFitError(f"fit_servo: the control period {h * 1e3:.3g} ms is no multiple of 1 ms")
    amp = np.sqrt(np.mean(u**2, axis=0))
    if np.any(amp < 1e-4):
        joints = ", ".join(str(j + 1) for j in np.flatnonzero(amp < 1e-4))
        raise ServoFitError(f"fit_servo: joint {joints} was never commanded to move (no step to fit)")
    max_d = int(round(max_delay_s / FINE_DT))
    u_fine = _fine(u, n)
    rows = [_fit_joint(u_fine[:, j], y[:, j], n, max_d) for j in range(N_JOINTS)]
    T, D, g, rms = (np.array(c) for c in zip(*rows, strict=True))
    return ServoFit(lag_s=T, delay_s=D, gain=g, rms_rad_s=rms, amplitude_rad_s=amp)


def predict_speed(fit: ServoFit, t, qd_cmd, qd0=None) -> np.ndarray:
    """The measured speeds [rad/s] (T, 7) the fitted servo predicts for commands ``qd_cmd`` (T, 7) at the
    evenly spaced times ``t`` (T,) (held over each period, as :func:`fit_servo`), from ``qd0`` (7,) (rest)."""
    t, u, _, h = _check_log(t, qd_cmd, np.zeros_like(np.asarray(qd_cmd, float)))
    n = max(int(round(h / FINE_DT)), 1)
    u_fine = _fine(u, n)
    d = np.round(np.asarray(fit.delay_s) / FINE_DT).astype(int)
    x = np.stack([np.concatenate([np.zeros(d[j]), u_fine[:u_fine.shape[0] - d[j], j]]) for j in range(N_JOINTS)],
                 axis=1) * np.asarray(fit.gain)
    a = np.exp(-FINE_DT / np.asarray(fit.lag_s))
    idx = np.arange(t.size) * n
    y = _lag_filter(x, a)[idx]
    if qd0 is not None:
        y = y + np.asarray(qd0, float) * a[None, :] ** idx[:, None]
    return y


def step_response(fit: ServoFit, t, amplitude_rad_s=1.0) -> np.ndarray:
    """Measured speed [rad/s] (T, 7) after a step of ``amplitude_rad_s`` (scalar or (7,)) commanded at t = 0,
    at times ``t`` [s] (T,): ``g A (1 - exp(-(t - D) / T))`` from the dead time on, 0 before."""
    t = np.asarray(t, float)[:, None]
    lag, delay, gain = (np.asarray(x, float)[None, :] for x in (fit.lag_s, fit.delay_s, fit.gain))
    s = np.clip(t - delay, 0.0, None)
    return np.asarray(amplitude_rad_s, float) * gain * (1.0 - np.exp(-s / lag))


def servo_steps(rate_hz: float, *, amplitude_rad_s=0.06, hold_s: float = 0.3, n_steps: int = 8,
                quiet_s: float = 0.4, seed: int = 0) -> np.ndarray:
    """Joint-speed commands [rad/s], shape (T, 7) at ``rate_hz``, for :func:`fit_servo`: still for ``quiet_s``,
    then ``n_steps`` (a multiple of 4) holds of ``hold_s`` each, every other one at rest and the others at
    +-``amplitude_rad_s`` (scalar or (7,)) per joint in a seeded order of their own, as many up as down (each
    joint ends where it started; no step reverses the speed, so dry friction acts alike on every step), then
    still again. The largest excursion is ``amplitude * hold_s * n_steps / 4`` [rad] (in the worst order)."""
    if n_steps < 4 or n_steps % 4:
        raise ServoFitError(f"servo_steps: n_steps must be a multiple of 4, got {n_steps}")
    amp = np.broadcast_to(np.asarray(amplitude_rad_s, float), (N_JOINTS,))
    if not (np.all(np.isfinite(amp)) and np.all(amp > 0) and hold_s > 0 and quiet_s >= 0 and rate_hz > 0):
        raise ServoFitError("servo_steps: amplitudes, hold and rate must be positive and finite")
    rng = np.random.default_rng(seed)
    signs = np.stack([rng.permutation(np.repeat([1.0, -1.0], n_steps // 4)) for _ in range(N_JOINTS)], axis=1)
    holds = np.zeros((n_steps, N_JOINTS))
    holds[0::2] = signs  # each move from rest and back to rest: no speed reversal inside a step
    per = int(round(hold_s * rate_hz))
    quiet = np.zeros((int(round(quiet_s * rate_hz)), N_JOINTS))
    return np.concatenate([quiet, np.repeat(holds * amp, per, axis=0), quiet])


def _reference(t, qd_cmd, fit: ServoFit):
    """(qd_ref [rad/s], q_ref [rad], a_ref [rad/s^2]), each (T, 7): the commands through the fitted dead time and
    lag (unit gain), as the samples see them, the reference's integral from 0 and its acceleration."""
    t, u, _, h = _check_log(t, qd_cmd, np.zeros_like(np.asarray(qd_cmd, float)))
    n = max(int(round(h / FINE_DT)), 1)
    u_fine = _fine(u, n)
    d = np.round(np.asarray(fit.delay_s, float) / FINE_DT).astype(int)
    x = np.stack([np.concatenate([np.zeros(d[j]), u_fine[:u_fine.shape[0] - d[j], j]]) for j in range(N_JOINTS)],
                 axis=1)
    r = _lag_filter(x, np.exp(-FINE_DT / np.asarray(fit.lag_s, float)))
    idx = np.arange(t.size) * n
    q_ref = np.concatenate([np.zeros((1, N_JOINTS)), np.cumsum(r[1:], axis=0) * FINE_DT])
    a_ref = np.diff(r, axis=0, prepend=r[:1]) / FINE_DT
    return r[idx], q_ref[idx], a_ref[idx]


def fit_stiffness(t, qd_cmd, q, qd, tau_load, fit: ServoFit, *, qdd=None, scale_std=0.0) -> ServoFit:
    """The PI gains K_v, K_i of each joint from a hold under a changing load (module docstring).

    Args:
      t: sample times [s], shape (T,), evenly spaced (as :func:`fit_servo`), T >= 4 x JACKKNIFE_BLOCKS.
      qd_cmd: commanded joint speeds [rad/s], (T, 7) (zero at a hold).
      q, qd: measured joint positions [rad] (unwrapped here) and speeds [rad/s], (T, 7).
      tau_load: the measured joint torque less what the servo feeds forward [N m], (T, 7) (at a hold: the
        sensor's torque, offset and scale taken off, less gravity through the calibrated model).
      fit: the :class:`ServoFit` of the speed steps (its lag and dead time shape the reference).
      qdd: joint accelerations [rad/s^2], (T, 7) (default: :func:`gen3jax.calibration.fit.estimate_acceleration`).
      scale_std: the relative standard error of the torques' scale [1], scalar or (7,) (the sensors' scale as the
        dynamics fit knows it): the gains scale with it, so it adds to their standard errors in quadrature.

    Returns:
      ``fit`` with ``kv``, ``ki``, their standard errors and ``load_nm`` per joint.

    Raises:
      ServoFitError: bad shapes, non-finite or unevenly spaced data, or too few samples.
    """
    from gen3jax.calibration.fit import estimate_acceleration

    t, u, y_qd, h = _check_log(t, qd_cmd, qd)
    q, tau_load = np.asarray(q, float), np.asarray(tau_load, float)
    if q.shape != u.shape or tau_load.shape != u.shape or t.size < 4 * JACKKNIFE_BLOCKS:
        raise ServoFitError(f"fit_stiffness: need q and tau_load ({t.size}, {N_JOINTS}) and at least "
                            f"{4 * JACKKNIFE_BLOCKS} samples; got {q.shape}, {tau_load.shape}")
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(tau_load))):
        raise ServoFitError("fit_stiffness: positions and torques must be finite")
    qdd = estimate_acceleration(t, y_qd) if qdd is None else np.asarray(qdd, float)
    qd_ref, q_ref, _ = _reference(t, u, fit)
    e, s = qd_ref - y_qd, q_ref - np.unwrap(q, axis=0)
    w = max(1, int(round(0.05 / h)))  # the load's span: 5-95 % of a 50 ms moving average (noise, transients off)
    smooth = np.stack([np.convolve(tau_load[:, j], np.ones(w) / w, mode="valid") for j in range(N_JOINTS)], axis=1)
    blocks = np.array_split(np.arange(t.size), JACKKNIFE_BLOCKS)
    coef, std = np.zeros((N_JOINTS, 2)), np.zeros((N_JOINTS, 2))
    for j in range(N_JOINTS):
        X = np.stack([e[:, j], s[:, j], qdd[:, j], np.ones(t.size)], axis=1)
        (kv, _), (kv_sd, _) = _regress(X, tau_load[:, j], blocks, 2)
        # K_i from the still samples alone (the load's plateaus): the transients' model (K_v, B, the samples'
        # period against the servo's ~70 ms) then cannot bias it
        speed = np.abs(y_qd[:, j])
        still = speed <= max(STILL_FRACTION * speed.max(), 1e-6)
        rows = np.flatnonzero(still) if still.mean() >= 0.25 else np.arange(t.size)
        Xs = np.stack([s[rows, j], np.ones(rows.size)], axis=1)
        (ki,), (ki_sd,) = _regress(Xs, tau_load[rows, j], np.array_split(np.arange(rows.size), JACKKNIFE_BLOCKS), 1)
        coef[j], std[j] = (kv, ki), (kv_sd, ki_sd)
    std = np.hypot(std, np.abs(coef) * np.broadcast_to(np.asarray(scale_std, float), (N_JOINTS,))[:, None])
    return fit._replace(kv=coef[:, 0], ki=coef[:, 1], kv_std=std[:, 0], ki_std=std[:, 1],
                        load_nm=np.diff(np.percentile(smooth, [5.0, 95.0], axis=0), axis=0)[0])


def _regress(X, y, blocks, n_out: int):
    """Least squares ``y ~ X`` (columns scaled to one size) and the block jackknife's standard errors: the first
    ``n_out`` coefficients and their standard errors, each (n_out,)."""
    size = np.maximum(np.abs(X).max(axis=0), 1e-12)
    Xn = X / size
    full = np.linalg.lstsq(Xn, y, rcond=None)[0][:n_out] / size[:n_out]
    leave = []
    for b in blocks:
        keep = np.ones(len(y), bool)
        keep[b] = False
        leave.append(np.linalg.lstsq(Xn[keep], y[keep], rcond=None)[0][:n_out] / size[:n_out])
    leave, k = np.asarray(leave), len(blocks)
    return full, np.sqrt((k - 1) / k * np.sum((leave - leave.mean(axis=0)) ** 2, axis=0))


def stiffness_seen(fit: ServoFit) -> np.ndarray:
    """Which joints' K_v and K_i the hold measured, (7,) bool: a load span of :data:`MIN_LOAD_NM` at least,
    positive gains and K_i's standard error within :data:`MAX_RELATIVE_STD` of it (all False: not measured)."""
    if fit.ki is None:
        return np.zeros(N_JOINTS, bool)
    ki, kv = np.asarray(fit.ki, float), np.asarray(fit.kv, float)
    return ((np.asarray(fit.load_nm, float) >= MIN_LOAD_NM) & (ki > 0) & (kv > 0)
            & (np.asarray(fit.ki_std, float) <= MAX_RELATIVE_STD * ki))


def servo_gains(fit: ServoFit, Kv, Ki) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(Kv [N m s/rad], Ki [N m/rad], source)``, each (7,), of the twin's servo: the measured gains where
    :func:`stiffness_seen`; a joint the hold did not load takes the median of the measured ones of its actuator
    size (:data:`ACTUATORS`: the Gen3's servos are tuned per actuator size, an assumption the report names);
    else the given ones (the plant's). ``source`` says which: ``"measured"``, ``"actuator"`` or ``"plant"``."""
    seen = stiffness_seen(fit)
    kv = np.broadcast_to(np.asarray(Kv, float), (N_JOINTS,)).copy()
    ki = np.broadcast_to(np.asarray(Ki, float), (N_JOINTS,)).copy()
    source = np.full(N_JOINTS, "plant", dtype=object)
    for group in ACTUATORS:
        g = np.asarray(group)
        measured = g[seen[g]]
        if measured.size:
            rest = g[~seen[g]]
            kv[rest], ki[rest] = np.median(fit.kv[measured]), np.median(fit.ki[measured])
            source[rest] = "actuator"
            kv[measured], ki[measured] = fit.kv[measured], fit.ki[measured]
            source[measured] = "measured"
    return kv, ki, source


def servo_kwargs(fit: ServoFit, Kv, Ki) -> dict:
    """The keyword arguments of :func:`gen3jax.sim.servo.servo_params` that run the fitted servo: its lag (the
    median over the joints: the plant's lag is one time constant) and the gains ``Kv`` [N m s/rad], ``Ki``
    [N m/rad] of :func:`servo_gains` (7,), the given ``Kv``, ``Ki`` (the plant's) where nothing was measured."""
    kv, ki, _ = servo_gains(fit, Kv, Ki)
    return {"tau_lag": float(np.median(np.asarray(fit.lag_s, float))), "Kv": kv, "Ki": ki}


def servo_deflection(tau_ext, Ki) -> np.ndarray:
    """How far a still servo holds each joint beyond its reference under a steady external torque ``tau_ext``
    [N m] (..., 7) along the joint axes: ``tau_ext / Ki`` [rad] (Ki [N m/rad], (7,)); what it gives back when
    the load goes (a law that moves its reference by it at a let-go releases the arm without a spring-back)."""
    return np.asarray(tau_ext, float) / np.asarray(Ki, float)


def release_motion(tau_ext, Kv, Ki, inertia, t) -> np.ndarray:
    """The joint motion ``q(t) - q(0)`` [rad] (T, 7) after a steady external torque ``tau_ext`` [N m] (7,) goes
    at t = 0, at the times ``t`` [s] (T,), the servo holding zero speed: the deflection ``d = q - q_ref`` obeys
    ``I d'' + Kv d' + Ki d = 0`` from ``d = tau_ext / Ki`` at rest (``I`` [kg m^2] (7,), the joint's link and
    rotor inertia), so the joint moves back toward its reference, opposite to the torque, by ``tau_ext / Ki``
    in all."""
    t = np.asarray(t, float)[:, None]
    I, kv, ki = (np.broadcast_to(np.asarray(x, float), (N_JOINTS,)) for x in (inertia, Kv, Ki))
    d0 = servo_deflection(tau_ext, ki)
    root = np.sqrt(kv.astype(complex) ** 2 - 4.0 * I * ki)
    r1, r2 = (-kv + root) / (2.0 * I), (-kv - root) / (2.0 * I)
    r2 = np.where(np.abs(r1 - r2) < 1e-9 * np.abs(r1), r1 * (1.0 + 1e-6), r2)  # critical damping: the limit
    d = d0 * np.real((r2 * np.exp(r1 * t) - r1 * np.exp(r2 * t)) / (r2 - r1))  # d(0) = d0, d'(0) = 0
    return d - d0


def feedback_latency(fit: ServoFit, baseline_delay_s: float = TRANSPORT_S) -> int:
    """The simulated feedback latency [1 ms periods] (:class:`gen3jax.sim.faults.FaultConfig` ``latency``) that
    gives the twin the fitted dead time (the median over the joints), its own ``baseline_delay_s`` [s] taken off."""
    return max(0, int(round((float(np.median(fit.delay_s)) - baseline_delay_s) / FINE_DT)))
