r"""Cartesian admittance at the tool: the law ``"cartesian"`` (:func:`gen3jax.control.step.controller_step`).

The hand's wrench at the tool flange drives a virtual mass-damper (optional spring) for
translation and rotation in a frame the user picks (``ControllerConfig(frame="base" | "tool")``),
whose twist becomes joint speeds through limit-weighted, damped pseudo-inverses, translation first;
the elbow (the seventh degree of freedom) moves in the null space only when pushed itself. Same
inputs, outputs, fault handling and jit/vmap/grad behaviour as the joint-space law; output
``"velocity"`` only.

Per sample (period :math:`\Delta t`; :math:`r` the external-torque estimate of
:mod:`gen3jax.control.observer`, :math:`b` its start-up offset, :func:`~gen3jax.control.observer.zeroing_step`;
:math:`J` the 6x7 tool Jacobian in the base frame, rows :math:`J_t` linear and :math:`J_r` angular,
:math:`W_R_T` the tool's orientation):

.. math::

   \tau &= r - b - \iota && \text{zeroed estimate [N m], less the sampled inertia } \iota
       \text{ (:func:`inertial_push`)} \\
   \lambda^2 &= \lambda_{max}^2 \big(1 - \sigma_{min}^2(J) / \sigma_0^2\big)_+
       && \text{grows near a singularity} \\
   F &= (J J^\top + \lambda^2 I)^{-1} J \tau
       && \text{wrench at the tool [N; N m], base frame} \\
   F_f &\leftarrow F_f + \alpha (F - F_f)
       && \text{low-pass, } \alpha = 1 - e^{-2\pi f_c \Delta t} \\
   \tilde F &= \big(\mathrm{dz}(f_f;\, s_f d_f, s_f w_f),\ \mathrm{dz}(m_f;\, s_m d_m, s_m w_m)\big), \quad
       \mathrm{dz}(x; d, w) = \mathrm{db}(\lVert x \rVert; d, w)\, x / \lVert x \rVert
       && \text{radial dead zone, exactly 0 inside } s (d - w) \\
   s_f &= \max\big(1, \lVert A_f \rVert_2 / n_f\big), \quad s_m = \max\big(1, \lVert A_m \rVert_2 / n_m\big)
       && A = (J J^\top + \lambda^2 I)^{-1} J, \text{ rows } A_f, A_m
       \text{ (:func:`~gen3jax.control.task_space.noise_scale`)} \\
   D' &= D\, L\, i\, P\, E, \quad M' = M \sqrt{L}
       && \text{guard } L \ge 1, \text{ intent } i, \text{ passivity } P \ge 1
       \ (:mod:`gen3jax.control.guard`), \text{ edge } E \ge 1 \ (:func:`edge_scale`) \\
   \nu^{*} &= \frac{M' \nu_0 + \Delta t\,(R^\top \tilde F - K\, R^\top e)}{M' + \Delta t D' + \Delta t^2 K}
       && M \dot\nu + D \nu + K e = F, \text{ per axis, frame } R

:math:`R` is the identity (frame ``"base"``) or :math:`W_R_T` (``"tool"``); :math:`\nu` the
virtual twist [m/s; rad/s] in that frame, :math:`(v^*, \omega^*) = R \nu^*` in the base frame;
:math:`n_f, n_m` (:data:`~gen3jax.control.task_space.NOISE_GAIN_HOME`) the noise gains of the estimate at
Home, so that the dead
zone grows where the estimate amplifies the torque sensors' noise more (near a singularity); while the
arm moves under a sustained push (the guard's slow force, low-passed at :math:`f_1`, beyond
:math:`s_f (d_f - w_f)`), :math:`s_f` is multiplied by :math:`\kappa` = :data:`SLIDE_FRACTION`: like sliding
friction below static friction, a hand that brings the arm to rest leaves less force on it (which the
servo's compliance gives back as a spring-back at the let-go), and noise alone still starts nothing;
:math:`e = (p - p_a,\ \log(R_T R_a^\top)^\vee)` the pose offset from the anchor (the start pose),
used only with :math:`K > 0` (default 0: no spring). Joint speeds, with
:math:`A^\#_W = W^{-1} A^\top (A W^{-1} A^\top + \lambda^2 I)^{-1}`:

.. math::

   \dot q_t &= J_t{}^\#_W\, v^*, \quad N_t = I - J_t{}^\#_W J_t
       && \text{translation, first} \\
   \dot q_r &= N_t\, (J_r N_t)^\#_W\, (\omega^* - J_r \dot q_t)
       && \text{rotation, in what translation leaves free (damped also by its own } \sigma_{min}) \\
   \dot q_n &= N\, \mathrm{dz}\big(\mathrm{lp}(\tau - J^\top F);\, d_n, w_n\big) / D_n
       && \text{elbow: null-space admittance, } N \text{ the null space of both}

A pure translation with the orientation held needs more joint speed than the arm has in places
(20 cm in 1 s along y at Home: 1.2 times the wrist's limit), so the rotation is the part that
yields. Then the joint limits, both stages by the saturation in the null space
(:func:`~gen3jax.control.task_space.saturated_speeds`, Flacco, De Luca and Khatib 2012: the joint that
overshoots its bound most is frozen at it and both tasks are solved again with the others, up to
:data:`~gen3jax.control.task_space.SATURATION_ROUNDS` joints), from the last command :math:`v_0`
(:func:`limited_speeds`):

.. math::

   u &= \mathrm{SNS}\big(v^*, \omega^*, \dot q_n + \dot q_h;\ \underline v, \overline v\big)
       && \text{the target within the speed and braking bounds} \\
   v &= \mathrm{clip}\Big(v_0 + \mathrm{SNS}\big(J_t (u - v_0), J_r (u - v_0), N (u - v_0);\
       \pm \Delta t\, \ddot q_{max}\big);\ \underline v, \overline v\Big)
       && \text{the change to it within each joint's acceleration} \\
   \nu_0 &\leftarrow R^\top J v
       && \text{the twist the arm is sent: no wind-up}

so the motion a braked joint (or one at its speed or acceleration limit) cannot take goes to the others,
the translation first, and what none can take is left undone: against a limit the tool stops and the hand's
force rises as against a wall, with no overshoot of any bound (the wrist used to take the braked joint's
motion, overshoot its speed bound under the hand's pull and stop the arm);
with :math:`\underline v, \overline v` of :func:`~gen3jax.control.task_space.braking_bounds`: those of
:func:`gen3jax.control.shaping.speed_bounds` (zero toward a limit at it), tightened to
:math:`\sqrt{2 a \delta + (a T)^2} - a T` so that a servo with lag :math:`T` braking at :math:`a`
stops at the limit; a joint brakes to rest at its limit and no force ever pushes it away. The
one exception is the hold where dropped (``hold_gain``): it may return a joint toward the pose
:math:`q_{hold}` where the hand let go, braking at it by the same law, since that pose was measured
inside the limits (a hand that pressed the arm against a limit leaves the servo's deflection, which
springs back at the let-go).

Weights (Chan and Dubey's weighted least norm, made one-sided):
:math:`W = \mathrm{diag}(w)`, :math:`w_j = 1 + c\,(z - \delta_j)_+ / \delta_j` on joints 2, 4, 6
where the wanted motion (:math:`J^\top R \nu^*`) drives joint j toward its limit at distance
:math:`\delta_j` (1 otherwise): a joint near its limit gives way to the others. Weights only
redistribute a motion; with no wrench the twist, and so every joint speed, is exactly zero: no
limit avoidance moves a released arm.

Stability: the virtual dynamics are integrated semi-implicitly, :math:`\nu^* = a \nu_0 + \dots`
with :math:`a = M'/(M' + \Delta t D' + \Delta t^2 K) \in [0, 1)` for any gains and rate (explicit
Euler diverges once :math:`D \Delta t / M > 2`); every limit is a non-expansive map of the
command. The coupled loop with the hand (a spring :math:`K_h` with damper :math:`D_h`) through
the servo's lag :math:`T_s` is, for one axis and no other lag,
:math:`M T_s s^3 + (M + D T_s) s^2 + (D + D_h) s + K_h`, stable (Routh) iff

.. math::

   (M + D T_s)(D + D_h) > M\, T_s\, K_h,

so a light mass is the stable choice at 1 kHz; the filters, the observer and the feedback delay
add lag on top (``gen3jax bench feel`` prints the phase margins), and the guard raises :math:`D`
and :math:`M` when a grip is stiffer than the design allows.

Passivity (:func:`gen3jax.control.guard.tank_step`): an energy tank on the port, the dead-zoned wrench
times the tool's measured motion over each period; a deficit (the arm gave the hand more than it took: the
lags of a loop with a stiff or braced grip, at any frequency) multiplies :math:`D'` at once, relaxing over
``guard_relax_s``. Gains per control period: :func:`rate_design` (:mod:`gen3jax.control.stability`).

Start-up zeroing (``ControllerConfig.zero_s``): until the estimate has been steady over the window,
the command is zero and nothing is integrated (``state.zero.guiding`` is 0).

Example::

    config = ControllerConfig(mode="cartesian", frame="base", dt=1e-3)
    gains = default_cartesian_gains(model)
    step = make_step(model, config)
    state = init_state(model, config, gains, robot.read())
    state, qd_cmd = step(gains, state, robot.read())

References: ros2_controllers ``admittance_controller`` (Cartesian M, D, K); Chiaverini 1997 (damped
least squares with a singular-value dependent damping); Chan and Dubey 1995 (weighted least-norm
limit avoidance); Ficuciello et al. 2015 (the null space of a redundant arm in admittance control);
Keemink et al. 2018 (admittance against delay and filtering); Lecours et al. 2012 (variable
admittance from intent); Dimeas and Aspragathos 2016 (online instability detection).
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from gen3jax import kinematics
from gen3jax.control import guard as osc_guard
from gen3jax.control import observer as torque_observer
from gen3jax.control import stability, task_space
from gen3jax.control.law import Bound, ControlLaw, ControllerState, Sample, Tuning, check_fields
from gen3jax.control.shaping import low_pass_alpha
from gen3jax.model.types import N_JOINTS, Model

FRAMES = ("base", "tool")
ZERO_S = 0.4
"""Default start-up zeroing window of mode ``"cartesian"`` [s]."""
BRAKE_FRACTION = 0.5
"""Braking toward a position limit at this fraction of ``accel_max``
(:func:`~gen3jax.control.task_space.braking_bounds`)."""
SLIDE_FRACTION = 2.0 / 3.0
"""The force's dead zone of an arm already moving, as a fraction of that of an arm at rest (like sliding friction below
static friction): a hand that brings the arm to rest leaves less force on it (the servo gives it back as a
spring-back at the let-go), while sensor noise alone still cannot start a motion."""
ROTATION_SINGULAR_VALUE = 0.3
"""sigma_0 of the rotation stage [1]: the smallest singular value of J_r N_t (the rotation left free by the
translation) below which its least squares are damped; 0.43 at Home, 0.41 8 degrees from j4's limit, 0.16-0.2
within 4 degrees of the wrist's singularity (j6 = 0)."""
ROTATION_SINGULAR_DAMPING = 0.2
"""lambda_max of the rotation stage [1]."""
BRAKE_LAG_S = 0.03
"""Lag of the arm's speed servo that the braking allows for [s] (Kortex-like: 25 ms, :mod:`gen3jax.sim.servo`)."""


