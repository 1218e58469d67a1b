r"""Interaction detection (a per-joint threshold test with N consecutive samples and hysteresis) and the checks of a
sensor that lies (:func:`sensor_check_step`: torque steps and spikes, encoder jumps, near-frozen torques, motion no
hand explains), each one pure step.

The detector watches a signal :math:`x \in \mathbb R^7` per sample: the momentum-observer residual
:math:`r` [N m] (:mod:`gen3jax.control.observer`, the default) or the report's trigger, the estimated
joint acceleration [rad/s^2] (:func:`acceleration_signal`),

.. math::

   x_k = \frac{\dot q_k - \dot q_{k-1}}{\Delta t} - \frac{\hat v_k - \hat v_{k-1}}{\Delta t}, \qquad
   \hat v_k = \hat v_{k-1} + (1 - e^{-\Delta t / T})\,(u_{k-1} - \hat v_{k-1}),

the measured acceleration less the one the arm was asked for: :math:`\hat v` is the speed command
:math:`u` through the speed servo's first-order lag :math:`T` (:func:`expected_speed`). Without that
term the arm's own motion trips the trigger: on the simulated arm, after a 20 N push at rest, the return
moves (up to 4.5 rad/s^2) re-triggered it 4 times in the next 2.5 s and no return was completed.

With an entry level :math:`\theta` and a lower exit level :math:`\theta_{off}` per joint,

.. math::

   o_k &= \exists j:\ |x_{k,j}| > \theta_j, \qquad u_k = \forall j:\ |x_{k,j}| < \theta_{off,j} \\
   n^{o}_k &= (n^{o}_{k-1} + 1)\,[o_k], \qquad n^{u}_k = (n^{u}_{k-1} + 1)\,[u_k] \\
   a_k &= \begin{cases} n^{u}_k < N_{release} & a_{k-1} \\ n^{o}_k \ge N_{detect} & \lnot a_{k-1} \end{cases}

so contact is declared after :math:`N_{detect}` samples in a row above the entry level on some joint,
and released after :math:`N_{release}` samples in a row (the hold time) with every joint below the exit
level. Between the two levels nothing changes (hysteresis). Since :math:`\theta_{off} < \theta`, a sample
can count towards only one of the two runs.

Why the residual: the acceleration trigger needs the arm to *move* under the push, which a stiff speed
servo prevents for a slow, quasi-static push, and differencing speeds amplifies noise; the residual
estimates the hand's torque itself, also during fast motion (``experiments/interrupting.py``
measures both).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from gen3jax.model.types import N_JOINTS, Model

SIGNALS = ("momentum", "acceleration")

# Default entry levels. Residual: above the observer's noise and model error (sensor noise 0.2 N m
# white, offset drift 0.1 N m, measured on the simulated arm at rest and in fast motion by
# tests/test_detect.py and experiments/interrupting.py) with margin, and about 5 N at the tool for a
# shoulder joint half a metre away. Acceleration: above the unexpected accelerations of the arm's own
# motion (the servo's lag and rate limit against its model) with margin.
RESIDUAL_ENTER = (2.5, 2.5, 2.0, 2.0, 0.8, 0.8, 0.6)  # N m
ACCEL_ENTER = (4.0,) * N_JOINTS  # rad/s^2


class DetectorParams(NamedTuple):
    """Detector levels and counts (a pytree; every field may be traced)."""

    enter: Any
    """Entry level theta per joint (N m for the residual, rad/s^2 for the acceleration), shape (7,)."""
    exit: Any
    """Exit level theta_off < theta per joint, same unit, shape (7,)."""
    n_detect: Any
    """Consecutive samples above ``enter`` on some joint that declare contact, int32 shape ()."""
    n_release: Any
    """Consecutive samples below ``exit`` on every joint that release it (the hold time), int32 shape ()."""


class DetectorState(NamedTuple):
    """Detector state (shapes ())."""

    n_over: Any
    """Current run of samples with some joint above its entry level (saturates at n_detect), int32."""
    n_under: Any
    """Current run of samples with every joint below its exit level (saturates at n_release), int32."""
    active: Any
    """Whether contact is declared, bool."""


def detector_params(
    model: Model,
    signal: str = "momentum",
    dt: float = 1e-3,
    *,
    enter=None,
    exit_ratio: float = 0.5,
    detect_s: float = 0.005,
    hold_s: float = 0.3,
) -> DetectorParams:
    """Validated :class:`DetectorParams` from levels and times.

    Args:
      model: the arm (dtype of the levels).
      signal: ``"momentum"`` (residual, N m) or ``"acceleration"`` (rad/s^2); picks the default levels.
      dt: sample period [s]; the counts are ``round(detect_s / dt)`` and ``round(hold_s / dt)``, at least 1.
      enter: entry levels, scalar or shape (7,) (default :data:`RESIDUAL_ENTER` / :data:`ACCEL_ENTER`).
      exit_ratio: exit level as a fraction of the entry level, in (0, 1).
      detect_s: how long a level must be exceeded [s]; hold_s: how long all must stay below exit [s].

    Raises:
      ValueError: naming the argument that is unknown, non-finite, of the wrong shape or out of range.
    """
    if signal not in SIGNALS:
        raise ValueError(f"signal: must be one of {SIGNALS}, got {signal!r}")
    if enter is None:
        enter = RESIDUAL_ENTER if signal == "momentum" else ACCEL_ENTER
    e = np.asarray(enter, dtype=float)
    e = np.full(N_JOINTS, float(e)) if e.ndim == 0 else e
    if e.shape != (N_JOINTS,) or not np.all(np.isfinite(e)) or np.any(e <= 0):
        raise ValueError(f"enter: must be positive finite levels, scalar or shape ({N_JOINTS},), got {enter!r}")
    if not 0.0 < exit_ratio < 1.0:
        raise ValueError(f"exit_ratio: must be in (0, 1) (hysteresis), got {exit_ratio!r}")
    for name, v in (("dt", dt), ("detect_s", detect_s), ("hold_s", hold_s)):
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"{name}: must be a positive time [s], got {v!r}")
    dtype = model.dtype
    return DetectorParams(
        enter=jnp.asarray(e, dtype),
        exit=jnp.asarray(exit_ratio * e, dtype),
        n_detect=jnp.asarray(max(1, round(detect_s / dt)), jnp.int32),
        n_release=jnp.asarray(max(1, round(hold_s / dt)), jnp.int32),
    )


def detector_init(active: bool = False) -> DetectorState:
    """A detector with empty runs (``active`` False: no contact)."""
    zero = jnp.asarray(0, jnp.int32)
    return DetectorState(n_over=zero, n_under=zero, active=jnp.asarray(active))


def detector_step(params: DetectorParams, state: DetectorState, x) -> DetectorState:
    """One sample of the detector (module docstring) on signal ``x``, shape (7,). Pure, jit-able."""
    ax = jnp.abs(x)
    over = jnp.any(ax > params.enter)
    under = jnp.all(ax < params.exit)
    # Runs saturate at the counts that matter (no overflow however long the arm stays idle).
    n_over = jnp.where(over, jnp.minimum(state.n_over + 1, params.n_detect), 0)
    n_under = jnp.where(under, jnp.minimum(state.n_under + 1, params.n_release), 0)
    active = jnp.where(state.active, n_under < params.n_release, n_over >= params.n_detect)
    return DetectorState(n_over=n_over.astype(jnp.int32), n_under=n_under.astype(jnp.int32), active=active)


def expected_speed(v_hat, command, lag, dt):
    """The speed the servo should reach after one period under ``command`` [rad/s]: a first-order lag ``lag`` [s]."""
    return v_hat + (-jnp.expm1(-dt / jnp.maximum(lag, 1e-9))) * (command - v_hat)


def acceleration_signal(qd, qd_prev, dt, v_hat=0.0, v_hat_prev=0.0):
    """The report's trigger: measured joint acceleration less the expected one [rad/s^2], shape (7,).

    Backward differences of the measured speeds ``qd``, ``qd_prev`` and of the expected speeds
    ``v_hat``, ``v_hat_prev`` (:func:`expected_speed`; 0: the plain measured acceleration).
    """
    return (qd - qd_prev) / dt - (v_hat - v_hat_prev) / dt


def detection_score(params: DetectorParams, x):
    """max_j |x_j| / theta_j, shape (): above 1 on a sample that counts towards detection."""
    return jnp.max(jnp.abs(x) / params.enter)



# --- sensor faults: the torque sensors and encoders checked against what a hand and the arm can do -----------------

FAULT_NONE = 0
FAULT_TOOL = 1
"""Zeroing at rest found the weight of a mass at the flange that the model does not carry (or not that mass)."""
FAULT_SIGN = 2
"""Zeroing at rest found torques that oppose gravity (a reversed torque sign)."""
FAULT_STEP = 3
"""A joint torque jumped in one sample, away from zero, and stayed (an offset step, a gain or sign change)."""
FAULT_SPIKES = 4
"""Too many single-sample torque outliers (spikes), each rejected, in the last second."""
FAULT_ENCODER = 5
"""A joint position jumped by more than its measured speed allows (an encoder offset or glitch)."""
FAULT_FROZEN = 6
"""A torque reading changes by far less than its own noise (near-frozen data: stuck by an ulp per sample)."""
FAULT_UNEXPLAINED = 7
"""The arm moves faster than commanded while the estimate shows no hand (something else moves it)."""
FAULT_NAMES = {FAULT_TOOL: "undeclared tool", FAULT_SIGN: "torque sign", FAULT_STEP: "torque step",
               FAULT_SPIKES: "torque spikes", FAULT_ENCODER: "encoder jump", FAULT_FROZEN: "frozen torque",
               FAULT_UNEXPLAINED: "unexplained motion"}
"""Fault code -> short name (:func:`gen3jax.runtime.checks.fault_reason` words the stop)."""


class SensorCheckParams(NamedTuple):
    """Levels of :func:`sensor_check_step` (static floats: a field of ``ControllerConfig``).

    The defaults: a torque outlier is ``jump_sigma`` standard deviations of the noise of a second difference
    (sqrt(6) sigma for white noise sigma), at least ``jump_floor``; 2.45 N m at the nominal 0.2 N m, so that a
    3 N m step is caught while Gaussian noise makes one false (harmless, one-sample) rejection per joint in
    about an hour at 1 kHz.
    """

    on: bool = True
    """Run the checks (False: the torque passes unchanged and no fault is ever raised)."""
    jump_sigma: float = 5.0
    """A second difference beyond this many of its noise's standard deviations is an outlier."""
    jump_floor: float = 0.5
    """Smallest outlier level [N m] (a sensor without noise)."""
    hand_rate: float = 10.0
    """Torque rate a hand may reach in a period from rest [N m/s], added (x dt) to the level of a still arm (1 N m
    at 10 Hz: a 3 N m step on a still arm is an outlier at every rate; a hand's grip that begins faster is held
    one sample, then accepted once it moves on)."""
    hand_jerk: float = 1000.0
    """Second derivative of a hand's torque the linear prediction may miss [N m/s^2], added (x dt^2) to its level
    (1 kHz: 0.001 N m; 40 Hz: 0.6; 10 Hz: 10: at slow rates a hand moves far in a period)."""
    noise_prior: float = 0.6
    """Noise of one reading assumed before it is measured [N m] (3x the nominal 0.2: no false outliers)."""
    noise_s: float = 1.0
    """Time constant of the running noise estimate [s]."""
    still_speed: float = 0.02
    """A joint speed and command below this is still [rad/s]."""
    still_s: float = 0.2
    """An arm still this long predicts its torque by the last value instead of a line [s]."""
    persist_s: float = 0.003
    """An outlier that lasts this long is a step, not a spike [s] ..."""
    persist_min: int = 2
    """... and this many samples after the first at least (at 40 Hz 75 ms: a hand's sharp onset at a slow rate
    rises over more than a period, and is then not flat)."""
    spike_rate: float = 0.01
    """Largest fraction of samples with a rejected spike, over ``spike_window_s``, before the arm stops."""
    spike_window_s: float = 1.0
    """Time constant of the spike rate [s]."""
    encoder_tol: float = 0.01
    """Largest position change beyond speed x period [rad] (plus one period at the larger speed: jitter)."""
    frozen_ratio: float = 0.01
    """A torque whose sample-to-sample change stays below this fraction of its zeroing noise is frozen."""
    frozen_s: float = 0.05
    """... for this long (5 samples at least) [s]."""
    motion_tol: float = 0.25
    """Speed beyond the servo's expected response that is unexplained [rad/s] (plus half the expected speed)."""
    motion_s: float = 0.2
    """... for this long (2 samples at least) [s], with the estimate below ``hand_nm`` on every joint."""
    hand_nm: float = 1.0
    """An estimate below this on every joint shows no hand [N m]."""
    servo_lag_s: float = 0.03
    """First-order lag of the arm's speed servo [s] (:func:`expected_speed`)."""


