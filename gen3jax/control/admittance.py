r"""Drag-to-move: an admittance controller as one pure step ``(gains, state, feedback) -> (state, command)``.

The same step runs in the 1 kHz real-time loop (numpy feedback in), in the CPU simulated arm and in
batched, differentiated MJX rollouts: it is plain ``jnp``, the modes are chosen by the static
:class:`ControllerConfig`, and every traced decision is a ``jnp.where``.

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
:math:`\tau_{rep}` and the bounds are :func:`limit_repulsion` and :func:`speed_bounds`, sat is
:func:`soft_clip`, :math:`\phi` the speed fraction. The limit repulsion is a brake, not a spring:
it acts only on joints whose free motion :math:`v_f` points into a limit, and at most stops them,
so an arm that nobody pushes never moves, even inside the zone (issue 11: it used to push a
released arm away from the limit by tens of millimetres).

Start-up zeroing (``ControllerConfig.zero_s``, off by default in this mode): the estimate's mean
over a steady window at rest is removed from it (:func:`gen3jax.control.observer.zeroing_step`);
until then the command is zero.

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

Smoothness: :func:`smooth_deadband` and :func:`limit_repulsion` (a C1 potential) are C1, the
acceleration limit :func:`soft_clip` C2. The speed limit is a projection (a clip) onto bounds that
are C1 in q, on purpose: it acts on the integrated speed, the state, so nothing winds up against
it, while a smooth saturation there settles a sustained push below the limit at a level set by
:math:`\Delta t\,\ddot q_{max}` (0.61 of 0.70 rad/s at 1 kHz with the default gains), so the feel
would change with the loop rate. The acceleration limit acts on the step, not the state, and is the
identity near rest, so steady states are exact.

Faults: a sample with a fault flag (other than ``FAULT_LIMIT``: a joint beyond its limit must still
be dragged back) or a non-finite value commands zero and leaves the state as it was, with zero
commanded speed. A zero torque does not hold the arm: on a fault the backend must ``stop()``.

Example::

    config = ControllerConfig(dt=1e-3)
    gains = default_gains(model)
    step = make_step(model, config)
    state = init_state(config, gains, model, robot.read())
    while running:
        state, qd_cmd = step(gains, state, robot.read())
        robot.command_velocity(np.asarray(qd_cmd))
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl

from gen3jax.control import observer as torque_observer
from gen3jax.control import paper
from gen3jax.control.gains import LIMITED_JOINTS, AdmittanceGains, PaperGains
from gen3jax.control.observer import ZeroState, zeroing_init, zeroing_step
from gen3jax.model.types import Model
from gen3jax.types import FAULT_LIMIT, Feedback

MODES = ("admittance", "paper", "cartesian")
INERTIAS = ("scaled_m", "diagonal")
OBSERVERS = ("direct", "momentum")
OUTPUTS = ("velocity", "torque")
SOFT_KNEE = 0.8
"""Fraction of a limit up to which :func:`soft_clip` is the identity."""
ZERO_TOL = (1.0, 1.0, 1.0, 1.0, 0.4, 0.4, 0.4)
"""Joint mode's zeroing: largest departure of the estimate from its window mean [N m], per joint."""
ZERO_SPEED = 0.02
"""Zeroing: largest joint speed of an arm at rest [rad/s]."""


