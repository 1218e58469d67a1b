"""The checks of every feedback sample the loop reads, before the controller sees it.

A sample stops the arm (the reason is one line) when

- it has a wrong shape or NaN/inf, carries a fault flag the loop stops on (stale, NaN, arm fault;
  a joint at its position limit is left to the controller), or its time stamp has not advanced
  for ``stale_cycles`` cycles (:func:`feedback_problem`);
- it is implausible (:class:`Plausibility`, new samples only): a measured speed beyond the model's
  limit (with a margin); torques, or positions and speeds, repeated bit for bit for ``frozen_s``
  while the arm moves or is commanded to (a dead or stuck sensor, old data under new stamps); the
  controller's estimate of the external torque (``state.tau_ext`` where the state has it) beyond
  what a hand can give at the current pose through the arm's levers (:func:`hand_torque_bound`), once guiding is
  on (while zeroing the command is zero and a hand on the arm is told to let go, :class:`ZeroingMonitor`, not
  blamed on the sensor);
- the controller's own checks raised a fault (``state.zero.fault``, :mod:`gen3jax.control.detect`): an
  undeclared tool or torques that oppose gravity at zeroing, a torque step, too many spikes, an encoder
  jump, a near-frozen torque, motion no hand explains (:func:`fault_reason` words it).

Kept cheap: they run in every cycle (a few us).
"""

from __future__ import annotations

import functools
import logging
import math

import numpy as np

from gen3jax.control import detect
from gen3jax.model.types import N_JOINTS, Model
from gen3jax.types import FAULT_ARM, FAULT_LIMIT, FAULT_NAN, FAULT_STALE, Feedback, feedback_fault

log = logging.getLogger(__name__)

MOVING_RAD_S = 0.01
"""A joint faster than this moves; a speed command beyond it is a command to move [rad/s]."""
HAND_FORCE_N = 300.0
"""The largest force a person's hand (one arm, braced) plausibly exerts on the arm [N] (a design figure: about what
one arm pulls at most standing; the benchmark's braced jerks peak near 190 N)."""
HAND_MOMENT_NM = 10.0
"""The largest moment a hand plausibly twists a link or the tool with, about any axis [N m] (a design figure)."""
BOUND_STEP_RAD = 0.005
"""The hand's bound is evaluated again once a joint has turned this far from where it was [rad] (a few hundred us
each time; the levers change by millimetres)."""
LINK_RADIUS_M = 0.06
"""How far a hand's grip lies beyond a link frame's origin, off its axis [m] (the Gen3's links are about 0.1 m
across: a margin on the lever)."""


@functools.cache
def _frame_points():
    """The jitted ``(model, q) -> (W_z_L (7, 3), W_p_L (7, 3), W_p_T (3,))``: joint axes, link origins, flange."""
    import jax

    from gen3jax import kinematics

    def points(model, q):
        W_R_L, W_p_L = kinematics.link_poses(model, q)
        return W_R_L[:, :, 2], W_p_L, kinematics.tool_pose(model, q)[1]

    return jax.jit(points)


def hand_levers(model: Model, q) -> np.ndarray:
    """The longest lever a hand on the arm has about each joint axis at pose ``q`` [rad] (7,): the largest distance
    from axis j of the link origins beyond it and of the flange, plus :data:`LINK_RADIUS_M` [m], shape (7,)."""
    W_z, W_p, W_p_T = (np.asarray(a, float) for a in _frame_points()(model, np.asarray(q, float)))
    points = np.concatenate([W_p, W_p_T[None]], axis=0)  # (8, 3): link origins 1-7, flange
    r = points[None, :, :] - W_p[:, None, :]  # (7, 8, 3): from the origin of axis j
    off_axis = np.linalg.norm(np.cross(r, W_z[:, None, :]), axis=-1)  # (7, 8)
    beyond = np.arange(8)[None, :] > np.arange(N_JOINTS)[:, None]  # the points axis j moves
    return np.max(np.where(beyond, off_axis, 0.0), axis=1) + LINK_RADIUS_M


def hand_torque_bound(model: Model, q, force_N: float = HAND_FORCE_N, moment_Nm: float = HAND_MOMENT_NM):
    """The largest torque [N m] (7,) a hand exerting at most ``force_N`` [N] and ``moment_Nm`` [N m] anywhere on
    the arm gives on each joint at pose ``q`` [rad] (7,): ``force_N * lever + moment_Nm`` (:func:`hand_levers`)."""
    return force_N * hand_levers(model, q) + moment_Nm


