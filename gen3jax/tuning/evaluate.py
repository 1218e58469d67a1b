"""Scenarios on the CPU simulated arm through ``gen3jax.runtime.loop.run_loop``: the reference for MJX rollouts.

:func:`cpu_rollout` runs one scenario exactly as ``gen3jax drag`` runs the arm: ``run_loop`` (read,
watchdog checks, controller step, command, ``divisor`` physics steps per cycle) on a
:class:`gen3jax.robot.sim_arm.SimArm` built from the scenario, with its push given to the arm
(``pushes=``: MuJoCo's ``xfrc_applied`` at the pushed link's CoM, with the scenario's ``load``, an
unknown tool's weight, as a second push; the MJX rollout applies the same forces as J^T F through
``qfrc_applied``, so comparing the two also checks that). The scenario's sensor offset and servo
lag go to the SimArm's sensor and servo parameters. The plant is the
SimArm's: joint limits as constraints, implicitfast.

The record: ``run_loop``'s :class:`gen3jax.runtime.log.RunLog` holds one row per control cycle of
what the controller saw (the delivered feedback) and sent; the per-physics-period ground truth that
tuning scores (:class:`gen3jax.sim.plant.Record`, the MJX rollout's output type) is the arm's own
trace, ``SimArm(trace=True).trace()``. That trace is the one converter: no other copy is kept. They
line up as follows, for control cycle ``c`` and ``divisor`` ``D``: Record rows ``c D .. c D + D - 1``
are the physics periods that follow log row ``c``; ``Record.cmd`` there is the log's ``command[c]``
after the arm's limits; the log's ``tool_position[c]`` is ``Record.W_p_T[c D - 1]`` (``c`` >= 1).
"""

from __future__ import annotations

import functools

import jax
import numpy as np

from gen3jax import types
from gen3jax.control.step import ControllerConfig, init_state, make_step
from gen3jax.model.types import Model
from gen3jax.robot.sim_arm import SimArm, twin_options
from gen3jax.runtime.controller import Controller
from gen3jax.runtime.loop import LoopConfig, run_loop
from gen3jax.sim import faults, sensors
from gen3jax.sim import servo as servo_model
from gen3jax.sim.mjx_rollout import RolloutConfig
from gen3jax.sim.plant import DT, Record
from gen3jax.sim.scenarios import Scenarios, take

# one compilation per controller config (and model structure), shared by every call
_init = jax.jit(init_state, static_argnums=(1,))


def controller_of(model: Model, config: ControllerConfig, step=None) -> Controller:
    """The ``run_loop`` controller of ``config``; ``step``: a jitted ``make_step(model, config)`` to reuse."""
    step = make_step(model, config) if step is None else step
    return Controller(config=config, step=step, init=functools.partial(_init, model, config))


def loop_config(cfg: RolloutConfig, delay: int) -> LoopConfig:
    """The ``run_loop`` settings of an MJX rollout config: unpaced, ``cfg.divisor`` physics steps per cycle.

    ``delay`` [physics periods]: the simulated delay line starts filled with the first sample, so the
    first ``delay`` periods deliver its time stamp again; the time-stamp watchdog allows for that.
    """
    return LoopConfig(rate_hz=1.0 / (cfg.divisor * DT), duration_s=cfg.n_steps * DT, physics_per_cycle=cfg.divisor,
                      stale_cycles=3 + -(-delay // cfg.divisor))


def cpu_rollout(model: Model, cfg: RolloutConfig, gains, scn: Scenarios, i: int, step=None,
                calibration=None) -> Record:
    """Scenario ``i`` of the batch ``scn`` on ``run_loop`` and a fresh SimArm: a :class:`Record`, leading axis n_steps.

    ``step``: a jitted controller step (``make_step(model, cfg.controller)``) to reuse across calls.
    Sensor noise follows ``cfg.noise`` (the draws differ from MJX's: only noise-free runs match).
    ``calibration``: the SimArm is that calibration's twin (:func:`gen3jax.robot.sim_arm.twin_options`; ``model``
    the calibrated arm), as the MJX plant of ``make_plant(model, calibration=...)``; a scenario's own servo lag
    still replaces the fitted one, as in MJX.

    Raises:
      ValueError: the scenario's divisor is not the config's.
      SafetyError: the loop stopped the arm before the end (its reason in the message).
    """
    one = jax.tree.map(lambda x: np.asarray(x[i]), scn)
    if int(one.divisor) != cfg.divisor:
        raise ValueError(f"scenario {i}: divisor {int(one.divisor)} differs from the rollout's {cfg.divisor}")
    hand = jax.tree.map(lambda x: jax.numpy.asarray(x, model.dtype), take(scn, i).hand)
    noise = float(one.noise_std) if cfg.noise else 0.0
    offset = float(one.offset_std) if cfg.noise else 0.0
    offset0 = 0.0 if one.sensor_offset is None else np.asarray(one.sensor_offset, float)
    sensor = sensors.SensorParams(noise_std=noise, offset_std=offset, offset0=offset0)
    pushes = one.push if one.load is None else jax.tree.map(lambda a, b: np.stack([a, b]), one.push, one.load)
    servo = None if one.servo_lag is None else servo_model.servo_params(model, tau_lag=float(one.servo_lag))
    options = dict(sensor=sensor, servo=servo, faults=faults.FaultConfig(latency=int(one.delay)))
    if calibration is not None:
        options = twin_options(calibration, model, **options)
        if servo is not None:  # the scenario's lag over the fitted one, as in MJX (mjx_rollout.sim_params)
            options["servo"] = servo
    arm = SimArm(model, q0=one.q0, hand=hand, seed=int(one.seed), pushes=pushes, trace=True, **options)
    delay = int(options["faults"].latency)
    result = run_loop(arm, controller_of(model, cfg.controller, step), gains, loop_config(cfg, delay))
    if result.stop_reason is not None:
        raise types.SafetyError(f"cpu_rollout: scenario {i}: the loop stopped the arm in cycle {result.stop_cycle}: "
                                f"{result.stop_reason}")
    return arm.trace()


__all__ = ["controller_of", "cpu_rollout", "loop_config"]
