r"""Every figure a command prints of a run log or a feel trace, one name per figure (NumPy).

**Run logs** (:class:`gen3jax.runtime.log.RunLog`, one row per control cycle; NumPy, JAX only for
the planned path of :func:`track_metrics`):
``gen3jax demo`` and ``drag`` print :func:`summarize`, ``track`` :func:`track_metrics`, ``replay``
:func:`replay_metrics` and a part of :func:`track_metrics`. Shapes: ``t`` (n,) [s]; positions and
forces (n, 3); joint arrays (n, 7). NaN marks values a backend cannot know (the hand force on a real
arm): the hand figures are then NaN as well (``null`` in JSON).

==========================  ========================================================================  =================
name (function or key)      what [unit]                                                               printed by
==========================  ========================================================================  =================
:func:`effort_Ns`           :math:`\int \lVert F_{hand} \rVert\, dt` (trapezoid) [N s]                demo, drag
:func:`peak_force_N`        :math:`\max_t \lVert F_{hand} \rVert` [N]                                 demo, drag, track
:func:`tracking_rms_m`      RMS tool-hand distance over the samples where the hand grips [m]          demo, drag
:func:`drift_m`             largest tool motion while nobody touches it [m]                           demo, drag
:func:`stop_time_s`         last release until the tool stays below 5 mm/s [s]                        demo, drag
:func:`oscillation_index`   share of the power in 2-10 Hz [1] (``oscillation_index``,                 demo, drag
                            ``oscillation_index_qd``; ``oscillation_signal`` says of what)
:func:`limit_violations`    samples beyond a speed, position or torque limit [count]                  demo, drag,
                            (:func:`limit_counts`: ``speed_``, ``position_``, ``torque_violations``)  track, replay
:func:`cycle_median_us`,    median and 99th percentile of the control compute per cycle [us]          demo, drag, track
:func:`cycle_p99_us`        (``cycle_max_us``: the largest)
:func:`overruns`            cycles that missed their deadline [count] (``overrun_pct`` [%])           demo, drag, track
``n_cycles``                rows of the log [count] (:func:`summarize`)                               demo, drag
``detect_latency_ms``       push onset to its first contact detection, worst push [ms]                track, replay
                            (``detect_latencies_ms``: every push's)
``false_positives``         contacts detected while the hand force is below 1 N [count]               track
``max_deviation_m``         largest tool distance from the planned path [m]                           track
``return_time_s``           end of the hold to tracking again, worst contact [s]                      track, replay
                            (``return_times_s``: every contact's)
``track_rms_rad``           RMS joint offset from the trajectory while tracking [rad]                 track, replay
``detections``              contacts detected [count]                                                 track, replay
``missed_pushes``           pushes with no detection [count]                                          track
``signal_peak``             largest detection signal per joint while tracking untouched, (7,)         track
                            (the signal's unit; None if never)
``finished``                the trajectory ran to its end [bool]                                      track, replay
:func:`replay_rms_rad`      RMS joint offset from the recording during the replay [rad]               replay
``approach_s``,             the approach move; the recording at the replay speed [s]                  replay
``replay_s``                (:func:`replay_metrics`)
==========================  ========================================================================  =================

(``detect_latency_ms`` to ``finished``: keys of :func:`track_metrics`; ``replay`` prints a part of them.)

The figures of rollout records (``gen3jax recover``, ``gen3jax tune``) and the smooth loss terms
tuning differentiates are in :mod:`gen3jax.tuning.figures` and :mod:`gen3jax.tuning.terms`.
"""

from __future__ import annotations

import math

import jax
import numpy as np

from gen3jax.model.types import Model

OSCILLATION_BAND_HZ = (2.0, 10.0)
"""Band of :func:`oscillation_index`: above the 0.2-1 Hz of deliberate hand motion, below the servo."""
STOP_SPEED_M_S = 0.005
"""Tool speed under which the arm counts as stopped [m/s] (:func:`stop_time_s`)."""
SETTLE_S = 0.5
"""Time after a release that :func:`drift_m` leaves out (the arm coasting to rest) [s]."""
F_ONSET_N = 1.0
"""Hand force from which a push counts as started (:func:`track_metrics`) [N]."""


# ------------------------------------------------------------------------------------------ run logs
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


def runs_of(flag) -> list[tuple[int, int]]:
    """[start, end) index pairs of the runs where ``flag`` (n,) is true."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], np.asarray(flag, int), [0]])))
    return list(zip(edges[::2], edges[1::2], strict=True))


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
    for start, end in runs_of(~(np.asarray(attached, dtype=float) > 0.5)):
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
    """Samples (rows) beyond each kind of limit: ``{"speed": .., "position": .., "torque": .., "any": ..}``.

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
    """Samples with |qd| > qd_max, q outside [q_lower, q_upper] or |tau| > tau_max on any joint [count]."""
    return limit_counts(q, qd, tau, q_lower, q_upper, qd_max, tau_max)["any"]


