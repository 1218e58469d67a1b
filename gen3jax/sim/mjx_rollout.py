r"""The closed loop in MJX: batched, jit-compiled, differentiable rollouts of the simulated arm.

One physics period (1 ms) is exactly a period of the CPU :class:`gen3jax.robot.sim_arm.SimArm`, with
MuJoCo's C step replaced by ``mjx.step``:

1. the push torque :math:`\tau_{push} = J_c(q)^\top F(t)` (force at the pushed link's CoM; and the
   same of a scenario's constant ``load``, an unknown tool's weight) joins
   the torque :func:`gen3jax.sim.plant.sim_cycle` computed at the end of the previous period
   (Kortex-like speed servo + hand), through ``qfrc_applied``; ``mjx.step`` advances the arm;
2. :func:`~gen3jax.sim.plant.sim_cycle` at the new time: torque sensors (noise, drifting offset),
   the feedback delay (the ring buffer of :mod:`gen3jax.sim.faults`, ``latency`` = the scenario's
   delay), the hand force and the servo torque of the next period.

Every ``divisor`` periods the controller runs, before the physics, behind the boundary the SimArm
has, traced here in jnp (the same functions the SimArm runs in NumPy): the sample, in the Kortex
units sim_cycle encodes it in, is delivered by :func:`gen3jax.types.kortex_feedback` (continuous
joints wrapped to (-pi, pi], NaN/limit flags); :func:`gen3jax.control.step.controller_step`
(the function of the real-time loop) computes the command; :func:`gen3jax.types.limit_velocity`
(or :func:`~gen3jax.types.limit_torque`) clips it to the limits and the arm holds it until the next
control period. A refused command (NaN/inf) is held as zero speed in speed mode, as a SimArm that
stops; unlike ``run_loop``, which then ends the run, the rollout goes on with the next control
period. So a rollout is ``gen3jax.runtime.loop.run_loop`` on the SimArm, scenario for scenario
(``tests/test_mjx_rollout.py`` compares the two, through :func:`gen3jax.tuning.evaluate.cpu_rollout`).

The plant (:func:`make_plant`) is ``to_mjcf(model, actuators=None, limits=False)`` with the
SimArm's rotor inertia, the Euler integrator and MuJoCo's sensors disabled. Why: reverse mode
through ``mjx.step`` fails in the constraint solver's ``while_loop`` and gives NaN with joint-limit
constraints, and MJX position/velocity actuators under implicitfast give zero gradients; without
constraints and actuators the solver is skipped and gradients match finite differences. The
controller's limit repulsion keeps the joints inside their limits; rollouts report violations
(:func:`gen3jax.tuning.figures.position_limit_excess_rad`). With no joint damping and no actuators,
Euler and implicitfast are the same update (the SimArm uses implicitfast, with limits).
``make_plant(model, limits=True)`` is the evaluation plant: limits as constraints, implicitfast, as
on the SimArm, for forward rollouts (validation) only.

The fused plant (``make_plant(model, physics="fused")``, ``--plant fused`` of tune, recover and bench scale): the
same rollout with ``mjx.step`` replaced by :func:`euler_step` on gen3jax's own dynamics (the contact-free arm, no
constraint solver: ``limits=False`` only); :mod:`gen3jax.sim.fused_rollout` runs the same period as one scalar graph
(lanes, the CUDA kernel). ``mjx.step`` returns float64 from a float32 model while ``jax_enable_x64`` is on: every
period casts back to the model's dtype (:func:`advance`), so a float32 rollout runs in a float64 process.

The calibrated twin (``make_plant(model, calibration=cal)``, a :class:`gen3jax.calibration.file.Calibration`;
``model``: the calibrated arm): :func:`plant_options` puts the fitted servo lag, feedback latency (added to
every scenario's delay), armature, viscous damping and torque-sensor offsets (added to the scenarios') into
the plant, as :func:`gen3jax.robot.sim_arm.twin_options` does into the SimArm. The dry friction
(``frictionloss``, a constraint in MuJoCo) goes only into the evaluation plant (``limits=True``): the
differentiable plant has no constraint solver, so its gradient sees the Coulomb friction nowhere.

Time structure: one scan over control periods, each a scan over its ``divisor`` physics periods
(left out for divisor 1). Truncated back-propagation scales the gradient through the state by
``carry_grad`` at the start of every ``chunk`` of periods, inside the same scan (a nested scan over
chunks doubles the XLA compile time: measured 250 against 130 CPU seconds); ``remat``
checkpoints each control period, so the backward pass stores one state per period and recomputes
the rest. Record ``k`` (:class:`gen3jax.sim.plant.Record`) holds the state at time ``(k + 1) dt``.

Example::

    plant = make_plant(model)
    cfg = RolloutConfig(n_steps=1500)
    traj = simulate(plant, cfg, default_gains(model), scenarios)   # leading axis: scenarios
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import io
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import mujoco
import numpy as np

with contextlib.redirect_stdout(io.StringIO()):  # mjx prints "Failed to import warp" (not used here): dropped
    from mujoco import mjx

from gen3jax import dynamics, kinematics, types
from gen3jax.control.law import ControllerState
from gen3jax.control.observer import ZeroingParams
from gen3jax.control.step import ControllerConfig, controller_step, init_state
from gen3jax.model.mjcf import to_mjcf
from gen3jax.model.types import Model
from gen3jax.sim import faults as fault_model
from gen3jax.sim import sensors as sensor_model
from gen3jax.sim import servo as servo_model
from gen3jax.sim.plant import (
    ARMATURE,
    DT,
    O_F,
    O_FAULT,
    O_GRIP,
    O_P_H,
    O_P_T,
    O_Q_DEG,
    O_QD_DEG,
    O_T,
    O_TAU,
    O_TAU_KORTEX,
    X_SIZE,
    Record,
    SimParams,
    SimState,
    initial_state,
    sim_cycle,
)
from gen3jax.sim.scenarios import Push, Scenarios
from gen3jax.types import N_JOINTS, Gen3jaxError


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["model", "mjx_model", "data0", "servo", "armature", "sensor_offset"],
    meta_fields=["dt", "latency", "physics"],
)
@dataclasses.dataclass(frozen=True)
class Plant:
    """The arm as MJX simulates it (a pytree: pass it to jitted functions as an argument)."""

    model: Model
    mjx_model: Any
    """``mjx.Model`` of ``to_mjcf(model, actuators=None, limits=False)``."""
    data0: Any
    """``mjx.Data`` template; each period sets its qpos, qvel and qfrc_applied."""
    servo: servo_model.ServoParams
    """The joint servo (``model`` None: the cycle passes the gravity torque)."""
    armature: Any
    """Rotor inertia [kg m^2], shape (7,)."""
    sensor_offset: Any = 0.0
    """Torque-sensor offsets at start [N m], shape (7,), added to every scenario's (a calibration's)."""
    dt: float = DT
    """Physics period [s]."""
    latency: int = 0
    """Feedback latency [physics periods] added to every scenario's delay (a calibration's); static."""
    physics: str = "mjx"
    """What advances the arm each period (static, :data:`PHYSICS`): ``"mjx"``, ``mjx.step``; ``"fused"``,
    :func:`euler_step` on gen3jax's own dynamics (the contact-free arm, no constraint solver)."""


