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

import contextlib
import io
import logging
import re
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


def calibrated(model, calibration):
    """``model`` with a calibration's inertials (:func:`gen3jax.calibration.file.calibrated_model`); None: as it is."""
    if calibration is None:
        return model
    from gen3jax.calibration.file import calibrated_model

    return calibrated_model(model, calibration)


def run_scenario(sc: Scenario, mode: str, gains_for, controllers: dict, seed: int = 0, calibration=None) -> dict:
    """Run one scenario; its row of figures (:data:`ROW_KEYS`) with the scenario's name and settings.
    ``calibration``: the arm and the controller's model are that calibration's twin.

    ``gains_for(model, dt)`` gives the gains; ``controllers`` caches compiled controllers by (mode, dt, payload).
    """
    from gen3jax.bench import feel_random
    from gen3jax.control.step import ControllerConfig
    from gen3jax.model import Payload, gen3, pose
    from gen3jax.runtime import metrics
    from gen3jax.runtime.controller import make_controller
    from gen3jax.runtime.loop import LoopConfig, run_loop

    model = calibrated(gen3(), calibration)
    arm_model = calibrated(gen3(payload=Payload(sc.payload_kg, TOOL_COM_M)), calibration) if sc.payload_kg else model
    tool = _controller_tool(sc, arm_model, model, seed)
    n_phys = round(1000.0 / sc.rate_hz)
    dt = n_phys * 1e-3
    key = (mode, dt, tool)
    if key not in controllers:
        ctrl_model = model if tool is None else calibrated(gen3(payload=tool), calibration)
        controllers[key] = make_controller(ctrl_model, ControllerConfig(mode=mode, dt=dt))
    controller = controllers[key]
    gains = gains_for(model, dt)
    arm, hand = _scenario_arm(sc, arm_model, seed, calibration)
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
           "tool_kg": None if tool is None else tool.mass,
           "margin_deg": feel_random.margin_deg(pose("home") if sc.q0 is None else np.asarray(sc.q0))}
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


def _scenario_arm(sc: Scenario, arm_model, seed: int, calibration=None):
    """``(arm, hand)``: the simulated arm of a scenario (its start pose, sensor offsets, hand; traced; a
    calibration's twin) and its hand (``"none"`` when untouched)."""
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
    if calibration is not None:
        from gen3jax.robot.sim_arm import twin_options

        kwargs = twin_options(calibration, arm_model, **kwargs)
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


# --- the randomised draws ------------------------------------------------------------------------

MASS_RE = re.compile(r"(\d+(?:\.\d+)?)\s*kg\b")
"""A mass in a stop reason or a message, e.g. ``"an undeclared tool of about 1.4 kg"``."""
LINE_RE = re.compile(r"let go|hand|touch", re.IGNORECASE)
"""A line that tells the user why the arm waits for the hand (``grip_start`` rows)."""
GUIDED_FRACTION = 0.5
"""A run guides when the tool has followed this share of the hand's pull by the pull's end."""


class _Lines(logging.Handler):
    """Collects the text of the log records of a run (gen3jax's loggers, INFO and above)."""

    def __init__(self):
        super().__init__(logging.INFO)
        self.lines: list[str] = []

    def emit(self, record):
        self.lines.append(record.getMessage())


def _result_lines(result) -> list[str]:
    """The strings a run result carries beyond its log and stop reason (messages, notes)."""
    out = []
    for name in getattr(result, "_fields", ()):
        if name in ("log", "stats", "stop_reason", "stop_cycle", "state"):
            continue
        v = getattr(result, name)
        if isinstance(v, str):
            out.append(v)
        elif isinstance(v, list | tuple):
            out += [x for x in v if isinstance(x, str)]
    meta = getattr(getattr(result, "log", None), "meta", {}) or {}
    out += [v for k, v in meta.items() if isinstance(v, str) and re.search(r"messag|note|warn|zero|refus", k)]
    return out


def named_mass_kg(texts) -> float | None:
    """The first mass [kg] named in ``texts`` (:data:`MASS_RE`), None if none."""
    for text in texts:
        m = MASS_RE.search(text or "")
        if m:
            return float(m.group(1))
    return None


