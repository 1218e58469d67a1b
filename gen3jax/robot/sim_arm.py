"""The simulated arm, the default backend: CPU MuJoCo at 1 kHz behaving as a Kortex arm.

The physics is the MJCF exported from the same :class:`~gen3jax.model.Model` (no actuators, joint
limits as constraints, rotor inertia as ``armature``). Everything the arm and the world add to it
(the Kortex-like servo, torque sensors, hand, faults) is the plant cycle of :mod:`gen3jax.sim.plant`,
whose torque MuJoCo receives through ``qfrc_applied``: one call per period of the cycle compiled to C
by :mod:`gen3jax.native` (with the decoding of the sample, :func:`plant_period`, and the command
limits in C too), or one jitted XLA dispatch (``backend="xla"``, or ``"auto"`` without a compiler);
both give the same samples.

One period, ``step()``:

1. MuJoCo advances 1 ms under the torque computed at the previous period (servo + hand), and the
   force of each push that is on (``pushes=``: :class:`gen3jax.sim.scenarios.Push`, through
   ``xfrc_applied`` at the pushed link's CoM);
2. :func:`gen3jax.sim.plant.sim_cycle` at the new time;
3. with ``trace=True``, one row of ground truth (:meth:`SimArm.trace`, a :class:`gen3jax.sim.plant.Record`).

So ``read()`` after ``step()`` is the state at ``sim_time``, and a command reaches the joints one
period after it is given (a 1 ms transport delay, as over the Kortex link). With a feedback delay
(``faults``: latency, jitter) the delay line starts with a history of the arm at rest: before the
first physics step the plant cycle runs at the times ``-(depth - 1) dt, ..., 0``, so the first
samples delivered are the rest pose under distinct, earlier time stamps (``t < 0``), never one sample
repeated (which a runner would take for stale feedback). The boundary is the one
the MJX rollout traces, run here in NumPy: ``read()`` is :func:`gen3jax.types.kortex_feedback` of the
sample in Kortex units, ``command_velocity`` / ``command_torque`` are
:func:`gen3jax.types.limit_velocity` / :func:`gen3jax.types.limit_torque` (a refused command stops
the arm, then raises ``SafetyError``).
"""

from __future__ import annotations

import functools
import math
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from gen3jax import native, types
from gen3jax.model import gen3, pose
from gen3jax.model.mjcf import to_mjmodel
from gen3jax.model.types import Model
from gen3jax.robot import base
from gen3jax.sim import faults as fault_model
from gen3jax.sim import hand as hand_model
from gen3jax.sim import scenarios
from gen3jax.sim import sensors as sensor_model
from gen3jax.sim import servo as servo_model
from gen3jax.sim.plant import (
    ARMATURE,
    DT,
    N_DRAWS,
    O_F,
    O_FAULT,
    O_GRIP,
    O_P_H,
    O_P_T,
    O_Q_DEG,
    O_QD_DEG,
    O_QD_REF,
    O_SIZE,
    O_T,
    O_TAU,
    O_TAU_KORTEX,
    X_CMD,
    X_FIRST,
    X_PASSIVE,
    X_Q,
    X_QACC,
    X_QD,
    X_SIZE,
    X_T,
    X_TORQUE_MODE,
    Record,
    SimParams,
    SimState,
    compiled_cycle,
    initial_state,
    sim_cycle,
)
from gen3jax.types import N_JOINTS


def plant_period(model: Model, shape: fault_model.FaultShape, dt: float, q_lower, q_upper, params: SimParams,
                 state: SimState, x):
    """One plant cycle and the sample it delivers, decoded: ``(state, out, feedback)`` (the native cycle).

    :func:`gen3jax.sim.plant.sim_cycle` (arguments as there), then :func:`gen3jax.types.kortex_feedback`
    (in jnp) of its Kortex-units sample with the limits ``q_lower``, ``q_upper`` [rad], shape (7,):
    what ``read()`` returns, computed in the same call (``t`` without the realtime clock's offset).
    """
    state, out = sim_cycle(model, shape, dt, params, state, x)
    fb = types.kortex_feedback(out[O_T], out[O_Q_DEG], out[O_QD_DEG], out[O_TAU_KORTEX], out[O_FAULT], q_lower,
                               q_upper, jnp)
    return state, out, fb


