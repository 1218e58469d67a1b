"""Scenarios on the CPU simulated arm (:class:`gen3jax.robot.sim_arm.SimArm`): the reference for MJX rollouts.

:func:`cpu_rollout` runs one scenario the way ``gen3jax.runtime.loop.run_loop`` runs the arm
(read, controller step, command, ``divisor`` physics steps), with the scenario's push applied as
MuJoCo's ``xfrc_applied`` at the pushed link's CoM (the MJX rollout applies the same force as
J^T F through ``qfrc_applied``, so comparing the two also checks that). The plant is the SimArm's:
joint limits as constraints, implicitfast. It returns the same :class:`Record` as an MJX rollout.
"""

from __future__ import annotations

import jax
import mujoco
import numpy as np

from gen3jax.control.admittance import init_state, make_step
from gen3jax.model.types import N_JOINTS, Model
from gen3jax.robot.sim_arm import SimArm
from gen3jax.runtime.loop import normalize_feedback
from gen3jax.sim import faults, sensors
from gen3jax.sim.mjx_rollout import Record, RolloutConfig
from gen3jax.sim.scenarios import Scenarios, take


def cpu_rollout(model: Model, cfg: RolloutConfig, gains, scn: Scenarios, i: int, step=None) -> Record:
    """Scenario ``i`` of the batch ``scn`` on a fresh SimArm: a :class:`Record` with leading axis n_steps.

    ``step``: a jitted controller step (``make_step(model, cfg.controller)``) to reuse across calls.
    Sensor noise follows ``cfg.noise`` (the draws differ from MJX's: only noise-free runs match).
    """
    one = jax.tree.map(lambda x: np.asarray(x[i]), scn)
    if int(one.divisor) != cfg.divisor:
        raise ValueError(f"scenario {i}: divisor {int(one.divisor)} differs from the rollout's {cfg.divisor}")
    hand = jax.tree.map(lambda x: jax.numpy.asarray(x, model.dtype), take(scn, i).hand)
    noise = float(one.noise_std) if cfg.noise else 0.0
    offset = float(one.offset_std) if cfg.noise else 0.0
    arm = SimArm(model, q0=one.q0, hand=hand, sensor=sensors.SensorParams(noise_std=noise, offset_std=offset),
                 faults=faults.FaultConfig(latency=int(one.delay)), seed=int(one.seed))
    step = make_step(model, cfg.controller) if step is None else step
    push = one.push
    body = mujoco.mj_name2id(arm.mj_model, mujoco.mjtObj.mjOBJ_BODY, model.link_names[int(push.link)])
    torque = cfg.controller.output == "torque"
    rec = {name: [] for name in Record._fields}
    with arm:
        state = init_state(cfg.controller, gains, model, normalize_feedback(arm.read()))
        for _ in range(cfg.n_steps // cfg.divisor):
            state, cmd = step(gains, state, normalize_feedback(arm.read()))
            (arm.command_torque if torque else arm.command_velocity)(np.asarray(cmd, float))
            held = arm._cmd.copy()
            for _ in range(cfg.divisor):
                t = arm.sim_time
                on = push.onset_s <= t < push.onset_s + push.duration_s
                arm.mj_data.xfrc_applied[:] = 0.0
                arm.mj_data.xfrc_applied[body, :3] = float(push.force_n) * push.W_u if on else 0.0
                arm.step()
                q, qd = arm.true_state()
                rec["q"].append(q)
                rec["qd"].append(qd)
                rec["W_p_T"].append(arm.tool_position())
                rec["W_p_H"].append(arm.hand_target())
                rec["W_F"].append(arm.hand_force)
                rec["grip"].append(float(arm.hand_attached))
                rec["cmd"].append(held)
    return Record(**{k: np.asarray(v) for k, v in rec.items()})


__all__ = ["N_JOINTS", "cpu_rollout"]
