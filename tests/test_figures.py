"""The figures of rollout records (:mod:`gen3jax.tuning.figures`) and the smooth loss terms beside them
(:mod:`gen3jax.tuning.terms`): the summaries that ``recover`` and ``tune`` print, the motion after the
release and at rest, the worst group, the soft peak of the hand force.

NumPy and jnp on hand-made arrays, no simulation: every expected value follows from the construction.
"""

import numpy as np
import pytest

from gen3jax.model import gen3
from gen3jax.tuning import figures, terms

MODEL = gen3()


def _per_scenario():
    """Four scenarios' figures: the last one never recovered and spent 3 periods beyond a limit."""
    return {
        "push_deviation_m": np.array([0.01, 0.02, 0.03, 0.04]),
        "recovery_time_s": np.array([0.1, 0.2, 0.3, np.inf]),
        "overshoot_m": np.array([0.0, 0.001, 0.002, 0.003]),
        "peak_speed_rad_s": np.array([0.5, 1.5, 1.0, 0.2]),
        "position_limit_periods": np.array([0.0, 0.0, 0.0, 3.0]),
        "success": np.array([1.0, 1.0, 1.0, 0.0]),
        "rollout_tracking_rms_m": np.array([0.004, 0.004, 0.008, 0.008]),
        "effort_rms_n": np.array([1.0, 2.0, 3.0, 4.0]),
        "oscillation_m_s": np.array([0.0, 0.0, 0.0, 0.01]),
    }


def test_recovery_summary():
    s = figures.recovery_summary(_per_scenario())
    assert s["n"] == 4 and s["success_rate"] == 0.75 and s["recovered"] == 3
    assert s["recovery_time_s_p50"] == pytest.approx(0.25) and s["recovery_time_s_p95"] is None  # falls on inf
    assert s["push_deviation_m_p50"] == pytest.approx(0.025) and s["peak_speed_rad_s_max"] == 1.5
    assert s["scenarios_beyond_position_limits"] == 1 and s["position_limit_periods_total"] == 3


def test_validation_summary_caps_the_recovery_time():
    s = figures.validation_summary(_per_scenario(), np.array([1.0, 1.0, 1.0, 0.5]))
    assert s["recovery_time_capped_s"] == pytest.approx((0.1 + 0.2 + 0.3 + 0.5) / 4)
    assert s["rollout_tracking_rms_m"] == pytest.approx(0.006) and s["effort_rms_n"] == pytest.approx(2.5)
    assert s["scenarios_beyond_position_limits"] == 1 and s["success_rate"] == 0.75


def _record(n, W_p_T, grip):
    """A hand-made :class:`gen3jax.sim.plant.Record` of ``n`` periods: the hand point at the origin."""
    import jax.numpy as jnp

    from gen3jax.sim.plant import Record

    z = jnp.zeros((n, 7))
    return Record(q=z, qd=z, W_p_T=jnp.asarray(W_p_T), W_p_H=jnp.zeros((n, 3)), W_F=jnp.zeros((n, 3)),
                  grip=jnp.asarray(grip, float), cmd=z)


def test_motion_after_the_release_and_drift_at_rest():
    """Gripped for 10 periods, then released at x = 5 mm and creeping to 8 mm; a push later cuts the window.
    An untouched arm that drifts 2 mm before a push. Expected values follow from the construction."""
    import jax.numpy as jnp

    from gen3jax.sim.scenarios import Push

    n, dt = 40, 1e-3
    x = np.where(np.arange(n) < 10, 0.005, 0.005 + 0.0001 * (np.arange(n) - 9))  # release row 9 at 5 mm
    x[30:] += 0.05  # the push at t = 31 ms moves it far: not motion at rest
    W_p_T = np.stack([x, np.zeros(n), np.zeros(n)], axis=1)
    push = Push(force_n=jnp.asarray(10.0), W_u=jnp.asarray([1.0, 0, 0]), onset_s=jnp.asarray(0.0305),
                duration_s=jnp.asarray(0.005), link=jnp.asarray(3))
    grip = np.arange(n) < 10
    m = figures.rollout_metrics(MODEL, _record(n, W_p_T, grip), jnp.zeros(3), push, dt)
    assert float(m.release_motion_m) == pytest.approx(0.0001 * 20, rel=1e-9)  # rows 10..29 before the push
    assert float(m.rest_drift_m) == 0.0  # gripped: no rest window
    loss_terms = terms.rollout_loss_terms(MODEL, _record(n, W_p_T, grip), jnp.zeros(3), push, dt)
    d = 0.0001 * np.arange(1, 21)
    assert float(loss_terms.release) == pytest.approx(np.mean(d**2) / 0.002**2, rel=1e-9)
    # nobody grips: the drift from the start, before the push
    free = figures.rollout_metrics(MODEL, _record(n, W_p_T - W_p_T[0], np.zeros(n)), jnp.zeros(3), push, dt)
    assert float(free.rest_drift_m) == pytest.approx(0.0001 * 20, rel=1e-9) and float(free.release_motion_m) == 0.0


def test_worst_group():
    w = figures.worst_group([1.0, 3.0, 2.0, 6.0], {"k": np.array(["a", "a", "b", "b"])})
    assert w["k"]["worst"] == "b" and w["k"]["mean"] == 4.0 and w["k"]["by"] == {"a": 2.0, "b": 4.0}