def velocity_limits(q_lower, q_upper, qd_max, qd_cmd, q):
    """:func:`gen3jax.types.limit_velocity` (jnp) with the arm's limits first (closed over in the native boundary)."""
    return types.limit_velocity(qd_cmd, q, q_lower, q_upper, qd_max, xp=jnp)


def torque_limits(tau_max, tau_cmd):
    """:func:`gen3jax.types.limit_torque` (jnp) with the arm's limits first."""
    return types.limit_torque(tau_cmd, tau_max, xp=jnp)


DRAW_CHUNK = 50
"""Periods of random draws made at once. The generators' streams do not depend on how they are cut, so
the draws are those of blocks of :data:`gen3jax.sim.plant.NOISE_BLOCK` periods (the same numbers for a
seed), made in smaller pieces, so that no single period pays for a whole block's draws (an overrun of a paced
1 kHz loop every block otherwise)."""


class KortexSample(NamedTuple):
    """A feedback sample in Kortex units, as the base-cyclic feedback carries it."""

    t: float
    """Time stamp [s]."""
    q_deg: np.ndarray
    """Joint positions [deg] in [0, 360), shape (7,)."""
    qd_deg_s: np.ndarray
    """Joint speeds [deg/s], shape (7,)."""
    tau_kortex: np.ndarray
    """Measured joint torques in Kortex's (reversed) sign [N m], shape (7,)."""
    fault: int
    """types.FAULT_* flags added on the way (stale)."""


MIN_JERK_PEAK_SPEED = 1.875
"""Peak speed of a minimum-jerk move over its mean speed [1] (the blend's rate 30 s^2 (1 - s)^2 at s = 1/2)."""
MIN_JERK_PEAK_ACCEL = 10.0 / math.sqrt(3.0)
"""Peak acceleration of a minimum-jerk move of length d over duration T, times T^2 / d [1] (5.77)."""


class LiveHand(NamedTuple):
    """A live hand's request (:meth:`SimArm.set_hand_target`), as posted."""

    W_p_H: np.ndarray
    """Where the hand point goes, world frame [m], shape (3,) (read-only)."""
    grip: bool
    """Gripping from the request on."""
    stiffness: float | None
    """The hand's spring [N/m] (None: unchanged)."""
    blend_s: float
    """The move's shortest duration [s]."""
    max_speed_m_s: float | None
    """The move's peak speed bound [m/s] (None: none)."""
    max_accel_m_s2: float | None
    """The move's peak acceleration bound [m/s^2] (None: none)."""


class HandTargetError(types.Gen3jaxError, ValueError):
    """A live hand target (:meth:`SimArm.set_hand_target`) that is not finite, or a hand out of range."""