def run_random(d, mode: str, gains_for, controllers: dict, seed: int = 0, calibration=None) -> dict:
    """Run one randomised draw (:class:`gen3jax.bench.feel_random.Draw`); its row: the draw's settings and
    parameters, ``stop_reason`` (a refusal raised by the runner included, ``refused``), the ``lines`` logged or
    printed during the run and those its result carries (the first 5), and its figures (:func:`random_figures`).
    The controller's model never knows the tool; ``calibration``: the arm and that model are its twin."""
    from gen3jax import kinematics
    from gen3jax.control.step import ControllerConfig
    from gen3jax.model import Payload, gen3
    from gen3jax.robot.sim_arm import SimArm
    from gen3jax.runtime import metrics
    from gen3jax.runtime.controller import make_controller
    from gen3jax.runtime.loop import LoopConfig, run_loop
    from gen3jax.sim import hand as hand_model
    from gen3jax.sim.faults import FaultConfig
    from gen3jax.sim.sensors import SensorParams
    from gen3jax.types import Gen3jaxError

    model = calibrated(gen3(), calibration)
    arm_model = calibrated(gen3(payload=Payload(d.payload_kg, d.payload_com)), calibration) if d.payload_kg else model
    dt = round(1000.0 / d.rate_hz) * 1e-3
    key = (mode, dt, None)
    if key not in controllers:
        controllers[key] = make_controller(model, ControllerConfig(mode=mode, dt=dt))
    q0 = np.asarray(d.q0, float)
    import jax

    W_p_T0 = np.asarray(jax.jit(kinematics.tool_pose)(arm_model, q0)[1])
    hand = "none"
    if d.hand is not None:
        h = d.hand
        hand = hand_model.hand_from_knots(h["times"], W_p_T0 + np.asarray(h["offsets"]), h["grips"],
                                          stiffness=h["k"], damping=h["d"], dtype=arm_model.dtype)
        if h["tremor_m"]:
            hand = hand_model.with_tremor(hand, h["tremor_m"], 0.1)
    if d.offset_rate is not None:
        sensor = SensorParams(noise_std=d.noise_std, offset_std=0.0, offset_tau=1e9,
                              offset0=np.asarray(d.offset0, float), offset_rate=np.asarray(d.offset_rate, float))
    else:
        sensor = SensorParams(noise_std=d.noise_std)
    faults = FaultConfig(**d.faults) if d.faults else FaultConfig()
    sim_seed = 1000 * seed + d.params["draw"]
    options = dict(q0=q0, hand=hand, sensor=sensor, faults=faults, seed=sim_seed, trace=True)
    if calibration is not None:
        from gen3jax.robot.sim_arm import twin_options

        options = twin_options(calibration, arm_model, **options)
    arm = SimArm(arm_model, **options)
    # two control periods more: the trace then covers the whole watch at every rate
    loop = LoopConfig(rate_hz=d.rate_hz, duration_s=d.duration_s + 2 * dt, plausibility=get_law(mode).plausibility)
    lines = _Lines()
    logger = logging.getLogger("gen3jax")
    level = logger.level
    logger.addHandler(lines)
    logger.setLevel(min(level or logging.INFO, logging.INFO))
    started = time.perf_counter()
    result, refused = None, None
    printed = io.StringIO()  # what the run prints for its user, too
    try:
        with contextlib.redirect_stdout(printed), contextlib.redirect_stderr(printed):
            result = run_loop(arm, controller=controllers[key], gains=gains_for(model, dt), config=loop)
    except Gen3jaxError as err:  # a refusal before the run (a detector that raises)
        refused = str(err)
    finally:
        logger.removeHandler(lines)
        logger.setLevel(level)
    wall = time.perf_counter() - started
    texts = lines.lines + [x for x in printed.getvalue().splitlines() if x.strip()]
    texts += [] if result is None else _result_lines(result)
    stop_reason = refused if result is None else result.stop_reason
    stop_t = 0.0 if result is None else (None if result.stop_cycle is None else (result.stop_cycle + 1) * dt)
    row = {"name": d.name, "group": "random", "kind": d.kind, "set": d.set_id, "rate_hz": d.rate_hz,
           "hand_k": None if d.hand is None else d.hand["k"], "hand_d": None if d.hand is None else d.hand["d"],
           "margin_deg": d.margin_deg, "q0": [round(float(x), 4) for x in d.q0], "params": d.params,
           "sim_seed": sim_seed, "wall_s": wall, "stop_reason": stop_reason, "refused": refused is not None,
           "stop_time_s": stop_t, "lines": texts[:5], "tool_kg": d.payload_kg or None,
           "named_kg": named_mass_kg([stop_reason, *texts]) if d.payload_kg else None}
    if result is not None:
        counts = metrics.limit_counts(result.log["q"], result.log["qd"], result.log["tau"], model.q_lower,
                                      model.q_upper, model.qd_max, model.tau_max)
        row["limit_violations"] = counts["any"]
    else:
        row["limit_violations"] = 0
    row.update(random_figures(d, arm.trace(), stop_t, texts))
    return row