PHYSICS = ("mjx", "fused")
"""The plants a rollout can run on (:attr:`Plant.physics`; ``--plant`` of tune, recover and bench scale)."""
FUSED_FORM = "flops"
"""The dynamics formulation of the fused plant (:data:`gen3jax.dynamics.FORMS`; fewer operations per state)."""


MAX_TWIN_LATENCY = 20
"""Largest calibrated feedback latency the MJX plant takes [1 ms periods]: the delay line's history is traced
cycle by cycle (:func:`init_carry`), so compile time grows with it; the SimArm's own transport is 1-2 ms."""


class PlantCalibrationError(Gen3jaxError, ValueError):
    """A calibration the MJX plant cannot take (one line)."""


class PlantChoiceError(Gen3jaxError, ValueError):
    """A plant that does not exist or cannot take the options asked (fused with constraints): one line."""


def plant_line(physics: str) -> str:
    """The one line a command prints to say which plant its rollouts run on (``physics``: :data:`PHYSICS`)."""
    if physics == "mjx":
        return "plant: mjx (mjx.step, the reference)"
    if physics == "fused":
        return ("plant: fused (gen3jax's dynamics in the XLA rollout: records and reverse-mode gradients; the "
                "CUDA kernel engine gives final states only, so it runs in bench scale's rows)")
    raise PlantChoiceError(f"plant: must be one of {', '.join(PHYSICS)}, got {physics!r}")