@dataclasses.dataclass(frozen=True)
class ControllerConfig:
    """Static choices of the controller (hashable: a ``jit`` static argument, never traced)."""

    mode: str = "admittance"
    """``"admittance"`` (joint space, this module), ``"cartesian"`` (at the tool, :mod:`gen3jax.control.cartesian`,
    velocity only) or ``"paper"`` (:mod:`gen3jax.control.paper`, velocity only)."""
    inertia: str = "diagonal"
    """Virtual inertia ``"scaled_m"`` (S M(q) S) or ``"diagonal"`` (diag(gains.inertia))."""
    observer: str = "momentum"
    """External-torque estimate ``"direct"`` or ``"momentum"``."""
    output: str = "velocity"
    """Command joint speeds [rad/s] (``"velocity"``) or joint torques [N m] (``"torque"``)."""
    dt: float = 1e-3
    """Control period [s]."""
    frame: str = "base"
    """Mode ``"cartesian"``: the frame of the virtual mass, damping and stiffness, ``"base"`` or ``"tool"``."""
    zero_s: float | None = None
    """Start-up zeroing window [s] (:func:`gen3jax.control.observer.zeroing_step`): the command is zero until
    the estimate has been steady this long, then its mean is removed. None: 0.4 s in mode ``"cartesian"``,
    0 (off) in mode ``"admittance"``; mode ``"paper"`` has none."""

    def __post_init__(self):
        from gen3jax.control import cartesian

        for field, allowed in (("mode", MODES), ("inertia", INERTIAS), ("observer", OBSERVERS), ("output", OUTPUTS)):
            if getattr(self, field) not in allowed:
                raise ValueError(f"ControllerConfig: {field} must be one of {allowed}, got {getattr(self, field)!r}")
        if not (isinstance(self.dt, int | float) and math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"ControllerConfig: dt must be a positive number of seconds, got {self.dt!r}")
        if self.mode == "paper" and self.output != "velocity":
            raise ValueError("ControllerConfig: mode 'paper' commands joint speeds; output must be 'velocity'")
        if self.mode == "cartesian" and self.output != "velocity":
            raise ValueError("ControllerConfig: mode 'cartesian' commands joint speeds (its torque output is not "
                             "written yet); output must be 'velocity'")
        cartesian.check_frame(self.frame)
        z = self.zero_s
        if z is not None and not (isinstance(z, int | float) and math.isfinite(z) and 0 <= z <= 10.0):
            raise ValueError(f"ControllerConfig: zero_s must be None or a window in [0, 10] s, got {z!r}")
        if self.mode == "paper" and z:
            raise ValueError("ControllerConfig: mode 'paper' is the report's algorithm as written: no zeroing")

    @property
    def zero_samples(self) -> int:
        """Samples of the start-up zeroing window (0: none)."""
        from gen3jax.control import cartesian

        default = cartesian.ZERO_S if self.mode == "cartesian" else 0.0
        return cartesian.zero_samples(default if self.zero_s is None else float(self.zero_s), self.dt)

    @property
    def needs_bias(self) -> bool:
        """Whether a step needs C qd + G."""
        return self.mode == "paper" or self.observer == "direct" or self.output == "torque"

    @property
    def needs_mass(self) -> bool:
        """Whether a step needs M(q)."""
        return (self.mode == "paper" or (self.mode == "admittance" and self.inertia == "scaled_m")
                or self.output == "torque")


class ControllerState(NamedTuple):
    """Controller state (shapes (7,), dtype of the model)."""

    tau_ext: Any
    """Latest external-torque estimate, before deadband and filter [N m]."""
    tau_f: Any
    """Deadbanded, low-passed external torque [N m]."""
    qd_cmd: Any
    """Commanded joint speed of the last sample [rad/s] (the virtual velocity; 0 in torque output)."""
    q_anchor: Any
    """Anchor pose of the virtual spring [rad]."""
    observer: torque_observer.ObserverState
    """Momentum-observer state (carried unchanged with the direct estimate and in mode ``"paper"``)."""
    zero: ZeroState
    """Start-up zeroing: the offset removed from ``tau_ext`` and whether guiding is on (``zero.guiding``)."""
    cart: Any = None
    """Mode ``"cartesian"``: its :class:`gen3jax.control.cartesian.CartesianState`, None in the other modes (in
    mode ``"cartesian"``, ``tau_f`` holds the low-passed elbow torque of the null space)."""


def smooth_deadband(x, band, width):
    r"""C1 deadband: exactly 0 for :math:`|x| \le d - w` (if w <= d), :math:`x \mp d` for :math:`|x| \ge d + w`.

    .. math::

       \mathrm{db}(x) = g(x - d) - g(-x - d), \qquad
       g(y) = \frac{(\mathrm{clip}(y, -w, w) + w)^2}{4 w} + \max(y - w, 0)

    ``g`` is a ramp whose corner is rounded by a parabola over :math:`[-w, w]`. Odd and monotone;
    for :math:`w > d` the band shrinks to a slope :math:`1 - d/w` around 0. ``band`` d >= 0 and
    ``width`` w > 0 [N m], broadcast against ``x``.
    """

    def g(y):
        return (jnp.clip(y, -width, width) + width) ** 2 / (4.0 * width) + jnp.maximum(y - width, 0.0)

    return g(x - band) - g(-x - band)