class CartesianGains(NamedTuple):
    """Gains of mode ``"cartesian"`` (a pytree: every field may be traced, batched or differentiated)."""

    mass: Any
    """Virtual mass [kg] (x, y, z) and rotational inertia [kg m^2] (about x, y, z), shape (6,)."""
    damping: Any
    """Virtual damping [N s/m] (x, y, z) and [N m s/rad] (about x, y, z), shape (6,)."""
    stiffness: Any
    """Virtual stiffness toward the anchor pose [N/m] and [N m/rad], shape (6,) (0: off, the default)."""
    deadband: Any
    """Radius of the dead zone of the force [N] and of the moment [N m], shape (2,)."""
    deadband_width: Any
    """Half-width of its smooth edge [N], [N m], shape (2,); <= deadband keeps a true dead zone."""
    cutoff_hz: Any
    """Cut-off of the first-order low-pass on the wrench [Hz], shape ()."""
    singular_value: Any
    """sigma_0: smallest singular value of J below which the least squares are damped [m/rad], shape ()."""
    singular_damping: Any
    """lambda_max: damping of the least squares at a singularity [m/rad], shape ()."""
    null_damping: Any
    """D_n: damping of the elbow's null-space motion [N m s/rad], shape ()."""
    null_deadband: Any
    """Radius of the dead zone of the residual (elbow) torque [N m], shape ()."""
    null_deadband_width: Any
    """Half-width of its smooth edge [N m], shape ()."""
    limit_weight: Any
    """c of the limit weights w = 1 + c (z - delta)_+ / delta [1], shape () (0: plain pseudo-inverse)."""
    limit_zone: Any
    """Zone inside each position limit where weights and speed bounds act [rad], shape (3,) (joints 2, 4, 6)."""
    speed_fraction: Any
    """Joint speed limit as a fraction of the model's ``qd_max``, shape (7,), in (0, 1]."""
    accel_max: Any
    """Joint acceleration limit of the command [rad/s^2], shape (7,)."""
    observer_gain: Any
    """Momentum-observer gain K_O [1/s], shape (7,) (observer ``"momentum"``)."""
    zero_tol: Any
    """Zeroing: largest departure of the estimate from its window mean [N m], shape (7,)."""
    zero_speed: Any
    """Zeroing: largest joint speed of an arm at rest [rad/s], shape ()."""
    guard_band_hz: Any
    """Oscillation band (f1, f2) [Hz], shape (2,); f2 is capped at a quarter of the control rate."""
    guard_power_hz: Any
    """Cut-off of the band power's low-pass [Hz], shape ()."""
    guard_threshold: Any
    """Band RMS above which the guard raises damping and mass [N], shape ()."""
    guard_ratio: Any
    """Threshold increase per newton of slow force [1], shape ()."""
    guard_rate: Any
    """Growth rate of log L while above the threshold [1/s], shape ()."""
    guard_relax_s: Any
    """Relaxation time of log L below half the threshold [s], shape ()."""
    guard_max: Any
    """Largest multiplier L_max [1], shape ()."""
    moment_length: Any
    """Length that turns moments into the guard's newtons [m], shape ()."""
    intent: Any
    """beta of the variable damping 1 - beta tanh(P_v / P_0) [1], shape () (0: constant damping)."""
    intent_power: Any
    """P_0 [W], shape ()."""
    hold_gain: Any
    """k_h of the hold where dropped: while no wrench is outside the dead zone the joints are held at the
    pose where the hand let go, v = -k_h (q - q_hold) [1/s], shape () (0: off; the servo's own compliance
    then springs the arm back by the residual force it held)."""
    tank_max: Any = 0.05
    """E_max of the passivity layer's energy tank [J], shape () (:mod:`gen3jax.control.guard`): the most energy
    the port may have taken in and still give back (a larger tank lets an oscillation run longer on what a pull
    put in: 0.5 J left a 3000 N/m hand at 10 Hz rippling by 106 N, 0.05 J by 0.9 N)."""
    tank_energy: Any = 0.005
    """E_0 [J], shape (): a deficit of the tank that adds one time the damping (up to ``guard_max`` times)."""
    edge_damping: Any = 1.0
    """The damping's multiple at the dead zone's edge [1], shape () (1: off): D (1 + (k - 1) e^{-|F| / F_e}) with
    |F| the dead-zoned force's (moment's) size and F_e the zone's smooth edge (``deadband_width``, scaled with it),
    so that a push that only just leaves the zone, as noise and a slowly drifting offset do, moves the arm slowly
    (:func:`edge_scale`), while a hand's push feels the light damping. At 40 Hz (2.94, the 1000 N/m design's
    damping at the edge) an offset drifting 0.05 N m/s on every joint moved the released arm 0.38 mm in 60 s, 0.88 mm
    without it (the drift test of ``tests/test_faults_detect.py``; the rotation's heavier damping took it from
    1.13 m)."""
    sampled_inertia: Any = 0.0
    """c: the share of the momentum observer's rate of momentum that is the arm's own acceleration as the sampled
    torques miss it [1], shape () (:func:`gen3jax.control.stability.sampled_inertia_fraction`; 0: off), taken
    out of the estimate (:func:`inertial_push`)."""