class SensorCheckState(NamedTuple):
    """State of :func:`sensor_check_step` (floats of the model dtype, shapes (7,) or ())."""

    a1: Any
    """Last accepted torque [N m], (7,)."""
    a2: Any
    """The one before [N m], (7,) (with ``a1``: the linear prediction of the next)."""
    held: Any
    """Samples in a row rejected per joint, (7,)."""
    flat: Any
    """1.0 while every sample of the current run of outliers stayed within half the level of its first, (7,)."""
    jump: Any
    """The torque's departure from its prediction at the first sample of the current run of outliers [N m], (7,)."""
    began_still: Any
    """1.0 where the current run of outliers began on a still arm (the last value predicts the next), (7,)."""
    noise2: Any
    """Running variance of one reading's noise, from second differences [N m^2], (7,)."""
    n_still: Any
    """Samples in a row with every joint and command below ``still_speed``, ()."""
    short2: Any
    """Running mean square of the sample-to-sample change over ``frozen_s`` / 4 [N m^2], (7,)."""
    n_frozen: Any
    """Samples in a row below the frozen level per joint, (7,)."""
    spikes: Any
    """Running fraction of samples with a rejected spike, ()."""
    q_prev: Any
    """Positions of the previous sample [rad], (7,)."""
    qd_prev: Any
    """Speeds of the previous sample [rad/s], (7,)."""
    tau_prev: Any
    """Raw torques of the previous sample [N m], (7,)."""
    v_hat: Any
    """Speed the servo should have reached [rad/s], (7,)."""
    n_motion: Any
    """Samples in a row of unexplained motion, ()."""


