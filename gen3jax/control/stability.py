r"""The linearised stability of hand guiding at a control rate: the maths the laws derive their gains from.

One translation axis of the Cartesian loop with a hand gripping the tool (virtual mass M and damping D, the
observer's first-order lag :math:`K_O`, the wrench filter :math:`\omega_c`, the servo's lag :math:`T_s`, the
feedback delay :math:`T_d`, the hand's spring-damper :math:`K_h, D_h`):

.. math::

   L(s) = \frac{K_h + D_h s}{s (M s + D)}\, \frac{K_O}{s + K_O}\, \frac{\omega_c}{s + \omega_c}\,
          \frac{e^{-s T_d}}{T_s s + 1}, \qquad T_d = (n/2 + 1 + \text{delay})\,\Delta t_{phys}

(:math:`n` physics periods of :data:`PHYSICS_DT` per control period: half a period of hold, one of transport).
:func:`phase_margin_deg` is its margin at the highest gain crossover; :func:`lightest_stable` the least damping
(and its mass) that keeps a margin; :func:`lightest_damping` the same at a given mass, by bisection.

The hold where dropped, :math:`v = -k_h (q - q_{hold})`, closes :math:`k_h e^{-s T_d} / (s (T_s s + 1))`
around each joint; :func:`hold_margin_deg` is its margin at :math:`\omega = k_h` (the crossover without the lag,
a lower bound on the margin) and :func:`largest_hold_gain` the largest gain that keeps one.

:func:`sampled_inertia_fraction`: the share of the arm's own rate of momentum that a momentum observer sampled once a
control period reads as a push behind the lagged servo (a negative mass this loop does not hold; the Cartesian law
takes it out of its estimate up to periods of the servo's lag).

:func:`noise_gain`: how much of the torque sensors' white noise of one sample reaches the wrench after the
momentum observer (trapezoid input, exact first-order residual) and the wrench filter, an RMS ratio.

Plain ``numpy`` (the gains are derived once per rate, not traced). ``gen3jax bench feel`` prints the same
margins and bounds (:mod:`gen3jax.bench.loop_margin`).
"""

from __future__ import annotations

import math

import numpy as np

SERVO_LAG_S = 0.025
"""Lag of the arm's speed servo the design assumes [s] (Kortex-like; the simulated arm's :mod:`gen3jax.sim.servo`)."""
PHYSICS_DT = 1e-3
"""Period of the arm's own loop [s] (1 kHz), the unit of the feedback delay."""
TORQUE_NOISE_NM = 0.2
"""White noise of one torque reading the designs assume [N m] (the simulated arm's :mod:`gen3jax.sim.sensors`)."""
SOFT_DESIGN_HAND = (400.0, 30.0)
"""The grip the Cartesian law's damping is designed for at control periods longer than the servo's lag (20 Hz and
slower): (K_h [N/m], D_h [N s/m]). There the lightest stable damping grows about in proportion to the hand's
stiffness (the loop gain of one sample is K_h dt / D), so a design for a 1000 N/m grip is two to three times heavier
than a soft one allows; stiffer grips are the oscillation guard's and the passivity layer's."""
BOUND_MARGIN_DEG = 30.0
"""The phase margin of the lightest stable feel ``gen3jax bench feel`` prints (its ``bounds``) [deg]; a law designed
with it at :data:`SOFT_DESIGN_HAND` sits at the printed bound of that hand."""


def sampled_inertia_fraction(dt: float, servo_lag_s: float = SERVO_LAG_S) -> float:
    r"""The share [1] of the arm's own rate of momentum that a momentum observer sampled every ``dt`` [s] reads as an
    external torque, behind a speed servo of lag ``servo_lag_s`` [s]: :math:`c = 1 - x / (e^x - 1)`, :math:`x = \Delta
    t / T_s` (0.02 at 1 kHz, 0.19 at 100 Hz, 0.42 at 40 Hz, 0.69 at 20 Hz, 0.93 at 10 Hz).

    After each command step the servo's reference accelerates as :math:`a_0 e^{-t / T_s}`, so the torque that
    drives the arm is largest just after a sample and smallest just before the next one, where the sensors are
    read: in a steady ramp the trapezoid of the sampled torques is :math:`x / (e^x - 1)` of their mean, which the
    momentum difference :math:`(p_k - p_{k-1}) / \Delta t` holds in full. The rest, :math:`c\,\Delta p / \Delta t`,
    is read as a push along the arm's own acceleration: a negative mass in the loop (:math:`c\,\Lambda`, 0.8-2 kg
    at Home at 40 Hz) that feeds the admittance's own motion back as force."""
    x = dt / servo_lag_s
    return float(x / 2.0 if x < 1e-6 else 1.0 - x / math.expm1(x))