class CartesianState(NamedTuple):
    """State of mode ``"cartesian"`` (dtype of the model)."""

    twist: Any
    """Virtual twist [m/s; rad/s] in the controller's frame, shape (6,)."""
    wrench_f: Any
    """Low-passed wrench [N; N m] (before the dead zone), base frame, shape (6,)."""
    guard: osc_guard.GuardState
    """The oscillation guard."""
    W_p_anchor: Any
    """Tool position of the anchor pose, base frame [m], shape (3,)."""
    W_R_anchor: Any
    """Tool orientation of the anchor pose, shape (3, 3)."""
    q_hold: Any
    """Joint positions where the hand let go [rad], shape (7,): the last sample at which the raw wrench
    estimate was outside the dead zone while engaged (the low-passed one, which ends the engagement, lags
    it by the filter's time constant, while the servo already springs back)."""
    tank: Any = 0.0
    """Energy the hand has put into the port and the arm not yet given back [J], shape () (<= tank_max; < 0: a
    deficit, :func:`gen3jax.control.guard.tank_step`)."""
    passive_log: Any = 0.0
    """Logarithm of the passivity layer's damping multiplier, >= 0, shape ()."""
    q_port: Any = None
    """Joint positions of the last sample [rad], shape (7,) (the port's motion is J (q - q_port))."""
    F_port: Any = None
    """The dead-zoned wrench of the last sample [N; N m], base frame, shape (6,)."""
    inertial: Any = None
    """The estimate's part that is the arm's own acceleration between samples [N m], shape (7,)
    (:func:`inertial_push`)."""


BOUNDS = {
    "mass": Bound(0.0, 200.0, "kg | kg m^2", "positive; heavier than a person can move is implausible", True),
    "damping": Bound(0.0, 5000.0, "N s/m | N m s/rad", "positive: without damping a push gives runaway speeds",
                     True),
    "stiffness": Bound(0.0, 5000.0, "N/m | N m/rad", "a spring the hand can still move"),
    "deadband": Bound(0.0, 30.0, "N | N m", "above it nothing a hand does would move the arm"),
    "deadband_width": Bound(0.0, 30.0, "N | N m", "the edge of the dead zone", True),
    "cutoff_hz": Bound(0.1, 200.0, "Hz", "below a fifth of the 1 kHz rate"),
    "singular_value": Bound(0.0, 0.5, "m/rad", "below the Jacobian's typical singular values", True),
    "singular_damping": Bound(0.0, 0.5, "m/rad", "comparable to sigma_0", True),
    "null_damping": Bound(0.0, 1000.0, "N m s/rad", "positive", True),
    "null_deadband": Bound(0.0, 50.0, "N m", "above the joints' torques"),
    "null_deadband_width": Bound(0.0, 50.0, "N m", "the edge of the dead zone", True),
    "limit_weight": Bound(0.0, 1e3, "", "a weight, not an infinity"),
    "limit_zone": Bound(0.0, 1.0, "rad", "a zone inside the position limits", True),
    "speed_fraction": Bound(0.0, 1.0, "", "a fraction of the speed limit", True),
    "accel_max": Bound(1e-2, 100.0, "rad/s^2", "a plausible joint acceleration limit"),
    "observer_gain": Bound(1.0, 1000.0, "1/s", "below the 1 kHz control rate"),
    "zero_tol": Bound(0.0, 10.0, "N m", "an estimate that varies more is not steady", True),
    "zero_speed": Bound(0.0, 0.2, "rad/s", "an arm at rest", True),
    "guard_band_hz": Bound(0.1, 200.0, "Hz", "above deliberate motion, below the servo"),
    "guard_power_hz": Bound(0.1, 100.0, "Hz", "a power averaged over a few periods"),
    "guard_threshold": Bound(0.0, 50.0, "N", "a ripple a hand feels", True),
    "guard_ratio": Bound(0.0, 2.0, "", "a fraction of the force"),
    "guard_rate": Bound(0.0, 200.0, "1/s", "a multiplier that grows within tens of milliseconds", True),
    "guard_relax_s": Bound(0.0, 60.0, "s", "a relaxation time", True),
    "guard_max": Bound(1.0, 1000.0, "", ">= 1"),
    "moment_length": Bound(0.0, 2.0, "m", "a lever of the hand", True),
    "intent": Bound(0.0, 0.9, "", "1 - beta keeps the damping positive"),
    "intent_power": Bound(0.0, 1000.0, "W", "positive", True),
    "hold_gain": Bound(0.0, 100.0, "1/s", "below the servo's bandwidth"),
    "tank_max": Bound(0.0, 100.0, "J", "an energy a hand gives the arm in a pull", True),
    "tank_energy": Bound(0.0, 10.0, "J", "a small energy", True),
    "edge_damping": Bound(1.0, 100.0, "", ">= 1: heavier at the dead zone's edge, never lighter"),
    "sampled_inertia": Bound(0.0, 1.0, "", "a share of the momentum's rate"),
}
"""Plausible range of every field (:func:`validate_cartesian_gains`)."""
SHAPES = {
    "mass": (6,), "damping": (6,), "stiffness": (6,), "deadband": (2,), "deadband_width": (2,),
    "limit_zone": (3,), "speed_fraction": (N_JOINTS,), "accel_max": (N_JOINTS,), "observer_gain": (N_JOINTS,),
    "zero_tol": (N_JOINTS,), "guard_band_hz": (2,),
}
"""Shape of every field that is not a scalar (the others have shape ())."""


