r"""The figures of rollout records, one name per figure: what ``gen3jax recover`` and ``gen3jax tune`` print.

**Rollout records** (:class:`gen3jax.sim.plant.Record` of one scenario, leading axis time,
record k at :math:`t_k = (k+1)\Delta t`; jnp, vmapped over a batch), so that MJX and CPU SimArm
rollouts are scored by the same code: the per-scenario :class:`RolloutMetrics`
(:func:`rollout_metrics`) that ``gen3jax recover`` summarises (:func:`recovery_summary`: ``_p50``,
``_p95`` percentiles, ``_max``, ``_total``) and the validation of ``gen3jax tune`` averages over its
held-out scenarios (:func:`validation_summary`), and the smooth loss terms tuning differentiates
(:func:`gen3jax.tuning.terms.rollout_loss_terms`). The reference the tool should be at is the hand
point while the hand grips, the tool's position at the release :math:`p_{rel}` once the hand has let
go, and the start position :math:`p_0` of an arm nobody grips:

.. math::

   e_k = \lVert p_{T,k} - r_k \rVert, \qquad r_k = \begin{cases} p_{H,k} & \text{grip} \\
       p_{rel} & \text{after the release} \\ p_0 & \text{never gripped} \end{cases}

====================================  ================================================================  =============
name (field or key)                   what [unit]                                                       printed by
====================================  ================================================================  =============
``push_deviation_m``                  :math:`\max_{t_k \ge t_{on}} e_k`, from the push onset on [m]     recover, tune
``recovery_time_s``                   :math:`t_{last} - t_e` (below) [s]; ``inf``: not recovered        recover
``recovery_time_capped_s``            the same, capped at the time left after the push [s]              tune
``overshoot_m``                       past the reference after the largest deviation (below) [m]        recover, tune
``peak_speed_rad_s``                  :math:`\max_{k,j} |\dot q_{j,k}|` [rad/s]                         recover, tune
``position_limit_periods``            periods with a joint beyond its position limits [count]           recover
                                      (:func:`position_limit_excess_rad`)
``scenarios_beyond_position_limits``  scenarios with such a period [count]                              recover, tune
``success``                           recovered, no limit period, finite [bool] (``success_rate`` [1])  recover, tune
``recovered``                         scenarios with a finite recovery time [count]                     recover
``rollout_tracking_rms_m``            RMS of e while gripped [m] (0 without grip): the rollout          tune
                                      counterpart of :func:`tracking_rms_m`
``effort_rms_n``                      RMS hand force while gripped [N]                                  tune
``oscillation_m_s``                   RMS tool speed relative to the reference over the last            recover, tune
                                      :data:`OSCILLATION_WINDOW_S` [m/s]
``release_motion_m``                  largest tool distance from where the hand let go, after it [m]    tune
                                      (``_max``: the worst scenario)
``rest_drift_m``                      largest tool distance from the start of an arm nobody grips [m]   tune
                                      (``_max``: the worst scenario)
``peak_force_n``                      largest hand force while gripped [N] (0 without grip)             tune
                                      (``_max``: the worst scenario)
====================================  ================================================================  =============

Recovery, after a push that ends at :math:`t_e`: :math:`t_{last}` is the last time with
:math:`e_k > \varepsilon` (:data:`RECOVERY_EPS_M`), the recovery time 0 if the tool never leaves
the ball after :math:`t_e`; the overshoot is :math:`\max(0, \max_{k > k^*} -(p_{T,k} - r_k)\cdot
u)`, :math:`u` the direction of the largest deviation (at :math:`k^*`). The oscillation speed is
taken over the final window, when nothing drives the arm any more (the scenario distributions end
hand motion and pushes before it): zero for a loop that settles, about the amplitude times the
frequency of a limit cycle (the coupled hand-arm instability) otherwise.

``trajectory_loss`` (tune) is the weighted sum of the loss terms, :func:`gen3jax.tuning.loss.trajectory_loss`;
``tune``'s ``comparison`` (changes against the defaults) is :func:`gen3jax.tuning.heldout.compare`, its
training losses come from the optimisers (:mod:`gen3jax.tuning.gradient`, :mod:`gen3jax.tuning.baselines`).
``recover`` and ``tune`` print nothing else that is measured (the rest is their inputs: seed, mode, config).
The figures of run logs and of the feel benchmark are in :mod:`gen3jax.runtime.metrics`.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from gen3jax.model.types import Model
from gen3jax.sim.scenarios import QUIET_S

RECOVERY_EPS_M = 0.01
"""Recovery ball radius [m] (:func:`rollout_metrics`)."""
OSCILLATION_WINDOW_S = QUIET_S
"""Final window of ``oscillation_m_s`` [s] (:data:`gen3jax.sim.scenarios.QUIET_S`)."""


class RolloutMetrics(NamedTuple):
    """Per-scenario figures of a rollout (second table of the module docstring); each shape () per
    scenario (a batch axis under vmap)."""

    push_deviation_m: jnp.ndarray
    recovery_time_s: jnp.ndarray
    overshoot_m: jnp.ndarray
    peak_speed_rad_s: jnp.ndarray
    position_limit_periods: jnp.ndarray
    success: jnp.ndarray
    rollout_tracking_rms_m: jnp.ndarray
    effort_rms_n: jnp.ndarray
    oscillation_m_s: jnp.ndarray
    release_motion_m: jnp.ndarray
    """Largest tool distance from its position at the release, after it (before a later push) [m]; 0: no release."""
    rest_drift_m: jnp.ndarray
    """Largest tool distance from the start of an arm nobody grips (before a push) [m]; 0: gripped."""
    peak_force_n: jnp.ndarray = 0.0
    """Largest hand force while gripped [N]; 0: never gripped."""


def position_limit_excess_rad(model: Model, q):
    """How far each joint is beyond its position limits [rad], shape of q (0 inside; continuous joints: 0)."""
    return jnp.maximum(model.q_lower - q, 0.0) + jnp.maximum(q - model.q_upper, 0.0)


def _phases(rec):
    """``(released, untouched)`` masks (n,) of a record: rows after the hand's last release, and rows of a
    scenario nobody ever grips; and the release row's tool position (3,) (p at row 0 without a release)."""
    grip = rec.grip > 0.5
    n = grip.shape[0]
    k = jnp.arange(n)
    ever = jnp.any(grip)
    k_last = jnp.max(jnp.where(grip, k, -1))  # last gripped row
    released = ever & (k > k_last)
    p_rel = rec.W_p_T[jnp.clip(k_last, 0, n - 1)]
    return released, ~ever & jnp.ones(n, bool), p_rel


