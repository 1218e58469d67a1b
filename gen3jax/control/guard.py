r"""Coupled-stability guard and variable admittance for hand guiding: pure ``jnp`` pieces of the Cartesian step.

**Oscillation guard.** The interaction force :math:`s` (the wrench estimate, moments divided by a
length so that every entry is in newtons, shape (6,)) is band-passed between :math:`f_1` (above
deliberate motion, 0.2-1.5 Hz) and :math:`f_2` (capped at a quarter of the control rate): a
first-order low-pass at :math:`f_2`, then a second-order high-pass at :math:`f_1`,
:math:`s^2/(s + \omega_1)^2 = 1 - 2\,\mathrm{lp} + \mathrm{lp}^2`, every stage exact at the samples
(:math:`\alpha(f) = 1 - e^{-2\pi f \Delta t}`),

.. math::

   y &\leftarrow y + \alpha(f_2)(s - y), \quad z_1 \leftarrow z_1 + \alpha(f_1)(y - z_1), \quad
   z_2 \leftarrow z_2 + \alpha(f_1)(z_1 - z_2), \qquad b = y - 2 z_1 + z_2 \\
   P &\leftarrow P + \alpha(f_P)(\lVert b \rVert^2 - P), \qquad r = \sqrt{P}
       && \text{band power, its RMS [N]}

(a ramp of force gives :math:`b = 0`; slow motion reaches :math:`b` only through its second
derivative, as :math:`\ddot s / \omega_1^2`).
The multiplier :math:`\ell = \log L \ge 0` of the virtual damping (:math:`D L`) and mass
(:math:`M L^{1/2}`) rises at a fixed rate while the band RMS is above its threshold, is held
between the two thresholds and relaxes toward 0 below the lower one:

.. math::

   r_{on} = r_0 + \rho\,\lVert z_2 \rVert, \qquad
   \ell \leftarrow \begin{cases} \min(\ell + \gamma \Delta t,\ \log L_{max}) & r > r_{on} \\
       \ell & r_{on}/2 < r \le r_{on} \\ \ell\, e^{-\Delta t / T_r} & r \le r_{on}/2 \end{cases}

The threshold grows with the slow force :math:`\lVert z_2 \rVert` (a firm push has more band
content than a light one, without oscillating). The guard cannot let an oscillation grow for long:
at :math:`L_{max}` the damping is far beyond what the stiffest hand destabilises (the loop gain
:math:`K_h / (D L \omega)` falls below 1 before the lags add up to 180 degrees), so the band power
stops growing, and it only relaxes once the power has fallen to a quarter of its threshold.

**Gradient of the switch.** The switch is hard in value (the law on the arm), but the hard ``where`` gives the
thresholds :math:`r_0, \rho` no gradient. :func:`guard_step` adds the logistic switch's weights,
:math:`\sigma((r - r_{on}) / w)` and :math:`\sigma((r - r_{on}/2) / (w/2))` with :math:`w = 0.1\, r_{on}`
(:data:`SWITCH_WIDTH_FRACTION`), on the branches' (gradient-stopped) values, minus themselves under
``stop_gradient`` (:func:`straight_through`): the value is bit for bit the hard switch's, its derivative with
respect to the thresholds and the signal is the smooth switch's (it falls as :math:`e^{-|r - r_{on}|/w}` away
from a switch), with respect to the branches' values (:math:`\gamma`, :math:`L_{max}`, :math:`T_r`) the
hard one's.

**Passivity of the variation.** :math:`M(t) \dot v + D(t) v = F` with the storage
:math:`S = \tfrac12 M v^2` gives :math:`F v = \dot S + (D - \tfrac12 \dot M) v^2`: it stays passive
while :math:`\dot M \le 2 D`. The mass grows as :math:`\dot M = \tfrac12 \gamma M` at most, so the
condition holds whenever :math:`\gamma \le 4 D / M` (checked by
:func:`gen3jax.control.cartesian.validate_cartesian_gains`); the damping may vary freely while it stays
positive.

**Passivity layer** (an energy tank on the port, :func:`tank_step`): the hand's wrench :math:`F` (as the
admittance takes it) and the arm's measured twist :math:`\dot x = J \dot q` give the port's power
:math:`p = F \cdot \dot x`; a passive arm returns at most the energy it was given:

.. math::

   E_k = \min\big(E_{k-1} + \tfrac12 (F_k + F_{k-1}) \cdot J (q_k - q_{k-1}),\ E_{max}\big)
       + \Delta t\, (1 - 1/P)\, \nu^\top D' \nu, \qquad
   P \ge 1 + \min\big((-E)_+ / E_0,\ L_{max} - 1\big),

(the port's energy over the period by the trapezoid rule on the measured motion, exact at any rate where the
power sampled once a period is not); a deficit :math:`E < 0` (energy the lags of the loop made: a growing
oscillation returns more to the hand than it took) multiplies the damping by :math:`P` at once, which relaxes
over :math:`T_r` (``guard_relax_s``) and the added dissipation refills the tank. The mass is not
touched (its growth would not be passive). Unlike the guard, which waits for band power, the tank acts on the
first cycle that returns energy, whatever its frequency (an oscillation at a slow rate's Nyquist frequency
is outside the guard's band).

**Variable damping** (intent): the power of the net virtual force on the virtual mass,
:math:`P_v = v \cdot (F - D v - K e)`, is positive while the person accelerates and negative while
they brake; the damping is scaled by

.. math::

   \iota = 1 - \beta \tanh(P_v / P_0), \qquad \beta \in [0, 1),

so it falls while the motion is sped up on purpose and rises when it is braked, between
:math:`(1 - \beta) D` and :math:`(1 + \beta) D`, never below a positive floor.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

RELAX_FRACTION = 0.5
"""The guard relaxes only below this fraction of its threshold (hysteresis)."""

SWITCH_WIDTH_FRACTION = 0.1
"""Width of the smooth switch that gives the guard's thresholds a gradient, as a fraction of each threshold [1]."""