def feedback_problem(fb: Feedback, stop_faults: int, stale_cycles: int, q_lower, q_upper, same_t: int) -> str | None:
    """Why ``fb`` must stop the arm, or None.

    Args:
      fb: the sample (float64 arrays, :func:`gen3jax.runtime.controller.normalize_feedback`).
      stop_faults: the ``gen3jax.types.FAULT_*`` flags that stop the arm.
      stale_cycles: cycles without an advancing time stamp that make the feedback stale.
      q_lower, q_upper: the position limits [rad], shape (7,) (for ``FAULT_LIMIT`` in ``stop_faults``).
      same_t: cycles in a row whose time stamp has not advanced.
    """
    if fb.q.shape != (N_JOINTS,) or fb.qd.shape != (N_JOINTS,) or fb.tau.shape != (N_JOINTS,):
        return "feedback has a wrong shape"
    # a NaN or inf anywhere makes the sum non-finite (finite values overflow only near 1e308: a stop too)
    total = fb.t + np.add.reduce(fb.q) + np.add.reduce(fb.qd) + np.add.reduce(fb.tau)
    flags = fb.fault if math.isfinite(total) else fb.fault | FAULT_NAN
    if stop_faults & FAULT_LIMIT and not flags & FAULT_NAN:
        flags = feedback_fault(fb, q_lower, q_upper)
    if flags & FAULT_NAN:
        return "feedback has NaN/inf"
    if flags & stop_faults & FAULT_STALE:
        return "feedback flagged stale"
    if flags & stop_faults & FAULT_ARM:
        return "the arm reports a fault"
    if flags & stop_faults:
        return f"feedback fault flags {flags:#x}"
    if same_t >= stale_cycles:
        return f"feedback time stamp has not advanced for {same_t} cycles"
    return None


