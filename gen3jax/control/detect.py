r"""Interaction detection: a per-joint threshold test with N consecutive samples and hysteresis, as one pure step.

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