DESIGN_HAND = (1000.0, 30.0)
"""The hand the damping is designed for at periods up to 5 ms (1 kHz): (K_h [N/m], D_h [N s/m]); stiffer grips are
the guard's."""
DESIGN_MARGIN_DEG = 45.0
"""Phase margin of the linearised loop with :data:`DESIGN_HAND` at the default damping, periods up to 5 ms (25 N s/m
at 1 kHz: the hand-set design that ``gen3jax bench feel`` passed with)."""
LAG_DESIGN_HAND = (200.0, 30.0)
"""The hand the damping is designed for at periods over 5 ms up to the servo's lag (100 and 40 Hz), with
:data:`SLOW_MARGIN_DEG`: the softest grip of the feel table (200-3000 N/m), since the printed bound of the softest
grip is the tightest a law must meet there. Stiffer grips keep their stability through the guard and the passivity
layer, once the sampled inertia is taken out of the estimate (:func:`inertial_push`). Measured 2026-12-25, at 40 Hz
(18 N s/m, 0.3 kg), 20 cm pulls: 10.7 N with a 266 N/m grip, 11.2-12.7 N with 900 N/m, 17.5 N with 3000 N/m
(printed bounds 10.8, 14.1 and 54 N). With the sampled inertia left in, 22 N s/m rang at 4 Hz with the 900 N/m grip
(18-20 N), and 53 N s/m (the 1000 N/m design) took 1.65 times the printed bound of the 266 N/m grip."""
SLOW_DESIGN_HAND = stability.SOFT_DESIGN_HAND
"""The hand the damping is designed for at periods longer than the servo's lag (20 Hz and slower; 400 N/m,
30 N s/m): a soft grip sets the feel there (:data:`gen3jax.control.stability.SOFT_DESIGN_HAND`); the sampled
inertia is not taken out there (its share, 0.69 at 20 Hz and 0.93 at 10 Hz, holds for a steady ramp, but the servo
settles within such a period: at 10 Hz taking it out made a 3400 N/m jerk trip the encoder check, a joint moving
0.07 rad beyond its measured speed in one period)."""
SLOW_MARGIN_DEG = stability.BOUND_MARGIN_DEG
"""Phase margin with :data:`SLOW_DESIGN_HAND` at the default damping (30 degrees): that of the lightest stable feel
``gen3jax bench feel`` prints, so the law sits at the printed bound of that hand."""
SLOW_MASS = 1.0
"""Virtual mass at periods longer than the servo's lag [kg] (0.3 at 40-100 Hz): there the mass is also the command's
smoothing from one sample to the next (time constant M / D, 30-40 ms at 20 and 10 Hz); at 0.3 kg a pull broke away
at the dead zone's edge in one sample and rang."""
HOLD_MARGIN_DEG = 45.0
"""Phase margin of the hold where dropped (:func:`gen3jax.control.stability.hold_margin_deg`)."""
HOLD_GAIN_MAX = 20.0
"""The hold's gain where the delay allows it [1/s] (faster holds against the servo's spring-back)."""
INTENT = 0.3
"""beta of the variable damping from intent (:func:`gen3jax.control.guard.intent_scale`), but at periods over 5 ms
up to the servo's lag, where it is 0: lowering the damping while the arm accelerates made the arm overshoot the
hand at the breakaway (at 40 Hz, 18 N s/m: a 266 N/m grip peaked at 13.5 N with it, 10.7 N without)."""
FAST_FILTER, SLOW_FILTER = (20.0, 200.0), (10.0, 80.0)
"""(wrench cut-off [Hz], observer gain [1/s]) of the 1 kHz design and of the slow one."""
EDGE_PER_NOISE = (2.0 / 0.594, 0.4 / 0.594)
"""The dead zone's inner edge [N], [N m] per unit of the noise gain of one sample (:func:`rate_design`), at a
period over 5 ms: the 40 Hz design's 2 N and 0.4 N m at its noise gain 0.594."""
LONG_PERIOD_EDGE = (1.3, 2.0)
"""The edges' factors at periods longer than the servo's lag (below 40 Hz): the arm's own accelerations between two
samples, which the observer sees as a push, add to the noise there (3.0 N and 0.92 N m at 20 Hz, 3.1 N and
0.95 N m at 10 Hz; with the 40 Hz factors the untouched arm moved 3-6 mm in 10 s at 20 Hz, 0.6 mm with these)."""