def low_pass_alpha(cutoff_hz, dt):
    r"""Smoothing factor :math:`\alpha = 1 - e^{-2\pi f_c \Delta t}` of a first-order low-pass.

    ``y_k = y_{k-1} + alpha (x_k - y_{k-1})``: a unit step gives :math:`y_n = 1 - e^{-2\pi f_c n \Delta t}`.
    """
    return 1.0 - jnp.exp(-2.0 * jnp.pi * cutoff_hz * dt)


def soft_clip(x, limit, knee: float = SOFT_KNEE):
    r"""Smooth saturation to :math:`[-l, l]`: the identity for :math:`|x| \le b = \kappa l`, then a tanh.

    .. math::

       \mathrm{sat}(x) = \begin{cases} x & |x| \le b \\
           \mathrm{sign}(x)\,\big(l - c\,(1 - \tanh\tfrac{|x| - b}{c})\big) & |x| > b \end{cases},
       \qquad c = l - b

    C2 at the knee; written as :math:`l` minus a non-negative term, so :math:`|\mathrm{sat}(x)| \le l`
    holds exactly in floating point.
    """
    c = (1.0 - knee) * limit
    b = knee * limit

    def tail(e):  # e = |x| - b >= 0 where used; clamped so the unused branch stays finite
        return limit - c * (1.0 - jnp.tanh(jnp.maximum(e, 0.0) / c))

    return jnp.where(x > b, tail(x - b), jnp.where(x < -b, -tail(-x - b), x))


def _limit_distances(model: Model, q):
    idx = jnp.array(LIMITED_JOINTS)
    q_l = q[idx]
    return q_l - model.q_lower[idx], model.q_upper[idx] - q_l


def limit_repulsion(model: Model, q, gain, zone):
    r"""Torque of the limit potential :math:`U = \tfrac{k}{2}\sum (z - \delta)_+^2` on joints 2, 4, 6 [N m], shape (7,).

    .. math::

       \tau_{rep} = -\partial U/\partial q = k\,\big((z - \delta_{lo})_+ - (z - \delta_{up})_+\big),
       \quad \delta_{lo} = q - q_{lower}, \ \delta_{up} = q_{upper} - q

    ``gain`` k [N m/rad] and ``zone`` z [rad] have shape (3,); zero outside the zones.
    """
    d_lo, d_up = _limit_distances(model, q)
    tau = gain * (jnp.maximum(zone - d_lo, 0.0) - jnp.maximum(zone - d_up, 0.0))
    return jnp.zeros_like(q).at[jnp.array(LIMITED_JOINTS)].set(tau)


def speed_bounds(model: Model, q, qd_max, zone):
    r"""Lower and upper speed bounds [rad/s], shape (7,) each: :math:`\mp\dot q_{max}`, shrunk near a limit.

    .. math::

       \underline v = -\dot q_{max}\, s(\delta_{lo}/z), \qquad \overline v = \dot q_{max}\, s(\delta_{up}/z),
       \qquad s(u) = 3u^2 - 2u^3 \text{ on } [0, 1]

    on joints 2, 4, 6 (:math:`s = 1` on the others): the full bound outside the zone, shrinking
    smoothly (C1 in q) inside it, exactly 0 toward a limit at (and beyond) it. ``qd_max`` has
    shape (7,), ``zone`` z [rad] shape (3,).
    """
    d_lo, d_up = _limit_distances(model, q)

    def s(u):
        u = jnp.clip(u, 0.0, 1.0)
        return u * u * (3.0 - 2.0 * u)

    idx = jnp.array(LIMITED_JOINTS)
    ones = jnp.ones_like(qd_max)
    return -qd_max * ones.at[idx].set(s(d_lo / zone)), qd_max * ones.at[idx].set(s(d_up / zone))


def _anchor_offset(model: Model, q, q_anchor):
    """q - q_anchor [rad], wrapped to (-pi, pi] on the continuous joints (infinite limits)."""
    dq = q - q_anchor
    wrapped = jnp.arctan2(jnp.sin(dq), jnp.cos(dq))
    return jnp.where(jnp.isinf(model.q_upper), wrapped, dq)