class SimArm(base.SimulatedRobot):
    """The simulated Gen3 (CPU MuJoCo, 1 kHz), the default backend.

    Args:
      model: the arm (default ``gen3()``).
      q0: initial joint positions: a pose name ("home", "retract", "candle") or shape (7,) [rad].
      hand: a path name of :data:`gen3jax.sim.hand.PATHS` or a :class:`~gen3jax.sim.hand.HandParams`.
      hand_stiffness: hand spring [N/m], 200-5000 (ValueError otherwise).
      hand_damping: hand damper [N s/m].
      servo: :class:`~gen3jax.sim.servo.ServoParams` (default ``servo_params(model)``).
      sensor: :class:`~gen3jax.sim.sensors.SensorParams` (default noise 0.2 N m, drift 0.1 N m).
      faults: :class:`~gen3jax.sim.faults.FaultConfig` (default: none); a delay starts with a history at
        rest (module docstring).
      seed: seed of the sensor noise and the faults.
      realtime: the runner paces this arm with its clock; time stamps are then on the monotonic
        clock (``time.monotonic()`` at construction + sim time). SimArm itself never sleeps.
      armature: rotor inertia [kg m^2], scalar or (7,); damping: motor-side viscous loss
        [N m s/rad], scalar or (7,); frictionloss: motor-side dry friction [N m], scalar or (7,) (MuJoCo's;
        :func:`twin_options` gives all three, and the servo, sensors and latency, of a calibration).
      pushes: a :class:`gen3jax.sim.scenarios.Push` of scalars (one push) or with a leading axis
        (several): each a constant force ``force_n * W_u`` [N] (world frame) on link ``link``'s
        CoM while ``onset_s <= sim_time < onset_s + duration_s`` (the time at the start of a period).
      trace: record the ground truth of every physics period (:meth:`trace`).
      backend: the plant cycle's: ``"auto"`` (native C where a compiler builds it, else XLA, the
        one-line reason in ``backend_note``), ``"native"`` (:class:`gen3jax.native.NativeError` when it
        cannot be built) or ``"xla"`` (one jitted dispatch per period). Both give the same samples.

    Attributes:
      backend: ``"native"`` or ``"xla"``, the plant cycle that runs; backend_note: why ``"auto"``
        runs XLA (one line), else None.
    """

    def __init__(
        self,
        model: Model | None = None,
        *,
        q0="home",
        hand="push_pull_hold_release",
        hand_stiffness: float = 1000.0,
        hand_damping: float = 30.0,
        servo: servo_model.ServoParams | None = None,
        sensor: sensor_model.SensorParams | None = None,
        faults: fault_model.FaultConfig = fault_model.FaultConfig(),  # noqa: B008 (frozen, immutable default)
        seed: int = 0,
        realtime: bool = False,
        armature=ARMATURE,
        damping=0.0,
        frictionloss=0.0,
        pushes: scenarios.Push | None = None,
        trace: bool = False,
        backend: str = "auto",
    ):
        native.check_backend(backend)
        self.model = gen3() if model is None else model
        self.dt = DT
        self.realtime = bool(realtime)
        self.faults = faults
        dtype = self.model.dtype
        q0 = pose(q0) if isinstance(q0, str) else np.asarray(q0, dtype=float)
        if q0.shape != (N_JOINTS,) or not np.all(np.isfinite(q0)):
            raise ValueError(f"q0: must be a pose name or a finite shape ({N_JOINTS},) array, got {q0!r}")
        self._q_lower = np.asarray(self.model.q_lower, dtype=float)
        self._q_upper = np.asarray(self.model.q_upper, dtype=float)
        self._qd_max = np.asarray(self.model.qd_max, dtype=float)
        self._tau_max = np.asarray(self.model.tau_max, dtype=float)

        self.mj_model = to_mjmodel(
            self.model, actuators=None, limits=True, armature=armature, damping=damping, frictionloss=frictionloss,
            timestep=DT,
            integrator="implicitfast",
        )
        self.mj_data = mujoco.MjData(self.mj_model)
        self.mj_data.qpos[:] = q0
        mujoco.mj_forward(self.mj_model, self.mj_data)
        self._tool_site = mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_SITE, "tool")
        self._pushes = None if pushes is None else self._push_table(pushes)
        self._rows = [] if trace else None
        W_p_T0 = self.mj_data.site_xpos[self._tool_site].copy()

        self.params = self._sim_params(servo, sensor, hand, hand_stiffness, hand_damping, W_p_T0)
        # Random draws come in blocks of DRAW_CHUNK periods from numpy generators seeded by `seed`
        # (no jax.random dispatch or compilation per period); the pure functions also take keys.
        seq_sensor, seq_fault = np.random.SeedSequence(seed).spawn(2)
        if faults.seed is not None:
            seq_fault = np.random.SeedSequence(faults.seed)
        self._rng_sensor, self._rng_fault = np.random.default_rng(seq_sensor), np.random.default_rng(seq_fault)
        self._build_plant(initial_state(self.params, faults.shape, dtype), backend)
        self._x = self._xs[:X_SIZE]
        self._draws = np.zeros((0, N_DRAWS))
        self._block = -1
        self._cmd = np.zeros(N_JOINTS)
        self._torque_mode = False
        self._k = 0  # physics periods run
        self._hand_request: LiveHand | None = None  # posted by set_hand_target (any thread) ...
        self._hand_taken: LiveHand | None = None  # ... and the last one step() took
        self._hand_busy_until = -math.inf  # when the live hand's current move ends [s]
        self._n = 0  # plant cycles run (the index of the random draws)
        self._t0 = time.monotonic() if self.realtime else 0.0
        # With a delay, the delay line starts with a history at rest (samples of distinct, earlier time
        # stamps) rather than copies of one sample: the first deliveries are the arm at rest, delayed.
        history = faults.depth - 1 if faults.active else 0
        rest = np.zeros(N_JOINTS)
        for j in range(history, -1, -1):  # at rest, held by the servo, the last one at t = 0
            self._run_cycle(t=-j * DT, first=j == history, qacc=rest)

    def _sim_params(self, servo, sensor, hand, hand_stiffness, hand_damping, W_p_T0) -> SimParams:
        """The plant's parameters (arguments as :class:`SimArm`'s; ``W_p_T0``: the tool at the start [m], (3,))."""
        dtype = self.model.dtype
        servo = servo_model.servo_params(self.model) if servo is None else servo
        sensor = sensor_model.validate_sensor(sensor_model.SensorParams() if sensor is None else sensor)
        if isinstance(hand, hand_model.HandParams):
            hand_p = hand
        else:
            hand_p = hand_model.hand_params(hand, W_p_T0, stiffness=hand_stiffness, damping=hand_damping, dtype=dtype)
        self.hand_params = hand_p

        def arr(v):
            return jax.tree.map(lambda a: jnp.asarray(a, dtype), v)

        return SimParams(
            servo=arr(servo._replace(model=None)),
            sensor=arr(sensor),
            hand=hand_p,
            faults=fault_model.fault_arrays(self.faults, dtype),
            armature=jnp.asarray(self.mj_model.dof_armature, dtype),
        )

    def _build_plant(self, state: SimState, backend: str) -> None:
        """The plant cycle of ``backend`` from the plant state ``state``: the native build (with the command
        limits), or, for ``"xla"`` or an ``"auto"`` build that fell back, the jitted cycle."""
        params, faults, dtype = self.params, self.faults, self.model.dtype
        self._native = self._limit_velocity = self._limit_torque = self.backend_note = None
        if backend != "xla":
            x, v = np.zeros(X_SIZE, dtype=np.dtype(dtype)), np.zeros(N_JOINTS)
            built = native.build({
                "plant": (functools.partial(plant_period, self.model, faults.shape, DT, self._q_lower, self._q_upper),
                          (params, state, x)),
                "velocity": (functools.partial(velocity_limits, self._q_lower, self._q_upper, self._qd_max), (v, v)),
                "torque": (functools.partial(torque_limits, self._tau_max), (v,)),
            }, backend=backend)
            if all(fn.backend == "native" for fn in built.values()):
                self._native, self._limit_velocity, self._limit_torque = (built[k] for k in ("plant", "velocity",
                                                                                            "torque"))
            else:
                self.backend_note = next(fn.note for fn in built.values() if fn.note)
        self.backend = "xla" if self._native is None else "native"
        if self._native is None:
            self._cycle, self._p, s_flat, self._unravel_state = compiled_cycle(self.model, faults.shape, DT, params,
                                                                              state)
            self._xs = np.zeros(X_SIZE + s_flat.size, dtype=np.dtype(dtype))
            self._xs[X_SIZE:] = s_flat
        else:
            self._xs = np.zeros(X_SIZE, dtype=np.dtype(dtype))
            self._plant_state = state

    def _push_table(self, pushes: scenarios.Push):
        """(bodies, forces [N] (P, 3), onsets [s], ends [s]) of the pushes; ValueError on bad ones."""
        force = np.atleast_1d(np.asarray(pushes.force_n, dtype=float))
        W_u = np.asarray(pushes.W_u, dtype=float).reshape(-1, 3)
        onset = np.atleast_1d(np.asarray(pushes.onset_s, dtype=float))
        duration = np.atleast_1d(np.asarray(pushes.duration_s, dtype=float))
        link = np.atleast_1d(np.asarray(pushes.link))
        n = force.shape[0]
        if force.ndim != 1 or any(a.shape[0] != n for a in (W_u, onset, duration, link)):
            raise ValueError("pushes: force_n, W_u, onset_s, duration_s and link must hold the same number of pushes")
        if not (np.all(np.isfinite(force) & (force >= 0)) and np.all(np.isfinite(W_u)) and np.all(np.isfinite(onset))
                and np.all(np.isfinite(duration) & (duration >= 0))):
            raise ValueError("pushes: forces and durations must be finite and >= 0, directions and onsets finite")
        if not (np.all(link == np.round(link)) and np.all((link >= 0) & (link < N_JOINTS))):
            raise ValueError(f"pushes: link must be an integer in 0..{N_JOINTS - 1}, got {link}")
        names = [self.model.link_names[int(k)] for k in link]
        bodies = np.array([mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_BODY, b) for b in names], dtype=int)
        return bodies, force[:, None] * W_u, onset, onset + duration

    # --- the period -------------------------------------------------------------------------
    def _run_cycle(self, t: float, first: bool = False, qacc=None) -> None:
        """The plant cycle at time ``t`` [s] on MuJoCo's state now (``qacc``: MuJoCo's unless given)."""
        d, x = self.mj_data, self._x
        x[X_T] = t
        x[X_FIRST] = 1.0 if first else 0.0
        x[X_TORQUE_MODE] = 1.0 if self._torque_mode else 0.0
        x[X_Q] = d.qpos
        x[X_QD] = d.qvel
        x[X_QACC] = d.qacc if qacc is None else qacc
        x[X_PASSIVE] = d.qfrc_passive
        x[X_CMD] = self._cmd
        block, i = divmod(self._n, DRAW_CHUNK)
        if block != self._block:  # a few rows at a time: no period pays for a whole block of draws
            self._draws = np.concatenate(
                [
                    self._rng_sensor.standard_normal((DRAW_CHUNK, 2 * N_JOINTS)),
                    self._rng_fault.random((DRAW_CHUNK, fault_model.N_UNIFORMS)),
                ],
                axis=1,
            ).astype(x.dtype)
            self._block = block
        x[38:X_SIZE] = self._draws[i]
        self._n += 1
        if self._native is not None:
            self._plant_state, out, fb = self._native(self.params, self._plant_state, x)
            self._fb = types.Feedback(self._t0 + float(fb.t), fb.q, fb.qd, fb.tau, int(fb.fault))
        else:
            ys = np.asarray(self._cycle(self._p, self._xs))
            self._xs[X_SIZE:] = ys[O_SIZE:]
            out = ys[:O_SIZE]
        self._out = out.astype(float, copy=False)  # the sample is unpacked when read

    def state(self) -> SimState:
        """The JAX state of the servo, sensors and faults now (a copy, as a :class:`SimState`)."""
        if self._native is not None:
            return jax.tree.map(jnp.array, self._plant_state)
        return self._unravel_state(jnp.asarray(self._xs[X_SIZE:]))

    def step(self) -> None:
        """Advance the physics by one period (1 ms) under the held command and take the next sample."""
        if self._hand_request is not self._hand_taken:
            self._take_hand_request(self._hand_request)
        d = self.mj_data
        d.qfrc_applied[:] = self._out[O_TAU]
        if self._pushes is not None:
            bodies, forces, onsets, ends = self._pushes
            t = self._k * DT
            on = (onsets <= t) & (t < ends)
            d.xfrc_applied[:] = 0.0
            np.add.at(d.xfrc_applied[:, :3], bodies[on], forces[on])
        mujoco.mj_step(self.mj_model, d)
        self._k += 1
        cmd = self._cmd
        self._run_cycle(self._k * DT)
        if self._rows is not None:
            o = self._out
            self._rows.append(np.concatenate([d.qpos, d.qvel, o[O_P_T], o[O_P_H], o[O_F], o[O_GRIP, None], cmd]))

    def trace(self) -> Record:
        """The ground truth of every physics period so far (``trace=True``), numpy, leading axis n_steps:
        row k is the state at time (k + 1) dt (MuJoCo's q, qd; tool, hand point, hand force, grip) and
        the command held over period k. The same record as an MJX rollout's (:mod:`gen3jax.sim.mjx_rollout`).

        Raises:
          Gen3jaxError: the arm was made without ``trace=True``.
        """
        if self._rows is None:
            raise types.Gen3jaxError("SimArm.trace(): this arm was made without trace=True")
        rows = np.stack(self._rows) if self._rows else np.zeros((0, 31))
        q, qd, W_p_T, W_p_H, W_F, grip, cmd = np.split(rows, np.cumsum([7, 7, 3, 3, 3, 1]), axis=1)
        return Record(q=q, qd=qd, W_p_T=W_p_T, W_p_H=W_p_H, W_F=W_F, grip=grip[:, 0], cmd=cmd)

    # --- the Robot protocol -----------------------------------------------------------------
    def read_kortex(self) -> KortexSample:
        """The latest sample in Kortex units, as the arm sends it (copies)."""
        out = self._out
        return KortexSample(
            t=float(out[O_T]),
            q_deg=out[O_Q_DEG].copy(),
            qd_deg_s=out[O_QD_DEG].copy(),
            tau_kortex=out[O_TAU_KORTEX].copy(),
            fault=int(out[O_FAULT]),
        )

    def read(self) -> types.Feedback:
        """The latest sample, decoded from Kortex units (:func:`gen3jax.types.kortex_feedback`): continuous
        joints in (-pi, pi], fault flags with the NaN and limit checks."""
        if self._native is not None:  # decoded by the same function in the native cycle (read-only arrays)
            return self._fb
        out = self._out
        fb = types.kortex_feedback(self._t0 + float(out[O_T]), out[O_Q_DEG], out[O_QD_DEG], out[O_TAU_KORTEX],
                                   int(out[O_FAULT]), self._q_lower, self._q_upper)
        return fb._replace(fault=int(fb.fault))

    def command_velocity(self, qd) -> None:
        """Joint-speed command [rad/s], shape (7,): clipped to qd_max, outward motion at a limit refused
        (:func:`gen3jax.types.limit_velocity` at MuJoCo's positions).

        Raises:
          SafetyError: on NaN/inf or a wrong shape; the arm has been stopped (zero speed).
        """
        qd = np.asarray(qd, dtype=float)
        if self._limit_velocity is not None and qd.shape == (N_JOINTS,):
            cmd, refused = self._limit_velocity(qd, self.mj_data.qpos)
        else:
            cmd, refused = types.limit_velocity(qd, self.mj_data.qpos, self._q_lower, self._q_upper, self._qd_max)
        if refused:
            self.stop()
            raise types.SafetyError(types.refusal("joint-speed", qd))
        self._cmd = cmd
        self._torque_mode = False

    def command_torque(self, tau) -> None:
        """Joint-torque command [N m], shape (7,), clipped to tau_max (no gravity compensation added).

        Raises:
          SafetyError: on NaN/inf or a wrong shape; the arm has been stopped (speed mode, zero speed).
        """
        tau = np.asarray(tau, dtype=float)
        if self._limit_torque is not None and tau.shape == (N_JOINTS,):
            cmd, refused = self._limit_torque(tau)
        else:
            cmd, refused = types.limit_torque(tau, self._tau_max)
        if refused:
            self.stop()
            raise types.SafetyError(types.refusal("joint-torque", tau))
        self._cmd = cmd
        self._torque_mode = True

    def stop(self) -> None:
        """Zero joint-speed command in speed mode (the servo brings the arm to rest)."""
        self._cmd = np.zeros(N_JOINTS)
        self._torque_mode = False

    # --- ground truth for metrics -----------------------------------------------------------
    @property
    def sim_time(self) -> float:
        """Simulated time [s]."""
        return self._k * DT

    @property
    def hand_force(self) -> np.ndarray:
        """The hand's force on the tool now, world frame [N], shape (3,) (zero when released)."""
        return self._out[O_F].copy()

    @property
    def hand_attached(self) -> bool:
        """Whether the simulated hand grips the tool now."""
        return bool(self._out[O_GRIP] > 0.5)

    @property
    def held_command(self) -> np.ndarray:
        """The command the arm holds now, after the limits [rad/s or N m], shape (7,) (a copy)."""
        return self._cmd.copy()

    @property
    def torque_mode(self) -> bool:
        """Whether the last command was a torque command."""
        return self._torque_mode

    def tool_position(self) -> np.ndarray:
        """True tool-flange position now, world frame [m], shape (3,)."""
        return self._out[O_P_T].copy()

    def hand_target(self) -> np.ndarray:
        """The scripted hand point now, world frame [m], shape (3,)."""
        return self._out[O_P_H].copy()

    def set_hand_target(self, W_p_H, grip: bool = True, *, stiffness: float | None = None,
                        blend_s: float = 0.05, max_speed_m_s: float | None = None,
                        max_accel_m_s2: float | None = None) -> None:
        """A live hand (a mouse, a tracker): the hand point goes to ``W_p_H`` and stays there.

        Safe from another thread than the one stepping the arm, however late that thread runs: this call only
        checks the request and posts it (one assignment); :meth:`step` takes it at the start of a period and
        builds the hand's move there, in simulated time, from the hand as it is then (:data:`LiveHand`):

        - gripping, the hand first ends its current move (each move starts and ends at rest, so the hand point
          is continuous in position, speed and acceleration), then moves to ``W_p_H`` along one minimum-jerk
          segment lasting at least ``blend_s`` [s] and long enough that its peak speed stays within
          ``max_speed_m_s`` [m/s] and its peak acceleration within ``max_accel_m_s2`` [m/s^2] (None: no bound);
        - a new ``stiffness`` [N/m] (None: unchanged) within :data:`gen3jax.sim.hand.STIFFNESS_RANGE` is taken
          with the hand at rest and its point moved so that the spring's force is the same on both sides;
        - a grip (released -> gripping) takes hold at the tool where it is (no spring force at first), at once;
          a let-go (gripping -> released) is at once (the force drops to zero).

        ``W_p_H``: world frame [m], shape (3,). A later call replaces a request not yet taken.

        Raises:
          HandTargetError: a target that is not a finite 3-vector, a stiffness out of range, a ``blend_s``
            outside [0.001, 1] s or a bound that is not positive (the hand is left as it was).
        """
        W_p_H = np.array(W_p_H, dtype=float)
        if W_p_H.shape != (3,) or not np.all(np.isfinite(W_p_H)):
            raise HandTargetError(f"hand target: must be a finite 3-vector [m], got {W_p_H!r}")
        if not (isinstance(blend_s, int | float) and 1e-3 <= blend_s <= 1.0):
            raise HandTargetError(f"hand target: blend_s must be in [0.001, 1] s, got {blend_s!r}")
        lo, hi = hand_model.STIFFNESS_RANGE
        if stiffness is not None and not (isinstance(stiffness, int | float) and lo <= stiffness <= hi):
            raise HandTargetError(f"hand target: stiffness must be in [{lo:g}, {hi:g}] N/m, got {stiffness!r}")
        for name, bound in (("max_speed_m_s", max_speed_m_s), ("max_accel_m_s2", max_accel_m_s2)):
            if bound is not None and not (isinstance(bound, int | float) and 0.0 < bound < math.inf):
                raise HandTargetError(f"hand target: {name} must be positive and finite, got {bound!r}")
        W_p_H.flags.writeable = False
        self._hand_request = LiveHand(W_p_H, bool(grip), None if stiffness is None else float(stiffness),
                                      float(blend_s), max_speed_m_s, max_accel_m_s2)

    def _take_hand_request(self, req: LiveHand) -> None:
        """Build the posted live hand ``req`` (:meth:`set_hand_target`) now, at ``sim_time``, if it can start now
        (the stepping thread; it never writes the request's slot, so no later request is lost)."""
        t_now = self._k * DT
        old = self.params.hand
        gripping = bool(self._out[O_GRIP] > 0.5)
        if req.grip and gripping and t_now < self._hand_busy_until:
            return  # the hand ends its move first (at rest), then takes the request
        self._hand_taken = req
        dtype = np.dtype(self.model.dtype)
        k_old = float(old.stiffness)
        k = k_old if req.stiffness is None else req.stiffness
        W_p_T = self._out[O_P_T]
        if req.grip and not gripping:
            W_p0 = W_p_T.copy()  # a grip takes hold at the tool
        elif req.grip:
            W_p0 = W_p_T + (k_old / k) * (self._out[O_P_H] - W_p_T)  # the same spring force with the new k
        else:
            W_p0 = self._out[O_P_H].copy()
        d = float(np.linalg.norm(req.W_p_H - W_p0))
        blend = req.blend_s
        if req.max_speed_m_s is not None:
            blend = max(blend, MIN_JERK_PEAK_SPEED * d / req.max_speed_m_s)
        if req.max_accel_m_s2 is not None:
            blend = max(blend, math.sqrt(MIN_JERK_PEAK_ACCEL * d / req.max_accel_m_s2))
        g = 1.0 if req.grip else 0.0
        pad = hand_model.N_KNOTS - 2

        def const(x):
            a = np.array(x, dtype=dtype)
            a.flags.writeable = False  # immutable: the native cycle copies it once
            return a

        fields = dict(stiffness=const(k), t_knots=const([t_now] + [t_now + blend] * (pad + 1)),
                      W_p_knots=const([W_p0] + [req.W_p_H] * (pad + 1)), grip_knots=const([g] * (pad + 2)),
                      circle_radius=const(0.0))
        if old.W_r_knots is not None:  # a twisting hand holds the orientation its path ended at
            fields["W_r_knots"] = const(np.repeat(np.asarray(old.W_r_knots)[-1:], pad + 2, axis=0))
        hand = old._replace(**fields)
        params = self.params._replace(hand=hand)
        if self._native is None:  # the jitted cycle reads the raveled params
            self._p = jnp.asarray(np.concatenate([np.ravel(np.asarray(x)) for x in jax.tree.leaves(params)]),
                                  dtype=self._p.dtype)
        self.params, self.hand_params = params, hand
        self._hand_busy_until = t_now + blend

    def servo_reference(self) -> np.ndarray:
        """The servo's shaped speed reference for the next period [rad/s], shape (7,)."""
        return self._out[O_QD_REF].copy()

    def true_state(self) -> tuple[np.ndarray, np.ndarray]:
        """MuJoCo's joint positions [rad] (unwrapped) and speeds [rad/s], shape (7,) each."""
        return self.mj_data.qpos.copy(), self.mj_data.qvel.copy()