def plant_options(cal, model: Model) -> dict:
    """Keyword arguments of :func:`make_plant` that make it the twin of the calibration ``cal`` (module
    docstring; ``model``: the calibrated arm): ``servo`` (the fitted lag, and the gains where measured, on
    ``model``'s servo), ``latency``
    [periods], ``armature`` [kg m^2], ``damping`` [N m s/rad], ``frictionloss`` [N m], ``sensor_offset`` [N m],
    shapes (7,).

    Raises:
      PlantCalibrationError: a latency over :data:`MAX_TWIN_LATENCY`, or a field not of shape (7,), finite, >= 0.
    """
    from gen3jax.calibration.file import twin_options

    twin = twin_options(cal, servo_model.KV, servo_model.KI)
    if not 0 <= twin.latency <= MAX_TWIN_LATENCY:
        raise PlantCalibrationError(f"calibration: feedback latency {twin.latency} ms (servo.delay_s) exceeds the "
                                    f"MJX plant's {MAX_TWIN_LATENCY} ms")
    for name in ("armature", "damping", "frictionloss", "sensor_offset"):
        a = np.asarray(getattr(twin, name), float)
        if a.shape != (N_JOINTS,) or not np.all(np.isfinite(a)) or (name != "sensor_offset" and np.any(a < 0)):
            raise PlantCalibrationError(f"calibration: {name} must be {N_JOINTS} finite numbers"
                                        f"{'' if name == 'sensor_offset' else ' >= 0'}, got {a.tolist()}"[:160])
    return dict(servo=servo_model.servo_params(model, **twin.servo), latency=int(twin.latency),
                armature=twin.armature, damping=twin.damping, frictionloss=twin.frictionloss,
                sensor_offset=twin.sensor_offset)


def make_plant(model: Model, *, armature=ARMATURE, servo: servo_model.ServoParams | None = None,
               integrator: str | None = None, limits: bool = False, damping=0.0, frictionloss=0.0, latency: int = 0,
               sensor_offset=0.0, calibration=None, physics: str = "mjx") -> Plant:
    """The MJX plant of ``model`` (module docstring), in the model's dtype.

    ``limits=False`` (default): differentiable, no constraints, Euler. ``limits=True``: the evaluation
    plant, joint limits as constraints and implicitfast as on the SimArm; forward only (reverse mode
    through the constraint solver fails or gives NaN). ``damping`` [N m s/rad], ``frictionloss`` [N m] (only
    with ``limits=True``), ``latency`` [periods] and ``sensor_offset`` [N m]: :class:`Plant`.
    ``calibration``: the twin of a :class:`gen3jax.calibration.file.Calibration` (:func:`plant_options`; it
    replaces those arguments and ``servo``). ``physics``: :attr:`Plant.physics` (``"fused"`` only without
    ``limits``: it has no constraint solver).

    Raises:
      PlantCalibrationError: a calibration the plant cannot take (:func:`plant_options`).
      PlantChoiceError: an unknown ``physics``, or ``"fused"`` with ``limits=True``.
    """
    if physics not in PHYSICS:
        raise PlantChoiceError(f"plant: must be one of {', '.join(PHYSICS)}, got {physics!r}")
    if physics == "fused" and limits:
        raise PlantChoiceError("plant: the fused plant has no constraint solver (limits=True needs mjx)")
    if calibration is not None:
        opts = plant_options(calibration, model)
        servo, latency, armature, damping = opts["servo"], opts["latency"], opts["armature"], opts["damping"]
        frictionloss, sensor_offset = opts["frictionloss"], opts["sensor_offset"]
    integrator = ("implicitfast" if limits else "Euler") if integrator is None else integrator
    mj = mujoco.MjModel.from_xml_string(
        to_mjcf(model, actuators=None, limits=limits, armature=armature, damping=damping,
                frictionloss=frictionloss if limits else 0.0, timestep=DT, integrator=integrator)
    )
    mj.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_SENSOR)  # not read; ~30 % of a step
    dtype = model.dtype

    def cast(x):  # a float32 model gets a float32 MJX model
        return x.astype(dtype) if isinstance(x, jax.Array) and x.dtype == jnp.float64 else x

    m = jax.tree.map(cast, mjx.put_model(mj))
    servo = servo_model.servo_params(model) if servo is None else servo
    return Plant(
        model=model,
        mjx_model=m,
        data0=jax.tree.map(cast, mjx.make_data(m)),
        servo=jax.tree.map(lambda a: jnp.asarray(a, dtype), servo._replace(model=None)),
        armature=jnp.asarray(mj.dof_armature, dtype),
        sensor_offset=jnp.broadcast_to(jnp.asarray(sensor_offset, dtype), (N_JOINTS,)),
        latency=int(latency),
        physics=physics,
    )