@functools.lru_cache(maxsize=64)
def rate_design(dt: float, mass: float) -> dict:
    """The rate-dependent part of the defaults at a control period ``dt`` [s] and virtual ``mass`` [kg] (floats):
    ``cutoff_hz``, ``observer_gain``, ``damping`` [N s/m] (two significant digits of
    :func:`gen3jax.control.stability.lightest_damping` at :data:`DESIGN_HAND`, :data:`DESIGN_MARGIN_DEG`; over
    the servo's lag at :data:`SLOW_DESIGN_HAND`, :data:`SLOW_MARGIN_DEG`),
    ``hold_gain`` [1/s] (:func:`gen3jax.control.stability.largest_hold_gain`), ``noise`` (the noise gain of one
    sample) and the dead zone's inner edges ``edge_f`` [N], ``edge_m`` [N m] (periods over 5 ms)."""
    rate = 1.0 / dt
    slow = dt > 5e-3
    cutoff, k_o = SLOW_FILTER if slow else FAST_FILTER
    noise = stability.noise_gain(cutoff, k_o, dt)
    soft = dt > stability.SERVO_LAG_S + 1e-9  # periods beyond the servo's lag: 20 Hz and slower
    lag = slow and not soft  # over 5 ms up to the servo's lag: 100 and 40 Hz
    if soft:
        hand, margin = SLOW_DESIGN_HAND, SLOW_MARGIN_DEG
    else:
        hand, margin = (LAG_DESIGN_HAND, SLOW_MARGIN_DEG) if lag else (DESIGN_HAND, DESIGN_MARGIN_DEG)
    d = stability.lightest_damping(rate, *hand, cutoff, k_o, mass, margin)
    d = float(f"{d:.2g}")
    # at the dead zone's edge the damping of the 1000 N/m design, which kept a drifting offset from moving the arm
    heavy = float(f"{stability.lightest_damping(rate, *DESIGN_HAND, cutoff, k_o, mass, DESIGN_MARGIN_DEG):.2g}")
    f_f, f_m = LONG_PERIOD_EDGE if soft else (1.0, 1.0)
    return dict(cutoff_hz=cutoff, observer_gain=k_o, damping=d, noise=noise, rot_damping=heavy if lag else d,
                edge_damping=round(max(1.0, heavy / d), 2) if lag else 1.0,
                sampled_inertia=0.0 if soft else stability.sampled_inertia_fraction(dt),
                intent=0.0 if lag else INTENT,
                hold_gain=round(stability.largest_hold_gain(rate, HOLD_GAIN_MAX, HOLD_MARGIN_DEG), 1),
                edge_f=f_f * EDGE_PER_NOISE[0] * noise, edge_m=f_m * EDGE_PER_NOISE[1] * noise)


def default_cartesian_gains(model: Model, dt: float = 1e-3) -> CartesianGains:
    """Cartesian gains for a control period ``dt`` [s] (dtype of the model), derived per rate (:func:`rate_design`).

    Damping: the least whose linearised loop (:mod:`gen3jax.control.stability`: the filter, the observer, the
    servo's 25 ms lag, half a period of hold and a period of transport) keeps :data:`DESIGN_MARGIN_DEG` with a
    1000 N/m hand (30 N s/m): 25 N s/m at 1 kHz (0.2 kg: a 20 cm pull in 1 s, 0.375 m/s at its peak, takes about
    10 N). Over 5 ms up to the servo's lag the same with the softest grip of the feel table and the bound's 30
    degrees (:data:`LAG_DESIGN_HAND`): 15 N s/m at 100 Hz and 18 at 40 Hz (0.3 kg; the 1000 N/m design gave 44 and
    53), with the sampled inertia taken out of the estimate (``sampled_inertia``, :func:`inertial_push`), no
    intent (:data:`INTENT`) and the 1000 N/m design's damping at the dead zone's edge (``edge_damping``, 2.9 times)
    and on rotation (2.6 and 3.2 N m s/rad): an offset drifting 0.05 N m/s on every joint moved the released arm
    0.38 mm in 60 s at 40 Hz (1.13 m with the light damping on rotation too: the wrist twitched with the noise at
    0.16-0.25 rad/s, beyond the bias tracker's still arm, so the tracker stopped following the drift). At periods
    longer than the servo's lag the law sits at the bound
    ``gen3jax bench feel`` prints for a 400 N/m hand (:data:`SLOW_DESIGN_HAND`, 30 degrees, 1 kg:
    :data:`SLOW_MASS`): 27 N s/m at 20 Hz and 34 at 10 Hz (the 1000 N/m design gave 68 and 98: 1.5 times the
    printed bound of a 266 N/m hand); stiffer grips are the guard's and the passivity layer's. Rotation:
    0.06 N m s/rad per N s/m of it (1.5 at 1 kHz) and 0.01 kg m^2.

    Filter and observer: 20 Hz and 200/s; at periods over 5 ms 10 Hz and 80/s (at 10-20 Hz they cut little
    noise, but the faster pair let the arm's own accelerations, which the observer sees between samples taken
    one period apart, move the untouched arm: 1.7 mm in 10 s at 10 Hz against 0.3). Dead zone: 1.5 N and 0.3 N m
    (edges 0.5 N, 0.1 N m) at 1 kHz, above the noise of the wrench estimate; at periods over 5 ms its inner edge
    grows with the noise of one sample (:data:`EDGE_PER_NOISE`, :data:`LONG_PERIOD_EDGE`), the smooth edge
    0.5 N and 0.2 N m: narrower,
    single samples of noise move an untouched arm; wider, the force a hand leaves on a held arm grows, which the
    servo's compliance gives back as a spring-back at the let-go
    (:data:`SLIDE_FRACTION`). Zeroing tolerances grow with the same noise.

    The guard's and the passivity layer's multipliers relax over 0.5 s at 1 kHz, 3 s at periods over 5 ms: after a
    jerk of a braced 4600 N/m hand the 3 s relaxation held the damping ~100 times up for seconds, and the arm crept
    back to the hand with up to 180 N (11.7 N of "ripple" once held); at 1 kHz the law at its own damping rang with
    no hand of the benchmark's randomised seeds 0-6, while at 10 Hz a 0.5 s relaxation let a stiff grip ring again
    (26-48 N; measured 2026-12-25).

    Hold where dropped: 20/s where its loop (the servo's lag and the delay) keeps :data:`HOLD_MARGIN_DEG`, less
    at low rates (10.4/s at 10 Hz, where 20/s rings). Below 200 Hz the least squares are damped to 0.2 below
    sigma 0.15 (Home's sigma_min is 0.159: untouched), which halves the joint speeds that the noise of the
    estimate asks for near the wrist's and shoulder's singularities, and joint speeds stop at 0.8 of the limit
    (the servo overshoots a slow command held while a stiff hand pulls; 0.9 at 1 kHz).
    """
    slow = dt > 5e-3
    mass = (SLOW_MASS if dt > stability.SERVO_LAG_S + 1e-9 else 0.3) if slow else 0.2
    r = rate_design(float(dt), mass)
    slow_tol = max(1.0, r["noise"] / rate_design(0.025, 0.3)["noise"])
    values = dict(
        mass=[mass] * 3 + [0.01] * 3,
        damping=[r["damping"]] * 3 + [round(0.06 * r["rot_damping"], 2)] * 3,
        stiffness=[0.0] * 6,
        deadband=[r["edge_f"] + 0.5, r["edge_m"] + 0.2] if slow else [1.5, 0.3],
        deadband_width=[0.5, 0.2] if slow else [0.5, 0.1],
        cutoff_hz=r["cutoff_hz"],
        singular_value=0.15 if slow else 0.1,
        singular_damping=0.2 if slow else 0.05,
        null_damping=5.0,
        null_deadband=2.0,
        null_deadband_width=0.5,
        limit_weight=2.0,
        limit_zone=[0.2, 0.2, 0.2],
        speed_fraction=[0.8 if slow else 0.9] * N_JOINTS,
        accel_max=[5.0] * N_JOINTS,
        observer_gain=[r["observer_gain"]] * N_JOINTS,
        zero_tol=[1.5 * slow_tol] * 4 + [0.8 * slow_tol] * 3 if slow else [0.5] * 4 + [0.25] * 3,
        zero_speed=0.02,
        guard_band_hz=[2.0, 20.0] if slow else [3.0, 20.0],
        guard_power_hz=3.0,
        guard_threshold=1.5,
        guard_ratio=0.3,
        guard_rate=8.0,
        guard_relax_s=3.0 if slow else 0.5,
        guard_max=30.0,
        moment_length=0.3,
        intent=r["intent"],
        intent_power=0.5,
        hold_gain=r["hold_gain"],
        tank_max=0.05,
        tank_energy=0.005,
        edge_damping=r["edge_damping"],
        sampled_inertia=r["sampled_inertia"],
    )
    return CartesianGains(**{k: jnp.asarray(np.asarray(v, dtype=float), dtype=model.dtype) for k, v in values.items()})