def twin_options(cal, model: Model, **given) -> dict:
    """:class:`SimArm` keyword arguments that make it the twin of a calibration (a
    :class:`gen3jax.calibration.file.Calibration`): its servo lag and gains where measured (on ``given``'s
    servo, else the default of ``model``, the calibrated arm), feedback latency (on ``given``'s faults),
    armature, joint friction as MuJoCo ``damping`` / ``frictionloss``, and the torque sensors' offsets at start
    (added to ``given``'s sensor's); the other ``given`` arguments pass unchanged."""
    import dataclasses

    from gen3jax.calibration.file import twin_options as calibration_twin

    servo = given.pop("servo", None)
    servo = servo_model.servo_params(model) if servo is None else servo
    twin = calibration_twin(cal, np.asarray(servo.Kv, float), np.asarray(servo.Ki, float))
    sensor = given.pop("sensor", None)
    sensor = sensor_model.SensorParams() if sensor is None else sensor
    faults = given.pop("faults", fault_model.FaultConfig())
    return {
        **given,
        "servo": servo._replace(**{k: jnp.asarray(v, servo.Kv.dtype) for k, v in twin.servo.items()}),
        "faults": dataclasses.replace(faults, latency=faults.latency + twin.latency),
        "sensor": sensor._replace(offset0=np.asarray(sensor.offset0, float) + twin.sensor_offset),
        "armature": twin.armature,
        "damping": twin.damping,
        "frictionloss": twin.frictionloss,
    }


