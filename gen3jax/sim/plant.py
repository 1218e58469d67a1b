"""The simulated plant: one period of the arm and its world after the physics step, in pure JAX.

:func:`sim_cycle` is the ONE function that both simulated arms run every 1 ms period: the CPU
:class:`gen3jax.robot.sim_arm.SimArm` (after MuJoCo's C step, one jitted dispatch per period,
:func:`compiled_cycle`) and the batched MJX rollout (after ``mjx.step``,
:mod:`gen3jax.sim.mjx_rollout`). In one period:

1. the sensors measure (joint torque of the period that just ended), the faults act on the
   sample (delay, drops);
2. the hand force is evaluated;
3. the Kortex-like servo computes the torque of the next period from the command held now.

Inputs and outputs are packed vectors (one transfer each way per period on the CPU); the ``X_*``
and ``O_*`` slices below give their layout. The sample leaves the cycle also in Kortex units, as
the base-cyclic feedback carries it (positions in degrees 0-360, speeds in deg/s, torques with
Kortex's reversed sign); both arms deliver it to the controller through the one boundary
function :func:`gen3jax.types.kortex_feedback` (NumPy on the CPU, jnp in MJX).

:func:`initial_state` is the state both arms start from, and :class:`Record` the ground truth of
one physics period that both can record (the MJX rollout's output, ``SimArm(trace=True).trace()``).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from gen3jax import types, units
from gen3jax.model.types import Model
from gen3jax.sim import faults as fault_model
from gen3jax.sim import hand as hand_model
from gen3jax.sim import sensors as sensor_model
from gen3jax.sim import servo as servo_model
from gen3jax.types import N_JOINTS

DT = 1e-3  # s, the Kortex low-level period
# Rotor inertia of the plant [kg m^2] (MuJoCo armature): gen3jax.sim.servo.ROTOR_INERTIA, an
# assumed order of magnitude, not a published Kinova figure. Besides realism it lets the explicit
# 1 kHz speed loop use useful gains on the light wrist joints (bare wrist inertia ~7e-4 kg m^2).
ARMATURE = servo_model.ROTOR_INERTIA

NOISE_BLOCK = 1000  # periods of sensor and fault random draws made at once (numpy, seeded)

# Layout of the packed input and output vectors of sim_cycle (one transfer each way per period).
X_T, X_FIRST, X_TORQUE_MODE = 0, 1, 2
X_Q, X_QD, X_QACC, X_PASSIVE, X_CMD = (slice(3 + 7 * i, 10 + 7 * i) for i in range(5))
X_NOISE = slice(38, 52)  # sensor standard normals (2, 7), row-major
X_UNIFORM = slice(52, 52 + fault_model.N_UNIFORMS)  # fault uniforms
X_SIZE = 52 + fault_model.N_UNIFORMS
N_DRAWS = X_SIZE - 38
O_TAU = slice(0, 7)
O_T = 7
O_Q, O_QD, O_TAU_MEAS = slice(8, 15), slice(15, 22), slice(22, 29)
O_FAULT = 29
O_F, O_P_T, O_P_H = slice(30, 33), slice(33, 36), slice(36, 39)
O_GRIP = 39
O_QD_REF = slice(40, 47)
O_Q_DEG, O_QD_DEG, O_TAU_KORTEX = slice(47, 54), slice(54, 61), slice(61, 68)  # the sample in Kortex units
O_SIZE = 68


class SimParams(NamedTuple):
    """The traced parameters of one period (a pytree; batch it for scenarios)."""

    servo: servo_model.ServoParams
    """Servo gains and limits (``model`` left None: the cycle's model is used)."""
    sensor: sensor_model.SensorParams
    hand: hand_model.HandParams
    faults: fault_model.FaultArrays
    armature: Any
    """Reflected rotor inertia of the plant [kg m^2], shape (7,) (motor side of the sensor)."""


class SimState(NamedTuple):
    """The JAX state carried from period to period."""

    servo: servo_model.ServoState
    sensor: sensor_model.SensorState
    faults: fault_model.FaultState
    tau_act: Any
    """Actuator torque applied over the period that ends now [N m], shape (7,)."""


class Record(NamedTuple):
    """The ground truth of a run, one row per physics period (leading axes: batch, time).

    Row ``k`` holds the state at time ``(k + 1) dt``, after the physics step of period ``k``.
    """

    q: Any
    """Joint positions [rad], (..., 7) (MuJoCo's, unwrapped)."""
    qd: Any
    """Joint speeds [rad/s], (..., 7)."""
    W_p_T: Any
    """Tool-flange position, world [m], (..., 3)."""
    W_p_H: Any
    """Hand point, world [m], (..., 3)."""
    W_F: Any
    """Hand force on the tool, world [N], (..., 3)."""
    grip: Any
    """Hand attached (1) or not (0), (...)."""
    cmd: Any
    """Command held over the period, after the boundary's limits [rad/s or N m], (..., 7)."""


def initial_state(params: SimParams, shape: fault_model.FaultShape, dtype) -> SimState:
    """The state of a new arm before its first :func:`sim_cycle` (servo at rest, sensor offset
    ``offset0``, and, when faults are on, a delay line of zeros that the first cycle refills with
    the first sample). No random keys: both arms pass the draws as inputs."""
    zero = jnp.zeros(N_JOINTS, dtype)
    fault_state = None
    if shape.active:
        placeholder = types.Feedback(t=jnp.zeros((), dtype), q=zero, qd=zero, tau=zero,
                                     fault=jnp.asarray(types.FAULT_NONE, jnp.int32))
        fault_state = fault_model.fault_init(shape, params.faults, placeholder, None)
    return SimState(
        servo=servo_model.servo_init(params.servo, zero),
        sensor=sensor_model.sensor_init(params.sensor, None, dtype),
        faults=fault_state,
        tau_act=zero,
    )


def kortex_encode(q, qd, tau):
    """A sample in Kortex units, as the arm's firmware produces it, shape (21,): positions [deg] in
    [0, 360), speeds [deg/s], torques [N m] in Kortex's reversed sign (:mod:`gen3jax.units` in
    jnp, so that it fuses into the cycle)."""
    return jnp.concatenate([units.rad_to_kortex_deg(q, jnp), units.rad_to_kortex_speed(qd, jnp),
                            units.joint_torque_to_kortex(tau, jnp)])


def sim_cycle(model: Model, shape: fault_model.FaultShape, dt: float, params: SimParams, state: SimState, x):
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
    t, first, torque_mode = x[X_T], x[X_FIRST] > 0.5, x[X_TORQUE_MODE] > 0.5
    q, qd, qacc, passive, cmd = x[X_Q], x[X_QD], x[X_QACC], x[X_PASSIVE], x[X_CMD]

    # The module functions as they are: XLA merges their passes over the kinematic chain (the
    # compiled cycle has as many kernels as a hand-fused version, measured: 49).
    qd_ref = servo_model.shape_reference(params.servo, state.servo.qd_ref, cmd, dt)
    G, M_qdd = servo_model.model_feedforward(model, q, (qd_ref - state.servo.qd_ref) / dt)
    tau_hand, W_F, W_p_T = hand_model.hand_joint_torque(params.hand, model, t, q, qd)
    servo_state, tau_act = servo_model.select_mode(
        torque_mode,
        servo_model.servo_law(params.servo, state.servo, qd_ref, qd, G, M_qdd, dt),
        servo_model.torque_step(params.servo, state.servo, cmd, q, qd, dt),
    )
    W_p_H, _, grip = hand_model.hand_target(params.hand, t)

    tau_prev = jnp.where(first, tau_act, state.tau_act)  # at the start the arm is held at rest
    tau_joint = sensor_model.transmitted_torque(tau_prev, passive, qacc, params.armature)
    noise = x[X_NOISE].reshape(2, N_JOINTS)
    sensor_state, tau_meas = sensor_model.torque_sensor_step(params.sensor, state.sensor, tau_joint, dt, noise)

    sample = types.Feedback(t=t, q=q, qd=qd, tau=tau_meas, fault=jnp.asarray(types.FAULT_NONE, jnp.int32))
    fault_state, fb = state.faults, sample
    if shape.active:  # the first sample is delivered as measured and fills the delay line
        stepped = fault_model.fault_step(shape, params.faults, fault_state, sample, x[X_UNIFORM])
        fresh = (fault_model.fault_init(shape, params.faults, sample, state.faults.key), sample)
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


def compiled_cycle(model: Model, shape: fault_model.FaultShape, dt: float, params: SimParams, state: SimState):
    """:func:`sim_cycle` jitted for the CPU arm, on flat vectors, cached across arms.

    Each period then costs one dispatch with two array arguments and one result: ``fn(p, xs) ->
    ys`` with ``p`` = the raveled params (on the device, made once), ``xs`` = [x (60) | raveled
    state] and ``ys`` = [out (68) | raveled new state], both host vectors (the state makes a round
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


