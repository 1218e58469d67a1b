"""The simulated arm, the default backend: CPU MuJoCo at 1 kHz behaving as a Kortex arm.

The plant is the MJCF exported from the same :class:`~gen3jax.model.Model` (no actuators, joint
limits as constraints, rotor inertia as ``armature``). Everything the arm and the world add to it
is pure JAX, from :mod:`gen3jax.sim`: the Kortex-like joint servo, the torque sensors, the
simulated hand and the feedback faults. They run as ONE jitted function per period,
:func:`sim_cycle`, whose torque MuJoCo receives through ``qfrc_applied``; a batched MJX rollout can
call the same function.

One period, ``step()``:

1. MuJoCo advances 1 ms under the torque computed at the previous period (servo + hand).
2. :func:`sim_cycle` at the new time: the sensors measure (joint torque of the period that just
   ended), the faults act on the sample, the hand force is evaluated and the servo computes the
   torque of the next period from the command held now.

So ``read()`` after ``step()`` is the state at ``sim_time``, and a command reaches the joints one
period after it is given (a 1 ms transport delay, as over the Kortex link).

Kortex units at the boundary: the arm side of the cycle encodes the sample as the Kortex
base-cyclic feedback carries it (positions in degrees 0-360, speeds in deg/s, torques with
Kortex's reversed sign, :meth:`SimArm.read_kortex`) and ``read()``, the client side, decodes it
with :mod:`gen3jax.robot.units`.
"""

from __future__ import annotations

import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jax.flatten_util import ravel_pytree

from gen3jax.model import gen3, pose
from gen3jax.model.mjcf import to_mjmodel
from gen3jax.model.types import N_JOINTS, Model
from gen3jax.robot import base, units
from gen3jax.sim import faults as flt
from gen3jax.sim import hand as hd
from gen3jax.sim import sensors as sns
from gen3jax.sim import servo as srv

DT = 1e-3  # s, the Kortex low-level period
# Rotor inertia of the plant [kg m^2] (MuJoCo armature): gen3jax.sim.servo.ROTOR_INERTIA, an
# assumed order of magnitude, not a published Kinova figure. Besides realism it lets the explicit
# 1 kHz speed loop use useful gains on the light wrist joints (bare wrist inertia ~7e-4 kg m^2).
ARMATURE = srv.ROTOR_INERTIA

NOISE_BLOCK = 1000  # periods of sensor and fault random draws made at once (numpy, seeded)

# Layout of the packed input and output vectors of sim_cycle (one transfer each way per period).
_X_T, _X_FIRST, _X_TORQUE_MODE = 0, 1, 2
_X_Q, _X_QD, _X_QACC, _X_PASSIVE, _X_CMD = (slice(3 + 7 * i, 10 + 7 * i) for i in range(5))
_X_NOISE = slice(38, 52)  # sensor standard normals (2, 7), row-major
_X_UNIFORM = slice(52, 52 + flt.N_UNIFORMS)  # fault uniforms
X_SIZE = 52 + flt.N_UNIFORMS
_N_DRAWS = X_SIZE - 38
_O_TAU = slice(0, 7)
_O_T = 7
_O_Q, _O_QD, _O_TAU_MEAS = slice(8, 15), slice(15, 22), slice(22, 29)
_O_FAULT = 29
_O_F, _O_P_T, _O_P_H = slice(30, 33), slice(33, 36), slice(36, 39)
_O_GRIP = 39
_O_QD_REF = slice(40, 47)
_O_Q_DEG, _O_QD_DEG, _O_TAU_KORTEX = slice(47, 54), slice(54, 61), slice(61, 68)  # the sample in Kortex units
O_SIZE = 68


class SimParams(NamedTuple):
    """The traced parameters of one period (a pytree; batch it for scenarios)."""

    servo: srv.ServoParams
    """Servo gains and limits (``model`` left None: the cycle's model is used)."""
    sensor: sns.SensorParams
    hand: hd.HandParams
    faults: flt.FaultArrays
    armature: Any
    """Reflected rotor inertia of the plant [kg m^2], shape (7,) (motor side of the sensor)."""


class SimState(NamedTuple):
    """The JAX state carried from period to period."""

    servo: srv.ServoState
    sensor: sns.SensorState
    faults: flt.FaultState
    tau_act: Any
    """Actuator torque applied over the period that ends now [N m], shape (7,)."""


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
    """base.FAULT_* flags added on the way (stale)."""


