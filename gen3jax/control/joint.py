r"""The joint-space admittance law (``ControllerConfig(mode="admittance")``): a virtual mass-damper per joint.

Run through :func:`gen3jax.control.step.controller_step` like every law; plain ``jnp``, every traced
decision a ``jnp.where``, the output path and the virtual inertia chosen by the static config.

Per sample (period :math:`\Delta t`; :math:`\hat\tau_{ext}` from :mod:`gen3jax.control.observer`):

.. math::

   x &= \mathrm{db}(\hat\tau_{ext};\, d, w)
       && \text{smooth deadband} \\
   \tau_f &\leftarrow \tau_f + \alpha (x - \tau_f), \quad \alpha = 1 - e^{-2\pi f_c \Delta t}
       && \text{first-order low-pass, exact at the samples} \\
   A\, v_f &= M_v v_0 + \Delta t\,\big(\tau_f - K_v\,(q \ominus q_a)\big),
       \quad A = M_v + \Delta t D_v + \Delta t^2 K_v
       && M_v \ddot q + D_v \dot q + K_v (q - q_a) = \tau_f \\
   v^{*}_j &= \begin{cases} \mathrm{clip}\big(v_{b,j};\ \min(v_{f,j}, 0), \max(v_{f,j}, 0)\big) &
       \tau_{rep,j}\, v_{f,j} < 0 \\ v_{b,j} & \text{else} \end{cases}, \quad
       A\, v_b = A\, v_f + \Delta t\, \tau_{rep}(q)|_{\tau_{rep} v_f < 0}
       && \text{limit brake} \\
   \underline v, \overline v &= -\phi \dot q_{max}\, s(\delta_{lo}/z),\ \phi \dot q_{max}\, s(\delta_{up}/z)
       && \text{speed bounds, 0 toward a limit at it} \\
   v &= \mathrm{clip}\big(v_0 + \Delta t\, \mathrm{sat}((v^{*} - v_0)/\Delta t;\, \ddot q_{max});\,
       \underline v, \overline v\big)
       && \text{output "velocity", } v_0 = \text{last command} \\
   \ddot q_d &= \mathrm{sat}\big((\mathrm{clip}(v^{*}; \underline v, \overline v) - v_0)/\Delta t;\,
       \ddot q_{max}\big)
       && \text{output "torque", } v_0 = \dot q \text{ measured}

:math:`q \ominus q_a` is the difference wrapped to :math:`(-\pi, \pi]` on the continuous joints;
:math:`\tau_{rep}` and the bounds are :func:`~gen3jax.control.shaping.limit_repulsion` and
:func:`~gen3jax.control.shaping.speed_bounds`, sat is :func:`~gen3jax.control.shaping.soft_clip`, :math:`\phi`
the speed fraction. The limit repulsion is a brake, not a spring: it acts only on joints whose free
motion :math:`v_f` points into a limit, and at most stops them, so an arm that nobody pushes never
moves, even inside the zone.

Start-up zeroing (``ControllerConfig.zero_s``, :data:`ZERO_S` by default, as the Cartesian law's): the
estimate's mean over a steady window at rest is removed from it (:func:`gen3jax.control.observer.zeroing_step`),
and the bias tracker follows it after; until then the command is zero. Users that run the law from the first
sample (the interrupt machine, the MJX rollouts and tuning, the Pinocchio mirror) pass ``zero_s=0``.

Sampled inertia (law state :class:`JointState`, from ``LAW.init``): at 100 and 40 Hz, with the momentum observer,
the share of the arm's own rate of momentum that the observer sampled once a period behind the lagged servo reads as
a push (:func:`sampled_share`) is taken out of the estimate before the deadband
(:func:`gen3jax.control.cartesian.inertial_push`, as the Cartesian law).

Integration: semi-implicit (damping and spring taken at the end of the step,
:math:`q_{k+1} \approx q_k + \Delta t\, v^*`). For one joint
:math:`v^* = \frac{m}{m + \Delta t d + \Delta t^2 k} v_0 + \dots`, a contraction for every
:math:`d, k \ge 0` at any :math:`\Delta t`, where explicit Euler diverges once
:math:`d \Delta t / m > 2`. The limits are non-expansive maps of :math:`v_0` (slopes in [0, 1]), so
the limited step stays stable.

Virtual inertia: ``"scaled_m"`` :math:`M_v = S M(q) S`, :math:`S = \mathrm{diag}(\sqrt{s})`
(the arm's own inertia, scaled; coupled, solved by Cholesky), or ``"diagonal"``
:math:`M_v = \mathrm{diag}(m_v)` (decoupled, no M(q) needed).

Command: output ``"velocity"`` sends :math:`v` [rad/s]; the bounds hold exactly, even where they
shrink faster than :math:`\ddot q_{max}` could follow. Output ``"torque"`` (the low-level path)
sends the inertia-shaping law

.. math::

   \tau_{cmd} = G + C \dot q + M(q)\,\ddot q_d - \tau_f

which makes the arm follow the virtual dynamics when :math:`\hat\tau_{ext}` is right (with
:math:`M_v = M` and no limit active it is :math:`G + C\dot q + \tau_{rep} - D_v v^* - K_v(q\ominus q_a)`,
gravity and Coriolis compensation plus implicit damping). The commanded acceleration stays within
:math:`\ddot q_{max}`, so the speed bounds are reached by braking at most that hard (a hand can
always overpower a torque-controlled arm). The direct estimate neglects :math:`M\ddot q`, which is
not small in torque mode: use the momentum observer there.

Smoothness: the deadband and the limit repulsion (a C1 potential) are C1, the acceleration limit
(:mod:`gen3jax.control.shaping`) C2. The speed limit is a projection (a clip) onto bounds that
are C1 in q, on purpose: it acts on the integrated speed, the state, so nothing winds up against
it, while a smooth saturation there settles a sustained push below the limit at a level set by
:math:`\Delta t\,\ddot q_{max}` (0.61 of 0.70 rad/s at 1 kHz with the default gains), so the feel
would change with the loop rate. The acceleration limit acts on the step, not the state, and is the
identity near rest, so steady states are exact.

Example::

    config = ControllerConfig(mode="admittance", dt=1e-3)
    gains = LAW.default_gains(model, config.dt)
    step = make_step(model, config)
    state = init_state(model, config, gains, robot.read())
    while running:
        state, qd_cmd = step(gains, state, robot.read())
        robot.command_velocity(np.asarray(qd_cmd))
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np

from gen3jax import kinematics
from gen3jax.control import observer as torque_observer
from gen3jax.control import stability
from gen3jax.control.cartesian import inertial_push
from gen3jax.control.law import FASTEST_RATE_HZ, Bound, ControlLaw, ControllerState, Sample, Tuning, check_fields
from gen3jax.control.shaping import (
    anchor_offset,
    limit_repulsion,
    low_pass_alpha,
    smooth_deadband,
    soft_clip,
    speed_bounds,
)
from gen3jax.model.build import pose
from gen3jax.model.types import N_JOINTS, Model

INERTIAS = ("scaled_m", "diagonal")
ZERO_TOL = (1.0, 1.0, 1.0, 1.0, 0.4, 0.4, 0.4)
"""Zeroing: largest departure of the estimate from its window mean [N m], per joint."""
ZERO_SPEED = 0.02
"""Zeroing: largest joint speed of an arm at rest [rad/s]."""
ZERO_S = 0.4
"""The start-up zeroing window of this law [s], ``LAW.zero_s`` (as the Cartesian law's: an unknown tool or a
sensor offset moves the untouched arm 0.62-0.64 m in 10 s without it, 0.1 mm with it). The interrupt machine,
the MJX rollouts, tuning and the Pinocchio mirror run the law from the first sample with ``zero_s=0``."""
CUTOFF_HZ, OBSERVER_GAIN = 5.0, 50.0
"""The default torque filter [Hz] and observer gain [1/s]."""


class AdmittanceGains(NamedTuple):
    """Gains of the joint-space law (every field an array in SI units: traced, batched or differentiated)."""

    inertia_scale: Any
    """Virtual inertia as a scale of the arm's own, shape (7,) [1]: M_v = S M(q) S, S = diag(sqrt(scale))
    (inertia ``"scaled_m"``)."""
    inertia: Any
    """Diagonal virtual inertia [kg m^2], shape (7,) (inertia ``"diagonal"``)."""
    damping: Any
    """Virtual damping D_v [N m s/rad], shape (7,)."""
    stiffness: Any
    """Virtual stiffness K_v toward the anchor pose [N m/rad], shape (7,) (0: off)."""
    deadband: Any
    """Half-width of the torque deadband [N m], shape (7,)."""
    deadband_width: Any
    """Half-width of the smooth transition around the deadband edge [N m], shape (7,)."""
    cutoff_hz: Any
    """Cut-off frequency of the first-order low-pass on the external torque [Hz], shape (7,)."""
    speed_fraction: Any
    """Speed limit as a fraction of the model's ``qd_max``, shape (7,), in (0, 1]."""
    accel_max: Any
    """Acceleration limit of the commanded motion [rad/s^2], shape (7,)."""
    repulsion_gain: Any
    """Stiffness of the limit-repulsion potential [N m/rad], shape (3,) (joints 2, 4, 6; 0: off)."""
    repulsion_zone: Any
    """Width of the zone inside each position limit where repulsion acts [rad], shape (3,)."""
    observer_gain: Any
    """Momentum-observer gain K_O [1/s], shape (7,) (observer ``"momentum"``)."""