class Plausibility:
    """The plausibility checks of the module docstring, on new samples only (a few us a cycle).

    Args:
      model: the arm (its speed limit ``qd_max`` [rad/s] and torque limit ``tau_max`` [N m]).
      period_s: the control period [s].
      output: the controller's output, ``"velocity"`` (a speed command counts as moving) or ``"torque"``.
      enabled: run the checks (``LoopConfig.plausibility``); the fields below are ``LoopConfig``'s.
      frozen_s: readings repeated bit for bit this long [s] (two samples at least) are frozen.
      speed_margin: a measured speed beyond ``(1 + speed_margin)`` times the limit is implausible.
      max_external_torque: largest plausible external-torque estimate [N m], scalar or shape (7,); None: what a
        hand gives at the pose of the last new sample (:func:`hand_torque_bound`), never below the model's
        ``tau_max`` (evaluated only for an estimate beyond ``tau_max``: a few us a cycle otherwise).
    """

    def __init__(self, model: Model, period_s: float, output: str, *, enabled: bool, frozen_s: float,
                 speed_margin: float, max_external_torque):
        self.enabled = bool(enabled)
        self.n_frozen = max(2, math.ceil(frozen_s / period_s - 1e-9))
        self.frozen_ms = 1e3 * self.n_frozen * period_s
        self.margin = float(speed_margin)
        self.qd_limit = (1.0 + self.margin) * np.asarray(model.qd_max, dtype=float)
        limit = model.tau_max if max_external_torque is None else max_external_torque
        self.tau_ext_max = np.broadcast_to(np.asarray(limit, dtype=float), (N_JOINTS,))
        self.model = model
        self.pose_bound = max_external_torque is None  # the hand's levers at the pose
        self.q = None  # positions of the last new sample [rad]
        self.bound_q, self.bound = None, None  # the pose where the hand's bound was evaluated, and the bound [N m]
        if self.enabled and self.pose_bound:
            hand_levers(model, np.zeros(N_JOINTS))  # compiled now, not in a cycle
        self.velocity_output = output == "velocity"
        self.previous = None  # (q, qd, tau) of the last new sample
        self.frozen_tau = self.frozen_state = 0

    def feedback(self, fb: Feedback, last_command) -> str | None:
        """Speed beyond the limit, or readings frozen while the arm moves or is commanded to."""
        self.q = fb.q
        speed = np.abs(fb.qd)
        if (speed > self.qd_limit).any():
            ratio = speed / self.qd_limit
            j = int(np.argmax(ratio))
            return (f"implausible feedback: joint {j + 1} measured at {fb.qd[j]:+.3f} rad/s, beyond its limit "
                    f"{self.qd_limit[j] / (1.0 + self.margin):.3f} rad/s (+{100 * self.margin:.0f} %)")
        moving = speed.max() > MOVING_RAD_S or (
            self.velocity_output and np.abs(last_command).max() > MOVING_RAD_S)
        # bit for bit: the bytes of the readings (NaN never gets here: it stops the run first)
        now = (fb.q.tobytes(), fb.qd.tobytes(), fb.tau.tobytes())
        previous = self.previous
        if previous is not None and moving:
            same_tau = now[2] == previous[2]
            same_state = now[0] == previous[0] and now[1] == previous[1]
            self.frozen_tau = self.frozen_tau + 1 if same_tau else 0
            self.frozen_state = self.frozen_state + 1 if same_state else 0
        else:
            self.frozen_tau = self.frozen_state = 0
        self.previous = now
        if self.frozen_tau >= self.n_frozen:
            return (f"implausible feedback: the torques repeated bit for bit for {self.frozen_ms:.0f} ms while the "
                    f"arm moves or is commanded (a dead or stuck torque sensor)")
        if self.frozen_state >= self.n_frozen:
            return (f"implausible feedback: positions and speeds repeated bit for bit for {self.frozen_ms:.0f} ms "
                    f"while the time stamps advance and the arm is commanded (old data under new stamps)")
        return None

    def estimate(self, state) -> str | None:
        """A fault the controller raised (``state.zero.fault``), or its external-torque estimate (``state.tau_ext``)
        beyond what a hand gives while guiding (zeroing commands zero: a large estimate then is a hand on the arm,
        which :class:`ZeroingMonitor` asks to let go)."""
        zero = getattr(state, "zero", None)
        if zero is not None and getattr(zero, "fault", None) is not None:
            if float(zero.fault) != 0.0:
                return fault_reason(zero)
            if float(zero.guiding) < 0.5:
                return None
        tau_ext = getattr(state, "tau_ext", None)
        if tau_ext is None:
            return None
        e = tau_ext if type(tau_ext) is np.ndarray and tau_ext.dtype == np.float64 else np.asarray(tau_ext, float)
        if e.shape != (N_JOINTS,):
            return None
        size = np.abs(e)
        if not (size > self.tau_ext_max).any():
            return None
        limit = self.tau_ext_max
        if self.pose_bound and self.q is not None and np.all(np.isfinite(self.q)):
            if self.bound_q is None or np.abs(self.q - self.bound_q).max() > BOUND_STEP_RAD:
                self.bound_q = self.q.copy()
                self.bound = np.maximum(limit, hand_torque_bound(self.model, self.q))
            limit = self.bound
            if not (size > limit).any():
                return None
        j = int(np.argmax(size / limit))
        why = (f"more than {HAND_FORCE_N:.0f} N anywhere on the arm gives there" if self.pose_bound
               else "the loop's max_external_torque")
        return (f"implausible external torque: joint {j + 1} estimated at {e[j]:+.1f} N m, beyond "
                f"{limit[j]:.1f} N m ({why}: a sensor or model fault)")


FIX_TOOL = "declare the tool: gen3jax identify, then --tool FILE.json, or --payload-kg KG"