def feedback_delay_s(rate_hz: float, delay_periods: int = 0) -> float:
    """T_d [s]: half a control period of hold, one physics period of transport, ``delay_periods`` more."""
    n = round(1.0 / (rate_hz * PHYSICS_DT))
    return (0.5 * n + 1 + delay_periods) * PHYSICS_DT


def phase_margins(masses, damping, rate_hz, hand_k, hand_d, cutoff_hz, observer_gain,
                  servo_lag_s=SERVO_LAG_S, delay_periods: int = 0, n_freq: int = 20000):
    """:func:`phase_margin_deg` of several masses (m,) [kg] at once [deg], shape (m,)."""
    w = np.logspace(-1, 4, n_freq)
    s = 1j * w
    wc = 2 * np.pi * cutoff_hz
    rest = ((hand_k + hand_d * s) / s * observer_gain / (s + observer_gain) * wc / (s + wc)
            * np.exp(-s * feedback_delay_s(rate_hz, delay_periods)) / (servo_lag_s * s + 1))
    masses = np.atleast_1d(np.asarray(masses, float))
    L = rest[None, :] / (masses[:, None] * s[None, :] + damping)
    mag = np.abs(L)
    phase = np.degrees(np.unwrap(np.angle(L), axis=1))  # from -90 degrees at low frequency, falling
    out = np.full(len(masses), 180.0)
    for i in range(len(masses)):
        cross = np.flatnonzero((mag[i, :-1] >= 1) & (mag[i, 1:] < 1))
        if mag[i, -1] >= 1:
            out[i] = -180.0
        elif len(cross):
            out[i] = 180.0 + phase[i, cross[-1]]
    return out


def phase_margin_deg(mass, damping, rate_hz, hand_k, hand_d, cutoff_hz, observer_gain, servo_lag_s=SERVO_LAG_S,
                     delay_periods: int = 0) -> float:
    """Phase margin [deg] of one translation axis of the Cartesian loop (module docstring) with a hand gripping
    it: mass [kg], damping [N s/m], rate [Hz], hand_k [N/m], hand_d [N s/m], cutoff [Hz], observer_gain [1/s],
    servo lag [s]. -180 where the loop gain stays above 1 at 10^4 rad/s."""
    return float(phase_margins(mass, damping, rate_hz, hand_k, hand_d, cutoff_hz, observer_gain, servo_lag_s,
                               delay_periods)[0])


def lightest_stable(rate_hz: float, hand_k: float, hand_d: float, cutoff_hz: float, observer_gain: float,
                    margin_deg: float = 30.0, servo_lag_s: float = SERVO_LAG_S) -> tuple[float, float]:
    """(D [N s/m], M [kg]) of the lightest feel with a phase margin >= ``margin_deg``: the smallest damping
    for which some mass on a grid (0.05-20 kg) keeps it, with that mass (NaN, NaN: none up to 2000 N s/m)."""
    masses = np.geomspace(0.05, 20.0, 40)
    for d in np.geomspace(5.0, 2000.0, 120):
        pm = phase_margins(masses, d, rate_hz, hand_k, hand_d, cutoff_hz, observer_gain, servo_lag_s, n_freq=4000)
        ok = np.flatnonzero(pm >= margin_deg)
        if len(ok):
            return float(d), float(masses[ok[0]])
    return math.nan, math.nan


def lightest_damping(rate_hz: float, hand_k: float, hand_d: float, cutoff_hz: float, observer_gain: float,
                     mass: float, margin_deg: float, servo_lag_s: float = SERVO_LAG_S) -> float:
    """The least damping [N s/m] (within 0.1 %, in [1, 5000]) whose loop keeps ``margin_deg`` with a hand
    (hand_k [N/m], hand_d [N s/m]) at the virtual ``mass`` [kg]: bisection in log D (the margin grows with D
    over that range; 5000 where even that is short of it)."""

    def ok(d):
        return phase_margins(mass, d, rate_hz, hand_k, hand_d, cutoff_hz, observer_gain, servo_lag_s)[0] >= margin_deg

    lo, hi = 1.0, 5000.0
    if ok(lo):
        return lo
    if not ok(hi):
        return hi
    while hi / lo > 1.001:
        mid = math.sqrt(lo * hi)
        lo, hi = (lo, mid) if ok(mid) else (mid, hi)
    return hi


def hold_margin_deg(gain: float, rate_hz: float, servo_lag_s: float = SERVO_LAG_S) -> float:
    """Phase margin [deg] of the hold where dropped, v = -gain (q - q_hold) [1/s], through the servo's lag and the
    feedback delay, at omega = gain: 90 - gain T_d - atan(gain T_s) in degrees (module docstring)."""
    return 90.0 - math.degrees(gain * feedback_delay_s(rate_hz)) - math.degrees(math.atan(gain * servo_lag_s))