def validate_cartesian_gains(gains: CartesianGains) -> None:
    """Raise ValueError naming the field (and entry) with a wrong shape, NaN/inf or an implausible value.

    Ranges: :data:`BOUNDS`; also a true dead zone (``deadband_width <= deadband``, both the wrench's
    and the elbow's), ``f1 < f2`` and the passivity of the guard's mass growth
    (``guard_rate <= 4 D / M``, :mod:`gen3jax.control.guard`). Skipped for traced values.
    """
    if not isinstance(gains, CartesianGains):
        raise TypeError(f"gains: expected CartesianGains, got {type(gains).__name__}")
    values = check_fields(gains, SHAPES, BOUNDS)
    if values is None:
        return
    if np.any(values["deadband_width"] > values["deadband"]) or values["null_deadband_width"] > values["null_deadband"]:
        raise ValueError("gains: deadband_width must be <= deadband (and null_deadband_width <= null_deadband): "
                         "a wider edge leaks a slope through zero, no true dead zone")
    if not values["guard_band_hz"][0] < values["guard_band_hz"][1]:
        raise ValueError(f"gains: guard_band_hz must be (f1, f2) with f1 < f2, got {values['guard_band_hz']}")
    limit = 4.0 * values["damping"] / values["mass"]
    if np.any(values["guard_rate"] > limit):
        raise ValueError(f"gains: guard_rate = {values['guard_rate']:g} 1/s exceeds 4 D / M = {limit.min():g} 1/s: "
                         "the guard's mass growth would not be passive")


# --- the step ------------------------------------------------------------------------------------


def cartesian_init(model: Model, q) -> CartesianState:
    """The Cartesian state at the first sample: at rest, anchored at the tool pose of ``q`` [rad] (7,)."""
    W_R_T, W_p_T = kinematics.tool_pose(model, q)
    zero6 = jnp.zeros(6, q.dtype)
    return CartesianState(twist=zero6, wrench_f=zero6, guard=osc_guard.guard_init(zero6), W_p_anchor=W_p_T,
                          W_R_anchor=W_R_T, q_hold=q, tank=jnp.zeros((), q.dtype),
                          passive_log=jnp.zeros((), q.dtype), q_port=q, F_port=zero6,
                          inertial=jnp.zeros(N_JOINTS, q.dtype))


def _wrench(g: CartesianGains, cs: CartesianState, J, tau, dt, was_guiding, noise_ratio=1.0):
    """The wrench stage: (F (6,), A (6, 7), lambda^2, low-passed F, the guard's new state and its fresh one,
    the dead-zoned wrench F_db (6,), the force's dead-zone scale s_f and the moment's s_m); ``noise_ratio`` (>= 1,
    shape ()) widens the dead zone with the sensors' measured noise (:func:`noise_ratio`)."""
    lam2 = task_space.singular_damping(J, g.singular_value, g.singular_damping)
    A = task_space.wrench_map(J, lam2)
    F = A @ tau
    wrench_f = cs.wrench_f + low_pass_alpha(g.cutoff_hz, dt) * (F - cs.wrench_f)
    signal = jnp.concatenate([F[:3], F[3:] / g.moment_length])
    fresh = osc_guard.guard_init(signal)
    previous = jax.tree.map(lambda a, b: jnp.where(was_guiding, a, b), cs.guard, fresh)
    guard = osc_guard.guard_step(previous, signal, dt, g.guard_band_hz, g.guard_power_hz, g.guard_threshold,
                                 g.guard_ratio, g.guard_rate, g.guard_relax_s, g.guard_max)
    # The force's dead zone narrows (SLIDE_FRACTION) while the arm moves under a sustained push: a slow force
    # (the guard's low-pass at f1) beyond the inner edge of the zone at rest, which noise does not reach.
    s_f, s_m = task_space.noise_scale(A) * noise_ratio
    slow_f = jnp.sqrt(jnp.sum(guard.slow2[:3] ** 2))
    sliding = jnp.any(cs.twist != 0.0) & (slow_f > s_f * (g.deadband[0] - g.deadband_width[0]))
    s_f = s_f * jnp.where(sliding, SLIDE_FRACTION, 1.0)
    F_db = jnp.concatenate([
        task_space.radial_deadband(wrench_f[:3], s_f * g.deadband[0], s_f * g.deadband_width[0]),
        task_space.radial_deadband(wrench_f[3:], s_m * g.deadband[1], s_m * g.deadband_width[1])])
    return F, lam2, wrench_f, guard, fresh, F_db, s_f, s_m


def _norm(x):
    """``|x|`` with a finite gradient (0) at x = 0, where ``sqrt``'s slope is infinite; the same value everywhere."""
    sq = jnp.sum(x ** 2)
    positive = sq > 0.0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)


def edge_scale(F_db, width_f, width_m, k):
    r"""The damping's multiple at the dead zone's edge, shape (6,): :math:`1 + (k - 1)\, e^{-\lVert f \rVert / w_f}`
    on the three forces and the same with the moment and :math:`w_m` on the three moments; ``F_db`` the dead-zoned
    wrench [N; N m] (6,), ``width_f`` [N], ``width_m`` [N m] the zone's smooth edges as scaled, ``k`` >= 1 [1].
    A damping that depends on the force only is still a damping: the virtual mass's energy can only fall by it.
    The norms are taken so that their gradient at a zero wrench (an untouched arm, inside the zone) is 0, not NaN."""
    f = _norm(F_db[:3])
    m = _norm(F_db[3:])
    s_f = 1.0 + (k - 1.0) * jnp.exp(-f / width_f)
    s_m = 1.0 + (k - 1.0) * jnp.exp(-m / width_m)
    return jnp.concatenate([jnp.broadcast_to(s_f, (3,)), jnp.broadcast_to(s_m, (3,))])


