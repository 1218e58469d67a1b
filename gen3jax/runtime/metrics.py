r"""Figures of merit of a drag run, each a plain function of logged arrays (NumPy, no JAX).

============================  =========================================================================
``effort_Ns``                 :math:`\int \lVert F_{hand} \rVert\, dt` (trapezoid) [N s]: how hard the person works
``peak_force_N``              :math:`\max_t \lVert F_{hand} \rVert` [N]
``tracking_rms_m``            RMS of :math:`\lVert p_T - p_H \rVert` over the samples where the hand grips [m]
``drift_m``                   largest tool motion while nobody touches it [m] (see :func:`drift_m`)
``stop_time_s``               time from the last release until the tool stays below 5 mm/s [s]
``oscillation_index``         share of the signal's power in 2-10 Hz (see :func:`oscillation_index`) [1]
``limit_violations``          samples with a speed, position or torque beyond the model's limits [count]
``cycle_median_us``, ``_p99``  median and 99th percentile of the control compute per cycle [us]
``overruns``                  cycles that missed their deadline [count] (see :func:`overruns`)
============================  =========================================================================

Shapes: ``t`` (n,) [s]; positions and forces (n, 3); joint arrays (n, 7). NaN marks values a
backend cannot know (the hand force on a real arm): the hand metrics are then NaN as well.
"""

from __future__ import annotations

import math

import numpy as np

OSCILLATION_BAND_HZ = (2.0, 10.0)
"""Band of :func:`oscillation_index`: above the 0.2-1 Hz of deliberate hand motion, below the servo."""
STOP_SPEED_M_S = 0.005
"""Tool speed under which the arm counts as stopped [m/s] (:func:`stop_time_s`)."""
SETTLE_S = 0.5
"""Time after a release that :func:`drift_m` leaves out (the arm coasting to rest) [s]."""


def _norm_rows(x) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    return np.abs(x) if x.ndim == 1 else np.linalg.norm(x, axis=-1)


def effort_Ns(t, force) -> float:
    """:math:`\\int \\lVert F \\rVert dt` by the trapezoid rule [N s]; ``force`` (n, 3) or (n,) [N]."""
    t = np.asarray(t, dtype=float)
    f = _norm_rows(force)
    if len(t) < 2:
        return 0.0
    return float(np.sum(0.5 * (f[1:] + f[:-1]) * np.diff(t)))


def peak_force_N(force) -> float:
    """Largest force magnitude [N] (NaN when every sample is NaN)."""
    f = _norm_rows(force)
    return float(np.max(f)) if len(f) and not np.all(np.isnan(f)) else math.nan


def tracking_rms_m(W_p_T, W_p_H, attached) -> float:
    """RMS distance between the tool and the hand point over the samples where the hand grips [m].

    NaN when the hand never grips (nothing to follow).
    """
    grip = np.asarray(attached, dtype=float) > 0.5
    if not grip.any():
        return math.nan
    d = np.linalg.norm(np.asarray(W_p_T, float)[grip] - np.asarray(W_p_H, float)[grip], axis=-1)
    return float(np.sqrt(np.mean(d * d)))


def _untouched_segments(attached) -> list[tuple[int, int]]:
    free = ~(np.asarray(attached, dtype=float) > 0.5)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], free.astype(int), [0]])))
    return list(zip(edges[::2], edges[1::2], strict=True))  # [start, end) of each untouched run


def drift_m(t, W_p_T, attached, settle_s: float = SETTLE_S) -> float:
    """Largest tool motion while nobody touches the arm [m].

    For each stretch of samples without grip the reference is the tool position at the start of
    the stretch if it starts the run (the arm starts at rest), else at ``settle_s`` after the
    release (the motion the hand gave it is left to die out first); the drift is the largest
    distance from that reference later in the stretch, the maximum over stretches (0 if none).
    """
    t = np.asarray(t, dtype=float)
    p = np.asarray(W_p_T, dtype=float)
    worst = 0.0
    for start, end in _untouched_segments(attached):
        ref = start if start == 0 else int(np.searchsorted(t, t[start] + settle_s))
        if ref >= end:
            continue
        d = np.linalg.norm(p[ref:end] - p[ref], axis=-1)
        worst = max(worst, float(np.nanmax(d)))
    return worst