def _inputs(model: Model, feedback: Feedback):
    dtype = model.dtype
    q, qd, tau = (jnp.asarray(x, dtype) for x in (feedback.q, feedback.qd, feedback.tau))
    return q, qd, tau


def init_state(config: ControllerConfig, gains, model: Model, feedback: Feedback) -> ControllerState:
    """The state at the first sample: anchor at the measured pose, zero speed and filtered torque.

    ``gains`` is accepted so that every mode shares one signature; no mode reads it at init. The
    observer residual starts at the direct estimate, so an arm at rest starts without a transient;
    with zeroing on (``config.zero_samples``) the window starts at it and guiding is off. Jit-compiled
    (once per model structure and config); also callable inside jit.
    """
    del gains
    return _init_state(config.mode == "cartesian", config.zero_samples > 0, model, *_inputs(model, feedback))


@functools.partial(jax.jit, static_argnums=(0, 1))
def _init_state(cartesian_mode: bool, zeroing: bool, model: Model, q, qd, tau) -> ControllerState:
    from gen3jax.control import cartesian

    terms = torque_observer.dynamics_terms(model, q, qd, need_bias=True, need_mass=False)
    zero = jnp.zeros_like(q)
    tau_ext = torque_observer.direct_estimate(terms, tau)
    return ControllerState(
        tau_ext=tau_ext,
        tau_f=zero,
        qd_cmd=zero,
        q_anchor=q,
        observer=torque_observer.observer_init(terms, tau),
        zero=zeroing_init(tau_ext, zeroing),
        cart=cartesian.cartesian_init(model, q) if cartesian_mode else None,
    )


def _estimate(config: ControllerConfig, observer_gain, zero_tol, zero_speed, state: ControllerState, qd, tau, terms):
    """(observer state, raw estimate, zeroing state, zeroed estimate) of one sample."""
    if config.observer == "momentum":
        observer_state = torque_observer.momentum_observer_step(terms, state.observer, tau, observer_gain, config.dt)
        tau_ext = observer_state.r
    else:
        observer_state = state.observer
        tau_ext = torque_observer.direct_estimate(terms, tau)
    zero = state.zero
    if config.zero_samples:
        zero = zeroing_step(zero, tau_ext, qd, config.zero_samples, zero_tol, zero_speed)
    return observer_state, tau_ext, zero, tau_ext - zero.offset


def _admittance(model: Model, config: ControllerConfig, g: AdmittanceGains, state, q, qd, tau, terms):
    dt = config.dt
    observer_state, tau_ext, zero, tau_zeroed = _estimate(config, g.observer_gain, jnp.asarray(ZERO_TOL, q.dtype),
                                                          ZERO_SPEED, state, qd, tau, terms)
    guiding = zero.guiding > 0.5
    x = smooth_deadband(tau_zeroed, g.deadband, g.deadband_width)
    tau_f = state.tau_f + low_pass_alpha(g.cutoff_hz, dt) * (x - state.tau_f)

    v0 = state.qd_cmd if config.output == "velocity" else qd
    force = tau_f - g.stiffness * _anchor_offset(model, q, state.q_anchor)
    repulsion = limit_repulsion(model, q, g.repulsion_gain, g.repulsion_zone)
    diag = dt * g.damping + dt * dt * g.stiffness
    if config.inertia == "diagonal":
        def solve(rhs):
            return rhs / (g.inertia + diag)

        v_free = solve(g.inertia * v0 + dt * force)
    else:
        sqrt_s = jnp.sqrt(g.inertia_scale)
        M_v = sqrt_s[:, None] * terms.M * sqrt_s[None, :]
        factor = jsl.cho_factor(M_v + jnp.diag(diag), lower=True)

        def solve(rhs):
            return jsl.cho_solve(factor, rhs)

        v_free = solve(M_v @ v0 + dt * force)
    # The limit repulsion brakes motion into a limit, and only that: it acts where the free motion
    # points into the limit and stops at zero speed, so it never pushes an arm that is left alone.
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
                          zero=zero, cart=None)
    return new, command


