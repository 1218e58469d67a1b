"""The linearised loop's maths (control.stability) against closed forms, and the gains derived per rate from it.

References: the phase margin from the crossover found by root-finding on the closed-form gain and the phase as a
sum of arctangents (no frequency grid, no unwrapping); the noise gains against scipy's filters on seeded white
noise; the bisections against the margin they bracket.
"""

import math

import numpy as np
import pytest
from scipy import optimize, signal

from gen3jax.bench import loop_margin
from gen3jax.control import cartesian, joint, stability
from gen3jax.model import gen3, pose

MODEL = gen3()
RATES = (10.0, 20.0, 40.0, 100.0, 1000.0)


def _closed_form_margin(M, D, rate, K, Dh, fc, ko, lag):
    """Phase margin [deg] from |L(jw)| = 1 solved by brentq and the phase as a sum of closed-form terms."""
    wc, Td = 2 * math.pi * fc, stability.feedback_delay_s(rate)

    def log_gain(w):
        return (0.5 * math.log(K**2 + (Dh * w) ** 2) - math.log(w) - 0.5 * math.log((M * w) ** 2 + D**2)
                - 0.5 * math.log(1 + (w / ko) ** 2) - 0.5 * math.log(1 + (w / wc) ** 2)
                - 0.5 * math.log(1 + (lag * w) ** 2))

    w = optimize.brentq(log_gain, 1e-1, 1e4, xtol=1e-12)  # the gain falls monotonically here: one crossover
    phase = (math.atan2(Dh * w, K) - math.pi / 2 - math.atan2(M * w, D) - math.atan(w / ko) - math.atan(w / wc)
             - w * Td - math.atan(lag * w))
    return math.degrees(math.pi + phase)


@pytest.mark.parametrize("rate", [10.0, 40.0, 1000.0])
@pytest.mark.parametrize("hand_k", [200.0, 1000.0, 3000.0])
def test_phase_margin_matches_the_closed_form(rate, hand_k):
    # The grid has 20000 points over 5 decades (0.06 % apart): the crossover is within that, the phase's slope
    # there below 2 deg per 0.1 %: 0.2 deg.
    args = (0.3, 60.0, rate, hand_k, 30.0, 10.0, 80.0, stability.SERVO_LAG_S)
    assert stability.phase_margin_deg(*args) == pytest.approx(_closed_form_margin(*args), abs=0.2)


def test_lightest_damping_is_the_least_that_keeps_the_margin():
    # The bisection brackets the margin within 0.1 % of D; it is the grid search's answer where their masses
    # agree (lightest_stable's grid of D is 5.2 % apart).
    for rate in (10.0, 40.0, 1000.0):
        d = stability.lightest_damping(rate, 1000.0, 30.0, 10.0, 80.0, 0.05, 30.0)
        assert stability.phase_margin_deg(0.05, d, rate, 1000.0, 30.0, 10.0, 80.0) >= 30.0
        assert stability.phase_margin_deg(0.05, d / 1.002, rate, 1000.0, 30.0, 10.0, 80.0) < 30.0
        d_grid, m_grid = stability.lightest_stable(rate, 1000.0, 30.0, 10.0, 80.0, 30.0)
        assert m_grid == pytest.approx(0.05) and d <= d_grid <= 1.053 * d
    # the bench's view is the same maths with the simulated servo's lag, which is the design's
    from gen3jax.sim import servo

    assert stability.SERVO_LAG_S == servo.TAU_LAG
    assert loop_margin.lightest_stable(40.0, 3000.0, 30.0, 10.0, 80.0) == stability.lightest_stable(
        40.0, 3000.0, 30.0, 10.0, 80.0)


def test_hold_gain_keeps_its_margin():
    # 90 - k T_d - atan(k T_s) in degrees at k = 10 / s and 10 Hz: T_d = 51 ms, T_s = 25 ms.
    expected = 90.0 - math.degrees(10.0 * 0.051) - math.degrees(math.atan(0.25))
    assert stability.hold_margin_deg(10.0, 10.0) == pytest.approx(expected, rel=1e-12)
    assert stability.largest_hold_gain(40.0, 20.0, 45.0) == 20.0  # the ceiling keeps 48 degrees at 40 Hz
    k = stability.largest_hold_gain(10.0, 20.0, 45.0)
    assert 5.0 < k < 20.0 and stability.hold_margin_deg(k, 10.0) >= 45.0 > stability.hold_margin_deg(k + 0.03, 10.0)