def random_figures(d, tr, stop_t: float | None, texts) -> dict:
    """The figures of a draw's ground-truth trace ``tr`` (rows at :data:`TRACE_DT`): ``motion_m`` (the tool's
    largest distance from its start [m]; ``motion_before_stop_m`` up to ``stop_t`` [s]), ``drift_m`` (untouched:
    after the zeroing), the hand's peak force [N], ripple over the hold's last second (up to the last gripped row:
    the let-go's row, with no force, is not the hold's), growth over the hold,
    ``release_motion_m`` over :data:`gen3jax.bench.feel_random.WATCH_S` after the let-go (None when the run did
    not last that long), and for ``t_guide`` draws ``pull_progress`` (the share of the pull followed by its end),
    ``guided``, ``clear_line`` (a logged line before the pull that tells why: :data:`LINE_RE`) and, for a hand on
    the arm at start, ``let_go_motion_m``: the tool's motion between the let-go and the new grip [m]."""
    from gen3jax.bench.feel_random import HOLD_S, WATCH_S, ZERO_S
    from gen3jax.runtime import metrics

    pdt = TRACE_DT
    p = np.asarray(tr.W_p_T)
    out: dict = {}
    if len(p) == 0:
        return {"motion_m": 0.0, "motion_before_stop_m": 0.0}
    dist = np.linalg.norm(p - p[0], axis=-1)
    out["motion_m"] = float(dist.max())
    k_stop = len(p) if stop_t is None else min(len(p), max(1, round(stop_t / pdt)))
    out["motion_before_stop_m"] = float(dist[:k_stop].max())
    if d.hand is None:
        k0 = round(ZERO_S / pdt)
        out["drift_m"] = float(np.max(np.linalg.norm(p[k0:] - p[min(k0, len(p) - 1)], axis=-1))) if len(p) > k0 else 0.0
        return out
    band = metrics.feel_band_hz(d.rate_hz)
    force = np.asarray(tr.W_F)
    gripped = np.flatnonzero(np.asarray(tr.grip) > 0.5)
    if len(gripped):
        out["peak_force_N"] = metrics.peak_force_N(force[gripped])
    if d.t_release is not None:
        k_rel = round(d.t_release / pdt)
        if k_rel <= len(p):
            # the hold ends at the last gripped row, as the matrix's (trace_figures): the let-go's own row (the
            # force 0) is no ripple of the hold
            k_end = min(k_rel, int(gripped[-1]) + 1) if len(gripped) else k_rel
            held = force[max(0, k_end - round(RIPPLE_WINDOW_S / pdt)):k_end]
            out["ripple_N"] = metrics.force_ripple_N(held)
            out["growth"] = metrics.oscillation_growth(force[max(0, k_end - round(HOLD_S / pdt)):k_end], 1000.0, band)
        n_watch = round(WATCH_S / pdt)
        out["release_motion_m"] = (metrics.release_motion_m(tr.W_p_T, k_rel, n_watch)
                                   if k_rel + n_watch <= len(p) and stop_t is None else None)
    if d.t_guide is not None:
        u = np.asarray(d.pull_m, float)
        k_end = min(len(p) - 1, round((d.t_guide + 1.0) / pdt))
        progress = float((p[k_end] - p[0]) @ u / (u @ u))
        out["pull_progress"] = progress
        out["guided"] = bool(progress >= GUIDED_FRACTION and (stop_t is None or stop_t > d.t_guide + 1.0))
        let_go = d.params.get("let_go_s")
        if let_go is not None:  # a hand zeroed away moves the arm once it lets go, before it grips again
            k_let = min(len(p) - 1, round(let_go / pdt))
            k_back = min(len(p), round(d.t_guide / pdt))
            out["let_go_motion_m"] = float(np.linalg.norm(p[k_let:k_back] - p[k_let], axis=-1).max())
        out["clear_line"] = any(LINE_RE.search(t or "") and "stopped" not in t and "implausible" not in t
                                for t in texts)
    return out