def _model_limits(model: Model) -> list[np.ndarray]:
    return [np.asarray(x, dtype=float) for x in (model.q_lower, model.q_upper, model.qd_max, model.tau_max)]


def cycle_median_us(cycle_us) -> float:
    """Median control compute per cycle [us] (NaN without a finite sample)."""
    c = np.asarray(cycle_us, dtype=float)
    c = c[np.isfinite(c)]
    return float(np.median(c)) if len(c) else math.nan


def cycle_p99_us(cycle_us) -> float:
    """99th percentile of the control compute per cycle [us] (NaN without a finite sample)."""
    c = np.asarray(cycle_us, dtype=float)
    c = c[np.isfinite(c)]
    return float(np.percentile(c, 99)) if len(c) else math.nan


def overruns(cycle_us, busy_us, late_us, period_us: float, realtime: bool) -> int:
    """Cycles that missed their deadline [count].

    Paced (``realtime``): the cycle's work ended after the next cycle's start,
    ``late_us + busy_us > period_us``. Not paced (simulated time, as fast as possible): the control
    compute alone did not fit one period, ``cycle_us > period_us`` (what would have overrun on the arm).
    """
    if realtime:
        spent = np.asarray(late_us, dtype=float) + np.asarray(busy_us, dtype=float)
    else:
        spent = np.asarray(cycle_us, dtype=float)
    return int(np.sum(spent > period_us))


def sample_rate_hz(t, period_s: float) -> float:
    """Sample rate of a log [Hz]: 1 / the median step of its time stamps ``t`` (n,) [s].

    ``1 / period_s`` where the stamps give none: fewer than two rows, or stamps that did not advance
    (a run stopped at its first cycles).
    """
    step = float(np.median(np.diff(np.asarray(t, dtype=float)))) if len(t) > 1 else math.nan
    return 1.0 / step if step > 0 else 1.0 / period_s


def summarize(log, model: Model) -> dict:
    """The figures of a drag run (the first table of the module docstring) for a :class:`RunLog`, as a dict.

    Keys: those of the table's demo/drag rows; ``oscillation_signal`` is ``"hand_force"`` when the
    hand ever pushed (``oscillation_index`` of the hand force), else ``"qd"`` (of the joint speeds,
    always ``oscillation_index_qd``). NaN values (unknowable on this backend) are returned as NaN;
    JSON writers turn them into null. A log of 0 or 1 rows, or of stamps that never advanced, gives
    figures too (NaN where there is nothing to measure).
    """
    a = log.arrays
    t = a["t"]
    n = len(t)
    period_s = float(log.meta.get("period_s", 1e-3))
    fs = sample_rate_hz(t, period_s)
    force = a["hand_force"]
    attached = np.nan_to_num(a["hand_attached"], nan=0.0)
    pushed = np.isfinite(force).all() and np.any(np.abs(force) > 0.0)
    counts = limit_counts(a["q"], a["qd"], a["tau"], *_model_limits(model))
    realtime = bool(log.meta.get("realtime", False))
    n_over = overruns(a["cycle_us"], a["busy_us"], a["late_us"], period_s * 1e6, realtime)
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