def test_soft_peak_of_the_hand_force():
    """The loss's peak term: a constant 12 N while gripped has soft peak 12 N exactly (a p-norm mean of equal
    values); a 10-row spike of 30 N among 90 rows of 10 N lies between the mean and the maximum and equals
    its closed form; the rows not gripped do not count; nobody gripping gives 0 with a finite gradient."""
    import jax
    import jax.numpy as jnp

    from gen3jax.sim.scenarios import Push

    n, p = 100, terms.PEAK_FORCE_P
    grip = jnp.asarray(np.arange(n) < 90, float)
    F = np.zeros((n, 3))
    F[:90, 1] = 12.0
    F[90:, 1] = 100.0  # after the release: not the hand's effort
    assert float(terms.soft_peak_force_n(jnp.asarray(F), grip)) == pytest.approx(12.0, rel=1e-12)
    F[:80, 1], F[80:90, 1] = 10.0, 30.0
    soft = float(terms.soft_peak_force_n(jnp.asarray(F), grip))
    assert soft == pytest.approx((80 / 90 * 10.0**p + 10 / 90 * 30.0**p) ** (1 / p), rel=1e-12)
    assert 30.0 * (10 / 90) ** (1 / p) < soft < 30.0
    none = jnp.zeros(n)
    g = jax.grad(lambda f: terms.soft_peak_force_n(f, none))(jnp.asarray(F))
    assert float(terms.soft_peak_force_n(jnp.asarray(F), none)) == 0.0 and bool(jnp.all(jnp.isfinite(g)))
    # in the loss terms: (P / 15 N)^2, and the rollout figure is the hard maximum while gripped
    rec = _record(n, np.zeros((n, 3)), grip)._replace(W_F=jnp.asarray(F))
    push = Push(force_n=jnp.asarray(0.0), W_u=jnp.asarray([1.0, 0, 0]), onset_s=jnp.asarray(1.0),
                duration_s=jnp.asarray(0.0), link=jnp.asarray(3))
    loss_terms = terms.rollout_loss_terms(MODEL, rec, jnp.zeros(3), push, 1e-3)
    assert float(loss_terms.peak) == pytest.approx((soft / 15.0) ** 2, rel=1e-12)
    assert float(figures.rollout_metrics(MODEL, rec, jnp.zeros(3), push, 1e-3).peak_force_n) == pytest.approx(30.0)


def test_soft_ripple_once_held():
    """The loss's ripple term against bench feel's ripple (:func:`gen3jax.runtime.metrics.force_ripple_N`,
    numpy's least squares): a force that only creeps along a straight line has none (1e-6 N: the norm's
    smoothing floor); a 1.5 N, 7 Hz ripple on a creep has a soft ripple between 0.75 and 1 of the bench's (a
    p = 8 mean of |sin|: (35/128)^(1/8) = 0.85) and nearer it at p = 64 (within 8 %); rows outside the hold (a
    40 N pull before it) do not count; no hold: 0 with a finite gradient; in the loss terms (P / 2 N)^2 from the
    hold start plus HOLD_SETTLE_S."""
    import jax
    import jax.numpy as jnp

    from gen3jax.runtime.metrics import force_ripple_N
    from gen3jax.sim.scenarios import Push

    dt, n = 1e-3, 1500
    t = np.arange(n) * dt
    held = t >= 0.5
    F = np.zeros((n, 3))
    F[:, 0] = 5.0 + 2.0 * t  # the creep of a hand that settles
    F[~held, 1] = 40.0  # the pull before the hold
    assert float(terms.soft_ripple_n(jnp.asarray(F), jnp.asarray(held), dt)) < 1.01e-6  # the norm's 1e-12 N^2 floor
    F[:, 2] = 1.5 * np.sin(2 * np.pi * 7.0 * t)
    bench = force_ripple_N(F[held])
    soft = float(terms.soft_ripple_n(jnp.asarray(F), jnp.asarray(held), dt))
    assert 0.75 * bench < soft < bench and 1.5 <= bench < 1.8  # the sine less its own fitted trend
    soft64 = float(terms.soft_ripple_n(jnp.asarray(F), jnp.asarray(held), dt, p=64))
    assert soft < soft64 < bench and soft64 == pytest.approx(bench, rel=0.08)  # mean |sin|^64 ^ (1/64): 0.965
    none = jnp.zeros(n, bool)
    g = jax.grad(lambda f: terms.soft_ripple_n(f, none, dt))(jnp.asarray(F))
    assert float(terms.soft_ripple_n(jnp.asarray(F), none, dt)) == 0.0 and bool(jnp.all(jnp.isfinite(g)))
    grip = jnp.ones(n)
    rec = _record(n, np.zeros((n, 3)), grip)._replace(W_F=jnp.asarray(F))
    push = Push(force_n=jnp.asarray(0.0), W_u=jnp.asarray([1.0, 0, 0]), onset_s=jnp.asarray(1.0),
                duration_s=jnp.asarray(0.0), link=jnp.asarray(3))
    hold_start = 0.5 + 0.5 * dt - terms.HOLD_SETTLE_S  # record k is at (k + 1) dt: rows k >= 500, as held
    loss_terms = terms.rollout_loss_terms(MODEL, rec, jnp.zeros(3), push, dt, hold_start_s=hold_start)
    assert float(loss_terms.ripple) == pytest.approx((soft / 2.0) ** 2, rel=1e-6)
    assert float(terms.rollout_loss_terms(MODEL, rec, jnp.zeros(3), push, dt).ripple) == 0.0
