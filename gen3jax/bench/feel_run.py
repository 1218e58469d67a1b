"""One scenario of ``gen3jax bench feel`` through the runner, and its row of figures.

Each scenario (:class:`gen3jax.bench.feel_matrix.Scenario`) is one :func:`gen3jax.runtime.loop.run_loop`
run on a :class:`gen3jax.robot.sim_arm.SimArm` (not paced: simulated time), its ground truth recorded at
1 kHz (``trace=True``). Figures per scenario (:data:`ROW_KEYS`, from :mod:`gen3jax.runtime.metrics`): peak
and mean hand force while gripped, the force ripple and the band RMS of the force over the last second of
the hold (band :func:`gen3jax.runtime.metrics.feel_band_hz`, tied to the control rate) with its growth over
the hold, the tool's motion from the release instant over 5 s, the time to stop, the drift of an untouched
arm, limit violations.
"""

from __future__ import annotations

import time

import numpy as np

from gen3jax.bench.feel_matrix import HOLD_S, STILL_S, TOOL_COM_M, TWIST_LEVER_M, WATCH_S, ZERO_S, Scenario
from gen3jax.control import cartesian
from gen3jax.control.laws import get_law

RIPPLE_WINDOW_S = 1.0
"""The end of the hold over which ripple and band RMS are taken [s]."""
ROW_KEYS = ("peak_force_N", "mean_force_N", "peak_moment_Nm", "ripple_N", "band_rms_N", "growth",
            "release_motion_m", "stop_time_s", "drift_m", "limit_violations", "guard_level", "stop_reason")
TRACE_DT = 1e-3
"""Period of the ground-truth trace [s] (the 1 kHz physics)."""


def _hand(sc: Scenario, W_R_T0, W_p_T0, dtype):
    """The scenario's hand: grip after the zeroing, move, hold, let go (a pull moves the grip point, a twist
    turns the grip about the twist axis, base frame, and holds the point)."""
    from gen3jax.sim import hand as hand_model

    p0 = np.asarray(W_p_T0, float)
    times = [0.0, ZERO_S, ZERO_S + sc.move_s, ZERO_S + sc.move_s + HOLD_S]
    grips = [0, 1, 1, 0]
    if sc.kind == "twist":
        r = np.asarray(sc.direction, float) / np.linalg.norm(sc.direction) * sc.distance
        return hand_model.hand_from_knots(times, [p0] * 4, grips, stiffness=sc.hand_k, damping=sc.hand_d,
                                          dtype=dtype, rot_stiffness=sc.hand_k * TWIST_LEVER_M**2,
                                          rot_damping=sc.hand_d * TWIST_LEVER_M**2,
                                          W_r_knots=[0 * r, 0 * r, r, r], W_R_ref=np.asarray(W_R_T0, float))
    d = np.asarray(sc.direction, float) * sc.distance
    return hand_model.hand_from_knots(times, [p0, p0, p0 + d, p0 + d], grips, stiffness=sc.hand_k,
                                      damping=sc.hand_d, dtype=dtype)


def hand_moments(hand, model, W_q, W_qd, dt: float = 1e-3):
    """The hand's moment [N m] (n, 3) of every row of a trace (rows k at time (k + 1) dt: joint positions
    ``W_q`` [rad] and speeds ``W_qd`` [rad/s], (n, 7)), as the plant applied it."""
    import jax
    import jax.numpy as jnp

    from gen3jax.sim import hand as hand_model

    t = (np.arange(len(W_q)) + 1) * dt
    fn = jax.jit(jax.vmap(lambda t, q, qd: hand_model.hand_joint_wrench(hand, model, t, q, qd)[2]))
    return np.asarray(fn(jnp.asarray(t), jnp.asarray(W_q), jnp.asarray(W_qd)))


def run_scenario(sc: Scenario, mode: str, gains_for, controllers: dict, seed: int = 0) -> dict:
    """Run one scenario; its row of figures (:data:`ROW_KEYS`) with the scenario's name and settings.

    ``gains_for(model, dt)`` gives the gains; ``controllers`` caches compiled controllers by (mode, dt, payload).
    """
    from gen3jax.control.step import ControllerConfig
    from gen3jax.model import Payload, gen3
    from gen3jax.runtime import metrics
    from gen3jax.runtime.controller import make_controller
    from gen3jax.runtime.loop import LoopConfig, run_loop

    model = gen3()
    arm_model = gen3(payload=Payload(sc.payload_kg, TOOL_COM_M)) if sc.payload_kg else model
    tool = _controller_tool(sc, arm_model, model, seed)
    n_phys = round(1000.0 / sc.rate_hz)
    dt = n_phys * 1e-3
    key = (mode, dt, tool)
    if key not in controllers:
        ctrl_model = model if tool is None else gen3(payload=tool)
        controllers[key] = make_controller(ctrl_model, ControllerConfig(mode=mode, dt=dt))
    controller = controllers[key]
    gains = gains_for(model, dt)
    arm, hand = _scenario_arm(sc, arm_model, seed)
    t_rel = ZERO_S + sc.move_s + HOLD_S
    duration = STILL_S + ZERO_S if sc.kind == "still" else t_rel + WATCH_S
    started = time.perf_counter()
    # The report's P-law has no plausibility checks of its own: its estimate G + C qd - tau_th is the whole
    # gravity torque on a joint under the threshold, which the runner's check would take for a fault.
    loop = LoopConfig(rate_hz=sc.rate_hz, duration_s=duration, plausibility=get_law(mode).plausibility)
    result = run_loop(arm, controller, gains, loop)
    wall = time.perf_counter() - started
    counts = metrics.limit_counts(result.log["q"], result.log["qd"], result.log["tau"], model.q_lower,
                                  model.q_upper, model.qd_max, model.tau_max)
    row = {"name": sc.name, "group": sc.group, "kind": sc.kind, "rate_hz": sc.rate_hz, "hand_k": sc.hand_k,
           "hand_d": sc.hand_d, "direction": list(sc.direction), "wall_s": wall,
           "stop_reason": result.stop_reason, "limit_violations": counts["any"],
           "tool_kg": None if tool is None else tool.mass}
    state = result.state
    law_state = state.law_state  # the Cartesian law's carries its oscillation guard
    row["guard_level"] = (float(np.exp(law_state.guard.log_level)) if isinstance(law_state, cartesian.CartesianState)
                          else None)
    row.update(trace_figures(sc, arm.trace(), hand, arm_model))
    return row