ROLLOUT_ZEROING = ZeroingParams(tool_min_kg=1e6)
"""The zeroing of a rollout: its undeclared-tool refusal off. A scenario's unknown tool is a model error the
law's feel is judged under (tuning, recovery studies); refusing it is a session's job, tested on the SimArm
(``tests/test_faults_detect.py``). With the refusal on, every scenario with a tool over 0.15 kg commands zero
and gives the tuning loss a zero gradient."""


def rollout_controller(mode: str = "admittance", inertia: str = "diagonal", dt: float = DT) -> ControllerConfig:
    """The controller config of a rollout: law ``mode``, period ``dt`` [s], :data:`ROLLOUT_ZEROING`. The
    joint-space law runs from the first sample here (``zero_s=0``): the scenarios, the tuning loss and its
    recorded figures take it so, and a rollout's offsets are the scenarios' own; the other laws keep their
    default zeroing."""
    return ControllerConfig(mode=mode, inertia=inertia, dt=dt, zero_s=0.0 if mode == "admittance" else None,
                            zeroing=ROLLOUT_ZEROING)


@dataclasses.dataclass(frozen=True)
class RolloutConfig:
    """The static shape of a rollout (hashable: one compilation per distinct config)."""

    n_steps: int
    """Physics periods (1 ms each)."""
    divisor: int = 1
    """Physics periods per control period."""
    controller: ControllerConfig | None = None
    """The controller; None: ``rollout_controller(dt=divisor * 1 ms)`` (the joint-space law from the first sample).
    Its dt must be divisor * dt."""
    max_delay: int = 0
    """Largest feedback delay of the scenarios [periods] (the ring-buffer length - 1)."""
    chunk: int | None = None
    """Physics periods per chunk of truncated BPTT; None: the whole horizon. A multiple of divisor."""
    remat: bool = False
    """Checkpoint every control period: the backward pass keeps the state, not the step's internals."""
    noise: bool = True
    """Draw torque-sensor noise (False: zero noise whatever the scenarios say; cheaper)."""
    record: bool = True
    """Return the per-period :class:`Record`; False: the final state only."""

    def __post_init__(self):
        if self.controller is None:
            object.__setattr__(self, "controller", rollout_controller(dt=self.divisor * DT))
        for name in ("n_steps", "divisor"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"RolloutConfig: {name} must be a positive integer, got {v!r}")
        if not isinstance(self.max_delay, int) or self.max_delay < 0:
            raise ValueError(f"RolloutConfig: max_delay must be an integer >= 0, got {self.max_delay!r}")
        chunk = self.n_steps if self.chunk is None else self.chunk
        if not isinstance(chunk, int) or chunk < 1 or chunk % self.divisor or self.n_steps % chunk:
            raise ValueError(f"RolloutConfig: chunk ({chunk!r}) must be a multiple of divisor ({self.divisor}) "
                             f"that divides n_steps ({self.n_steps})")
        if abs(self.controller.dt - self.divisor * DT) > 1e-12:
            raise ValueError(f"RolloutConfig: controller dt {self.controller.dt:g} s must be divisor x "
                             f"{DT:g} s = {self.divisor * DT:g} s")

    @property
    def fault_shape(self) -> fault_model.FaultShape:
        return fault_model.FaultShape(depth=self.max_delay + 1, active=self.max_delay > 0)


