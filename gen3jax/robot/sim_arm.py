"""The simulated arm, the default backend: CPU MuJoCo at 1 kHz behaving as a Kortex arm.

The physics is the MJCF exported from the same :class:`~gen3jax.model.Model` (no actuators, joint
limits as constraints, rotor inertia as ``armature``). Everything the arm and the world add to it
(the Kortex-like servo, torque sensors, hand, faults) is the plant cycle of :mod:`gen3jax.sim.plant`,
one jitted dispatch per period, whose torque MuJoCo receives through ``qfrc_applied``.

One period, ``step()``:

1. MuJoCo advances 1 ms under the torque computed at the previous period (servo + hand), and the
   force of each push that is on (``pushes=``: :class:`gen3jax.sim.scenarios.Push`, through
   ``xfrc_applied`` at the pushed link's CoM);
2. :func:`gen3jax.sim.plant.sim_cycle` at the new time;
3. with ``trace=True``, one row of ground truth (:meth:`SimArm.trace`, a :class:`gen3jax.sim.plant.Record`).

So ``read()`` after ``step()`` is the state at ``sim_time``, and a command reaches the joints one
period after it is given (a 1 ms transport delay, as over the Kortex link). The boundary is the one
the MJX rollout traces, run here in NumPy: ``read()`` is :func:`gen3jax.types.kortex_feedback` of the
sample in Kortex units, ``command_velocity`` / ``command_torque`` are
:func:`gen3jax.types.limit_velocity` / :func:`gen3jax.types.limit_torque` (a refused command stops
the arm, then raises ``SafetyError``).
"""

from __future__ import annotations

import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from gen3jax import types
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
    NOISE_BLOCK,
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
)
from gen3jax.types import N_JOINTS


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


class SimArm(base.Robot):
    """The simulated Gen3 (CPU MuJoCo, 1 kHz), the default backend.

    Args:
      model: the arm (default ``gen3()``).
      q0: initial joint positions: a pose name ("home", "retract", "candle") or shape (7,) [rad].
      hand: a path name of :data:`gen3jax.sim.hand.PATHS` or a :class:`~gen3jax.sim.hand.HandParams`.
      hand_stiffness: hand spring [N/m], 200-5000 (ValueError otherwise).
      hand_damping: hand damper [N s/m].
      servo: :class:`~gen3jax.sim.servo.ServoParams` (default ``servo_params(model)``).
      sensor: :class:`~gen3jax.sim.sensors.SensorParams` (default noise 0.2 N m, drift 0.1 N m).
      faults: :class:`~gen3jax.sim.faults.FaultConfig` (default: none).
      seed: seed of the sensor noise and the faults.
      realtime: the runner paces this arm with its clock; time stamps are then on the monotonic
        clock (``time.monotonic()`` at construction + sim time). SimArm itself never sleeps.
      armature: rotor inertia [kg m^2], scalar or (7,); damping: motor-side viscous loss
        [N m s/rad], scalar or (7,).
      pushes: a :class:`gen3jax.sim.scenarios.Push` of scalars (one push) or with a leading axis
        (several): each a constant force ``force_n * W_u`` [N] (world frame) on link ``link``'s
        CoM while ``onset_s <= sim_time < onset_s + duration_s`` (the time at the start of a period).
      trace: record the ground truth of every physics period (:meth:`trace`).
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
        pushes: scenarios.Push | None = None,
        trace: bool = False,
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
        self._pushes = None if pushes is None else self._push_table(pushes)
        self._rows = [] if trace else None
        W_p_T0 = self.mj_data.site_xpos[self._tool_site].copy()

        servo = servo_model.servo_params(self.model) if servo is None else servo
        sensor = sensor_model.validate_sensor(sensor_model.SensorParams() if sensor is None else sensor)
        if isinstance(hand, hand_model.HandParams):
            hand_p = hand
        else:
            hand_p = hand_model.hand_params(hand, W_p_T0, stiffness=hand_stiffness, damping=hand_damping, dtype=dtype)
        self.hand_params = hand_p

        def arr(v):
            return jax.tree.map(lambda a: jnp.asarray(a, dtype), v)

        params = SimParams(
            servo=arr(servo._replace(model=None)),
            sensor=arr(sensor),
            hand=hand_p,
            faults=fault_model.fault_arrays(faults, dtype),
            armature=jnp.asarray(self.mj_model.dof_armature, dtype),
        )
        # Random draws come in blocks of NOISE_BLOCK periods from numpy generators seeded by `seed`
        # (no jax.random dispatch or compilation per period); the pure functions also take keys.
        seq_sensor, seq_fault = np.random.SeedSequence(seed).spawn(2)
        if faults.seed is not None:
            seq_fault = np.random.SeedSequence(faults.seed)
        self._rng_sensor, self._rng_fault = np.random.default_rng(seq_sensor), np.random.default_rng(seq_fault)
        state = initial_state(params, faults.shape, dtype)
        self._cycle, self._p, s_flat, self._unravel_state = compiled_cycle(self.model, faults.shape, DT, params, state)
        self.params = params
        self._xs = np.zeros(X_SIZE + s_flat.size, dtype=np.dtype(dtype))
        self._xs[X_SIZE:] = s_flat
        self._draws = np.zeros((0, N_DRAWS))
        self._block = -1
        self._cmd = np.zeros(N_JOINTS)
        self._torque_mode = False
        self._k = 0
        self._t0 = time.monotonic() if self.realtime else 0.0
        self._run_cycle(first=True, qacc=np.zeros(N_JOINTS))  # at rest, held by the servo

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
    def _run_cycle(self, first: bool = False, qacc=None) -> None:
        d, xs = self.mj_data, self._xs
        xs[X_T] = self._k * DT
        xs[X_FIRST] = 1.0 if first else 0.0
        xs[X_TORQUE_MODE] = 1.0 if self._torque_mode else 0.0
        xs[X_Q] = d.qpos
        xs[X_QD] = d.qvel
        xs[X_QACC] = d.qacc if qacc is None else qacc
        xs[X_PASSIVE] = d.qfrc_passive
        xs[X_CMD] = self._cmd
        block, i = divmod(self._k, NOISE_BLOCK)
        if block != self._block:
            self._draws = np.concatenate(
                [
                    self._rng_sensor.standard_normal((NOISE_BLOCK, 2 * N_JOINTS)),
                    self._rng_fault.random((NOISE_BLOCK, fault_model.N_UNIFORMS)),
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
        """Advance the physics by one period (1 ms) under the held command and take the next sample."""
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
        self._run_cycle()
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

    def servo_reference(self) -> np.ndarray:
        """The servo's shaped speed reference for the next period [rad/s], shape (7,)."""
        return self._out[O_QD_REF].copy()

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


if __name__ == "__main__":  # python -m gen3jax.robot.sim_arm: the per-period cost
    import os

    jax.config.update("jax_enable_x64", True)
    print(f"SimArm period cost [us] (load average {os.getloadavg()[0]:.1f}):")
    for name, (lo, med) in benchmark().items():
        print(f"  {name:8s} min {lo:7.1f}   median {med:7.1f}")