def benchmark(steps: int = 3000, backend: str = "auto") -> dict:
    """Cost of one SimArm period on this machine [us], from ``steps`` timed calls each.

    Returns ``{name: (min, median)}`` for ``step`` (the whole ``step()``: mj_step, the jitted cycle
    with its transfers, the bookkeeping), ``cycle`` (the jitted call and its transfers alone),
    ``mj_step``, ``read`` and ``period`` (read + command_velocity + step, what the runner does), on the
    plant cycle of ``backend`` (:class:`SimArm`).
    The minimum is the cost on an idle core; the median includes what other processes take.
    """
    arm = SimArm(backend=backend)
    for _ in range(200):  # warm up (and compile)
        arm.step()
    xs = arm._xs.copy()

    def cycle():
        if arm._native is not None:
            return arm._native(arm.params, arm._plant_state, xs)[1]
        return np.asarray(arm._cycle(arm._p, xs))

    def period():
        arm.read()
        arm.command_velocity(np.zeros(N_JOINTS))
        arm.step()

    def timed(fn):
        ts = np.empty(steps)
        for i in range(steps):
            t0 = time.perf_counter()
            fn()
            ts[i] = time.perf_counter() - t0
        return float(ts.min() * 1e6), float(np.median(ts) * 1e6)

    return {
        "step": timed(arm.step),
        "cycle": timed(cycle),
        "mj_step": timed(lambda: mujoco.mj_step(arm.mj_model, arm.mj_data)),
        "read": timed(arm.read),
        "period": timed(period),
    }


if __name__ == "__main__":  # python -m gen3jax.robot.sim_arm: the per-period cost
    import os

    jax.config.update("jax_enable_x64", True)
    for backend in ("native", "xla"):
        print(f"SimArm period cost [us], plant cycle {backend} (load average {os.getloadavg()[0]:.1f}):")
        for name, (lo, med) in benchmark(backend=backend).items():
            print(f"  {name:8s} min {lo:7.1f}   median {med:7.1f}")