def _virtual_twist(g: CartesianGains, cs: CartesianState, guard, R, F_db, W_R_T, W_p_T, dt, passive=1.0):
    """The virtual mass-damper(-spring) of one step in the frame R: (the twist nu* (6,), the guard's multiplier L,
    the damping D' (6,)); ``passive`` multiplies the damping (the passivity layer's, and :func:`edge_scale`'s)."""
    F_c = task_space.rotate(R, F_db, inverse=True)
    e = task_space.rotate(R, jnp.concatenate([W_p_T - cs.W_p_anchor,
                                              task_space.rotation_error(W_R_T, cs.W_R_anchor)]), inverse=True)
    nu0 = cs.twist
    level = osc_guard.level(guard)
    net = F_c - g.damping * nu0 - g.stiffness * e
    iota = osc_guard.intent_scale(jnp.sum(nu0 * net), g.intent_power, g.intent)
    D = g.damping * level * iota * passive
    M = g.mass * jnp.sqrt(level)
    return (M * nu0 + dt * (F_c - g.stiffness * e)) / (M + dt * D + dt * dt * g.stiffness), level, D


def limited_speeds(model: Model, g: CartesianGains, q, q_hold, v0, J, w, lam2, N, nu_W, extra, dt):
    """Joint speeds [rad/s] (7,) of the twist ``nu_W`` (6,), base frame, and the motion ``extra`` (7,) within the
    limits, both by the saturation in the null space (:func:`~gen3jax.control.task_space.saturated_speeds`):
    the target within the braking bounds (:func:`~gen3jax.control.task_space.braking_bounds`: speed and position
    limits), then the change to it from the last command ``v0`` within ``accel_max`` per joint (its twist, then
    its part in the null space ``N`` (7, 7), so that a joint at its acceleration limit leaves its share of the
    change to the others), clipped to the braking bounds."""
    v_max = g.speed_fraction * model.qd_max
    lo, hi = task_space.braking_bounds(model, q, v_max, g.limit_zone, BRAKE_FRACTION * g.accel_max, BRAKE_LAG_S,
                                       q_hold)
    u = task_space.saturated_speeds(J, w, lam2, nu_W[:3], nu_W[3:], extra, lo, hi, ROTATION_SINGULAR_VALUE,
                                    ROTATION_SINGULAR_DAMPING)
    du = u - v0
    J_du = J @ du
    reach = dt * g.accel_max
    step = task_space.saturated_speeds(J, w, lam2, J_du[:3], J_du[3:], N @ du, -reach, reach,
                                       ROTATION_SINGULAR_VALUE, ROTATION_SINGULAR_DAMPING)
    return jnp.clip(v0 + step, lo, hi)  # where the bounds shrank faster than accel_max, braking wins


def cartesian_command(model: Model, frame: str, dt: float, g: CartesianGains, cs: CartesianState, tau_f_null,
                      v0, q, tau, guiding, was_guiding, noise_ratio=1.0):
    """The Cartesian law of one sample (module docstring), after the estimate and its zeroing.

    Args:
      model: the arm; frame: ``"base"`` or ``"tool"`` (static); dt: control period [s].
      g: :class:`CartesianGains`; cs: the previous :class:`CartesianState`.
      tau_f_null: the previous low-passed elbow (residual) torque [N m], shape (7,).
      v0: the last command [rad/s], shape (7,); q: joint positions [rad], shape (7,).
      tau: the zeroed external-torque estimate [N m], shape (7,).
      guiding: bool, shape (): False while zeroing (command and state stay at zero).
      was_guiding: bool, shape (): guiding at the previous sample (the guard starts afresh when it begins).
      noise_ratio: the dead zone's scale for the sensors' measured noise, shape () (:func:`noise_ratio`).

    Returns:
      (cs, tau_f_null, qd_cmd, diagnostics): new state, new elbow torque [N m] (7,), the joint-speed
      command [rad/s] (7,), and a dict of the wrench F (6,) and the multiplier L ().
    """
    W_R_T, W_p_T = kinematics.tool_pose(model, q)
    J = kinematics.tool_jacobian(model, q)
    F, lam2, wrench_f, guard, fresh, F_db, s_f, s_m = _wrench(g, cs, J, tau, dt, was_guiding, noise_ratio)
    R = task_space.frame_rotation(frame, W_R_T)
    # The passivity layer: the port's energy over the period, the mean of the last two dead-zoned wrenches (what
    # the admittance takes) times the tool's measured motion, fills the tank; a deficit raises the damping.
    dq = q - cs.q_port
    dq = jnp.where(jnp.isinf(model.q_upper), jnp.arctan2(jnp.sin(dq), jnp.cos(dq)), dq)  # continuous joints wrap
    energy = 0.5 * jnp.sum((F_db + cs.F_port) * (J @ dq))
    tank0 = jnp.where(was_guiding, cs.tank, 0.0)
    tank, passive, passive_log = osc_guard.tank_step(tank0, energy, jnp.where(was_guiding, cs.passive_log, 0.0), dt,
                                                     g.tank_max, g.tank_energy, g.guard_max, g.guard_relax_s)
    edge = edge_scale(F_db, s_f * g.deadband_width[0], s_m * g.deadband_width[1], g.edge_damping)
    nu_star, level, D_eff = _virtual_twist(g, cs, guard, R, F_db, W_R_T, W_p_T, dt, passive * edge)
    tank = osc_guard.tank_credit(tank, (1.0 - 1.0 / passive) * jnp.sum(D_eff * nu_star**2), dt, g.tank_max)
    nu_W = task_space.rotate(R, nu_star, inverse=False)
    w = task_space.limit_weights(model, q, J.T @ nu_W, g.limit_zone, g.limit_weight)
    _, _, N = task_space.prioritized_speeds(J, w, lam2, nu_W[:3], nu_W[3:], ROTATION_SINGULAR_VALUE,
                                            ROTATION_SINGULAR_DAMPING)
    tau_f_null = tau_f_null + low_pass_alpha(g.cutoff_hz, dt) * (tau - J.T @ F - tau_f_null)
    null_db = task_space.radial_deadband(tau_f_null, g.null_deadband, g.null_deadband_width)
    qd_null = N @ (null_db / g.null_damping)
    engaged = jnp.any(F_db != 0.0) | jnp.any(null_db != 0.0)
    offset = q - cs.q_hold
    offset = jnp.where(jnp.isinf(model.q_upper), jnp.arctan2(jnp.sin(offset), jnp.cos(offset)), offset)
    hold = jnp.where(engaged, 0.0, -g.hold_gain * offset)
    v = limited_speeds(model, g, q, cs.q_hold, v0, J, w, lam2, N, nu_W, qd_null + hold, dt)

    v = jnp.where(guiding, v, 0.0)
    twist = jnp.where(guiding & engaged, task_space.rotate(R, J @ v, inverse=True), 0.0)  # the hold: no virtual motion
    loaded = ((jnp.linalg.norm(F[:3]) > s_f * g.deadband[0]) | (jnp.linalg.norm(F[3:]) > s_m * g.deadband[1])
              | jnp.any(null_db != 0.0))
    q_hold = jnp.where(guiding & ~(engaged & loaded), cs.q_hold, q)
    guard = jax.tree.map(lambda a, b: jnp.where(guiding, a, b), guard, fresh)
    new = CartesianState(twist=twist, wrench_f=jnp.where(guiding, wrench_f, 0.0), guard=guard,
                         W_p_anchor=cs.W_p_anchor, W_R_anchor=cs.W_R_anchor, q_hold=q_hold,
                         tank=jnp.where(guiding, tank, 0.0), passive_log=jnp.where(guiding, passive_log, 0.0),
                         q_port=q, F_port=jnp.where(guiding, F_db, 0.0), inertial=cs.inertial)
    return new, jnp.where(guiding, tau_f_null, 0.0), v, {"wrench": F, "level": level, "passive": passive}