def fault_reason(zero) -> str:
    """The one-line stop reason of a fault the controller raised (``zero``: its
    :class:`gen3jax.control.observer.ZeroState`, whose ``payload`` is the tool the controller's model carries)."""
    code, j, v = int(float(zero.fault)), int(float(zero.fault_joint)) + 1, float(zero.fault_value)
    payload_kg = float(zero.payload)
    if code == detect.FAULT_TOOL:
        if payload_kg > 0.0:
            return (f"refused to guide: the declared tool ({payload_kg:.2f} kg) does not match: the torques at rest "
                    f"are those of about {payload_kg + v:.2f} kg at the flange ({v:+.2f} kg); {FIX_TOOL}")
        return (f"refused to guide: an undeclared tool of about {v:.2f} kg at the flange (the torques at rest; or a "
                f"torque gain error); {FIX_TOOL}")
    if code == detect.FAULT_SIGN:
        return (f"refused to guide: the torques at rest oppose gravity (gain {v:+.2f} of G(q)): a reversed torque sign "
                "or a wrong model; check the sensors")
    if code == detect.FAULT_STEP:
        return (f"torque sensor fault: joint {j} jumped by {v:+.1f} N m in one sample and stayed (an offset step, a "
                "gain or sign change; a hand changes its push smoothly, but one held still through zeroing and let go "
                "looks the same: zero again with the arm untouched)")
    if code == detect.FAULT_SPIKES:
        return (f"torque sensor fault: spikes in {100 * v:.1f} % of the samples over the last second (last on joint "
                f"{j}), each rejected")
    if code == detect.FAULT_ENCODER:
        return (f"encoder fault: joint {j} jumped by {v:+.3f} rad beyond what its measured speed allows in one "
                "sample (an encoder offset or glitch)")
    if code == detect.FAULT_FROZEN:
        return (f"torque sensor fault: joint {j} changes by {v:.1e} N m per sample, far below its own noise "
                "(near-frozen data)")
    if code == detect.FAULT_UNEXPLAINED:
        return (f"unexplained motion: joint {j} moves at {v:+.2f} rad/s beyond its command while the estimate shows "
                "no hand (something else moves the arm)")
    return f"controller fault code {code} on joint {j} ({v:g})"


def zeroing_line(zero, elapsed_s: float, timeout_s: float) -> str:
    """Why zeroing is still waiting, in one line (``zero``: the :class:`gen3jax.control.observer.ZeroState`)."""
    head = f"zeroing has not completed in {timeout_s:g} s; still waiting: " if elapsed_s >= timeout_s else "zeroing: "
    if float(zero.moving) > 0.5:
        return head + "let go of the arm and keep it still: it moves"
    spread = np.asarray(zero.spread, float)
    limit = np.asarray(zero.spread_limit, float)
    if not (limit > 0).any():
        return head + "measuring the torques at rest, keep the arm still"
    j = int(np.argmax(spread / np.maximum(limit, 1e-12)))
    return (head + f"let go of the arm: the estimate on joint {j + 1} varies by {spread[j]:.2f} N m "
            f"(steady is below {limit[j]:.2f} N m)")


class ZeroingMonitor:
    """The one line a session prints while zeroing waits (the loop calls :meth:`update` each cycle).

    Args:
      period_s: the control period [s]; window_s: the zeroing window [s]; timeout_s: when to say it has not
        completed [s] (``ControllerConfig.zeroing.timeout_s``); every_s: the shortest time between two lines [s].
      notify: where lines go (default: this module's logger, warning level: one line on stderr).
    """

    def __init__(self, period_s: float, window_s: float, timeout_s: float, every_s: float = 2.0, notify=None):
        self.period_s, self.window_s, self.timeout_s, self.every_s = period_s, window_s, timeout_s, every_s
        self.notify = notify if notify is not None else log.warning
        self.lines: list[tuple[float, str]] = []
        self.cycles = 0
        self.last_s = -math.inf
        self.timed_out = False
        self.guiding_s: float | None = None

    @classmethod
    def of(cls, config, period_s: float) -> ZeroingMonitor:
        """The monitor of a controller's config (a :class:`gen3jax.control.step.ControllerConfig`; another config:
        the defaults, and a state without zeroing prints nothing)."""
        window_s = getattr(config, "zero_samples", 0) * period_s
        zeroing = getattr(config, "zeroing", None)
        return cls(period_s, window_s, zeroing.timeout_s if zeroing is not None else 10.0)

    def update(self, state) -> str | None:
        """The line to print now, or None (and it is printed through ``notify``)."""
        zero = getattr(state, "zero", None)
        if zero is None or self.guiding_s is not None or getattr(zero, "spread", None) is None:
            return None
        t = self.cycles * self.period_s
        self.cycles += 1
        if float(zero.guiding) > 0.5 or float(zero.fault) != 0.0:
            self.guiding_s = t
            return None
        late = t >= self.timeout_s and not self.timed_out
        if not late and (t < self.window_s + 0.2 or t - self.last_s < self.every_s):
            return None
        self.timed_out = self.timed_out or late
        line = zeroing_line(zero, t, self.timeout_s)
        self.last_s = t
        self.lines.append((t, line))
        self.notify(line)
        return line