def track_metrics(model: Model, params, log) -> dict:
    """The ``track`` figures (module docstring) of a run log with its trace (mode, traj_s, signal).

    Also ``detect_latencies_ms`` and ``return_times_s`` (per push and per contact), ``peak_force_N``
    and ``signal_peak`` (the largest detection signal per joint while tracking untouched; None if never).
    """
    from gen3jax import kinematics
    from gen3jax.control import interrupt, trajectory

    a = log.arrays
    t, mode = a["t"] - a["t"][0], a["mode"]
    contact = (mode == interrupt.YIELD) | (mode == interrupt.HOLD)
    F = np.linalg.norm(a["hand_force"], axis=1)
    started = np.flatnonzero(mode == interrupt.TRACK)
    first = int(started[0]) if len(started) else len(t)
    contacts = runs_of(contact)
    rises = np.array([start for start, _ in contacts], dtype=int)
    false_pos = int(np.sum(F[rises] < F_ONSET_N)) if len(rises) else 0  # NaN force (real arm): not counted
    latencies, missed = [], 0
    for f0, f1 in runs_of(F >= F_ONSET_N):  # each push: its first contact while the hand presses
        hit = rises[(rises >= f0) & (rises < f1)]
        if len(hit):
            latencies.append(1e3 * (t[hit[0]] - t[f0]))
        else:
            missed += 1
    returns = []
    for start, end in contacts:
        hold = np.flatnonzero(mode[start:end] != interrupt.HOLD)
        hold_start = start + (int(hold[-1]) + 1 if len(hold) else 0)
        back = np.flatnonzero(mode[end:] == interrupt.TRACK)
        returns.append(float(t[end + back[0]] - t[hold_start]) if len(back) else math.nan)
    fk = jax.jit(jax.vmap(lambda s: kinematics.tool_pose(model, trajectory.evaluate(params.traj, s)[0])[1]))
    valid = np.isfinite(a["traj_s"])
    ref = np.full((len(t), 3), np.nan)
    ref[valid] = np.asarray(fk(a["traj_s"][valid]))
    dev = np.linalg.norm(a["tool_position"] - ref, axis=1)[first:]
    q_ref = np.asarray(jax.vmap(lambda s: trajectory.evaluate(params.traj, s)[0])(np.nan_to_num(a["traj_s"])))
    err = np.asarray(trajectory.joint_offset(model, q_ref, a["q"]))
    free = (mode == interrupt.TRACK) & valid
    free[:first] = False
    # Tracking untouched, after the observer's first 50 ms: where the detection signal is noise and model
    # error alone, what the entry levels must stay above on this arm.
    quiet = free & ~(F >= F_ONSET_N)
    quiet[:50] = False
    return {
        "detect_latency_ms": max(latencies) if latencies else math.nan,
        "false_positives": false_pos,
        "max_deviation_m": float(np.nanmax(dev)) if len(dev) else math.nan,
        "return_time_s": max(returns) if returns else math.nan,
        "limit_violations": limit_violations(a["q"], a["qd"], a["tau"], *_model_limits(model)),
        "detections": len(contacts),
        "missed_pushes": missed,
        "detect_latencies_ms": latencies,
        "return_times_s": returns,
        "track_rms_rad": float(np.sqrt(np.mean(err[free] ** 2))) if free.any() else math.nan,
        "peak_force_N": peak_force_N(a["hand_force"]),
        "signal_peak": np.nanmax(np.abs(a["signal"][quiet]), axis=0).tolist() if quiet.any() else None,
        "finished": bool(mode[-1] == interrupt.TRACK and a["traj_s"][-1] >= float(params.traj.t[-1])),
    }


def replay_rms_rad(model: Model, log, arrays, meta, speed_used: float) -> float:
    """RMS [rad] of measured q against the recording, over the replay (TRACK samples within the motion).

    ``arrays``, ``meta``: the teach file's (:func:`gen3jax.control.teach.load_teach`). Replay time s
    maps to file time s * speed_used and to recording time s * speed_used / time_scale.
    """
    from gen3jax.control import interrupt, trajectory
    from gen3jax.control.teach import unwrap_continuous

    a = log.arrays
    s = a["traj_s"]
    t_end = float(arrays["t"][-1]) / speed_used
    on = (a["mode"] == interrupt.TRACK) & np.isfinite(s) & (s <= t_end)
    t_rec = s[on] * speed_used / float(meta["time_scale"])
    rec_q = unwrap_continuous(model, arrays["rec_q"])
    q_rec = np.stack([np.interp(t_rec, arrays["rec_t"], rec_q[:, j]) for j in range(rec_q.shape[1])], axis=1)
    err = np.asarray(trajectory.joint_offset(model, q_rec, a["q"][on]))
    return float(np.sqrt(np.mean(err**2))) if err.size else math.nan


def replay_metrics(model: Model, log, arrays, meta, speed_used: float) -> dict:
    """The ``replay`` figures of its own: ``replay_rms_rad`` (:func:`replay_rms_rad`), ``approach_s``
    (first sample to the first TRACK sample [s]; NaN if it never tracks) and ``replay_s`` (the
    file's motion at ``speed_used`` [s]). The rest of what ``replay`` prints is :func:`track_metrics`'s.
    """
    from gen3jax.control import interrupt

    a = log.arrays
    tracking = np.flatnonzero(a["mode"] == interrupt.TRACK)
    return {
        "replay_rms_rad": replay_rms_rad(model, log, arrays, meta, speed_used),
        "approach_s": float(a["t"][tracking[0]] - a["t"][0]) if len(tracking) else math.nan,
        "replay_s": float(arrays["t"][-1]) / speed_used,
    }


# ------------------------------------------------------------------------------ hand-guiding feel
# The figures of ``gen3jax bench feel`` (:mod:`gen3jax.bench.feel`), of 1 kHz ground truth (a
# SimArm trace) or of a run log; NumPy.
#
# ========================  ==========================================================================
# name                      what [unit]
# ========================  ==========================================================================
# :func:`feel_band_hz`      the oscillation band of a control rate: 0.5 Hz to min(20 Hz, rate / 4) [Hz]
# :func:`band_rms_N`        RMS of a force's part inside a band (detrended, FFT) [N]
# :func:`oscillation_growth` band RMS of the second half of a window over the first's [1]
# :func:`force_ripple_N`    largest departure of the force from its straight-line trend [N]
# :func:`mean_force_N`      mean force magnitude [N]
# :func:`release_motion_m`  largest tool distance from its position at the release instant [m]
# :func:`time_to_stop_s`    release to the last sample faster than 5 mm/s [s]
# :func:`anisotropy`        max / min peak force over directions [1]
# ========================  ==========================================================================