SHAPES = {name: ((3,) if name.startswith("repulsion") else (N_JOINTS,)) for name in AdmittanceGains._fields}
SIGNS = {"inertia_scale": "pos", "inertia": "pos", "damping": "pos", "stiffness": "nonneg", "deadband": "nonneg",
         "deadband_width": "pos", "cutoff_hz": "pos", "speed_fraction": "fraction", "accel_max": "pos",
         "repulsion_gain": "nonneg", "repulsion_zone": "pos", "observer_gain": "pos"}
"""Sign of every field (:data:`gen3jax.control.law.SIGN_RULES`), checked before its range."""
BOUNDS = {
    "inertia_scale": Bound(1e-2, 100.0, "", "a scale of the arm's own inertia"),
    "inertia": Bound(1e-3, 50.0, "kg m^2", "lighter feels weightless and rings, heavier cannot be moved"),
    "damping": Bound(0.1, 1000.0, "N m s/rad", "a floor: below it a push gives runaway speeds"),
    "stiffness": Bound(0.0, 500.0, "N m/rad", "a spring the hand can still move"),
    "deadband": Bound(0.0, 50.0, "N m", "above the joints' torques nothing would move"),
    "deadband_width": Bound(0.0, 50.0, "N m", "above the joints' torques"),
    "cutoff_hz": Bound(0.1, FASTEST_RATE_HZ / 2, "Hz", "below the Nyquist frequency of the 1 kHz loop", hi_open=True),
    "speed_fraction": Bound(0.0, 1.0, "", "a fraction of the speed limit"),
    "accel_max": Bound(1e-2, 100.0, "rad/s^2", "a plausible joint acceleration limit"),
    "repulsion_gain": Bound(0.0, 1000.0, "N m/rad", "a spring the hand can still move"),
    "repulsion_zone": Bound(0.0, 1.0, "rad", "a zone inside the position limits"),
    "observer_gain": Bound(1.0, FASTEST_RATE_HZ, "1/s", "below the 1 kHz control rate", hi_open=True),
}
"""Plausible range per field, checked after the sign (:func:`validate_admittance_gains`). The hand-set defaults and
tuning's range (a factor of 10 either way of them, :mod:`gen3jax.tuning.params`) lie well inside."""