def _cartesian(model: Model, config: ControllerConfig, g, state: ControllerState, q, qd, tau, terms):
    from gen3jax.control import cartesian

    observer_state, tau_ext, zero, tau_zeroed = _estimate(config, g.observer_gain, g.zero_tol, g.zero_speed, state,
                                                          qd, tau, terms)
    cart, tau_f, v, _ = cartesian.cartesian_command(model, config.frame, config.dt, g, state.cart, state.tau_f,
                                                    state.qd_cmd, q, tau_zeroed, zero.guiding > 0.5,
                                                    state.zero.guiding > 0.5)
    new = ControllerState(tau_ext=tau_ext, tau_f=tau_f, qd_cmd=v, q_anchor=state.q_anchor, observer=observer_state,
                          zero=zero, cart=cart)
    return new, v


def controller_step(model: Model, config: ControllerConfig, gains, state: ControllerState, feedback: Feedback):
    """One control sample: ``(state, command)``, pure and jit-able with ``config`` static.

    Args:
      model: the arm (traced or closed over).
      config: static :class:`ControllerConfig`.
      gains: :class:`AdmittanceGains` (mode ``"admittance"``), :class:`PaperGains` (mode ``"paper"``) or
        :class:`gen3jax.control.cartesian.CartesianGains` (mode ``"cartesian"``).
      state: :class:`ControllerState` from :func:`init_state` or the previous step.
      feedback: :class:`gen3jax.types.Feedback` (numpy or jax arrays; cast to the model dtype).

    Returns:
      (state, command): command is joint speeds [rad/s] or joint torques [N m], shape (7,).
    """
    from gen3jax.control.cartesian import CartesianGains

    expected = {"paper": PaperGains, "cartesian": CartesianGains}.get(config.mode, AdmittanceGains)
    if not isinstance(gains, expected):
        raise TypeError(f"mode {config.mode!r} takes {expected.__name__}, got {type(gains).__name__}")
    q, qd, tau = _inputs(model, feedback)
    ok = jnp.bitwise_and(jnp.asarray(feedback.fault), ~FAULT_LIMIT) == 0
    ok = ok & jnp.all(jnp.isfinite(q) & jnp.isfinite(qd) & jnp.isfinite(tau))
    # A bad sample is replaced by a harmless one before any arithmetic, so that neither the values
    # nor the gradients of the branch that is thrown away can be NaN.
    q = jnp.where(ok, q, state.q_anchor)
    qd = jnp.where(ok, qd, 0.0)
    tau = jnp.where(ok, tau, 0.0)
    terms = torque_observer.dynamics_terms(model, q, qd, need_bias=config.needs_bias, need_mass=config.needs_mass)
    if config.mode == "paper":
        command = paper.paper_command(gains, q, qd, tau, terms, config.dt)
        new = state._replace(tau_ext=paper.torque_estimate(gains, tau, terms), qd_cmd=command)
    elif config.mode == "cartesian":
        new, command = _cartesian(model, config, gains, state, q, qd, tau, terms)
    else:
        new, command = _admittance(model, config, gains, state, q, qd, tau, terms)
    held = state._replace(qd_cmd=jnp.zeros_like(state.qd_cmd))
    new = jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), new, held)
    return new, jnp.where(ok, command, 0.0)


def make_step(model: Model, config: ControllerConfig):
    """A jit-compiled ``step(gains, state, feedback) -> (state, command)`` for one arm and config.

    The model is closed over: its arrays become compile-time constants (XLA folds the parameter
    arithmetic), and a new model means a new ``make_step``. Gains, state and feedback are traced, so
    new values of the same shapes and dtypes never retrace. Send ``t`` as a Python float and
    ``fault`` as a Python int (weakly typed): a NumPy scalar has another type and traces once more
    (:func:`gen3jax.runtime.loop.normalize_feedback` does this). To vmap over models (or
    differentiate w.r.t. them), jit :func:`controller_step` with ``config`` static instead.
    """
    if not isinstance(config, ControllerConfig):
        raise TypeError(f"config must be a ControllerConfig, got {type(config).__name__}")

    @jax.jit
    def step(gains, state: ControllerState, feedback: Feedback):
        return controller_step(model, config, gains, state, feedback)

    return step