class Carry(NamedTuple):
    """The loop state between physics periods."""

    qpos: Any
    """Joint positions [rad], shape (7,) (MuJoCo's, unwrapped)."""
    qvel: Any
    """Joint speeds [rad/s], shape (7,)."""
    sim: SimState
    """Servo, sensor and feedback-path state."""
    out: Any
    """sim_cycle's packed output of the last period, shape (68,): torque to apply, delivered sample, ..."""
    ctrl: ControllerState
    cmd: Any
    """Held command [rad/s or N m], shape (7,)."""
    torque_mode: Any
    """Whether the held command is a torque (bool, shape ()); False after a refused one."""


def push_torque(model: Model, push: Push, t, q):
    """J_c(q)^T F of the push at time t [s] on one scenario's arm [N m], shape (7,) (zero outside it)."""
    on = (t >= push.onset_s) & (t < push.onset_s + push.duration_s)
    W_F = jnp.where(on, push.force_n, 0.0) * push.W_u
    onehot = (jnp.arange(N_JOINTS) == push.link)[:, None]

    def W_p_C(x):
        return jnp.sum(jnp.where(onehot, kinematics.com_positions(model, x), 0.0), axis=0)

    _, pullback = jax.vjp(W_p_C, q)
    return pullback(W_F.astype(q.dtype))[0]


def sim_params(plant: Plant, scn: Scenarios) -> SimParams:
    """The SimArm parameters of one scenario (no batch axis)."""
    dtype = plant.model.dtype
    offset0 = plant.sensor_offset + (0.0 if scn.sensor_offset is None else jnp.asarray(scn.sensor_offset, dtype))
    sensor = sensor_model.SensorParams(noise_std=scn.noise_std, offset_std=scn.offset_std,
                                       offset_tau=jnp.asarray(sensor_model.OFFSET_TAU, dtype), offset0=offset0)
    faults = fault_model.fault_arrays(fault_model.FaultConfig(), dtype)
    faults = faults._replace(latency=jnp.asarray(scn.delay, jnp.int32))
    servo = plant.servo if scn.servo_lag is None else plant.servo._replace(tau_lag=jnp.asarray(scn.servo_lag, dtype))
    return SimParams(servo=servo, sensor=sensor, hand=scn.hand, faults=faults, armature=plant.armature)


def _noise(cfg: RolloutConfig, scn: Scenarios, k, dtype):
    if not cfg.noise:
        return jnp.zeros(2 * N_JOINTS, dtype)
    return sensor_model.sensor_noise(jax.random.fold_in(jax.random.key(scn.seed), k), dtype=dtype).reshape(-1)


def _prefill_noise(cfg: RolloutConfig, scn: Scenarios, j: int, dtype):
    """Sensor noise of the delay line's history cycle at t = -j dt (:func:`init_carry`)."""
    if not cfg.noise:
        return jnp.zeros(2 * N_JOINTS, dtype)
    key = jax.random.fold_in(jax.random.fold_in(jax.random.key(scn.seed), 0), j)
    return sensor_model.sensor_noise(key, dtype=dtype).reshape(-1)


def _cycle(plant: Plant, cfg: RolloutConfig, sp, state, t, first, q, qd, qacc, passive, cmd, torque_mode, noise):
    dtype = plant.model.dtype
    head = jnp.asarray([t, first, torque_mode], dtype)
    x = jnp.concatenate([head, q, qd, qacc, passive, cmd, noise, jnp.zeros(X_SIZE - 38 - noise.size, dtype)])
    return sim_cycle(plant.model, cfg.fault_shape, plant.dt, sp, state, x)