@pytest.mark.parametrize("cutoff, gain, dt", [(20.0, 200.0, 1e-3), (10.0, 80.0, 0.025), (10.0, 80.0, 0.1)])
def test_noise_gain_against_filtered_white_noise(cutoff, gain, dt):
    # scipy's lfilter of the three stages on 2e5 seeded samples: the RMS ratio's sampling error is ~0.5 %
    # (correlated over the filters' memory, a few samples at most here): 3 %.
    x = np.random.default_rng(7).standard_normal(200_000)
    a, alpha = math.exp(-gain * dt), 1.0 - math.exp(-2 * math.pi * cutoff * dt)
    y = signal.lfilter([0.5, 0.5], [1.0], x)
    y = signal.lfilter([1.0 - a], [1.0, -a], y)
    y = signal.lfilter([alpha], [1.0, -(1.0 - alpha)], y)
    assert stability.noise_gain(cutoff, gain, dt) == pytest.approx(np.std(y[1000:]) / np.std(x), rel=0.03)
    # no filtering at all leaves the trapezoid's two samples: sqrt(1/2) exactly
    assert stability.noise_gain(1e6, 1e6, dt) == pytest.approx(math.sqrt(0.5), rel=1e-9)


@pytest.mark.parametrize("rate", RATES)
def test_cartesian_defaults_keep_their_margin_at_every_rate(rate):
    # At 1 kHz the design hand (1000 N/m, 30 N s/m) keeps 45 degrees; over 5 ms up to the servo's lag (100, 40 Hz)
    # the softest grip of the feel table (200 N/m) keeps the 30 degrees of the bound bench feel prints, and at the
    # dead zone's edge (edge_damping) and on rotation the damping is the 1000 N/m design's (45 degrees); at periods
    # longer than the servo's lag (20, 10 Hz) the soft design hand (400 N/m) keeps the 30 degrees (two significant
    # digits of D move either by up to 2.1 degrees: 15.4 to 15 at 100 Hz); the hold keeps 45, the gains are valid,
    # 1 kHz is the hand-set design; the sampled inertia is taken out up to the servo's lag, intent is off over 5 ms
    # up to it.
    dt = round(1000.0 / rate) * 1e-3
    g = cartesian.default_cartesian_gains(MODEL, dt)
    cartesian.validate_cartesian_gains(g)
    m, d = float(g.mass[0]), float(g.damping[0])
    soft = dt > stability.SERVO_LAG_S + 1e-9
    lag = dt > 5e-3 and not soft
    if soft:
        hand, margin = cartesian.SLOW_DESIGN_HAND, cartesian.SLOW_MARGIN_DEG
    else:
        hand, margin = ((cartesian.LAG_DESIGN_HAND, cartesian.SLOW_MARGIN_DEG) if lag
                        else (cartesian.DESIGN_HAND, cartesian.DESIGN_MARGIN_DEG))
    cutoff, k_o = float(g.cutoff_hz), float(g.observer_gain[0])
    pm = stability.phase_margin_deg(m, d, rate, *hand, cutoff, k_o)
    assert margin - 2.5 <= pm <= margin + 2.0, f"{rate:g} Hz: D {d:g} N s/m keeps {pm:.1f} deg"
    assert m == pytest.approx(cartesian.SLOW_MASS if soft else (0.3 if dt > 5e-3 else 0.2)), f"{rate:g} Hz: {m} kg"
    heavy = d * float(g.edge_damping)  # the damping at the dead zone's edge, 1 elsewhere than 100 and 40 Hz
    assert (float(g.edge_damping) > 2.0) if lag else (float(g.edge_damping) == 1.0), f"{rate:g} Hz"
    if lag:
        pm = stability.phase_margin_deg(m, heavy, rate, *cartesian.DESIGN_HAND, cutoff, k_o)
        assert cartesian.DESIGN_MARGIN_DEG - 1.0 <= pm <= cartesian.DESIGN_MARGIN_DEG + 2.0, f"{rate:g} Hz: {pm:.1f}"
    assert float(g.damping[3]) == pytest.approx(0.06 * heavy, abs=0.01), f"{rate:g} Hz: rotation"
    assert float(g.intent) == (0.0 if lag else cartesian.INTENT), f"{rate:g} Hz"
    c = 0.0 if soft else stability.sampled_inertia_fraction(dt)
    assert float(g.sampled_inertia) == pytest.approx(c, rel=1e-6), f"{rate:g} Hz"
    assert stability.hold_margin_deg(float(g.hold_gain), rate) >= cartesian.HOLD_MARGIN_DEG - 0.1
    if rate == 1000.0:
        assert (d, m, float(g.hold_gain), float(g.deadband[0])) == (25.0, 0.2, 20.0, 1.5)
    else:  # the dead zone's edge grows with the noise of one sample
        edge = float(g.deadband[0] - g.deadband_width[0])
        noise = stability.noise_gain(cutoff, k_o, dt)
        factor = cartesian.LONG_PERIOD_EDGE[0] if rate < 40.0 else 1.0  # beyond the servo's lag
        assert edge == pytest.approx(factor * cartesian.EDGE_PER_NOISE[0] * noise, rel=1e-6)


def _reach_by_differences(q, h=1e-6):
    """Squared reach per joint [m^2] (7,): the tool position's central differences, not the Jacobian."""
    from gen3jax import kinematics

    out = []
    for j in range(7):
        dq = np.eye(7)[j] * h
        plus, minus = (np.asarray(kinematics.tool_pose(MODEL, q + s * dq)[1]) for s in (1.0, -1.0))
        out.append(float(np.sum(((plus - minus) / (2 * h)) ** 2)))
    return np.array(out)