class SensorVerdict(NamedTuple):
    """One sample's findings: the torque to use and the first fault seen (code 0: none)."""

    tau: Any
    """The torque with outliers replaced by their prediction [N m], (7,)."""
    code: Any
    """A ``FAULT_*`` code, float ()."""
    joint: Any
    """Index of the joint it concerns (0-6), float ()."""
    value: Any
    """Its size: the jump [N m], the spike rate [1], the position error [rad] or the speed [rad/s], ()."""


def sensor_check_init(params: SensorCheckParams, q, qd, tau) -> SensorCheckState:
    """Checks at the first sample (``q``, ``qd``, ``tau``, shapes (7,)): history at it, noise at the prior."""
    zero = jnp.zeros_like(tau)
    return SensorCheckState(a1=tau, a2=tau, held=zero, flat=zero + 1.0, jump=zero, began_still=zero,
                            noise2=zero + params.noise_prior ** 2,
                            n_still=zero[0],
                            short2=zero + params.noise_prior ** 2, n_frozen=zero, spikes=zero[0], q_prev=q,
                            qd_prev=qd, tau_prev=tau, v_hat=qd, n_motion=zero[0])


def safe_sqrt(x):
    """sqrt(max(x, 1e-30)): a root whose gradient stays finite at 0 (a noise-free rollout differentiated by tuning)."""
    return jnp.sqrt(jnp.maximum(x, 1e-30))