def delivered(model: Model, out) -> types.Feedback:
    """The sample ``SimArm.read()`` returns, from sim_cycle's packed output ``out`` (68,): its Kortex-unit
    sample through :func:`gen3jax.types.kortex_feedback`."""
    return types.kortex_feedback(out[O_T], out[O_Q_DEG], out[O_QD_DEG], out[O_TAU_KORTEX], out[O_FAULT],
                                 model.q_lower, model.q_upper, jnp)


def held_command(cfg: RolloutConfig, model: Model, cmd, q):
    """``(command, torque_mode)`` the arm holds after the controller's ``cmd`` at MuJoCo's positions
    ``q`` [rad]: :func:`gen3jax.types.limit_velocity` / :func:`~gen3jax.types.limit_torque`, as
    ``SimArm.command_velocity`` / ``command_torque``; a refused command is zero speed in speed mode."""
    if cfg.controller.output == "torque":
        tau, refused = types.limit_torque(cmd, model.tau_max, jnp)
        return tau, ~refused
    qd, _ = types.limit_velocity(cmd, q, model.q_lower, model.q_upper, model.qd_max, xp=jnp)
    return qd, jnp.asarray(False)


def init_carry(plant: Plant, cfg: RolloutConfig, gains, scn: Scenarios) -> Carry:
    """The state at t = 0 of one scenario: at rest at ``scn.q0``, held by the servo (as a new SimArm).

    With a feedback delay d > 0 (``scn.delay``), the delay line starts with a history at rest, as the
    SimArm's does: d plant cycles at t = -d dt, ..., -dt (the first initialises the state), then the one
    at t = 0, so the sensors' state (a decaying offset, noise) has run d periods before t = 0 and the
    first deliveries carry distinct, earlier time stamps. ``cfg.max_delay`` cycles are traced; those
    before the scenario's own -d dt leave the state as it is (``jnp.where``), so one compiled rollout
    serves every delay. Noise of the cycle at t = -j dt: key ``fold_in(fold_in(seed, 0), j)``.
    """
    dtype = plant.model.dtype
    sp = sim_params(plant, scn)
    zero = jnp.zeros(N_JOINTS, dtype)
    q0 = jnp.asarray(scn.q0, dtype)
    speed = jnp.asarray(False)
    delay = jnp.asarray(scn.delay) if cfg.max_delay else 0
    state = initial_state(sp, cfg.fault_shape, dtype)
    for j in range(cfg.max_delay, -1, -1):  # at rest, the last one at t = 0 (its output is the first sample)
        noise = _noise(cfg, scn, 0, dtype) if j == 0 else _prefill_noise(cfg, scn, j, dtype)
        first = jnp.asarray(j == delay, dtype) if cfg.max_delay else 1.0
        s_j, out = _cycle(plant, cfg, sp, state, -j * plant.dt, first, q0, zero, zero, zero, zero, speed, noise)
        run = j <= delay  # the cycle at t = 0 always runs
        state = s_j if j == 0 else jax.tree.map(lambda a, b, run=run: jnp.where(run, a, b), s_j, state)
    ctrl = init_state(plant.model, cfg.controller, gains, delivered(plant.model, out))
    return Carry(qpos=q0, qvel=zero, sim=state, out=out, ctrl=ctrl, cmd=zero, torque_mode=speed)