def release_reference(rec, p0):
    """The reference of every row [m], (n, 3): the hand point while gripped, the tool's position at the
    release after the hand let go, ``p0`` (the start) in a scenario nobody grips."""
    released, _, p_rel = _phases(rec)
    grip = rec.grip[:, None] > 0.5
    return jnp.where(grip, rec.W_p_H, jnp.where(released[:, None], p_rel, p0))


def tracking_error(rec, p0):
    """The tool's offset from the reference of every row [m], (n, 3) (:func:`release_reference`)."""
    return rec.W_p_T - release_reference(rec, p0)


def rest_windows(rec, p0, push, dt):
    """``(released, untouched, p_rel)`` of :func:`_phases`, both masks cut at a push onset that follows (the
    push moves an admittance on purpose: motion at rest is judged before it)."""
    released, untouched, p_rel = _phases(rec)
    t = (jnp.arange(rec.grip.shape[0]) + 1) * dt
    before = (t < push.onset_s) | (push.force_n <= 0)
    k = jnp.arange(rec.grip.shape[0])
    k_rel = jnp.min(jnp.where(released, k, k.shape[0]))
    t_rel = (k_rel + 1) * dt
    cut = jnp.where(push.onset_s >= t_rel, before, True)  # a push before the release does not cut
    return released & cut, untouched & before, p_rel


def guidance_squares(rec, err, dt):
    """Mean squares of the tracking error and hand force while gripped, and of the final-window speed."""
    grip = (rec.grip > 0.5).astype(err.dtype)
    n_grip = jnp.maximum(jnp.sum(grip), 1.0)
    e2 = jnp.sum(err * err, axis=-1)
    f2 = jnp.sum(rec.W_F * rec.W_F, axis=-1)
    n_win = max(2, round(OSCILLATION_WINDOW_S / dt))
    v = jnp.diff(err[-n_win:], axis=0) / dt
    return jnp.sum(grip * e2) / n_grip, jnp.sum(grip * f2) / n_grip, jnp.mean(jnp.sum(v * v, axis=-1))


def rollout_metrics(model: Model, rec, p0, push, dt: float, eps: float = RECOVERY_EPS_M) -> RolloutMetrics:
    """The :class:`RolloutMetrics` of one scenario (module docstring).

    Args:
      rec: its :class:`gen3jax.sim.plant.Record` (leading axis: physics periods).
      p0: the tool's start position [m], (3,); push: its :class:`gen3jax.sim.scenarios.Push` (fields shape ()).
      dt: physics period [s]; eps: recovery ball radius [m].
    """
    err = tracking_error(rec, p0)
    e = jnp.linalg.norm(err, axis=-1)
    n = e.shape[0]
    t = (jnp.arange(n) + 1) * dt
    t_end = push.onset_s + push.duration_s
    after_on = t >= push.onset_s
    e_on = jnp.where(after_on, e, 0.0)
    k_star = jnp.argmax(e_on)
    u = err[k_star] / jnp.maximum(e_on[k_star], 1e-12)
    past = jnp.where(jnp.arange(n) > k_star, -(err @ u), 0.0)
    out = (e > eps) & (t >= t_end)
    t_last = jnp.max(jnp.where(out, t, t_end))
    recovered = ~out[-1]
    rec_time = jnp.where(recovered, t_last - t_end, jnp.inf)
    periods = jnp.sum(jnp.any(position_limit_excess_rad(model, rec.q) > 0, axis=-1))
    e2, f2, v2 = guidance_squares(rec, err, dt)
    finite = jnp.all(jnp.isfinite(rec.q)) & jnp.all(jnp.isfinite(rec.W_p_T))
    released, untouched, p_rel = rest_windows(rec, p0, push, dt)
    d_rel = jnp.linalg.norm(rec.W_p_T - p_rel, axis=-1)
    d_rest = jnp.linalg.norm(rec.W_p_T - p0, axis=-1)
    return RolloutMetrics(
        push_deviation_m=jnp.max(e_on),
        recovery_time_s=rec_time,
        overshoot_m=jnp.maximum(jnp.max(past), 0.0),
        peak_speed_rad_s=jnp.max(jnp.abs(rec.qd)),
        position_limit_periods=periods,
        success=recovered & (periods == 0) & finite,
        rollout_tracking_rms_m=jnp.sqrt(e2),
        effort_rms_n=jnp.sqrt(f2),
        oscillation_m_s=jnp.sqrt(v2),
        release_motion_m=jnp.max(jnp.where(released, d_rel, 0.0)),
        rest_drift_m=jnp.max(jnp.where(untouched, d_rest, 0.0)),
        peak_force_n=jnp.max(jnp.where(rec.grip > 0.5, jnp.linalg.norm(rec.W_F, axis=-1), 0.0)),
    )


