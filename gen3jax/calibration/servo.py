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
integral stiffness under load) leave the speed response unchanged; they need a load (a torque at
rest), which :func:`servo_kwargs` leaves at the plant's values.

:func:`servo_kwargs` maps the fit onto :func:`gen3jax.sim.servo.servo_params` (the lag) and
:func:`feedback_latency` the dead time onto the simulated feedback's latency, so that the SimArm and the
MJX plant run the measured servo.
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


def servo_kwargs(fit: ServoFit) -> dict:
    """The keyword arguments of :func:`gen3jax.sim.servo.servo_params` that run the fitted servo: its lag (the
    median over the joints: the plant's lag is one time constant); the gains stay the caller's (module docstring)."""
    return {"tau_lag": float(np.median(np.asarray(fit.lag_s, float)))}


def feedback_latency(fit: ServoFit, baseline_delay_s: float = TRANSPORT_S) -> int:
    """The simulated feedback latency [1 ms periods] (:class:`gen3jax.sim.faults.FaultConfig` ``latency``) that
    gives the twin the fitted dead time (the median over the joints), its own ``baseline_delay_s`` [s] taken off."""
    return max(0, int(round((float(np.median(fit.delay_s)) - baseline_delay_s) / FINE_DT)))
