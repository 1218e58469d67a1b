"""The phase margin of the linearised Cartesian loop with a hand gripping it, and the lightest feel it allows.

:func:`phase_margin_deg` is one translation axis of the loop (virtual mass and damping, observer,
filter, the servo's lag and the transport delay, the hand's spring-damper);
:func:`lightest_stable` searches the least damping (and its mass) that keeps a margin. ``gen3jax
bench feel`` reports both over its hands (:func:`gen3jax.bench.feel.margins`,
:func:`gen3jax.bench.feel.bounds`).
"""

from __future__ import annotations

import math

import numpy as np


def phase_margin_deg(mass, damping, rate_hz, hand_k, hand_d, cutoff_hz, observer_gain, servo_lag_s,
                     delay_periods: int = 0) -> float:
    r"""Phase margin [deg] of one translation axis of the Cartesian loop with a hand gripping it.

    .. math::

       L(s) = \frac{K_h + D_h s}{s (M s + D)}\, \frac{K_O}{s + K_O}\, \frac{\omega_c}{s + \omega_c}\,
              \frac{e^{-s T_d}}{T_s s + 1}, \qquad T_d = (n/2 + 1 + \text{delay})\,\Delta t_{phys}

    (:math:`n` physics periods per control period: half a period of hold, one of transport). The
    margin at the highest gain crossover; -180 where the loop gain stays above 1 at 10^4 rad/s.
    """
    return float(_phase_margins(np.atleast_1d(mass), damping, rate_hz, hand_k, hand_d, cutoff_hz, observer_gain,
                                servo_lag_s, delay_periods)[0])


def _phase_margins(masses, damping, rate_hz, hand_k, hand_d, cutoff_hz, observer_gain, servo_lag_s,
                   delay_periods: int = 0, n_freq: int = 20000):
    """:func:`phase_margin_deg` of several masses (m,) at once [deg], shape (m,)."""
    w = np.logspace(-1, 4, n_freq)
    s = 1j * w
    n = round(1000.0 / rate_hz)
    T_d = (0.5 * n + 1 + delay_periods) * 1e-3
    wc = 2 * np.pi * cutoff_hz
    rest = ((hand_k + hand_d * s) / s * observer_gain / (s + observer_gain) * wc / (s + wc)
            * np.exp(-s * T_d) / (servo_lag_s * s + 1))
    L = rest[None, :] / (np.asarray(masses, float)[:, None] * s[None, :] + damping)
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


def lightest_stable(rate_hz: float, hand_k: float, hand_d: float, cutoff_hz: float, observer_gain: float,
                    margin_deg: float = 30.0) -> tuple[float, float]:
    """(D [N s/m], M [kg]) of the lightest feel with a phase margin >= ``margin_deg``: the smallest damping
    for which some mass on a grid (0.05-20 kg) keeps it, with that mass."""
    from gen3jax.sim import servo

    masses = np.geomspace(0.05, 20.0, 40)
    for d in np.geomspace(5.0, 2000.0, 120):
        pm = _phase_margins(masses, d, rate_hz, hand_k, hand_d, cutoff_hz, observer_gain, servo.TAU_LAG,
                            n_freq=4000)
        ok = np.flatnonzero(pm >= margin_deg)
        if len(ok):
            return float(d), float(masses[ok[0]])
    return math.nan, math.nan