def _percentile(x, q):
    with np.errstate(invalid="ignore"):  # inf - inf where the percentile falls between unrecovered scenarios
        v = float(np.percentile(x, q))
    return v if math.isfinite(v) else None


def recovery_summary(m: dict) -> dict:
    """What ``gen3jax recover`` prints of a study: ``m`` holds the :class:`RolloutMetrics` fields as
    arrays (n,). JSON-ready; a percentile that falls on an unrecovered scenario is None."""
    rec = m["recovery_time_s"]
    return dict(
        n=len(m["success"]),
        success_rate=float(np.mean(m["success"])),
        recovered=int(np.sum(np.isfinite(rec))),
        recovery_time_s_p50=_percentile(rec, 50),
        recovery_time_s_p95=_percentile(rec, 95),
        push_deviation_m_p50=_percentile(m["push_deviation_m"], 50),
        push_deviation_m_p95=_percentile(m["push_deviation_m"], 95),
        overshoot_m_p95=_percentile(m["overshoot_m"], 95),
        peak_speed_rad_s_max=float(np.max(m["peak_speed_rad_s"])),
        scenarios_beyond_position_limits=int(np.sum(m["position_limit_periods"] > 0)),
        position_limit_periods_total=int(np.sum(m["position_limit_periods"])),
        oscillation_m_s_p95=_percentile(m["oscillation_m_s"], 95),
    )


def validation_summary(m: dict, recovery_cap_s) -> dict:
    """What the validation of ``gen3jax tune`` prints per controller (but ``trajectory_loss``): means
    over the scenarios of the :class:`RolloutMetrics` fields in ``m`` (arrays (n,)), the recovery
    time capped at ``recovery_cap_s`` [s] (scalar or (n,): the time left after each push), the
    scenarios beyond a position limit [count] and the success rate [1]."""
    capped = np.minimum(m["recovery_time_s"], recovery_cap_s)
    return dict(
        rollout_tracking_rms_m=float(np.mean(m["rollout_tracking_rms_m"])),
        effort_rms_n=float(np.mean(m["effort_rms_n"])),
        oscillation_m_s=float(np.mean(m["oscillation_m_s"])),
        recovery_time_capped_s=float(np.mean(capped)),
        push_deviation_m=float(np.mean(m["push_deviation_m"])),
        overshoot_m=float(np.mean(m["overshoot_m"])),
        peak_speed_rad_s=float(np.mean(m["peak_speed_rad_s"])),
        scenarios_beyond_position_limits=int(np.sum(m["position_limit_periods"] > 0)),
        success_rate=float(np.mean(m["success"])),
        **({} if "release_motion_m" not in m else dict(
            release_motion_m=float(np.mean(m["release_motion_m"])),
            release_motion_m_max=float(np.max(m["release_motion_m"])),
            rest_drift_m=float(np.mean(m["rest_drift_m"])),
            rest_drift_m_max=float(np.max(m["rest_drift_m"])))),
        **({} if "peak_force_n" not in m else dict(
            peak_force_n=float(np.mean(m["peak_force_n"])), peak_force_n_max=float(np.max(m["peak_force_n"])))),
    )


def worst_group(values, keys: dict) -> dict:
    """The worst (largest) mean of ``values`` (n,) over the groups of each grouping in ``keys`` (``{name:
    labels (n,)}``): ``{name: {"worst": label, "mean": its mean, "by": {label: mean}}}`` (NumPy; JSON-ready)."""
    values = np.asarray(values, dtype=float)
    out = {}
    for name, labels in keys.items():
        labels = np.asarray(labels)
        by = {str(k): float(np.mean(values[labels == k])) for k in np.unique(labels)}
        worst = max(by, key=by.get)
        out[name] = {"worst": worst, "mean": by[worst], "by": by}
    return out