def _first(bad, value, code):
    """(code, joint, value) of the first joint where ``bad`` (7,) is True; code 0 where none."""
    j = jnp.argmax(bad)
    return jnp.where(jnp.any(bad), float(code), 0.0), j.astype(value.dtype), value[j]


def sensor_check_step(params: SensorCheckParams, s: SensorCheckState, q, qd, tau, qd_cmd, est, noise, guiding,
                      dt, velocity_output: bool):
    r"""One sample of the sensor checks: ``(state, verdict)``. Pure, jit-able, no branches on traced values.

    Per joint, with :math:`\hat\tau_k = 2 a_1 - a_2` the linear prediction from the last two accepted torques
    (:math:`a_1`, the last one, once the arm has been still for ``still_s``: no ramp of its own motion to follow):

    - **outlier**: :math:`|\tau_k - \hat\tau_k| > \max(k \sqrt{6}\,\hat\sigma, \tau_{floor}) + \ddot\tau_h \Delta t^2`
      (``jump_sigma``, ``hand_jerk``; :math:`\sqrt 2` and :math:`\dot\tau_h \Delta t`, ``hand_rate``, while still;
      :math:`\hat\sigma^2` the running variance of the accepted second differences / 6 (first differences / 2
      while quiet), each clipped at 3 sigma; half that level once a
      run of outliers has begun). The sample is replaced by :math:`\hat\tau_k`. An outlier that ends within
      ``persist_s`` (and ``persist_min`` samples) was a spike if it was the only joint's run (counted: more than
      ``spike_rate`` of the samples stops the arm; runs on several joints at once, a hand's jerk through
      :math:`J^\top` at a slow rate, are rejected but not counted); one that lasts is a step: away from zero (the
      zeroed estimate ``est`` grows) and flat (every sample within the noise's level,
      :math:`\max(k \sqrt{6}\,\hat\sigma, \tau_{floor})` without the hand's allowance, of where it jumped)
      it is a fault; toward zero (a let-go) it is accepted; one that leaves where it jumped (a hand's ramp that
      began abruptly) is accepted at that sample; either way the
      history restarts at it, so no data is hidden for longer than the run. Below 64 Hz (where a hand's push
      changes by more than a quarter of the noise floor in a period, ``hand_jerk`` :math:`\Delta t^2`) only a run
      that began on a still arm is a fault. A hand's torque is smooth and never
      stays put within the sensor's noise while it pushes (its second difference is small at any rate, and it
      varies); a sensor's step jumps within one sample and then stays.
    - **gain**: a sample whose departure projected on the last accepted torque's direction :math:`u`,
      :math:`|e \cdot u|`, exceeds the same level for that one direction (the noise of
      :math:`\sum_j u_j^2 \hat\sigma_j^2`) starts a run on every joint whose share :math:`|e \cdot u\, u_j|` and
      own departure exceed half its level: a gain or sign change jumps along the torque itself, spread over the
      joints (at a pose of little gravity no joint alone shows it).
    - **encoder**: :math:`|\mathrm{wrap}(q_k - q_{k-1}) - \Delta t (\dot q_k + \dot q_{k-1})/2| >`
      ``encoder_tol`` :math:`+ \Delta t \max(|\dot q_k|, |\dot q_{k-1}|)`.
    - **frozen**: the mean square change over ``frozen_s``/4 below ``(frozen_ratio * noise)^2`` for ``frozen_s``
      (``noise`` [N m], (7,): measured by zeroing; below 1e-6 N m it is off: a sensor without noise cannot be told
      from a
      frozen one).
    - **unexplained motion** (``velocity_output``, static): :math:`|\dot q - \hat v| >` ``motion_tol`` + half
      :math:`|\hat v|` (:func:`expected_speed` of the last command ``qd_cmd``) for ``motion_s`` while
      :math:`|est| <` ``hand_nm`` on every joint.

    A repeated sample (q, qd and tau equal bit for bit to the last: a missed frame) changes nothing. Only while
    ``guiding`` (bool ()) are step, frozen and motion faults raised; outliers are rejected from the first sample.

    Args:
      s: the previous :class:`SensorCheckState`; q [rad], qd [rad/s], tau [N m]: the sample, shapes (7,).
      qd_cmd: the last command [rad/s] (7,); est: the last zeroed estimate [N m] (7,); guiding: bool ();
      dt: the period [s].
    """
    p = params
    dtype = tau.dtype
    repeated = jnp.all(q == s.q_prev) & jnp.all(qd == s.qd_prev) & jnp.all(tau == s.tau_prev)
    # torque outliers
    # a still arm (no motion, no command for still_s) needs no extrapolation: the last value (first differences,
    # less noise); a hand's ramp that begins there is told from a step by its not staying flat
    still = jnp.all(jnp.abs(qd) <= p.still_speed) & jnp.all(jnp.abs(qd_cmd) <= p.still_speed)
    n_still = jnp.where(still, jnp.minimum(s.n_still + 1.0, 1e7), 0.0)
    quiet = n_still >= max(1, round(p.still_s / dt))
    pred = jnp.where(quiet, s.a1, 2.0 * s.a1 - s.a2)
    e = tau - pred
    noise_level = jnp.maximum(p.jump_sigma * safe_sqrt(jnp.where(quiet, 2.0, 6.0) * s.noise2), p.jump_floor)
    level = noise_level + jnp.where(quiet, p.hand_rate * dt, p.hand_jerk * dt * dt)
    out = jnp.abs(e) > jnp.where(s.held > 0.0, 0.5 * level, level)  # a run of outliers ends below half the level
    # a gain change scales every torque at once: its jump lies along the torque itself (u), where the noise of
    # the projection is that of one joint while each joint sees only its share (a low-gravity pose)
    u = s.a1 / safe_sqrt(jnp.sum(s.a1 * s.a1))
    c_u = jnp.sum(e * u)
    noise_u = p.jump_sigma * safe_sqrt(jnp.where(quiet, 2.0, 6.0) * jnp.sum(u * u * s.noise2))
    level_u = jnp.maximum(noise_u, p.jump_floor) + jnp.where(quiet, p.hand_rate * dt, p.hand_jerk * dt * dt)
    along = (jnp.abs(c_u) > level_u) & jnp.all(s.held == 0.0)
    out = out | (along & (jnp.abs(c_u * u) > 0.5 * level) & (jnp.abs(e) > 0.5 * level))
    n_persist = max(p.persist_min, round(p.persist_s / dt))
    held = jnp.where(out, s.held + 1.0, 0.0)
    jump = jnp.where(out & (s.held == 0.0), e, s.jump)
    began_still = jnp.where(out & (s.held == 0.0), quiet.astype(dtype), s.began_still)
    # on a moving arm a hand's push may change by hand_jerk dt^2 in a period, beyond the noise below 64 Hz (0.25 N m
    # at 63 Hz, 10 N m at 10 Hz): its runs stay flat as often as a sensor's step; there, only a step on a still arm
    # is one
    moving_steps = p.hand_jerk * dt * dt <= 0.5 * p.jump_floor
    lasted = out & (held > n_persist)
    away = jnp.abs(est - e) > jnp.abs(est)  # the estimate (G - tau - b) changes by -e
    # a step stays where it jumped, every sample of the run, within the noise alone (the hand's allowance of a
    # period, hand_jerk dt^2 = 10 N m at 10 Hz, is what a hand may change in a period, not how still a step stays);
    # a ramp (a hand) goes on: accepted as soon as it has left where it jumped, so a hand is held one sample only
    flat = jnp.where(out & (s.held > 0.0), s.flat * (jnp.abs(e - jump) <= noise_level), 1.0)
    flat = flat > 0.5
    step_bad = lasted & away & flat & guiding & ((began_still > 0.5) | moving_steps)
    decided = lasted | (out & ~flat)
    letgo = decided  # decided either way: the history restarts at the new level (the fault, if any, is raised)
    # a spike is one joint's lie for a sample; a run on several joints at once is a wrench through J^T (a hand's
    # jerk at a slow rate, gone within a period): rejected as well, not counted
    spike = jnp.any((~out) & (s.held > 0.0)) & (jnp.sum(s.held > 0.0) == 1)
    clean = jnp.where(out & ~letgo, pred, tau)
    a2 = jnp.where(letgo, tau, s.a1)
    held = jnp.where(letgo, 0.0, held)
    beta = min(1.0, dt / p.noise_s)
    d2 = jnp.minimum(e * e / jnp.where(quiet, 2.0, 6.0), 9.0 * s.noise2)  # clipped at 3 sigma: robust to steps
    noise2 = jnp.where(out, s.noise2, s.noise2 + beta * (d2 - s.noise2))
    rate = s.spikes + min(1.0, dt / p.spike_window_s) * (spike.astype(dtype) - s.spikes)
    # near-frozen torques
    d = tau - s.tau_prev
    short2 = s.short2 + min(1.0, 4.0 * dt / p.frozen_s) * (d * d - s.short2)
    frozen = (noise > 1e-6) & (short2 < (p.frozen_ratio * noise) ** 2)  # no noise at all: cannot tell
    n_frozen = jnp.where(frozen, s.n_frozen + 1.0, 0.0)
    frozen_bad = (n_frozen >= max(5, round(p.frozen_s / dt))) & guiding
    # encoder jumps
    dq = q - s.q_prev
    dq = jnp.arctan2(jnp.sin(dq), jnp.cos(dq))
    q_err = dq - 0.5 * dt * (qd + s.qd_prev)
    q_bad = jnp.abs(q_err) > p.encoder_tol + dt * jnp.maximum(jnp.abs(qd), jnp.abs(s.qd_prev))
    # motion no hand explains
    v_hat = expected_speed(s.v_hat, qd_cmd, p.servo_lag_s, dt)
    if velocity_output:
        fast = jnp.abs(qd - v_hat) > p.motion_tol + 0.5 * jnp.abs(v_hat)
        unexplained = jnp.any(fast) & jnp.all(jnp.abs(est) < p.hand_nm) & guiding
    else:
        fast = jnp.zeros(q.shape, bool)
        unexplained = jnp.zeros((), bool)
    n_motion = jnp.where(unexplained, s.n_motion + 1.0, 0.0)
    motion_bad = fast & (n_motion >= max(2, round(p.motion_s / dt)))

    new = SensorCheckState(a1=clean, a2=a2, held=held, flat=flat.astype(dtype), jump=jump, began_still=began_still,
                           noise2=noise2,
                           n_still=n_still, short2=short2,
                           n_frozen=n_frozen,
                           spikes=rate, q_prev=q, qd_prev=qd, tau_prev=tau, v_hat=v_hat, n_motion=n_motion)
    new = jax.tree.map(lambda a, b: jnp.where(repeated, b, a), new, s)
    checks = (
        (step_bad, jump, FAULT_STEP),
        (q_bad, q_err, FAULT_ENCODER),
        (jnp.where(rate > p.spike_rate, jnp.abs(e) == jnp.max(jnp.abs(e)), False), rate + 0.0 * e, FAULT_SPIKES),
        (frozen_bad, safe_sqrt(short2), FAULT_FROZEN),
        (motion_bad, qd, FAULT_UNEXPLAINED),
    )
    code, joint, value = jnp.zeros((), dtype), jnp.zeros((), dtype), jnp.zeros((), dtype)
    for bad, v, c in reversed(checks):  # the first in the list wins
        c_, j_, v_ = _first(bad & ~repeated, v.astype(dtype), c)
        hit = c_ > 0
        code, joint, value = jnp.where(hit, c_, code), jnp.where(hit, j_, joint), jnp.where(hit, v_, value)
    if not p.on:
        return s, SensorVerdict(tau=tau, code=jnp.zeros((), dtype), joint=joint * 0, value=value * 0)
    return new, SensorVerdict(tau=jnp.where(repeated, s.a1, clean), code=code, joint=joint, value=value)