def kortex_encode(q, qd, tau):
    """A sample in Kortex units, as the arm's firmware produces it, shape (21,): positions [deg] in
    [0, 360), speeds [deg/s], torques [N m] in Kortex's reversed sign. The same conversion as
    ``units.rad_to_kortex_deg``, ``units.rad_to_kortex_speed`` and ``units.joint_torque_to_kortex``
    (numpy, used by clients to decode), written in JAX so that it fuses into the cycle."""
    deg = jnp.mod(jnp.rad2deg(q), 360.0)
    deg = jnp.where(deg >= 360.0, 0.0, deg)
    return jnp.concatenate([deg, jnp.rad2deg(qd), units.KORTEX_TORQUE_SIGN * tau])


def sim_cycle(model: Model, shape: flt.FaultShape, dt: float, params: SimParams, state: SimState, x):
    """One period of the simulated arm after the physics step (pure; jit with model, shape, dt static).

    Args:
      model: the arm (closed over, so its constants fold into the compiled code).
      shape: static :class:`gen3jax.sim.faults.FaultShape`.
      dt: period [s].
      params: :class:`SimParams`; state: :class:`SimState` (``faults`` None when no fault is on).
      x: packed inputs, shape (60,): t [s], first (1 at the first call), torque_mode (1/0),
        q [rad], qd [rad/s], qacc [rad/s^2], qfrc_passive [N m], cmd [rad/s or N m] (7 each),
        sensor standard normals (14), fault uniforms (8).

    Returns:
      state: new :class:`SimState`.
      out: packed outputs, shape (68,): tau to apply [N m] (7), feedback t, q, qd, tau (1+7+7+7),
        fault flags (1), hand force W_F [N] (3), tool W_p_T [m] (3), hand W_p_H [m] (3), grip (1),
        servo speed reference [rad/s] (7), and the feedback as the arm sends it, in Kortex units:
        q [deg, 0-360), qd [deg/s], tau [N m, Kortex sign] (7 each).
    """
    t, first, torque_mode = x[_X_T], x[_X_FIRST] > 0.5, x[_X_TORQUE_MODE] > 0.5
    q, qd, qacc, passive, cmd = x[_X_Q], x[_X_QD], x[_X_QACC], x[_X_PASSIVE], x[_X_CMD]

    # The module functions as they are: XLA merges their passes over the kinematic chain (the
    # compiled cycle has as many kernels as a hand-fused version, measured: 49).
    qd_ref = srv.shape_reference(params.servo, state.servo.qd_ref, cmd, dt)
    G, M_qdd = srv.model_feedforward(model, q, (qd_ref - state.servo.qd_ref) / dt)
    tau_hand, W_F, W_p_T = hd.hand_joint_torque(params.hand, model, t, q, qd)
    servo_state, tau_act = srv.select_mode(
        torque_mode,
        srv.servo_law(params.servo, state.servo, qd_ref, qd, G, M_qdd, dt),
        srv.torque_step(params.servo, state.servo, cmd, q, qd, dt),
    )
    W_p_H, _, grip = hd.hand_target(params.hand, t)

    tau_prev = jnp.where(first, tau_act, state.tau_act)  # at the start the arm is held at rest
    tau_joint = sns.transmitted_torque(tau_prev, passive, qacc, params.armature)
    noise = x[_X_NOISE].reshape(2, N_JOINTS)
    sensor_state, tau_meas = sns.torque_sensor_step(params.sensor, state.sensor, tau_joint, dt, noise)

    sample = base.Feedback(t=t, q=q, qd=qd, tau=tau_meas, fault=jnp.asarray(base.FAULT_NONE, jnp.int32))
    fault_state, fb = state.faults, sample
    if shape.active:  # the first sample is delivered as measured and fills the delay line
        stepped = flt.fault_step(shape, params.faults, fault_state, sample, x[_X_UNIFORM])
        fresh = (flt.fault_init(shape, params.faults, sample, state.faults.key), sample)
        fault_state, fb = jax.tree.map(lambda a, b: jnp.where(first, a, b), fresh, stepped)

    out = jnp.concatenate(
        [
            tau_act + tau_hand,
            fb.t[None],
            fb.q,
            fb.qd,
            fb.tau,
            jnp.asarray(fb.fault, q.dtype)[None],
            W_F,
            W_p_T,
            W_p_H,
            grip.astype(q.dtype)[None],
            servo_state.qd_ref,
            kortex_encode(fb.q, fb.qd, fb.tau),
        ]
    )
    return SimState(servo_state, sensor_state, fault_state, tau_act), out