DESIGN_HAND = (1000.0, 30.0)
"""The grip the per-rate damping is designed with: (K_h [N/m], D_h [N s/m]) at the tool, reflected to each joint
through its reach at Home (:func:`gen3jax.control.stability.joint_phase_margins`)."""
DESIGN_POSE = "home"
"""The pose whose reaches (the tool's linear speed per unit joint speed) reflect :data:`DESIGN_HAND` to the joints."""
DEADBAND_NOISE = 5.0
"""The deadband is at least this many standard deviations of one sample's torque noise after the observer and the
filter (:func:`gen3jax.control.stability.noise_gain`): 0.7 N m at 10 Hz, where each sample carries it in full."""
FAST_DT = 1e-3
"""The period of the hand-set gains [s] (1 kHz)."""
DESIGN_MASS = 0.3
"""At periods longer than the servo's lag (20 Hz and slower) the damping grows as that of the task-space loop of
this virtual mass [kg] with a 1000 N/m grip, 45 degrees (:func:`gen3jax.control.stability.damping_scale`), on every
joint alike (:func:`rate_design`)."""
MARGIN_CAP_DEG = 45.0
"""The margin a joint keeps at slower rates is its 1 kHz one up to this [deg] (a joint the grip barely reaches has
a wide margin at 1 kHz that no damping could keep at 10 Hz)."""