SWITCH_WIDTH_FLOOR_N = 1e-3
"""Least width of that switch [N] (a zero threshold keeps a finite slope)."""

POWER_FLOOR_N2 = 1e-12
"""Band power [N^2] below which the smooth switch takes no gradient from the signal (sqrt's slope is infinite at 0)."""


class GuardState(NamedTuple):
    """State of the oscillation guard (shapes (6,) or ())."""

    fast: Any
    """Low-pass of the signal at the band's upper edge [N], shape (6,)."""
    slow1: Any
    """First stage of the low-pass at the band's lower edge [N], shape (6,)."""
    slow2: Any
    """Second stage of it [N], shape (6,)."""
    power: Any
    """Low-passed power of the band [N^2], shape ()."""
    log_level: Any
    """Logarithm of the damping multiplier, >= 0, shape ()."""


def _alpha(f_hz, dt):
    return 1.0 - jnp.exp(-2.0 * jnp.pi * f_hz * dt)


def smooth_step(x, width):
    """Logistic step 1 / (1 + exp(-x / width)) in [0, 1], written with tanh (every backend has it); shapes broadcast."""
    return 0.5 + 0.5 * jnp.tanh(0.5 * x / width)


def switch_weight(signal, threshold):
    """Weight in [0, 1] of the smooth switch at ``threshold``: :func:`smooth_step` of ``signal - threshold`` over the
    width ``max(SWITCH_WIDTH_FRACTION * threshold, SWITCH_WIDTH_FLOOR_N)`` (same units as both); shapes broadcast."""
    return smooth_step(signal - threshold, jnp.maximum(SWITCH_WIDTH_FRACTION * threshold, SWITCH_WIDTH_FLOOR_N))


def straight_through(hard, soft):
    """``hard`` in value, bit for bit (it adds ``soft - stop_gradient(soft)``, exactly 0; a non-finite ``soft``, from
    a NaN signal, is taken as 0), the gradient of ``hard`` plus that of ``soft``; shapes broadcast."""
    soft = jnp.where(jnp.isfinite(soft), soft, 0.0)
    return hard + (soft - jax.lax.stop_gradient(soft))


def guard_init(signal) -> GuardState:
    """The guard at the first sample: every filter at ``signal`` [N], shape (6,); no band power, multiplier 1."""
    signal = jnp.asarray(signal)
    zero = jnp.zeros((), signal.dtype)
    return GuardState(fast=signal, slow1=signal, slow2=signal, power=zero, log_level=zero)


def band_edges(band_hz, dt):
    """(f1, f2) [Hz] of the band: ``band_hz`` (2,) with the upper edge capped at a quarter of 1/dt."""
    return band_hz[0], jnp.minimum(band_hz[1], 0.25 / dt)