def _controller_tool(sc: Scenario, arm_model, model, seed: int):
    """The :class:`gen3jax.model.Payload` the controller's model carries (None: none): the scenario's tool
    if ``"known"``, identified on the arm (``arm_model``, seed ``seed + 1``) if ``"identified"``."""
    from gen3jax.model import Payload

    tool = None
    if sc.payload_kg and sc.tool == "known":
        tool = Payload(sc.payload_kg, TOOL_COM_M)
    elif sc.payload_kg and sc.tool == "identified":
        from gen3jax.robot.sim_arm import SimArm
        from gen3jax.sessions.identify import identify_tool

        fit, _ = identify_tool(SimArm(arm_model, hand="none", seed=seed + 1), model)
        tool = fit.payload()
    return tool


def _scenario_arm(sc: Scenario, arm_model, seed: int):
    """``(arm, hand)``: the simulated arm of a scenario (its start pose, sensor offsets, hand; traced) and
    its hand (``"none"`` when untouched)."""
    import jax

    from gen3jax import kinematics
    from gen3jax.model import pose
    from gen3jax.robot.sim_arm import SimArm
    from gen3jax.sim.sensors import SensorParams

    kwargs = dict(q0=np.asarray(sc.q0) if sc.q0 is not None else "home", seed=seed, trace=True)
    if sc.offsets is not None:
        kwargs["sensor"] = SensorParams(offset0=np.asarray(sc.offsets), offset_std=0.0, offset_tau=1e9)
    q_start = pose("home") if sc.q0 is None else np.asarray(sc.q0)
    W_R_T0, W_p_T0 = (np.asarray(a) for a in jax.jit(kinematics.tool_pose)(arm_model, q_start))
    hand = "none" if sc.kind == "still" else _hand(sc, W_R_T0, W_p_T0, arm_model.dtype)
    return SimArm(arm_model, hand=hand, **kwargs), hand


def trace_figures(sc: Scenario, tr, hand, arm_model) -> dict:
    """The figures of a scenario's ground-truth trace ``tr`` (``SimArm.trace()``, rows at :data:`TRACE_DT`):
    ``drift_m`` [m] of an untouched arm, else the hand's forces [N] (a twist's: its moment [N m] over the
    lever), their ripple and growth, the motion after the release [m] and the time to stop [s]."""
    from gen3jax.runtime import metrics

    pdt = TRACE_DT
    band = metrics.feel_band_hz(sc.rate_hz)
    if sc.kind == "still":
        start = round(ZERO_S / pdt)
        p = np.asarray(tr.W_p_T)[start:]
        return {"drift_m": float(np.max(np.linalg.norm(p - p[0], axis=-1))), "band_rms_N": None}
    # rows k_grip..k_rel - 1 are gripped (row k is the state at (k + 1) ms); row k_rel is the release instant
    gripped_rows = np.flatnonzero(np.asarray(tr.grip) > 0.5)
    k_grip, k_rel = (int(gripped_rows[0]), int(gripped_rows[-1]) + 1) if len(gripped_rows) else (0, 0)
    k_hold = k_rel - round(RIPPLE_WINDOW_S / pdt)
    if sc.kind == "twist":
        moment = hand_moments(hand, arm_model, tr.q, tr.qd, pdt)
        force = moment / TWIST_LEVER_M  # the force at the lever that makes the moment
    else:
        moment = None
        force = np.asarray(tr.W_F)
    gripped = force[k_grip:k_rel]
    held = force[k_hold:k_rel]
    return {
        "peak_force_N": metrics.peak_force_N(gripped),
        "mean_force_N": metrics.mean_force_N(gripped[: round(sc.move_s / pdt)]),
        "peak_moment_Nm": metrics.peak_force_N(moment[k_grip:k_rel]) if moment is not None else None,
        "ripple_N": metrics.force_ripple_N(held),
        "band_rms_N": metrics.band_rms_N(held, 1000.0, band),
        "growth": metrics.oscillation_growth(force[k_rel - round(HOLD_S / pdt):k_rel], 1000.0, band),
        "release_motion_m": metrics.release_motion_m(tr.W_p_T, k_rel, round(WATCH_S / pdt)),
        "stop_time_s": metrics.time_to_stop_s(tr.W_p_T, pdt, k_rel),
    }