class JointState(NamedTuple):
    """The joint-space law's own state (``ControllerState.law_state``)."""

    inertial: Any
    """The arm's own acceleration as the sampled momentum observer reads it [N m], shape (7,)
    (:func:`gen3jax.control.cartesian.inertial_push`), taken out of the estimate."""


def joint_init(model: Model, q) -> JointState:
    """The law state at the first sample: no inertial push (``q`` [rad] (7,) gives the dtype)."""
    return JointState(inertial=jnp.zeros(N_JOINTS, q.dtype))


SHARE_MIN_DT = 5e-3
"""The sampled inertia is taken out at periods over this [s] (100 and 40 Hz): at 1 kHz its share is 0.02 and taking it
out moved nothing of ``bench feel --quick --mode admittance`` but a 5000 N/m jerk's let-go (43.9 to 46.3 mm,
2026-12-25)."""


def sampled_share(dt: float) -> float:
    """The share [1] of the arm's own rate of momentum taken out of the momentum observer's estimate at the period
    ``dt`` [s]: :func:`gen3jax.control.stability.sampled_inertia_fraction` over :data:`SHARE_MIN_DT` up to the
    servo's lag (100 and 40 Hz: 0.19 and 0.42), else 0: at longer periods the servo settles within a period and the
    steady-ramp share does not hold (as the Cartesian law, :func:`gen3jax.control.cartesian.rate_design`)."""
    inside = SHARE_MIN_DT < dt <= stability.SERVO_LAG_S + 1e-9
    return stability.sampled_inertia_fraction(dt) if inside else 0.0


def _hand_set():
    """The 1 kHz gains' per-joint virtual inertia [kg m^2] and damping [N m s/rad] and deadband [N m], each (7,)."""
    def per_joint(big, wrist):  # joints 1-4 (shoulder, elbow), joints 5-7 (wrist)
        return np.asarray([big] * 4 + [wrist] * 3, float)

    return np.asarray([0.5, 0.5, 0.3, 0.3, 0.05, 0.05, 0.05]), per_joint(10.0, 1.5), per_joint(1.0, 0.3)


def design_reach(model: Model) -> np.ndarray:
    """Squared reach of each joint at :data:`DESIGN_POSE` [m^2], shape (7,): |J_v column j|^2 of the tool
    Jacobian, the tool's squared linear speed per unit speed of that joint alone."""
    J = np.asarray(kinematics.tool_jacobian(model, jnp.asarray(pose(DESIGN_POSE), model.dtype)), float)
    return np.sum(J[:3] ** 2, axis=0)


@functools.lru_cache(maxsize=64)
def rate_design(dt: float, reach_sq: tuple) -> dict:
    """The rate-dependent part of the defaults at a period ``dt`` [s] over 1 ms, joints' squared reaches
    ``reach_sq`` [m^2] (7 floats, :func:`design_reach`): ``damping`` [N m s/rad] (7,), ``deadband_floor`` [N m],
    ``margins`` [deg] (7,).

    Each joint is the loop of :mod:`gen3jax.control.stability` on its own (:func:`stability.joint_phase_margins`:
    the hand-set virtual inertia and damping, :data:`DESIGN_HAND` reflected through the joint's reach, the 5 Hz
    filter, the 50/s observer, the servo's lag and the period's delay). The damping at ``dt`` is the least that
    keeps the margin the 1 kHz gains keep with that grip (at most :data:`MARGIN_CAP_DEG`), joint by joint, never
    below the hand-set one (:func:`stability.joint_lightest_damping`), at periods up to the servo's lag (100 and
    40 Hz), where the sampled inertia is taken out of the estimate (:func:`sampled_share`). At longer periods the
    sampled inertia is left in, which the linear loop does not hold, and the damping is the hand-set one times
    :func:`stability.damping_scale` of :data:`DESIGN_MASS` (1.56 at 20 Hz, 2.13 at 10 Hz): the per-joint design
    there (1.4 and 1.8 times on joints 1-4) rang with a stiff grip (``bench feel --quick --mode admittance``,
    2026-12-25: a 10 Hz reversal with a 1046 N/m grip grew 1.63, target 1.5; 1.46 with these), and so did adding
    the left-in share of the arm's reflected inertia at Home to the virtual inertia (1.80)."""
    inertia, damping, _ = _hand_set()
    reach = np.asarray(reach_sq, float)
    margins = stability.joint_phase_margins(inertia, damping, reach, 1.0 / FAST_DT, DESIGN_HAND, CUTOFF_HZ,
                                            OBSERVER_GAIN)
    if dt > stability.SERVO_LAG_S + 1e-9:  # beyond the servo's lag: the per-joint loop rang (the docstring)
        need = damping * stability.damping_scale(1.0 / dt, CUTOFF_HZ, OBSERVER_GAIN, DESIGN_MASS)
    else:
        need = np.round(stability.joint_lightest_damping(inertia, reach, np.minimum(margins, MARGIN_CAP_DEG),
                                                         1.0 / dt, DESIGN_HAND, CUTOFF_HZ, OBSERVER_GAIN), 2)
    floor = DEADBAND_NOISE * stability.TORQUE_NOISE_NM * stability.noise_gain(CUTOFF_HZ, OBSERVER_GAIN, dt)
    return dict(damping=np.maximum(damping, need), deadband_floor=floor, margins=margins)