def euler_step(plant: Plant, q, qd, tau):
    r"""One semi-implicit Euler period of the contact-free arm on gen3jax's dynamics, as ``mjx.step`` does it:
    ``(q', qd', qacc, passive)``, each (7,) [rad, rad/s, rad/s^2, N m], from joint positions ``q``, speeds ``qd``
    and applied torque ``tau`` [N m]. With rotor inertia ``a``, viscous damping ``d`` and period ``h``:
    :math:`f = \tau - C\dot q - G - d\dot q`, the update
    :math:`\dot q' = \dot q + h\,(M + \mathrm{diag}(a + h d))^{-1} f` (the damping implicit, MuJoCo's Euler),
    :math:`q' = q + h\dot q'`; reported as ``mjx.step`` reports them: ``qacc`` =
    :math:`(M + \mathrm{diag}(a))^{-1} f` (explicit) and ``passive`` = :math:`-d\dot q`, which the torque
    sensor reads (:func:`gen3jax.sim.sensors.transmitted_torque`). Two Cholesky solves."""
    M, b = dynamics.mass_matrix_and_bias(plant.model, q, qd, form=FUSED_FORM)
    damping = jnp.asarray(plant.mjx_model.dof_damping, M.dtype)  # a calibrated twin's viscous friction, else 0
    M_a = M + jnp.diag(plant.armature)
    passive = -damping * qd
    f = jnp.asarray(tau, M.dtype) - b + passive
    qacc = jsl.cho_solve(jsl.cho_factor(M_a, lower=True), f)
    qd1 = qd + plant.dt * jsl.cho_solve(jsl.cho_factor(M_a + jnp.diag(plant.dt * damping), lower=True), f)
    return q + plant.dt * qd1, qd1, qacc, passive


def advance(plant: Plant, q, qd, tau):
    """One period of the plant's physics (:attr:`Plant.physics`): ``(q', qd', qacc, passive torque)``, each (7,),
    in the model's dtype (``mjx.step`` under float64 on returns float64 from a float32 model: cast back)."""
    dtype = plant.model.dtype
    if plant.physics == "fused":
        return euler_step(plant, q, qd, tau)
    d = mjx.step(plant.mjx_model, plant.data0.replace(qpos=q, qvel=qd, qfrc_applied=tau))
    return tuple(jnp.asarray(x, dtype) for x in (d.qpos, d.qvel, d.qacc, d.qfrc_passive))


def physics_step(plant: Plant, cfg: RolloutConfig, scn: Scenarios, carry: Carry, k, noise=None):
    """One physics period from time k dt (k: int, the period index): ``(carry, record)``. ``noise``: the sensor
    normals of period k + 1, shape (14,); None: drawn here from the scenario's key (the lanes and kernel forms of
    :mod:`gen3jax.sim.fused_rollout` pass them in)."""
    t = k * plant.dt
    tau = carry.out[O_TAU] + push_torque(plant.model, scn.push, t, carry.qpos)
    if scn.load is not None:  # an unknown tool's weight
        tau = tau + push_torque(plant.model, scn.load, t, carry.qpos)
    q, qd, qacc, passive = advance(plant, carry.qpos, carry.qvel, tau)
    noise = _noise(cfg, scn, k + 1, plant.model.dtype) if noise is None else noise
    sim, out = _cycle(plant, cfg, sim_params(plant, scn), carry.sim, t + plant.dt, 0.0, q, qd, qacc,
                      passive, carry.cmd, carry.torque_mode, noise)
    carry = carry._replace(qpos=q, qvel=qd, sim=sim, out=out)
    rec = Record(q=q, qd=qd, W_p_T=out[O_P_T], W_p_H=out[O_P_H], W_F=out[O_F], grip=out[O_GRIP],
                 cmd=carry.cmd) if cfg.record else None
    return carry, rec


def control_period(plant: Plant, cfg: RolloutConfig, gains, scn: Scenarios, carry: Carry, ks):
    """The controller on the delivered sample, then ``divisor`` physics periods (``ks``: their indices)."""
    ctrl, cmd = controller_step(plant.model, cfg.controller, gains, carry.ctrl, delivered(plant.model, carry.out))
    held, torque_mode = held_command(cfg, plant.model, cmd, carry.qpos)
    carry = carry._replace(ctrl=ctrl, cmd=held, torque_mode=torque_mode)
    if cfg.divisor == 1:  # no loop of one iteration (fewer nested loops: faster to compile)
        carry, rec = physics_step(plant, cfg, scn, carry, ks[0])
        return carry, jax.tree.map(lambda r: r[None], rec)
    return jax.lax.scan(lambda c, k: physics_step(plant, cfg, scn, c, k), carry, ks)