def test_joint_defaults_keep_each_joints_margin_up_to_the_servos_lag():
    # 1 kHz: the hand-set gains, unchanged. 100 and 40 Hz: each joint's damping is the least whose loop, with the
    # 1000 N/m grip reflected through the joint's reach at Home, keeps the margin the 1 kHz gains keep (cap 45 deg);
    # checked against the closed-form margin (brentq; within the grid's 0.2 deg and the rounding to 0.01), and the
    # damping 3 % lighter falls short where the bound, not the hand-set floor, sets it.
    fast = joint.default_gains(MODEL, 1e-3)
    np.testing.assert_array_equal(np.asarray(fast.damping), [10.0] * 4 + [1.5] * 3)
    np.testing.assert_array_equal(np.asarray(fast.deadband), [1.0] * 4 + [0.3] * 3)
    reach = _reach_by_differences(pose("home"))
    np.testing.assert_allclose(joint.design_reach(MODEL), reach, rtol=1e-5, atol=1e-9)
    inertia, (k_h, d_h) = np.asarray(fast.inertia), joint.DESIGN_HAND
    args = (joint.CUTOFF_HZ, joint.OBSERVER_GAIN, stability.SERVO_LAG_S)
    reached = reach > 1e-3  # joint 7's axis points at the tool: no grip reaches it
    assert list(reached) == [True] * 6 + [False]
    target = [min(_closed_form_margin(inertia[j], 1.5 if j > 3 else 10.0, 1000.0, k_h * reach[j], d_h * reach[j],
                                      *args), joint.MARGIN_CAP_DEG) for j in range(6)]
    previous = np.asarray(fast.damping)
    for rate in (100.0, 40.0, 20.0, 10.0):
        g = joint.default_gains(MODEL, 1.0 / rate)
        joint.validate_admittance_gains(g)
        d = np.asarray(g.damping)
        assert np.all(d >= previous), (rate, d)  # heavier as the rate falls, never below 1 kHz
        floor = joint.DEADBAND_NOISE * stability.TORQUE_NOISE_NM * stability.noise_gain(joint.CUTOFF_HZ,
                                                                                          joint.OBSERVER_GAIN, 1 / rate)
        assert np.all(np.asarray(g.deadband) >= floor - 1e-6)
        previous = d
        if rate < 40.0:  # beyond the servo's lag: the task-space loop's scale on every joint (measured: see joint)
            scale = stability.damping_scale(rate, joint.CUTOFF_HZ, joint.OBSERVER_GAIN, joint.DESIGN_MASS)
            np.testing.assert_allclose(d, np.asarray(fast.damping) * scale, rtol=1e-6)
            assert joint.sampled_share(1.0 / rate) == 0.0
            continue
        assert d[6] == 1.5 and joint.sampled_share(1.0 / rate) > 0.1  # no grip reaches joint 7
        for j in range(6):
            m, kr, dr = inertia[j], k_h * reach[j], d_h * reach[j]
            assert _closed_form_margin(m, d[j], rate, kr, dr, *args) >= target[j] - 0.3, (rate, j)
            if d[j] > 1.03 * np.asarray(fast.damping)[j]:
                assert _closed_form_margin(m, d[j] / 1.03, rate, kr, dr, *args) < target[j], (rate, j)
        if rate == 40.0:  # the per-joint design is lighter than the task-space scale it replaces there (1.27)
            assert np.all(d[:6] < 1.25 * np.asarray(fast.damping)[:6]), d


@pytest.mark.parametrize("x", [0.04, 0.4, 1.0, 2.0, 4.0])
def test_sampled_inertia_fraction_is_what_the_trapezoid_misses_of_a_steady_ramp(x):
    # Independent reference: the servo's reference speed follows a command that steps up by one unit each period
    # h through a lag T (50 exact sub-steps a period); once steady, the trapezoid of the accelerations sampled just
    # before each step (what the momentum observer integrates) falls short of the period's mean acceleration (the
    # momentum difference over h) by the fraction c. Tolerance: rounding only (1e-9).
    T = stability.SERVO_LAG_S
    h, n = x * T, 50
    decay = math.exp(-h / n / T)
    v, a_before, v_start = 0.0, [], []
    for k in range(int(30.0 / x) + 10):  # the transient e^{-x k} is gone
        command = float(k + 1)
        a_before.append((command - 1.0 - v) / T)  # the sample at the period's start sees the last command
        v_start.append(v)
        for _ in range(n):
            v = command + (v - command) * decay
    mean = (v - v_start[-1]) / h
    trapezoid = 0.5 * (a_before[-1] + (command - v) / T)  # this period's two samples
    c = 1.0 - trapezoid / mean
    assert stability.sampled_inertia_fraction(h) == pytest.approx(c, rel=1e-9, abs=1e-12), (x, c)
    assert 0.0 < c < 1.0