def default_gains(model: Model, dt: float = 1e-3) -> AdmittanceGains:
    """Joint-space gains that feel light and stay stable at a control period ``dt`` [s] (dtype of the model).

    At 1 kHz (and faster): a push of about 5 N m on a shoulder/elbow joint (10 N at half a metre) or 1 N m
    on a wrist joint gives 0.4-0.5 rad/s ((|tau| - deadband) / damping), with virtual time constants
    m/D of 30-50 ms, a deadband above the torque noise and model error of the sensors, and a 5 Hz
    torque filter. At slower rates each joint's damping is the least that keeps, with a 1000 N/m grip at the
    tool reflected through the joint's reach at Home, the phase margin the 1 kHz gains keep (:func:`rate_design`;
    on joints 1-4 1.07 times at 100 Hz, 1.2 at 40 Hz; 1.56 and 2.13 times on every joint at 20 and 10 Hz, where
    the loop's need of a 0.3 kg task-space axis sets it), and the deadband is at least
    :data:`DEADBAND_NOISE` standard deviations of one sample's noise. At 100 and 40 Hz the law also takes the
    arm's own acceleration, as the sampled observer reads it, out of the estimate (:func:`sampled_share`).
    """
    inertia, damping, deadband = _hand_set()
    if dt > FAST_DT + 1e-12:
        r = rate_design(float(dt), tuple(float(x) for x in design_reach(model)))
        damping, deadband = r["damping"], np.maximum(deadband, r["deadband_floor"])
    values = dict(
        inertia_scale=[1.0] * N_JOINTS,
        inertia=inertia,
        damping=damping,
        stiffness=[0.0] * N_JOINTS,
        deadband=deadband,
        deadband_width=np.minimum([0.5] * 4 + [0.15] * 3, deadband),
        cutoff_hz=[CUTOFF_HZ] * N_JOINTS,
        speed_fraction=[0.5] * N_JOINTS,
        accel_max=[3.0] * 4 + [6.0] * 3,
        repulsion_gain=[20.0, 20.0, 3.0],
        repulsion_zone=[0.2, 0.2, 0.2],
        observer_gain=[OBSERVER_GAIN] * N_JOINTS,
    )
    return AdmittanceGains(**{k: jnp.asarray(np.asarray(v, dtype=float), dtype=model.dtype) for k, v in values.items()})


def validate_admittance_gains(gains: AdmittanceGains) -> None:
    """Raise ValueError naming the field (and joint) with a wrong shape, NaN/inf, a bad sign or an implausible value.

    The plausible ranges are :data:`BOUNDS` (e.g. the observer gain below the 1 kHz control rate, the
    torque cut-off below its Nyquist frequency, floors on damping and inertia). Skipped for traced
    values (inside jit/grad), where the checks cannot run.
    """
    if not isinstance(gains, AdmittanceGains):
        raise TypeError(f"gains: expected AdmittanceGains, got {type(gains).__name__}")
    check_fields(gains, SHAPES, BOUNDS, SIGNS)


def _free_motion(config, g: AdmittanceGains, v0, force, terms):
    """(v_free, solve): the virtual dynamics' step from ``v0`` under ``force`` [N m], and its linear solve."""
    dt = config.dt
    diag = dt * g.damping + dt * dt * g.stiffness
    if config.inertia == "diagonal":
        def solve(rhs):
            return rhs / (g.inertia + diag)

        return solve(g.inertia * v0 + dt * force), solve
    sqrt_s = jnp.sqrt(g.inertia_scale)
    M_v = sqrt_s[:, None] * terms.M * sqrt_s[None, :]
    factor = jsl.cho_factor(M_v + jnp.diag(diag), lower=True)

    def solve(rhs):
        return jsl.cho_solve(factor, rhs)

    return solve(M_v @ v0 + dt * force), solve