def largest_hold_gain(rate_hz: float, ceiling: float, margin_deg: float, servo_lag_s: float = SERVO_LAG_S) -> float:
    """The largest hold gain [1/s] <= ``ceiling`` whose :func:`hold_margin_deg` is >= ``margin_deg`` (bisection,
    within 0.1 %)."""
    if hold_margin_deg(ceiling, rate_hz, servo_lag_s) >= margin_deg:
        return float(ceiling)
    lo, hi = 0.0, float(ceiling)
    while hi - lo > 1e-3 * ceiling:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if hold_margin_deg(mid, rate_hz, servo_lag_s) >= margin_deg else (lo, mid)
    return lo


def noise_gain(cutoff_hz: float, observer_gain: float, dt: float, n_taps: int = 4000) -> float:
    r"""RMS of the wrench filter's output over that of the white torque noise of one sample [1]: the impulse
    response :math:`h` of the observer's trapezoid input :math:`\tfrac12 (1 + z^{-1})`, its residual
    :math:`(1 - a)/(1 - a z^{-1})`, :math:`a = e^{-K_O \Delta t}`, and the low-pass
    :math:`\alpha / (1 - (1 - \alpha) z^{-1})`, :math:`\sqrt{\sum h_k^2}` over ``n_taps`` samples."""
    a = math.exp(-observer_gain * dt)
    alpha = 1.0 - math.exp(-2.0 * math.pi * cutoff_hz * dt)
    k = np.arange(n_taps)
    h = np.convolve(np.convolve([0.5, 0.5], (1.0 - a) * a**k)[:n_taps], alpha * (1.0 - alpha) ** k)[:n_taps]
    return float(np.sqrt(np.sum(h * h)))


def damping_scale(rate_hz: float, cutoff_hz: float, observer_gain: float, mass: float, hand=(1000.0, 30.0),
                  margin_deg: float = 45.0, servo_lag_s: float = SERVO_LAG_S) -> float:
    """How much more damping [1] the loop needs at ``rate_hz`` than at 1 kHz to keep ``margin_deg`` with ``hand``
    ((K_h [N/m], D_h [N s/m])), through the same filter [Hz], observer [1/s] and virtual mass [kg]: the ratio of
    :func:`lightest_damping` at the two rates (1 at 1 kHz, >= 1 below it)."""
    at = lightest_damping(rate_hz, *hand, cutoff_hz, observer_gain, mass, margin_deg, servo_lag_s)
    fast = lightest_damping(1.0 / PHYSICS_DT, *hand, cutoff_hz, observer_gain, mass, margin_deg, servo_lag_s)
    return max(1.0, at / fast)


def joint_phase_margins(inertia, damping, reach_sq, rate_hz: float, hand=(1000.0, 30.0), cutoff_hz: float = 5.0,
                        observer_gain: float = 50.0, servo_lag_s: float = SERVO_LAG_S):
    r"""Phase margins [deg], shape (7,), of the same loop applied per joint of a joint-space admittance: virtual
    inertia ``inertia`` [kg m^2] (7,) and damping ``damping`` [N m s/rad] (7,), the hand's spring-damper
    ``hand`` ((K_h [N/m], D_h [N s/m]) at the tool) reflected to each joint through its squared reach
    :math:`r_j^2 = |J_{v,j}|^2` [m^2] (7,) (:math:`K_h r_j^2` [N m/rad], :math:`D_h r_j^2` [N m s/rad]: the tool's
    linear speed per unit speed of that joint alone), the torque filter [Hz] and observer [1/s]. 180 where the hand
    does not reach the joint."""
    return np.array([phase_margin_deg(m, d, rate_hz, hand[0] * r, hand[1] * r, cutoff_hz, observer_gain, servo_lag_s)
                     for m, d, r in zip(np.asarray(inertia, float), np.asarray(damping, float),
                                        np.asarray(reach_sq, float), strict=True)])


def joint_lightest_damping(inertia, reach_sq, margins_deg, rate_hz: float, hand=(1000.0, 30.0),
                           cutoff_hz: float = 5.0, observer_gain: float = 50.0, servo_lag_s: float = SERVO_LAG_S):
    """The least damping per joint [N m s/rad], shape (7,), whose loop (:func:`joint_phase_margins`) keeps
    ``margins_deg`` (7,) [deg] at ``rate_hz`` (:func:`lightest_damping` per joint, within 0.1 %; 1 where the hand
    does not reach the joint, the bisection's floor)."""
    return np.array([lightest_damping(rate_hz, hand[0] * r, hand[1] * r, cutoff_hz, observer_gain, m, p, servo_lag_s)
                     for m, r, p in zip(np.asarray(inertia, float), np.asarray(reach_sq, float),
                                        np.asarray(margins_deg, float), strict=True)])