def _model_key(model: Model):
    leaves = jax.tree.leaves(model)
    return (
        model.variant,
        model.link_names,
        model.joint_names,
        str(model.dtype),
        tuple(np.asarray(a).tobytes() for a in leaves),
    )


def _structure(tree):
    return jax.tree.structure(tree), tuple((jnp.shape(a), str(jnp.result_type(a))) for a in jax.tree.leaves(tree))


_CYCLES: dict = {}


def compiled_cycle(model: Model, shape: flt.FaultShape, dt: float, params: SimParams, state: SimState):
    """:func:`sim_cycle` jitted for the CPU arm, on flat vectors, cached across arms.

    Each period then costs one dispatch with two array arguments and one result: ``fn(p, xs) ->
    ys`` with ``p`` = the raveled params (on the device, made once), ``xs`` = [x (60) | raveled
    state] and ``ys`` = [out (47) | raveled new state], both host vectors (the state makes a round
    trip through the host, a few hundred bytes, cheaper than one more pytree leaf per dispatch).
    The model's arrays are compile-time constants; arms with equal models, fault shapes and
    parameter/state structures share one compilation.

    Returns:
      fn: the jitted function; p: the raveled params; s: the raveled state (numpy);
      unravel_state: flat vector -> :class:`SimState`.
    """
    p_flat, unravel_p = ravel_pytree(params)
    s_flat, unravel_s = ravel_pytree(state)
    key = (_model_key(model), tuple(shape), float(dt), _structure(params), _structure(state))
    fn = _CYCLES.get(key)
    if fn is None:

        def flat_cycle(p, xs):
            new_state, out = sim_cycle(model, shape, dt, unravel_p(p), unravel_s(xs[X_SIZE:]), xs[:X_SIZE])
            return jnp.concatenate([out, ravel_pytree(new_state)[0]])

        fn = jax.jit(flat_cycle)
        _CYCLES[key] = fn
    return fn, p_flat, np.asarray(s_flat), unravel_s