def guard_step(state: GuardState, signal, dt, band_hz, power_hz, threshold, ratio, rate, relax_s,
               level_max) -> GuardState:
    """One sample of the guard (module docstring).

    Args:
      state: the previous :class:`GuardState`.
      signal: the interaction force [N], shape (6,).
      dt: control period [s] (static or traced).
      band_hz: (f1, f2) [Hz], shape (2,); power_hz: cut-off of the power's low-pass f_P [Hz].
      threshold: r_0 [N]; ratio: rho [1] of the slow force; rate: gamma [1/s]; relax_s: T_r [s];
        level_max: L_max [1] (all shape ()).
    """
    f1, f2 = band_edges(band_hz, dt)
    fast = state.fast + _alpha(f2, dt) * (signal - state.fast)
    a1 = _alpha(f1, dt)
    slow1 = state.slow1 + a1 * (fast - state.slow1)
    slow2 = state.slow2 + a1 * (slow1 - state.slow2)
    band = fast - 2.0 * slow1 + slow2
    power = state.power + _alpha(power_hz, dt) * (jnp.sum(band * band) - state.power)
    rms = jnp.sqrt(power)
    r_on = threshold + ratio * jnp.sqrt(jnp.sum(slow2 * slow2) + 1e-12)
    up = jnp.minimum(state.log_level + rate * dt, jnp.log(level_max))
    relax = state.log_level * jnp.exp(-dt / relax_s)
    hard = jnp.where(rms > r_on, up, jnp.where(rms > RELAX_FRACTION * r_on, state.log_level, relax))
    # the switch's gradient: a logistic one's weights on the branches' values (their own gradient is the hard one's)
    rms_soft = jnp.sqrt(jnp.maximum(power, POWER_FLOOR_N2))  # no infinite slope at zero power (a still hand)
    on, hold = switch_weight(rms_soft, r_on), switch_weight(rms_soft, RELAX_FRACTION * r_on)
    sg = jax.lax.stop_gradient
    soft = on * sg(up) + (1.0 - on) * (hold * sg(state.log_level) + (1.0 - hold) * sg(relax))
    log_level = straight_through(hard, soft)
    return GuardState(fast=fast, slow1=slow1, slow2=slow2, power=power, log_level=log_level)


def band_rms(state: GuardState):
    """RMS of the band-passed interaction force [N], shape ()."""
    return jnp.sqrt(state.power)


def level(state: GuardState):
    """The damping multiplier L >= 1, shape ()."""
    return jnp.exp(state.log_level)


def tank_step(tank, energy_j, passive_log, dt, tank_max, energy0_j, level_max, relax_s):
    r"""The passivity layer's energy tank before the step: (E [J], the damping multiplier P >= 1, log P), shape ().

    .. math::

       E \leftarrow \min(E + \Delta E,\ E_{max}), \qquad
       \log P \leftarrow \max\big(\log(1 + \min((-E)_+ / E_0,\ L_{max} - 1)),\ e^{-\Delta t / T_r} \log P\big)

    ``tank`` E [J] (the last :func:`tank_credit`), ``energy_j`` Delta E [J] the port's energy over the period
    (> 0 while the hand does work on the arm), ``passive_log`` the last log P, ``tank_max`` E_max [J],
    ``energy0_j`` E_0 [J] > 0, ``level_max`` L_max [1], ``relax_s`` T_r [s]. A passive arm gives back at most
    what it was given: a deficit (E < 0) is energy that the loop's lags made; the damping grows with it at once
    and relaxes over T_r (a refill within a cycle of the oscillation does not undo it).
    """
    tank = jnp.minimum(tank + energy_j, tank_max)
    demand = jnp.log(1.0 + jnp.minimum(jnp.maximum(-tank, 0.0) / energy0_j, level_max - 1.0))
    passive_log = jnp.maximum(demand, passive_log * jnp.exp(-dt / relax_s))
    return tank, jnp.exp(passive_log), passive_log


def tank_credit(tank, dissipated_w, dt, tank_max):
    """The tank after the step [J], shape (): E + dt times what the added damping dissipated [W] (>= 0), <= E_max."""
    return jnp.minimum(tank + dt * dissipated_w, tank_max)


def intent_scale(power_w, reference_w, beta):
    """Damping scale 1 - beta tanh(P_v / P_0) [1] (module docstring): < 1 while accelerating, > 1 while braking.

    ``power_w`` P_v [W], ``reference_w`` P_0 [W] > 0, ``beta`` in [0, 1); shapes broadcast.
    """
    return 1.0 - beta * jnp.tanh(power_w / reference_w)