def stop_time_s(t, W_p_T, attached, speed_tol: float = STOP_SPEED_M_S) -> float:
    """Time from the last release until the tool speed stays below ``speed_tol`` [s].

    NaN if the hand never lets go (or never grips), or the tool has not stopped by the end.
    The speed is the finite-difference derivative of the tool position.
    """
    t = np.asarray(t, dtype=float)
    grip = np.asarray(attached, dtype=float) > 0.5
    if len(t) < 3 or not grip.any() or grip[-1]:
        return math.nan
    release = int(np.flatnonzero(grip)[-1]) + 1
    speed = np.linalg.norm(np.gradient(np.asarray(W_p_T, float), t, axis=0), axis=-1)
    moving = np.flatnonzero(speed[release:] >= speed_tol)
    if len(moving) == 0:
        return 0.0
    last = release + int(moving[-1]) + 1
    if last >= len(t):
        return math.nan
    return float(t[last] - t[release])


def oscillation_index(x, fs: float, band=OSCILLATION_BAND_HZ, segment_s: float = 2.0) -> float:
    r"""Share of a signal's power in ``band`` (default 2-10 Hz), in [0, 1].

    .. math::

       \mathrm{OI} = \frac{\sum_{f_k \in [f_1, f_2]} P(f_k)}{\sum_{f_k > 0} P(f_k)}

    with :math:`P` Welch's estimate (Hann windows of ``segment_s`` seconds, half overlapping,
    summed over channels) of the linearly detrended signal. A sine in the band gives ~1, slow
    deliberate motion (a push, a ramp) ~0. A signal with (numerically) nothing left after the
    detrend has no oscillation: 0.

    Args:
      x: samples, shape (n,) or (n, channels).
      fs: sample rate [Hz].
      band: (low, high) [Hz].
      segment_s: Welch segment length [s] (frequency resolution 1/segment_s).
    """
    x = np.asarray(x, dtype=float)
    if x.ndim == 1:
        x = x[:, None]
    x = x[:, np.all(np.isfinite(x), axis=0)]
    n = x.shape[0]
    if n < 4 or x.shape[1] == 0:
        return 0.0
    tt = np.arange(n, dtype=float)
    A = np.stack([tt - tt.mean(), np.ones(n)], axis=1)
    resid = x - A @ np.linalg.lstsq(A, x, rcond=None)[0]
    scale = np.mean(x * x) + 1e-300
    if np.mean(resid * resid) <= 1e-20 * scale:  # only round-off left: a line
        return 0.0
    nseg = int(min(n, max(8, round(segment_s * fs))))
    hop = max(1, nseg // 2)
    window = np.hanning(nseg)
    power = np.zeros(nseg // 2 + 1)
    for s in range(0, n - nseg + 1, hop):
        seg = resid[s : s + nseg]
        seg = seg - seg.mean(axis=0)
        power += np.sum(np.abs(np.fft.rfft(seg * window[:, None], axis=0)) ** 2, axis=1)
    freqs = np.fft.rfftfreq(nseg, d=1.0 / fs)
    total = power[1:].sum()
    if total <= 0.0:
        return 0.0
    inband = (freqs >= band[0]) & (freqs <= band[1])
    return float(power[inband].sum() / total)


def limit_counts(q, qd, tau, q_lower, q_upper, qd_max, tau_max) -> dict:
    """Samples (rows) beyond each kind of limit: ``{"speed": .., "position": .., "torque": ..}``.

    Strict comparisons against the model's limits, no tolerance: the servo clips torque and speed
    to the limits, so only a sample that is really beyond one (or noise on a saturated torque)
    counts. NaN rows count as nothing.
    """
    q, qd, tau = (np.asarray(a, dtype=float) for a in (q, qd, tau))
    with np.errstate(invalid="ignore"):
        speed = np.any(np.abs(qd) > np.asarray(qd_max), axis=-1)
        position = np.any((q < np.asarray(q_lower)) | (q > np.asarray(q_upper)), axis=-1)
        torque = np.any(np.abs(tau) > np.asarray(tau_max), axis=-1)
    return {"speed": int(speed.sum()), "position": int(position.sum()), "torque": int(torque.sum()),
            "any": int((speed | position | torque).sum())}


def limit_violations(q, qd, tau, q_lower, q_upper, qd_max, tau_max) -> int:
    """Samples with |qd| > qd_max, q outside [q_lower, q_upper] or |tau| > tau_max on any joint."""
    return limit_counts(q, qd, tau, q_lower, q_upper, qd_max, tau_max)["any"]


def cycle_median_us(cycle_us) -> float:
    """Median control compute per cycle [us]."""
    c = np.asarray(cycle_us, dtype=float)
    c = c[np.isfinite(c)]
    return float(np.median(c)) if len(c) else math.nan


def cycle_p99_us(cycle_us) -> float:
    """99th percentile of the control compute per cycle [us]."""
    c = np.asarray(cycle_us, dtype=float)
    c = c[np.isfinite(c)]
    return float(np.percentile(c, 99)) if len(c) else math.nan


def overruns(cycle_us, busy_us, late_us, period_us: float, realtime: bool) -> int:
    """Cycles that missed their deadline.

    Paced (``realtime``): the cycle's work ended after the next cycle's start,
    ``late_us + busy_us > period_us``. Not paced (simulated time, as fast as possible): the control
    compute alone did not fit one period, ``cycle_us > period_us`` (what would have overrun on the arm).
    """
    if realtime:
        spent = np.asarray(late_us, dtype=float) + np.asarray(busy_us, dtype=float)
    else:
        spent = np.asarray(cycle_us, dtype=float)
    return int(np.sum(spent > period_us))


def summarize(log, model) -> dict:
    """Every metric of the module docstring for a :class:`gen3jax.runtime.log.RunLog`, as a dict.

    Also ``stop_time_s``, ``cycle_max_us``, ``overrun_pct``, ``n_cycles``, per-kind limit counts
    (``speed_violations``, ``position_violations``, ``torque_violations``), ``oscillation_signal``
    (``"hand_force"`` when the hand ever pushed, else ``"qd"``) and ``oscillation_index_qd``.
    NaN values (unknowable on this backend) are returned as NaN; JSON writers turn them into null.
    """
    a = log.arrays
    t = a["t"]
    n = len(t)
    fs = 1.0 / float(np.median(np.diff(t))) if n > 1 else 1.0
    force = a["hand_force"]
    attached = np.nan_to_num(a["hand_attached"], nan=0.0)
    pushed = np.isfinite(force).all() and np.any(np.abs(force) > 0.0)
    limits = [np.asarray(x, dtype=float) for x in (model.q_lower, model.q_upper, model.qd_max, model.tau_max)]
    counts = limit_counts(a["q"], a["qd"], a["tau"], *limits)
    period_us = float(log.meta.get("period_s", 1e-3)) * 1e6
    realtime = bool(log.meta.get("realtime", False))
    n_over = overruns(a["cycle_us"], a["busy_us"], a["late_us"], period_us, realtime)
    osc_qd = oscillation_index(a["qd"], fs)
    finite_cycles = a["cycle_us"][np.isfinite(a["cycle_us"])]
    return {
        "effort_Ns": effort_Ns(t, force),
        "peak_force_N": peak_force_N(force),
        "tracking_rms_m": tracking_rms_m(a["tool_position"], a["hand_position"], attached),
        "drift_m": drift_m(t, a["tool_position"], attached),
        "stop_time_s": stop_time_s(t, a["tool_position"], attached),
        "oscillation_index": oscillation_index(force, fs) if pushed else osc_qd,
        "oscillation_signal": "hand_force" if pushed else "qd",
        "oscillation_index_qd": osc_qd,
        "limit_violations": counts["any"],
        "speed_violations": counts["speed"],
        "position_violations": counts["position"],
        "torque_violations": counts["torque"],
        "cycle_median_us": cycle_median_us(a["cycle_us"]),
        "cycle_p99_us": cycle_p99_us(a["cycle_us"]),
        "cycle_max_us": float(finite_cycles.max()) if len(finite_cycles) else math.nan,
        "overruns": n_over,
        "overrun_pct": 100.0 * n_over / n if n else 0.0,
        "n_cycles": n,
    }