DESIGN_TORQUE_NOISE = 0.2
"""Noise of one joint-torque reading the hand-set dead zones are designed for [N m] (Kinova's sensors as the
simulated arm models them, ``gen3jax.sim.sensors.NOISE_STD``)."""
NOISE_ALLOWANCE = 1.2
"""Measured noise up to this multiple of :data:`DESIGN_TORQUE_NOISE` leaves the dead zone as designed (a window of
a few hundred samples measures the noise within a few per cent)."""


def noise_ratio(noise):
    r"""The dead zone's scale for the noise zeroing measured, shape ():
    :math:`\max(1, \sqrt{\overline{n^2}} / (a\, n_0))` with :math:`n` the noise of one torque reading per joint
    [N m], shape (7,) (0 until measured: scale 1), :math:`n_0` = :data:`DESIGN_TORQUE_NOISE` and :math:`a` =
    :data:`NOISE_ALLOWANCE`. With sensors noisier than the design, single samples would otherwise cross the zone
    and move an untouched arm (measured at 3x the nominal noise: 2.3 mm in 2 s at Home)."""
    rms = jnp.sqrt(jnp.mean(jnp.square(noise)))
    return jnp.maximum(rms / (NOISE_ALLOWANCE * DESIGN_TORQUE_NOISE), 1.0)


def inertial_push(share, gain, inertial, p, p_prev, dt):
    r"""The part of the momentum observer's estimate that is the arm's own acceleration [N m], shape (7,):
    :math:`\iota_k = a\, \iota_{k-1} + (1 - a)\, c\, (p_k - p_{k-1}) / \Delta t`, :math:`a = e^{-K_O \Delta t}`
    (the observer's own first-order response), ``share`` c [1] ()
    (:func:`gen3jax.control.stability.sampled_inertia_fraction`), ``gain`` K_O [1/s] (7,), ``inertial`` the last
    :math:`\iota` [N m] (7,), ``p``, ``p_prev`` the momenta M(q) qd of this sample and the last [kg m^2/s] (7,),
    ``dt`` [s]. Zero at rest; subtracted from the estimate, it removes the negative mass the sampled torques put
    in the loop at control periods near the servo's lag and longer (at 40 Hz a pull with a 900 N/m grip rang at
    4 Hz on it, the estimate 7-9 N above the hand's force while the arm accelerated)."""
    a = jnp.exp(-gain * dt)
    return a * inertial + (1.0 - a) * share * (p - p_prev) / dt


def cartesian_step(model: Model, config, g: CartesianGains, state: ControllerState, sample: Sample):
    """The law's sample for the dispatcher: the estimate and its zeroing, less the arm's own acceleration as the
    sampled observer sees it (:func:`inertial_push`, observer ``"momentum"``), then :func:`cartesian_command`."""
    observer_state, tau_ext, zero, tau_zeroed = torque_observer.estimate(model, config, g.observer_gain, g.zero_speed,
                                                                         state, sample)
    cs = state.law_state
    if config.observer == "momentum":
        inertial = inertial_push(g.sampled_inertia, g.observer_gain, cs.inertial, sample.terms.p, state.observer.p,
                                 config.dt)
    else:
        inertial = jnp.zeros_like(tau_zeroed)
    cart, tau_f, v, _ = cartesian_command(model, config.frame, config.dt, g, cs, state.tau_f,
                                          state.qd_cmd, sample.q, tau_zeroed - inertial, zero.guiding > 0.5,
                                          state.zero.guiding > 0.5, noise_ratio(zero.noise))
    cart = cart._replace(inertial=inertial)
    new = ControllerState(tau_ext=tau_ext, tau_f=tau_f, qd_cmd=v, q_anchor=state.q_anchor, observer=observer_state,
                          zero=zero, law_state=cart)
    return new, v


GUARD_PASSIVITY = 0.99
"""Tuning: the guard's rate is capped at this fraction of 4 min(D / M) (the passivity of its mass growth)."""


def passive_guard(g: CartesianGains) -> CartesianGains:
    """The gains with the guard's rate capped at ``GUARD_PASSIVITY * 4 min(D / M)`` (traceable), so that tuned
    damping and mass keep :func:`validate_cartesian_gains` true."""
    return g._replace(guard_rate=jnp.minimum(g.guard_rate, GUARD_PASSIVITY * 4.0 * jnp.min(g.damping / g.mass)))


LAW = ControlLaw(
    name="cartesian",
    summary="Cartesian admittance at the tool, with its oscillation guard (the default)",
    gains_type=CartesianGains,
    default_gains=default_cartesian_gains,
    validate=validate_cartesian_gains,
    command=cartesian_step,
    bounds=BOUNDS,
    shapes=SHAPES,
    init=cartesian_init,
    outputs=("velocity",),
    zero_s=ZERO_S,
    needs_bias=lambda config: config.observer == "direct",
    needs_mass=lambda config: False,
    tuning=Tuning(
        fields=("mass", "damping", "deadband", "cutoff_hz", "hold_gain", "null_damping", "null_deadband",
                "observer_gain", "guard_threshold", "guard_rate", "guard_max", "intent", "intent_power", "accel_max"),
        spec=(("mass", "group"), ("damping", "group"), ("deadband", "each"), ("cutoff_hz", "all"),
              ("hold_gain", "all"), ("observer_gain", "all"), ("guard_threshold", "all"), ("intent", "all")),
        linked={"deadband": "deadband_width", "null_deadband": "null_deadband_width"},
        constrain=passive_guard,
        multirate=True,
        floors={"intent": 0.03},  # intent is 0 at 100 and 40 Hz: tuned from there in log space
    ),
)
"""The Cartesian admittance at the tool (not its stiffness: no spring toward an anchor unless asked)."""