FEEL_BAND_MAX_HZ = 20.0
"""Upper edge of :func:`feel_band_hz` at fast control rates [Hz]."""
GROWTH_FLOOR_N = 0.25
"""Band RMS under which the first half of a window counts as quiet in :func:`oscillation_growth` [N]
(sensor noise alone gives ~0.1 N on the simulated arm)."""


def feel_band_hz(rate_hz: float) -> tuple[float, float]:
    """The oscillation band of a control rate [Hz]: 0.5 Hz (above deliberate motion's slowest) to
    min(20 Hz, rate / 4) (a loop at rate f cannot ring faster than f / 2; a quarter leaves its margin)."""
    return 0.5, min(FEEL_BAND_MAX_HZ, rate_hz / 4.0)


def band_rms_N(x, fs: float, band) -> float:
    """RMS of the part of ``x`` (n,) or (n, c) with frequencies in ``band`` [Hz], summed over the
    channels: of the linearly detrended signal, by the FFT (Parseval). ``fs`` [Hz]; 0 for n < 4."""
    x = np.asarray(x, dtype=float)
    if x.ndim == 1:
        x = x[:, None]
    n = x.shape[0]
    if n < 4:
        return 0.0
    tt = np.arange(n) - (n - 1) / 2
    x = x - x.mean(axis=0)
    x = x - np.outer(tt, (tt @ x) / (tt @ tt))
    spec = np.fft.rfft(x, axis=0)
    f = np.fft.rfftfreq(n, 1.0 / fs)
    keep = (f >= band[0]) & (f <= band[1])
    return float(np.sqrt(2.0 * np.sum(np.abs(spec[keep]) ** 2) / n**2))


def oscillation_growth(force, fs: float, band, floor: float = GROWTH_FLOOR_N) -> float:
    """Band RMS (:func:`band_rms_N`) of the second half of ``force`` (n, 3) over that of its first half,
    the first floored at ``floor`` [N] [1]: above 1 an oscillation grows, about 1 or less it does not."""
    f = np.asarray(force, dtype=float)
    half = len(f) // 2
    if half < 4:
        return math.nan
    return band_rms_N(f[half:], fs, band) / max(band_rms_N(f[:half], fs, band), floor)


def force_ripple_N(force) -> float:
    """Largest departure of the force (n, 3) [N] from its straight-line trend: the ripple amplitude [N]
    (a trend, the slow creep of a hand that settles, is no ripple). NaN for n < 3."""
    f = np.asarray(force, dtype=float)
    n = len(f)
    if n < 3:
        return math.nan
    A = np.stack([np.arange(n) - (n - 1) / 2, np.ones(n)], axis=1)
    resid = f - A @ np.linalg.lstsq(A, f, rcond=None)[0]
    return float(np.max(np.linalg.norm(resid, axis=-1)))


def mean_force_N(force) -> float:
    """Mean force magnitude [N] of ``force`` (n, 3) (NaN when empty)."""
    f = _norm_rows(force)
    return float(np.mean(f)) if len(f) else math.nan


def release_motion_m(W_p_T, k_release: int, n: int) -> float:
    """Largest distance of the tool (rows of ``W_p_T``, (N, 3) [m]) from its position at row
    ``k_release`` (the release instant) over the n rows from there [m] (NaN when none)."""
    p = np.asarray(W_p_T, dtype=float)[k_release:k_release + n]
    return float(np.max(np.linalg.norm(p - p[0], axis=-1))) if len(p) else math.nan


def time_to_stop_s(W_p_T, dt: float, k_release: int, speed: float = STOP_SPEED_M_S) -> float:
    """From row ``k_release`` of ``W_p_T`` (N, 3) [m], rows ``dt`` [s] apart, to the end of the last
    step faster than ``speed`` [m/s] [s] (0: never faster after the release)."""
    v = np.linalg.norm(np.diff(np.asarray(W_p_T, float)[k_release:], axis=0), axis=-1) / dt
    fast = np.flatnonzero(v >= speed)
    return float((fast[-1] + 1) * dt) if len(fast) else 0.0


def anisotropy(peaks) -> float:
    """max / min of the peak forces of several directions [1] (NaN with fewer than two finite, or a 0)."""
    p = np.asarray([v for v in peaks if v is not None and math.isfinite(v)], dtype=float)
    return float(p.max() / p.min()) if len(p) >= 2 and p.min() > 0 else math.nan