def joint_command(model: Model, config, g: AdmittanceGains, state: ControllerState, sample: Sample):
    """One sample of the joint-space law (module docstring): ``(state, command)``."""
    q, qd, tau, terms = sample
    dt = config.dt
    observer_state, tau_ext, zero, tau_zeroed = torque_observer.estimate(model, config, g.observer_gain, ZERO_SPEED,
                                                                         state, sample)
    share = sampled_share(dt)
    if config.observer == "momentum" and share > 0.0:  # the arm's own acceleration the sampled observer reads
        inertial = inertial_push(share, g.observer_gain, state.law_state.inertial, terms.p, state.observer.p, dt)
    else:
        inertial = jnp.zeros_like(tau_zeroed)
    tau_zeroed = tau_zeroed - inertial
    guiding = zero.guiding > 0.5
    x = smooth_deadband(tau_zeroed, g.deadband, g.deadband_width)
    tau_f = state.tau_f + low_pass_alpha(g.cutoff_hz, dt) * (x - state.tau_f)

    v0 = state.qd_cmd if config.output == "velocity" else qd
    force = tau_f - g.stiffness * anchor_offset(model, q, state.q_anchor)
    v_free, solve = _free_motion(config, g, v0, force, terms)
    # The limit repulsion brakes motion into a limit, and only that: it acts where the free motion
    # points into the limit and stops at zero speed, so it never pushes an arm that is left alone.
    repulsion = limit_repulsion(model, q, g.repulsion_gain, g.repulsion_zone)
    into = repulsion * v_free < 0.0
    v_braked = v_free + solve(dt * jnp.where(into, repulsion, 0.0))
    v_star = jnp.where(into, jnp.where(v_free < 0.0, jnp.minimum(v_braked, 0.0), jnp.maximum(v_braked, 0.0)),
                       v_braked)

    bounds = speed_bounds(model, q, g.speed_fraction * model.qd_max, g.repulsion_zone)
    if config.output == "velocity":  # the bounds hold exactly, even where they shrink faster than a_max allows
        v = jnp.clip(v0 + dt * soft_clip((v_star - v0) / dt, g.accel_max), *bounds)
        v = jnp.where(guiding, v, 0.0)
        command, qd_cmd = v, v
    else:  # the commanded acceleration, and so the torque, stays bounded: brake at most at a_max
        qdd = soft_clip((jnp.clip(v_star, *bounds) - v0) / dt, g.accel_max)
        tau_f = jnp.where(guiding, tau_f, 0.0)
        qdd = jnp.where(guiding, qdd, -jnp.clip(qd / dt, -g.accel_max, g.accel_max))  # zeroing: hold at rest
        command, qd_cmd = terms.bias + terms.M @ qdd - tau_f, jnp.zeros_like(v0)
    tau_f = jnp.where(guiding, tau_f, 0.0)
    new = ControllerState(tau_ext=tau_ext, tau_f=tau_f, qd_cmd=qd_cmd, q_anchor=state.q_anchor, observer=observer_state,
                          zero=zero, law_state=JointState(inertial=inertial))
    return new, command


LAW = ControlLaw(
    name="admittance",
    summary="joint-space admittance: a virtual mass-damper per joint",
    gains_type=AdmittanceGains,
    default_gains=default_gains,
    validate=validate_admittance_gains,
    command=joint_command,
    bounds=BOUNDS,
    init=joint_init,
    shapes=SHAPES,
    outputs=("velocity", "torque"),
    zero_s=ZERO_S,
    needs_bias=lambda config: config.observer == "direct" or config.output == "torque",
    needs_mass=lambda config: config.inertia == "scaled_m" or config.output == "torque",
    tuning=Tuning(
        fields=("inertia", "inertia_scale", "damping", "stiffness", "deadband", "cutoff_hz"),
        spec=(("inertia", "group"), ("damping", "joint"), ("stiffness", "all"), ("deadband", "group"),
              ("cutoff_hz", "all")),
        groupings=("joint", "group", "all"),
        floors={"stiffness": 0.5},
        unused=lambda config: ({"diagonal": "inertia_scale", "scaled_m": "inertia"}[config.inertia],),
    ),
)
"""The joint-space admittance law."""