def _scale_gradient(tree, c):
    """``tree`` unchanged in value, its gradient multiplied by c (0: stopped) on the float leaves."""
    def one(x):
        if not jnp.issubdtype(jnp.result_type(x), jnp.inexact):
            return x
        x0 = jax.lax.stop_gradient(x)
        return x0 + jnp.asarray(c, x.dtype) * (x - x0)

    return jax.tree.map(one, tree)


def with_plant_latency(plant: Plant, cfg: RolloutConfig, scn: Scenarios):
    """``(cfg, scn)`` with the plant's feedback latency (a calibrated twin's, static) on every scenario's delay
    and on ``cfg.max_delay``; unchanged for latency 0. Every rollout of a plant starts with it."""
    if not plant.latency:
        return cfg, scn
    return (dataclasses.replace(cfg, max_delay=cfg.max_delay + plant.latency),
            scn._replace(delay=jnp.asarray(scn.delay) + plant.latency))


def rollout(plant: Plant, cfg: RolloutConfig, gains, scn: Scenarios, carry_grad=1.0):
    """One scenario (no batch axis): ``(final Carry, Record with leading axis n_steps or None)``.

    ``carry_grad`` (traced, shape ()) scales the gradient that flows back through the state at the
    start of every chunk of ``cfg.chunk`` periods: 1 is full back-propagation through time, 0
    truncated BPTT (the values are the same, and one compilation serves both).
    """
    cfg, scn = with_plant_latency(plant, cfg, scn)
    chunk = cfg.n_steps if cfg.chunk is None else cfg.chunk
    n_periods, per_chunk = cfg.n_steps // cfg.divisor, chunk // cfg.divisor
    ks = jnp.arange(cfg.n_steps, dtype=jnp.int32).reshape(n_periods, cfg.divisor)

    def body(carry, xs):
        i, ks_period = xs  # i: the control period, the same for every scenario (not batched)
        carry = _scale_gradient(carry, jnp.where(i % per_chunk == 0, carry_grad, 1.0))
        return control_period(plant, cfg, gains, scn, carry, ks_period)

    if cfg.remat:
        body = jax.checkpoint(body)
    carry, rec = jax.lax.scan(body, init_carry(plant, cfg, gains, scn), (jnp.arange(n_periods), ks))
    if rec is not None:
        rec = jax.tree.map(lambda r: r.reshape((cfg.n_steps,) + r.shape[2:]), rec)
    return carry, rec


def rollout_batch(plant: Plant, cfg: RolloutConfig, gains, scn: Scenarios, gains_batched: bool = False,
                  carry_grad=1.0):
    """:func:`rollout` vmapped over the scenarios' leading axis (and the gains' if ``gains_batched``)."""
    fn = functools.partial(rollout, carry_grad=carry_grad)
    return jax.vmap(fn, in_axes=(None, None, 0 if gains_batched else None, 0))(plant, cfg, gains, scn)


_rollout_batch_jit = jax.jit(rollout_batch, static_argnums=(1, 4))


def check_batch(cfg: RolloutConfig, scn: Scenarios) -> None:
    """ValueError unless the (concrete) scenarios fit ``cfg``: one divisor equal to cfg's, delays within it."""
    div, delay = np.asarray(scn.divisor), np.asarray(scn.delay)
    if div.size == 0:
        raise ValueError("scenarios: empty batch (n = 0)")
    if np.any(div != cfg.divisor):
        raise ValueError(f"scenarios: rate divisors {sorted(set(div.tolist()))} do not all equal the rollout's "
                         f"{cfg.divisor}; split them with scenarios.by_divisor")
    if delay.max() > cfg.max_delay:
        raise ValueError(f"scenarios: delay {int(delay.max())} exceeds the rollout's max_delay {cfg.max_delay}")


def simulate(plant: Plant, cfg: RolloutConfig, gains, scn: Scenarios, gains_batched: bool = False):
    """Jitted :func:`rollout_batch` after :func:`check_batch`: ``(final Carry, Record)`` with a batch axis."""
    check_batch(cfg, scn)
    return _rollout_batch_jit(plant, cfg, gains, scn, gains_batched)