class SimArm(base.Robot):
    """The simulated Gen3 (CPU MuJoCo, 1 kHz), the default backend.

    Args:
      model: the arm (default ``gen3()``).
      q0: initial joint positions: a pose name ("home", "retract", "candle") or shape (7,) [rad].
      hand: a path name of :data:`gen3jax.sim.hand.PATHS` or a :class:`~gen3jax.sim.hand.HandParams`.
      hand_stiffness: hand spring [N/m], 200-3000 (ValueError otherwise).
      hand_damping: hand damper [N s/m].
      servo: :class:`~gen3jax.sim.servo.ServoParams` (default ``servo_params(model)``).
      sensor: :class:`~gen3jax.sim.sensors.SensorParams` (default noise 0.2 N m, drift 0.1 N m).
      faults: :class:`~gen3jax.sim.faults.FaultConfig` (default: none).
      seed: seed of the sensor noise and the faults.
      realtime: the runner paces this arm with its clock; time stamps are then on the monotonic
        clock (``time.monotonic()`` at construction + sim time). SimArm itself never sleeps.
      armature: rotor inertia [kg m^2], scalar or (7,); damping: motor-side viscous loss
        [N m s/rad], scalar or (7,).
    """

    def __init__(
        self,
        model: Model | None = None,
        *,
        q0="home",
        hand="push_pull_hold_release",
        hand_stiffness: float = 1000.0,
        hand_damping: float = 30.0,
        servo: srv.ServoParams | None = None,
        sensor: sns.SensorParams | None = None,
        faults: flt.FaultConfig = flt.FaultConfig(),  # noqa: B008 (frozen, immutable default)
        seed: int = 0,
        realtime: bool = False,
        armature=ARMATURE,
        damping=0.0,
    ):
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
            self.model, actuators=None, limits=True, armature=armature, damping=damping, timestep=DT,
            integrator="implicitfast",
        )
        self.mj_data = mujoco.MjData(self.mj_model)
        self.mj_data.qpos[:] = q0
        mujoco.mj_forward(self.mj_model, self.mj_data)
        self._tool_site = mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_SITE, "tool")
        W_p_T0 = self.mj_data.site_xpos[self._tool_site].copy()

        servo = srv.servo_params(self.model) if servo is None else servo
        sensor = sns.validate_sensor(sns.SensorParams() if sensor is None else sensor)
        if isinstance(hand, hd.HandParams):
            hand_p = hand
        else:
            hand_p = hd.hand_params(hand, W_p_T0, stiffness=hand_stiffness, damping=hand_damping, dtype=dtype)
        self.hand_params = hand_p

        def arr(v):
            return jax.tree.map(lambda a: jnp.asarray(a, dtype), v)

        params = SimParams(
            servo=arr(servo._replace(model=None)),
            sensor=arr(sensor),
            hand=hand_p,
            faults=flt.fault_arrays(faults, dtype),
            armature=jnp.asarray(self.mj_model.dof_armature, dtype),
        )
        # Random draws come in blocks of NOISE_BLOCK periods from numpy generators seeded by `seed`
        # (no jax.random dispatch or compilation per period); the pure functions also take keys.
        seq_sensor, seq_fault = np.random.SeedSequence(seed).spawn(2)
        if faults.seed is not None:
            seq_fault = np.random.SeedSequence(faults.seed)
        self._rng_sensor, self._rng_fault = np.random.default_rng(seq_sensor), np.random.default_rng(seq_fault)
        fault_state = None
        if faults.active:  # the buffer is refilled with the first sample inside the first cycle
            placeholder = base.Feedback(
                t=jnp.zeros((), dtype), q=jnp.zeros(N_JOINTS, dtype), qd=jnp.zeros(N_JOINTS, dtype),
                tau=jnp.zeros(N_JOINTS, dtype), fault=jnp.asarray(0, jnp.int32),
            )
            fault_state = flt.fault_init(faults.shape, params.faults, placeholder, None)
        state = SimState(
            servo=srv.servo_init(params.servo, np.zeros(N_JOINTS)),
            sensor=sns.sensor_init(sensor, None, dtype),  # no key: the draws are inputs
            faults=fault_state,
            tau_act=jnp.zeros(N_JOINTS, dtype),
        )
        self._cycle, self._p, s_flat, self._unravel_state = compiled_cycle(self.model, faults.shape, DT, params, state)
        self.params = params
        self._xs = np.zeros(X_SIZE + s_flat.size, dtype=np.dtype(dtype))
        self._xs[X_SIZE:] = s_flat
        self._draws = np.zeros((0, _N_DRAWS))
        self._block = -1
        self._cmd = np.zeros(N_JOINTS)
        self._torque_mode = False
        self._k = 0
        self._t0 = time.monotonic() if self.realtime else 0.0
        self._run_cycle(first=True, qacc=np.zeros(N_JOINTS))  # at rest, held by the servo

    # --- the period -------------------------------------------------------------------------
    def _run_cycle(self, first: bool = False, qacc=None) -> None:
        d, xs = self.mj_data, self._xs
        xs[_X_T] = self._k * DT
        xs[_X_FIRST] = 1.0 if first else 0.0
        xs[_X_TORQUE_MODE] = 1.0 if self._torque_mode else 0.0
        xs[_X_Q] = d.qpos
        xs[_X_QD] = d.qvel
        xs[_X_QACC] = d.qacc if qacc is None else qacc
        xs[_X_PASSIVE] = d.qfrc_passive
        xs[_X_CMD] = self._cmd
        block, i = divmod(self._k, NOISE_BLOCK)
        if block != self._block:
            self._draws = np.concatenate(
                [
                    self._rng_sensor.standard_normal((NOISE_BLOCK, 2 * N_JOINTS)),
                    self._rng_fault.random((NOISE_BLOCK, flt.N_UNIFORMS)),
                ],
                axis=1,
            ).astype(xs.dtype)
            self._block = block
        xs[38:X_SIZE] = self._draws[i]
        ys = np.asarray(self._cycle(self._p, xs))
        xs[X_SIZE:] = ys[O_SIZE:]
        self._out = ys[:O_SIZE].astype(float, copy=False)  # the sample is unpacked when read

    def state(self) -> SimState:
        """The JAX state of the servo, sensors and faults now (a copy, as a :class:`SimState`)."""
        return self._unravel_state(jnp.asarray(self._xs[X_SIZE:]))

    def step(self) -> None:
        """Advance the physics by one period (1 ms) and take the next sample."""
        self.mj_data.qfrc_applied[:] = self._out[_O_TAU]
        mujoco.mj_step(self.mj_model, self.mj_data)
        self._k += 1
        self._run_cycle()

    # --- the Robot protocol -----------------------------------------------------------------
    def read_kortex(self) -> KortexSample:
        """The latest sample in Kortex units, as the arm sends it (copies)."""
        out = self._out
        return KortexSample(
            t=float(out[_O_T]),
            q_deg=out[_O_Q_DEG].copy(),
            qd_deg_s=out[_O_QD_DEG].copy(),
            tau_kortex=out[_O_TAU_KORTEX].copy(),
            fault=int(out[_O_FAULT]),
        )

    def read(self) -> base.Feedback:
        """The latest sample, converted from Kortex units; fault flags include NaN and limit checks."""
        k = self.read_kortex()
        fb = base.Feedback(
            t=self._t0 + k.t,
            q=units.kortex_deg_to_rad(k.q_deg),
            qd=units.kortex_speed_to_rad(k.qd_deg_s),
            tau=units.kortex_torque_to_joint(k.tau_kortex),
            fault=k.fault,
        )
        return fb._replace(fault=base.feedback_fault(fb, self._q_lower, self._q_upper))

    def command_velocity(self, qd) -> None:
        """Joint-speed command [rad/s], shape (7,): clipped to qd_max, outward motion at a limit refused.

        Raises:
          SafetyError: on NaN/inf or a wrong shape; the arm has been stopped (zero speed).
        """
        try:
            cmd = base.safe_velocity(qd, self.mj_data.qpos, self._q_lower, self._q_upper, self._qd_max)
        except base.SafetyError:
            self.stop()
            raise
        self._cmd = cmd
        self._torque_mode = False

    def command_torque(self, tau) -> None:
        """Joint-torque command [N m], shape (7,), clipped to tau_max (no gravity compensation added).

        Raises:
          SafetyError: on NaN/inf or a wrong shape; the arm has been stopped (speed mode, zero speed).
        """
        try:
            cmd = base.safe_torque(tau, self._tau_max)
        except base.SafetyError:
            self.stop()
            raise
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
        return self._out[_O_F].copy()

    @property
    def hand_attached(self) -> bool:
        """Whether the simulated hand grips the tool now."""
        return bool(self._out[_O_GRIP] > 0.5)

    @property
    def torque_mode(self) -> bool:
        """Whether the last command was a torque command."""
        return self._torque_mode

    def tool_position(self) -> np.ndarray:
        """True tool-flange position now, world frame [m], shape (3,)."""
        return self._out[_O_P_T].copy()

    def hand_target(self) -> np.ndarray:
        """The scripted hand point now, world frame [m], shape (3,)."""
        return self._out[_O_P_H].copy()

    def servo_reference(self) -> np.ndarray:
        """The servo's shaped speed reference for the next period [rad/s], shape (7,)."""
        return self._out[_O_QD_REF].copy()

    def true_state(self) -> tuple[np.ndarray, np.ndarray]:
        """MuJoCo's joint positions [rad] (unwrapped) and speeds [rad/s], shape (7,) each."""
        return self.mj_data.qpos.copy(), self.mj_data.qvel.copy()


def benchmark(steps: int = 3000) -> dict:
    """Cost of one SimArm period on this machine [us], from ``steps`` timed calls each.

    Returns ``{name: (min, median)}`` for ``step`` (the whole ``step()``: mj_step, the jitted cycle
    with its transfers, the bookkeeping), ``cycle`` (the jitted call and its transfers alone),
    ``mj_step``, ``read`` and ``period`` (read + command_velocity + step, what the runner does).
    The minimum is the cost on an idle core; the median includes what other processes take.
    """
    arm = SimArm()
    for _ in range(200):  # warm up (and compile)
        arm.step()
    xs = arm._xs.copy()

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
        "cycle": timed(lambda: np.asarray(arm._cycle(arm._p, xs))),
        "mj_step": timed(lambda: mujoco.mj_step(arm.mj_model, arm.mj_data)),
        "read": timed(arm.read),
        "period": timed(period),
    }


if __name__ == "__main__":  # python -m gen3jax.robot.sim: the per-period cost
    import os

    jax.config.update("jax_enable_x64", True)
    print(f"SimArm period cost [us] (load average {os.getloadavg()[0]:.1f}):")
    for name, (lo, med) in benchmark().items():
        print(f"  {name:8s} min {lo:7.1f}   median {med:7.1f}")
