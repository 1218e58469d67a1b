"""Seeded scenario distributions for recovery studies and tuning: a batch of scenarios as one pytree.

A scenario is what the world does to the arm during one rollout: where the arm starts, what the
hand does (a spring-damper gripping the tool and moving it along a minimum-jerk path), a push on
one link (magnitude, direction, onset, duration), the controller's rate divisor and feedback delay,
and the torque-sensor noise. :func:`sample` draws ``n`` of them from a :class:`ScenarioDist`
with numpy's seeded generator, so a study is reproducible from ``(dist, n, seed)``; the result is
a :class:`Scenarios` of arrays with a leading batch axis, ready for ``vmap`` (and for sharding
along that axis, :mod:`gen3jax.sim.sharding`).

The hand path of every scenario is: grip the tool at its start position p0, hold still until
``hand_start_s``, move by ``d = amplitude * direction`` over a duration drawn in
``[hand_move_s, hand_move_max_s]`` (minimum jerk), hold still; with ``release`` the hand lets go
after a hold drawn from ``hand_hold_s`` and nobody touches the arm for the rest of the horizon (the
whole use: grip, pull, hold, let go, untouched). Amplitude 0 is a hand that just holds the tool
(the recovery study); a scenario without grip (``p_free``) is an arm nobody touches.

What start-up zeroing leaves and the plant's spread: an unknown tool's weight
(``tool_mass``: a constant downward force at the bracelet's CoM, :attr:`Scenarios.load`; zeroing
removes its torque at the start pose, not its change as the arm moves), a constant torque-sensor
offset per joint (``sensor_offset``, which zeroing should remove), the servo's reference lag
(``servo_lag``) and the feedback delay; start poses from several named poses (``q0_poses``) with a
spread, and with probability ``p_near_limit`` one of joints 2, 4, 6 started 0.1-0.2 rad inside a
position limit.

Example::

    dist = ScenarioDist()
    scn = sample(dist, n=64, seed=0, model=gen3())
    scn.push.force_n.shape   # (64,)
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from gen3jax import kinematics
from gen3jax.model import pose
from gen3jax.model.types import N_JOINTS, Model
from gen3jax.sim import hand as hand_model

QUIET_S = 0.3
"""The final window of every scenario free of hand motion and pushes [s] (where settling is judged)."""


class Push(NamedTuple):
    """A push on one link: a constant force at the link's CoM over [onset, onset + duration)."""

    force_n: Any
    """Magnitude [N], shape (B,) (0: no push)."""
    W_u: Any
    """Direction, world frame, unit, shape (B, 3)."""
    onset_s: Any
    """Start time [s], shape (B,)."""
    duration_s: Any
    """Duration [s], shape (B,)."""
    link: Any
    """0-based index of the pushed link (0 = shoulder link, 6 = bracelet), int32, shape (B,)."""


class Scenarios(NamedTuple):
    """A batch of B scenarios (every leaf has the leading axis B)."""

    q0: Any
    """Initial joint positions [rad], shape (B, 7) (the arm starts at rest)."""
    hand: hand_model.HandParams
    """The simulated hand, every field with a leading axis B."""
    push: Push
    """The push disturbance."""
    divisor: Any
    """Physics periods per control period, int32, shape (B,) (1: 1 kHz, 25: 40 Hz)."""
    delay: Any
    """Feedback delay [physics periods], int32, shape (B,)."""
    noise_std: Any
    """Torque-sensor white noise [N m], shape (B,)."""
    offset_std: Any
    """Torque-sensor drifting offset, stationary standard deviation [N m], shape (B,)."""
    seed: Any
    """Per-scenario seed of the sensor noise, uint32, shape (B,)."""
    load: Push | None = None
    """A constant force over the whole horizon (an unknown tool's weight at link 6's CoM); None: none."""
    sensor_offset: Any = None
    """Constant torque-sensor offset [N m], shape (B, 7) (start of the drifting offset); None: 0."""
    servo_lag: Any = None
    """The servo's reference lag [s], shape (B,); None: the plant's."""

    @property
    def n(self) -> int:
        """Batch size B."""
        return int(np.shape(self.push.force_n)[0])


def _pair(name, value, *, lo=0.0, hi=np.inf, integer=False):
    v = tuple(value)
    if len(v) != 2 or not all(np.isfinite(x) for x in v) or not lo <= v[0] <= v[1] <= hi:
        raise ValueError(f"ScenarioDist: {name} must be a (low, high) pair with {lo:g} <= low <= high <= {hi:g}, "
                         f"got {value!r}")
    if integer and not all(float(x).is_integer() for x in v):
        raise ValueError(f"ScenarioDist: {name} must be whole numbers of physics periods, got {value!r}")


@dataclasses.dataclass(frozen=True)
class ScenarioDist:
    """A distribution of scenarios; every range is (low, high), drawn uniformly (stiffness log-uniformly)."""

    horizon_s: float = 1.5
    """Rollout length the scenarios are made for [s] (pushes end before it)."""
    q0: str = "home"
    """Named start pose (:func:`gen3jax.model.pose`)."""
    q0_spread: float = 0.15
    """Half-width of the uniform perturbation of every joint of the start pose [rad]."""
    hand_stiffness: tuple = (400.0, 3000.0)
    """Hand spring [N/m], within :data:`gen3jax.sim.hand.STIFFNESS_RANGE`."""
    hand_damping: tuple = (10.0, 40.0)
    """Hand damper [N s/m]."""
    hand_amplitude: tuple = (0.02, 0.08)
    """Distance the hand moves the tool [m] (0: it holds the tool still)."""
    hand_start_s: float = 0.1
    """Time the hand starts moving [s] (>= the controller's zeroing window in mode ``"cartesian"``)."""
    hand_move_s: float = 0.5
    """Shortest duration of the hand's move [s]."""
    hand_move_max_s: float = 0.0
    """Longest duration of the move [s] (drawn uniformly; 0: always ``hand_move_s``)."""
    hand_hold_s: tuple = (0.0, 0.0)
    """Hold still after the move, before the release [s] (with ``release``)."""
    release: bool = False
    """The hand lets go after the hold; the rest of the horizon nobody touches the arm."""
    p_free: float = 0.0
    """Probability that nobody grips the tool."""
    push_force: tuple = (5.0, 30.0)
    """Push magnitude [N]."""
    push_duration: tuple = (0.02, 0.15)
    """Push duration [s]."""
    push_onset: tuple = (0.7, 0.9)
    """Push start [s]."""
    push_links: tuple = (2, 3, 4, 5, 6)
    """Links that may be pushed (0-based)."""
    divisors: tuple = (1,)
    """Rate divisors to choose from (each its own compiled rollout)."""
    delay: tuple = (0, 3)
    """Feedback delay [physics periods]."""
    noise_std: tuple = (0.0, 0.2)
    """Torque-sensor white noise [N m]."""
    offset_std: tuple = (0.0, 0.1)
    """Torque-sensor offset drift [N m]."""
    q0_poses: tuple = ()
    """More named start poses, drawn uniformly with ``q0`` (() : ``q0`` only)."""
    p_near_limit: float = 0.0
    """Probability that one of joints 2, 4, 6 starts 0.1-0.2 rad inside one of its position limits."""
    tool_mass: tuple = (0.0, 0.0)
    """Unknown tool mass [kg] (its weight acts at link 6's CoM; the controller is not told)."""
    sensor_offset: tuple = (0.0, 0.0)
    """Largest constant torque-sensor offset per joint [N m] (drawn uniformly in +-(low..high), signed)."""
    servo_lag: tuple = (0.0, 0.0)
    """The servo's reference lag [s]; (0, 0): the plant's (:data:`gen3jax.sim.servo.TAU_LAG`)."""
    p_jerk: float = 0.0
    """Probability that a gripped scenario's move is a jerk instead: out by ``jerk_amplitude`` in a random
    direction and straight back, ``jerk_move_s`` each way (minimum jerk), by a braced hand (``jerk_stiffness``),
    then the hold and the release as the others (bench feel's ``jerk`` draws)."""
    jerk_amplitude: tuple = (0.03, 0.05)
    """Distance of a jerk out (and back) [m]."""
    jerk_move_s: tuple = (0.1, 0.2)
    """Duration of a jerk each way [s]."""
    jerk_stiffness: tuple = (3000.0, 5000.0)
    """Hand spring of a jerk [N/m] (log-uniform), within :data:`gen3jax.sim.hand.STIFFNESS_RANGE`."""

    def __post_init__(self):
        if not (np.isfinite(self.horizon_s) and self.horizon_s > 0):
            raise ValueError(f"ScenarioDist: horizon_s must be positive, got {self.horizon_s!r}")
        if not (np.isfinite(self.q0_spread) and 0 <= self.q0_spread <= 1.0):
            raise ValueError(f"ScenarioDist: q0_spread must be in [0, 1] rad, got {self.q0_spread!r}")
        for name in (self.q0, *self.q0_poses):
            pose(name)  # ValueError for an unknown pose name
        _pair("hand_stiffness", self.hand_stiffness, lo=hand_model.STIFFNESS_RANGE[0], hi=hand_model.STIFFNESS_RANGE[1])
        _pair("hand_damping", self.hand_damping, lo=hand_model.DAMPING_RANGE[0], hi=hand_model.DAMPING_RANGE[1])
        _pair("hand_amplitude", self.hand_amplitude, hi=0.5)
        for name in ("hand_start_s", "hand_move_s", "hand_move_max_s"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= (1e-3 if name == "hand_move_s" else 0)):
                raise ValueError(f"ScenarioDist: {name} must be a non-negative time [s], got {v!r}")
        if self.hand_move_max_s and self.hand_move_max_s < self.hand_move_s:
            raise ValueError(f"ScenarioDist: hand_move_max_s ({self.hand_move_max_s:g}) must be 0 or >= hand_move_s "
                             f"({self.hand_move_s:g})")
        _pair("hand_hold_s", self.hand_hold_s)
        if not isinstance(self.release, bool):
            raise ValueError(f"ScenarioDist: release must be true or false, got {self.release!r}")
        _pair("jerk_amplitude", self.jerk_amplitude, hi=0.5)
        _pair("jerk_move_s", self.jerk_move_s, lo=1e-3)
        _pair("jerk_stiffness", self.jerk_stiffness, lo=hand_model.STIFFNESS_RANGE[0], hi=hand_model.STIFFNESS_RANGE[1])
        for name in ("p_free", "p_near_limit", "p_jerk"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"ScenarioDist: {name} must be a probability, got {getattr(self, name)!r}")
        _pair("tool_mass", self.tool_mass, hi=5.0)
        _pair("sensor_offset", self.sensor_offset, hi=5.0)
        _pair("servo_lag", self.servo_lag, hi=0.2)
        _pair("push_force", self.push_force)
        _pair("push_duration", self.push_duration)
        _pair("push_onset", self.push_onset)
        for what, end in (("a push", self.push_onset[1] + self.push_duration[1]),
                          ("the hand motion", self.hand_end_s)):
            if end + QUIET_S > self.horizon_s + 1e-12:
                raise ValueError(f"ScenarioDist: {what} must end {QUIET_S:g} s before the horizon "
                                 f"({end:g} s + {QUIET_S:g} s > {self.horizon_s:g} s)")
        if not self.push_links or any(int(k) != k or not 0 <= k < N_JOINTS for k in self.push_links):
            raise ValueError(f"ScenarioDist: push_links must be link indices 0-6, got {self.push_links!r}")
        if not self.divisors or any(int(k) != k or k < 1 for k in self.divisors):
            raise ValueError(f"ScenarioDist: divisors must be positive integers, got {self.divisors!r}")
        _pair("delay", self.delay, integer=True)
        _pair("noise_std", self.noise_std)
        _pair("offset_std", self.offset_std)

    @property
    def longest_move_s(self) -> float:
        """The longest move of the hand [s]."""
        return max(self.hand_move_s, self.hand_move_max_s)

    @property
    def hand_end_s(self) -> float:
        """The latest end of the hand's motion (the release with ``release``) [s]."""
        move = max(self.longest_move_s, 2.0 * self.jerk_move_s[1] if self.p_jerk else 0.0)
        return self.hand_start_s + move + (self.hand_hold_s[1] if self.release else 0.0)

    @classmethod
    def from_dict(cls, d: dict) -> ScenarioDist:
        """From a JSON object (lists for the pairs); unknown keys raise ValueError."""
        names = {f.name for f in dataclasses.fields(cls)}
        if unknown := sorted(set(d) - names):
            raise ValueError(f"ScenarioDist: unknown field(s) {unknown}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})

    def to_dict(self) -> dict:
        """The JSON object (lists for the pairs); the jerk fields only with ``p_jerk`` > 0, so that the records of
        runs made before them (a checkpoint's config) stay as they were."""
        d = {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}
        if not self.p_jerk:
            for k in JERK_FIELDS:
                d.pop(k)
        return d


JERK_FIELDS = ("p_jerk", "jerk_amplitude", "jerk_move_s", "jerk_stiffness")
"""The fields of the jerks (:attr:`ScenarioDist.p_jerk`), added after runs were committed."""


QUICK = ScenarioDist(horizon_s=0.6, hand_start_s=0.0, hand_move_s=0.2, hand_amplitude=(0.02, 0.05),
                     push_force=(15.0, 30.0), push_duration=(0.02, 0.1), push_onset=(0.1, 0.2), delay=(0, 3),
                     noise_std=(0.0, 0.0), offset_std=(0.0, 0.0))
"""A 0.6 s, noise-free distribution for quick checks: the hand moves the tool 2-5 cm in 0.2 s, a
15-30 N push at 0.1-0.2 s. The tests and the notebooks' small mode use it (600 periods, delays up
to 3), so that they share compiled rollouts through the persistent compilation cache."""


def _is_number(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def checked_scenario_dist(d, where: str, base: dict | None = None) -> ScenarioDist:
    """A :class:`ScenarioDist` from a JSON object ``d`` (over ``base``, a ``to_dict()``; default: the
    class defaults), its values type-checked against the fields' defaults (``true`` is no number).

    Raises:
      ValueError: ``"{where}: <field> must be ..."`` for a wrong type, an unknown field or a bad value.
    """
    if not isinstance(d, dict):
        raise ValueError(f"{where} must be a JSON object, got {d!r}")
    defaults = ScenarioDist()
    for k, v in d.items():
        default = getattr(defaults, k, None)
        if k == "q0_poses":
            ok, what = isinstance(v, list | tuple) and all(isinstance(x, str) for x in v), "a list of pose names"
        elif isinstance(default, bool):
            ok, what = isinstance(v, bool), "true or false"
        elif isinstance(default, tuple):
            ok, what = isinstance(v, list | tuple) and all(_is_number(x) for x in v), "a list of numbers"
        elif isinstance(default, str):
            ok, what = isinstance(v, str), "a string"
        elif default is not None:
            ok, what = _is_number(v), "a number"
        else:
            continue  # unknown: ScenarioDist.from_dict names it
        if not ok:
            raise ValueError(f"{where}: {k} must be {what}, got {v!r}")
    try:
        return ScenarioDist.from_dict({**(base or {}), **d})
    except (ValueError, TypeError) as err:
        raise ValueError(f"{where}: {str(err).removeprefix('ScenarioDist: ')}") from None


@jax.jit
def _tool_positions(model: Model, q):
    """Tool-flange positions [m], (n, 3), of joint positions q (n, 7)."""
    return jax.vmap(lambda x: kinematics.tool_pose(model, x)[1])(q)


def _unit(rng, n):
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def hand_knots(p0, d, grip: bool, t_start: float, t_move: float, t_release: float | None = None):
    """Knot table (times (K,), positions (K, 3), grips (K,)) of the path: hold, move by d, hold (and let go at
    ``t_release`` [s], after the move, if given)."""
    t_end = t_start + t_move
    times = [0.0, t_start, t_end] + [t_end] * (hand_model.N_KNOTS - 3)
    pos = [p0, p0, p0 + d] + [p0 + d] * (hand_model.N_KNOTS - 3)
    grips = np.full(hand_model.N_KNOTS, 1.0 if grip else 0.0)
    if t_release is not None:
        times[3:] = [max(t_release, t_end)] * (hand_model.N_KNOTS - 3)
        grips[3:] = 0.0
    return np.array(times), np.array(pos), grips


def jerk_knots(p0, d, t_start: float, t_each: float, t_release: float | None = None):
    """Knot table of a jerk: hold, out by d and straight back (``t_each`` [s] each way), hold (and let go at
    ``t_release`` [s], after it, if given); as :func:`hand_knots`."""
    t_back = t_start + 2.0 * t_each
    times = [0.0, t_start, t_start + t_each, t_back] + [t_back] * (hand_model.N_KNOTS - 4)
    pos = [p0, p0, p0 + d, p0] + [p0] * (hand_model.N_KNOTS - 4)
    grips = np.ones(hand_model.N_KNOTS)
    if t_release is not None:
        times[4:] = [max(t_release, t_back)] * (hand_model.N_KNOTS - 4)
        grips[4:] = 0.0
    return np.array(times), np.array(pos), grips


def near_limit_poses(rng, q0, lo, hi, near) -> np.ndarray:
    """``q0`` (n, 7) with, where ``near`` (n,) is True, one of joints 2, 4, 6 moved 0.1-0.2 rad inside a limit."""
    q0 = q0.copy()
    n = len(q0)
    joint = rng.choice(np.array([1, 3, 5]), size=n)
    depth = rng.uniform(0.1, 0.2, size=n)
    upper = rng.uniform(size=n) < 0.5
    for i in np.flatnonzero(near):
        j = joint[i]
        q0[i, j] = hi[j] - depth[i] if upper[i] else lo[j] + depth[i]
    return q0


def sample(dist: ScenarioDist, n: int, seed: int, model: Model) -> Scenarios:
    """``n`` scenarios from ``dist``, reproducible from ``seed`` (numpy PCG64), in the model's dtype.

    Raises:
      ValueError: ``n < 1``.
    """
    if int(n) != n or n < 1:
        raise ValueError(f"scenarios: the batch must hold at least one scenario, got n = {n!r}")
    n = int(n)
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(model.q_lower, float), np.asarray(model.q_upper, float)
    q0 = pose(dist.q0) + rng.uniform(-dist.q0_spread, dist.q0_spread, size=(n, N_JOINTS))
    q0 = np.clip(q0, lo + 0.3, hi - 0.3)  # start clear of the repulsion zones
    extra = _extended_draws(dist, n, rng, lo, hi) if _extended(dist) else None
    if extra is not None:
        q0 = extra.pop("q0")
    W_p_T0 = np.asarray(_tool_positions(model, jnp.asarray(q0, model.dtype)))
    log_k = rng.uniform(*np.log(dist.hand_stiffness), size=n)
    hand_d = rng.uniform(*dist.hand_damping, size=n)
    amp = rng.uniform(*dist.hand_amplitude, size=n)
    hand_u = _unit(rng, n)
    grip = rng.uniform(size=n) >= dist.p_free
    move = release = None
    if extra is None:
        knots = [hand_knots(W_p_T0[i], amp[i] * hand_u[i], grip[i], dist.hand_start_s, dist.hand_move_s)
                 for i in range(n)]
    else:
        move, release = extra.pop("move_s"), extra.pop("release_s")
        knots = [hand_knots(W_p_T0[i], amp[i] * hand_u[i], grip[i], dist.hand_start_s, move[i],
                            None if release is None else release[i]) for i in range(n)]
    push = Push(
        force_n=rng.uniform(*dist.push_force, size=n),
        W_u=_unit(rng, n),
        onset_s=rng.uniform(*dist.push_onset, size=n),
        duration_s=rng.uniform(*dist.push_duration, size=n),
        link=rng.choice(np.asarray(dist.push_links), size=n).astype(np.int32),
    )
    circle_u = np.tile([1.0, 0.0, 0.0], (n, 1))
    hand = hand_model.HandParams(
        stiffness=np.exp(log_k),
        damping=hand_d,
        t_knots=np.stack([k[0] for k in knots]),
        W_p_knots=np.stack([k[1] for k in knots]),
        grip_knots=np.stack([k[2] for k in knots]),
        circle_radius=np.zeros(n),
        circle_period=np.full(n, 4.0),
        circle_t0=np.zeros(n),
        W_u_circle=circle_u,
        W_v_circle=np.tile([0.0, 1.0, 0.0], (n, 1)),
    )
    scn = Scenarios(
        q0=q0,
        hand=hand,
        push=push,
        divisor=rng.choice(np.asarray(dist.divisors), size=n).astype(np.int32),
        delay=rng.integers(int(dist.delay[0]), int(dist.delay[1]) + 1, size=n).astype(np.int32),
        noise_std=rng.uniform(*dist.noise_std, size=n),
        offset_std=rng.uniform(*dist.offset_std, size=n),
        seed=rng.integers(0, 2**32, size=n, dtype=np.uint32),
    )
    if extra is not None:
        scn = scn._replace(**extra)
    if dist.p_jerk > 0:  # drawn last: the other draws stay those of a distribution without jerks
        scn = scn._replace(hand=_with_jerks(dist, rng, scn.hand, W_p_T0, grip, move, release))
    return as_arrays(validate(scn), model.dtype)


def _with_jerks(dist: ScenarioDist, rng, hand, W_p_T0, grip, move, release):
    """``hand`` with, in a fraction ``p_jerk`` of the gripped scenarios, the move replaced by a jerk
    (:func:`jerk_knots`) of a braced hand, the hold before the release kept."""
    n = len(grip)
    jerk = grip & (rng.uniform(size=n) < dist.p_jerk)
    amp = rng.uniform(*dist.jerk_amplitude, size=n)
    each = rng.uniform(*dist.jerk_move_s, size=n)
    u = _unit(rng, n)
    k = np.exp(rng.uniform(*np.log(dist.jerk_stiffness), size=n))
    t_knots, W_p_knots, grips = (np.array(hand.t_knots), np.array(hand.W_p_knots), np.array(hand.grip_knots))
    stiffness = np.array(hand.stiffness)
    for i in np.flatnonzero(jerk):
        t_move = dist.hand_move_s if move is None else move[i]
        t_rel = None if release is None else release[i] - t_move + 2.0 * each[i]
        t_knots[i], W_p_knots[i], grips[i] = jerk_knots(W_p_T0[i], amp[i] * u[i], dist.hand_start_s, each[i], t_rel)
        stiffness[i] = k[i]
    return hand._replace(t_knots=t_knots, W_p_knots=W_p_knots, grip_knots=grips, stiffness=stiffness)


def _extended(dist: ScenarioDist) -> bool:
    """Whether ``dist`` uses a field added with the whole use (older distributions draw as they did)."""
    return bool(dist.hand_move_max_s or dist.release or dist.q0_poses or dist.p_near_limit or dist.tool_mass[1]
                or dist.p_jerk
                or dist.sensor_offset[1] or dist.servo_lag[1])


def _extended_draws(dist: ScenarioDist, n: int, rng, lo, hi) -> dict:
    """The draws of the added fields (after those of the older ones, so these stay as they were)."""
    names = (dist.q0, *dist.q0_poses)
    base = np.stack([pose(names[k]) for k in rng.integers(0, len(names), size=n)])
    q0 = np.clip(base + rng.uniform(-dist.q0_spread, dist.q0_spread, size=(n, N_JOINTS)), lo + 0.3, hi - 0.3)
    q0 = near_limit_poses(rng, q0, lo, hi, rng.uniform(size=n) < dist.p_near_limit)
    move = rng.uniform(dist.hand_move_s, dist.longest_move_s, size=n)
    hold = rng.uniform(*dist.hand_hold_s, size=n)
    mass = rng.uniform(*dist.tool_mass, size=n)
    sign = np.where(rng.uniform(size=(n, N_JOINTS)) < 0.5, -1.0, 1.0)
    offset = sign * rng.uniform(*dist.sensor_offset, size=(n, N_JOINTS))
    lag = rng.uniform(*dist.servo_lag, size=n) if dist.servo_lag[1] > 0 else None
    load = Push(force_n=9.81 * mass, W_u=np.tile([0.0, 0.0, -1.0], (n, 1)), onset_s=np.zeros(n),
                duration_s=np.full(n, dist.horizon_s + 1.0), link=np.full(n, N_JOINTS - 1, np.int32))
    return dict(q0=q0, move_s=move, release_s=dist.hand_start_s + move + hold if dist.release else None,
                load=load, sensor_offset=offset, servo_lag=lag)


def as_arrays(scn: Scenarios, dtype) -> Scenarios:
    """The scenarios as jax arrays: floating leaves in ``dtype``, integer leaves kept."""
    def cast(x):
        x = np.asarray(x)
        return jnp.asarray(x, dtype) if np.issubdtype(x.dtype, np.floating) else jnp.asarray(x)

    return jax.tree.map(cast, scn)


_NONNEG = ("push.force_n", "push.onset_s", "push.duration_s", "noise_std", "offset_std", "hand.damping", "delay",
           "load.force_n", "load.duration_s")


def _leaves(scn: Scenarios) -> dict:
    out = {}
    for name, value in scn._asdict().items():
        if value is None:
            continue
        if isinstance(value, tuple):
            out.update({f"{name}.{k}": v for k, v in value._asdict().items() if v is not None})
        else:
            out[name] = value
    return out


def validate(scn: Scenarios) -> Scenarios:
    """Return ``scn`` if it is a valid, non-empty batch; ValueError naming the field and scenario otherwise.

    Checks: at least one scenario, one batch size for every leaf, no NaN/inf, non-negative
    magnitudes, times, delays and noise, positive divisors, pushed links 0-6, unit push
    directions, hand stiffness within :data:`gen3jax.sim.hand.STIFFNESS_RANGE`.
    """
    leaves = {k: np.asarray(v) for k, v in _leaves(scn).items()}
    sizes = {k: (v.shape[0] if v.ndim else None) for k, v in leaves.items()}
    n = sizes["push.force_n"]
    if not n:
        raise ValueError("scenarios: empty batch (n = 0); sample at least one scenario")
    for name, size in sizes.items():
        if size != n:
            raise ValueError(f"scenarios: {name} has batch size {size}, expected {n}")
    for name, v in leaves.items():
        if np.issubdtype(v.dtype, np.floating) and not np.all(np.isfinite(v)):
            i = int(np.argwhere(~np.isfinite(v.reshape(n, -1)))[0, 0])
            raise ValueError(f"scenarios: {name} of scenario {i} is NaN or inf")
    for name in (k for k in _NONNEG if k in leaves):
        if (bad := np.flatnonzero(np.reshape(leaves[name] < 0, (n, -1)).any(axis=1))).size:
            raise ValueError(f"scenarios: {name} of scenario {int(bad[0])} is negative ({leaves[name][bad[0]]})")
    checks = (
        ("divisor", leaves["divisor"] < 1, "must be >= 1"),
        ("push.link", (leaves["push.link"] < 0) | (leaves["push.link"] >= N_JOINTS), "must be a link index 0-6"),
        ("push.W_u", np.abs(np.linalg.norm(leaves["push.W_u"], axis=1) - 1.0) > 1e-6, "must be a unit vector"),
        ("servo_lag", leaves.get("servo_lag", np.ones(n)) <= 0, "must be a positive time [s]"),
        ("hand.stiffness", (leaves["hand.stiffness"] < hand_model.STIFFNESS_RANGE[0])
         | (leaves["hand.stiffness"] > hand_model.STIFFNESS_RANGE[1]),
         f"must be within {hand_model.STIFFNESS_RANGE} N/m"),
    )
    for name, bad, what in checks:
        if name not in leaves:
            continue
        if (idx := np.flatnonzero(bad)).size:
            raise ValueError(f"scenarios: {name} of scenario {int(idx[0])} {what}, got {leaves[name][idx[0]]}")
    return scn


def take(scn: Scenarios, idx) -> Scenarios:
    """The scenarios at ``idx`` (an int array or slice) along the batch axis."""
    return jax.tree.map(lambda x: x[idx], scn)


def concat(parts) -> Scenarios:
    """Batches joined along the batch axis."""
    return jax.tree.map(lambda *xs: jnp.concatenate(xs, axis=0), *parts)


def by_divisor(scn: Scenarios) -> dict[int, np.ndarray]:
    """Indices of the scenarios of each rate divisor: ``{divisor: indices}`` (a rollout compiles per divisor)."""
    div = np.asarray(scn.divisor)
    return {int(k): np.flatnonzero(div == k) for k in np.unique(div)}
