"""Hand-guiding feel on the simulated arm: a scenario matrix through the runner, every target with PASS/FAIL.

Each scenario is one :func:`gen3jax.runtime.loop.run_loop` run on a :class:`gen3jax.robot.sim_arm.SimArm`
(not paced: simulated time), its ground truth recorded at 1 kHz (``trace=True``):

- **pull**: the arm at rest and untouched while the controller zeroes (0.6 s), the hand grips and
  pulls the tool 20 cm in 1 s (minimum jerk) along x, y or z, holds still 2 s, lets go, and
  the arm is watched 5 s; ``rot`` twists the tool 15 degrees about the vertical instead, holding
  the grip point (the simulated hand's rotational spring-damper, K_h r^2 and D_h r^2 on a lever
  r of 10 cm, beside its translational one: :func:`gen3jax.sim.hand.hand_from_knots`);
- the matrix: directions x, y, z, rot x hand 200 / 1000 / 3000 / 5000 N/m (damping 30 N s/m;
  5000 N/m also with 10 N s/m, the least damped grip) x 40 Hz and 1 kHz control;
- **specials** (1 kHz and 40 Hz): a fast pull (0.5 m/s), a quick jerk (4 cm in 0.15 s), starts
  8 degrees from the j4 and j6 limits (a relaxed hand pulls 10 cm toward them), the wrist near its
  singularity (j6 at 3 degrees), a 1 kg tool (CoM off the flange) identified first
  (:func:`gen3jax.sessions.identify.identify_tool`) and pulled; untouched for 10 s after zeroing:
  the identified tool, sensor offsets up to 2 N m, and (for information) the unknown tool.

Figures per scenario (:data:`ROW_KEYS`, from :mod:`gen3jax.runtime.metrics`): peak and mean hand
force while gripped, the force ripple and the band RMS of the force over the last second of the
hold (band :func:`gen3jax.runtime.metrics.feel_band_hz`, tied to the control rate) with its growth
over the hold, the tool's motion from the release instant over 5 s, the time to stop, the drift of
an untouched arm, limit violations. Targets (those of issue 11) are checked over the matrix;
``--json`` prints ``{"targets": [...], "rows": [...], "margins": ..., "bounds": ...}`` (``bounds``: the lightest
feel whose linearised loop alone keeps each hand stable, :func:`bounds`).

``--gains FILE``: a gains file of the mode. A file that records its control rates
(``meta.control_rates_hz``, as ``gen3jax tune`` writes them) is used at those rates only, and the
scenarios at the other rate run the hand-set defaults of that rate
(:func:`gen3jax.control.cartesian.default_cartesian_gains` differs per rate), which the report states
(``gains``, and the first line of the tables); a file whose rates the matrix does not run is refused in
one line (:class:`GainsRateError`); a file that records none is used at every rate (said too).

``--mode admittance`` (the joint-space law, today's default) or ``--mode paper`` (the report's
P-law, at 10 and 20 Hz) run the same matrix for comparison. ``--quick``: 8 scenarios (a few
minutes less).
"""

from __future__ import annotations

import json
import math
import time
from typing import NamedTuple

import numpy as np

from gen3jax.control.gains import GainsRateError, gains_rates_hz

HAND_STIFFNESS = (200.0, 1000.0, 3000.0, 5000.0)
"""Hand springs of the matrix [N/m]: relaxed to braced (5000: beyond the simulated hand's validated range)."""
HAND_DAMPING = 30.0
"""Hand damper of the matrix [N s/m] (the issue's figures); the least damped grip has :data:`STIFF_DAMPING`."""
STIFF_DAMPING = 10.0
DIRECTIONS = ("x", "y", "z", "rot")
ZERO_S = 0.6
"""Untouched start [s]: the controller's zeroing window (0.4 s) and a margin."""
PULL_M, PULL_S, HOLD_S, WATCH_S = 0.2, 1.0, 2.0, 5.0
TWIST_RAD = math.radians(15.0)
TWIST_LEVER_M = 0.1
"""Lever of the twisting hand [m]: its rotational spring is K_h r^2 [N m/rad] (r^2 D_h its damper)."""
STILL_S = 10.0
TOOL_COM_M = (0.01, -0.02, 0.05)
"""CoM of the scenarios' tool in the tool frame [m] (off the flange: its weight also twists the wrist)."""
RIPPLE_WINDOW_S = 1.0
"""The end of the hold over which ripple and band RMS are taken [s]."""
TARGETS = {
    "peak_force_1khz_N": 15.0,
    "peak_force_40hz_N": 30.0,
    "anisotropy": 1.5,
    "growth_max": 1.5,
    "ripple_N": 2.0,
    "release_motion_m": 1e-3,
    "drift_m": 1e-3,
    "limit_violations": 0,
}
"""Targets of issue 11's table. The peak forces are those of the default gains with the guard: hands of
200-1000 N/m stay inside the linearised loop's stability with 30 degrees of margin (:func:`bounds`), 3000 N/m
does not at either rate (40 Hz: no feel lighter than ~54 N alone), so its peak is the guard's."""
ROW_KEYS = ("peak_force_N", "mean_force_N", "peak_moment_Nm", "ripple_N", "band_rms_N", "growth",
            "release_motion_m", "stop_time_s", "drift_m", "limit_violations", "guard_level", "stop_reason")


class Scenario(NamedTuple):
    """One run of the matrix."""

    name: str
    kind: str
    """``"pull"`` (grip, move, hold, release, watch), ``"twist"`` (the same as a rotation) or ``"still"``."""
    rate_hz: float
    direction: tuple = (1.0, 0.0, 0.0)
    """Pull direction, base frame (unit), or the twist axis."""
    distance: float = PULL_M
    """Pull [m] or twist [rad]."""
    move_s: float = PULL_S
    hand_k: float = 1000.0
    hand_d: float = HAND_DAMPING
    q0: tuple | None = None
    """Start pose [rad] (None: Home)."""
    payload_kg: float = 0.0
    """A tool on the simulated arm [kg] (CoM :data:`TOOL_COM_M`)."""
    tool: str = "unknown"
    """What the controller's model knows of it: ``"unknown"`` (nothing: zeroing only), ``"identified"``
    (:func:`gen3jax.sessions.identify.identify_tool` on the arm first) or ``"known"``."""
    offsets: tuple | None = None
    """Torque-sensor offsets [N m], shape (7,) (constant)."""
    group: str = "matrix"


# --- the matrix ----------------------------------------------------------------------------------


def _unit(axis: str) -> tuple:
    return {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0), "rot": (0.0, 0.0, 1.0)}[axis]


def near_limit_pose(joint: int, margin_rad: float) -> tuple:
    """Home with joint ``joint`` (0-based: 3 or 5) ``margin_rad`` inside the limit nearer to it [rad]."""
    from gen3jax.model import gen3, pose

    model = gen3()
    q = pose("home").copy()
    lo, hi = float(model.q_lower[joint]), float(model.q_upper[joint])
    q[joint] = lo + margin_rad if q[joint] - lo < hi - q[joint] else hi - margin_rad
    return tuple(q)


def into_limit_direction(q0, joint: int) -> tuple:
    """The base axis (+-x, +-y, +-z) whose tool motion drives ``joint`` fastest into its nearer limit."""
    import jax
    import jax.numpy as jnp

    from gen3jax import kinematics
    from gen3jax.model import gen3

    model = gen3()
    q = jnp.asarray(q0)
    J = np.asarray(jax.jit(kinematics.tool_jacobian)(model, q))[:3]
    lo, hi = float(model.q_lower[joint]), float(model.q_upper[joint])
    sign = -1.0 if q0[joint] - lo < hi - q0[joint] else 1.0
    qd = np.linalg.pinv(J) @ np.eye(3)  # column k: joint speeds for a unit tool speed along axis k
    k = int(np.argmax(np.abs(qd[joint])))
    u = np.eye(3)[k] * np.sign(qd[joint, k]) * sign
    return tuple(u)


def scenarios(quick: bool = False, rates=(1000.0, 40.0)) -> list[Scenario]:
    """The scenario matrix (module docstring); ``quick``: a subset of 8."""
    out = []
    for rate in rates:
        tag = f"{rate:g}Hz"
        for k in HAND_STIFFNESS:
            for axis in DIRECTIONS:
                kind = "twist" if axis == "rot" else "pull"
                dist = TWIST_RAD if axis == "rot" else PULL_M
                out.append(Scenario(f"{axis}_{k:g}_{tag}", kind, rate, _unit(axis), dist, hand_k=k))
        out.append(Scenario(f"y_5000_d10_{tag}", "pull", rate, _unit("y"), hand_k=5000.0, hand_d=STIFF_DAMPING))
        out.append(Scenario(f"fast_x_{tag}", "pull", rate, _unit("x"), move_s=0.75, group="special"))
        out.append(Scenario(f"jerk_y_{tag}", "pull", rate, _unit("y"), distance=0.04, move_s=0.15, group="special"))
        for joint in (3, 5):  # a relaxed hand pulls 10 cm toward the limit: the arm brakes at it
            q0 = near_limit_pose(joint, math.radians(8.0))
            out.append(Scenario(f"near_j{joint + 1}_limit_{tag}", "pull", rate, into_limit_direction(q0, joint),
                                distance=0.1, hand_k=200.0, q0=q0, group="special"))
        wrist = list(near_limit_pose(5, 0.0))
        wrist[5] = math.radians(3.0)
        out.append(Scenario(f"wrist_singular_{tag}", "pull", rate, _unit("y"), q0=tuple(wrist), group="special"))
        out.append(Scenario(f"identified_tool_pull_{tag}", "pull", rate, _unit("z"), payload_kg=1.0,
                            tool="identified", group="special"))
    out.append(Scenario("unknown_tool_still_1000Hz", "still", 1000.0, payload_kg=1.0, group="info"))
    out.append(Scenario("identified_tool_still_1000Hz", "still", 1000.0, payload_kg=1.0, tool="identified",
                        group="still"))
    offsets = (0.0, 2.0, 0.0, -1.5, 0.3, 0.3, -0.2)
    out.append(Scenario("offsets_still_1000Hz", "still", 1000.0, offsets=offsets, group="still"))
    out.append(Scenario("offsets_still_40Hz", "still", 40.0, offsets=offsets, group="still"))
    if quick:
        keep = {"x_1000_1000Hz", "y_1000_1000Hz", "z_1000_1000Hz", "y_5000_d10_1000Hz", "y_3000_40Hz",
                "near_j4_limit_1000Hz", "identified_tool_still_1000Hz", "offsets_still_1000Hz"}
        out = [s for s in out if s.name in keep]
    return out


# --- one run -------------------------------------------------------------------------------------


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
    import jax

    from gen3jax import kinematics
    from gen3jax.control.admittance import ControllerConfig
    from gen3jax.model import Payload, gen3, pose
    from gen3jax.robot.sim_arm import SimArm
    from gen3jax.runtime import metrics
    from gen3jax.runtime.controller import make_controller
    from gen3jax.runtime.loop import LoopConfig, run_loop
    from gen3jax.sim.sensors import SensorParams

    model = gen3()
    arm_model = gen3(payload=Payload(sc.payload_kg, TOOL_COM_M)) if sc.payload_kg else model
    tool = None
    if sc.payload_kg and sc.tool == "known":
        tool = Payload(sc.payload_kg, TOOL_COM_M)
    elif sc.payload_kg and sc.tool == "identified":
        from gen3jax.sessions.identify import identify_tool

        fit, _ = identify_tool(SimArm(arm_model, hand="none", seed=seed + 1), model)
        tool = fit.payload()
    n_phys = round(1000.0 / sc.rate_hz)
    dt = n_phys * 1e-3
    key = (mode, dt, tool)
    if key not in controllers:
        ctrl_model = model if tool is None else gen3(payload=tool)
        controllers[key] = make_controller(ctrl_model, ControllerConfig(mode=mode, dt=dt))
    controller = controllers[key]
    gains = gains_for(model, dt)
    kwargs = dict(q0=np.asarray(sc.q0) if sc.q0 is not None else "home", seed=seed, trace=True)
    if sc.offsets is not None:
        kwargs["sensor"] = SensorParams(offset0=np.asarray(sc.offsets), offset_std=0.0, offset_tau=1e9)
    t_rel = ZERO_S + sc.move_s + HOLD_S
    q_start = pose("home") if sc.q0 is None else np.asarray(sc.q0)
    W_R_T0, W_p_T0 = (np.asarray(a) for a in jax.jit(kinematics.tool_pose)(arm_model, q_start))
    hand = "none" if sc.kind == "still" else _hand(sc, W_R_T0, W_p_T0, arm_model.dtype)
    arm = SimArm(arm_model, hand=hand, **kwargs)
    duration = STILL_S + ZERO_S if sc.kind == "still" else t_rel + WATCH_S
    started = time.perf_counter()
    # The report's P-law has no plausibility checks of its own: its estimate G + C qd - tau_th is the whole
    # gravity torque on a joint under the threshold, which the runner's check would take for a fault.
    loop = LoopConfig(rate_hz=sc.rate_hz, duration_s=duration, plausibility=mode != "paper")
    result = run_loop(arm, controller, gains, loop)
    wall = time.perf_counter() - started
    tr = arm.trace()
    pdt = 1e-3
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
    counts = metrics.limit_counts(result.log["q"], result.log["qd"], result.log["tau"], model.q_lower,
                                  model.q_upper, model.qd_max, model.tau_max)
    row = {"name": sc.name, "group": sc.group, "kind": sc.kind, "rate_hz": sc.rate_hz, "hand_k": sc.hand_k,
           "hand_d": sc.hand_d, "direction": list(sc.direction), "wall_s": wall,
           "stop_reason": result.stop_reason, "limit_violations": counts["any"],
           "tool_kg": None if tool is None else tool.mass}
    state = result.state
    cart = getattr(state, "cart", None)
    row["guard_level"] = float(np.exp(cart.guard.log_level)) if cart is not None else None
    band = metrics.feel_band_hz(sc.rate_hz)
    if sc.kind == "still":
        start = round(ZERO_S / pdt)
        p = np.asarray(tr.W_p_T)[start:]
        row["drift_m"] = float(np.max(np.linalg.norm(p - p[0], axis=-1)))
        row["band_rms_N"] = None
        return row
    gripped = force[k_grip:k_rel]
    row["peak_force_N"] = metrics.peak_force_N(gripped)
    row["mean_force_N"] = metrics.mean_force_N(gripped[: round(sc.move_s / pdt)])
    row["peak_moment_Nm"] = metrics.peak_force_N(moment[k_grip:k_rel]) if moment is not None else None
    held = force[k_hold:k_rel]
    row["ripple_N"] = metrics.force_ripple_N(held)
    row["band_rms_N"] = metrics.band_rms_N(held, 1000.0, band)
    row["growth"] = metrics.oscillation_growth(force[k_rel - round(HOLD_S / pdt):k_rel], 1000.0, band)
    row["release_motion_m"] = metrics.release_motion_m(tr.W_p_T, k_rel, round(WATCH_S / pdt))
    row["stop_time_s"] = metrics.time_to_stop_s(tr.W_p_T, pdt, k_rel)
    return row


# --- targets -------------------------------------------------------------------------------------


def _values(rows, key, **where):
    out = []
    for r in rows:
        if all((r.get(k) in v) if isinstance(v, tuple | list | set) else r.get(k) == v for k, v in where.items()):
            v = r.get(key)
            if v is not None and (not isinstance(v, float) or math.isfinite(v)):
                out.append(v)
    return out


def targets(rows, rates=(1000.0, 40.0)) -> list[dict]:
    """Every target of the issue's table over ``rows`` (``passed`` None where nothing was measured); ``rates``
    [Hz]: the fast and the slow rate of the matrix (the peak-force targets are theirs)."""
    from gen3jax.runtime import metrics

    def check(name, values, target, reduce=max, op="<="):
        if not values:
            return {"name": name, "value": None, "target": target, "passed": None, "op": op}
        v = float(reduce(values))
        return {"name": name, "value": v, "target": target, "passed": bool(v <= target), "op": op}

    xyz = ("x", "y", "z")
    peak = {}
    for rate in rates:
        peak[rate] = [r["peak_force_N"] for r in rows if r["group"] == "matrix" and r["rate_hz"] == rate
                      and r["kind"] == "pull" and r["hand_k"] <= 3000 and r["name"].split("_")[0] in xyz
                      and r.get("peak_force_N") is not None]
    aniso = []
    for rate in rates:
        for k in (k for k in HAND_STIFFNESS if k <= 3000):  # the hands of the peak-force target
            p = [r.get("peak_force_N") for r in rows if r["group"] == "matrix" and r["rate_hz"] == rate
                 and r["hand_k"] == k and r["hand_d"] == HAND_DAMPING and r["name"].split("_")[0] in xyz]
            if len(p) == 3:
                aniso.append(metrics.anisotropy(p))
    pulls = [r for r in rows if r["kind"] != "still"]
    matrix = [r for r in pulls if r["group"] == "matrix"]
    out = [
        check(f"peak force, 20 cm in 1 s, x/y/z, 200-3000 N/m, {rates[0]:g} Hz [N]", peak[rates[0]],
              TARGETS["peak_force_1khz_N"]),
        check(f"peak force, the same at {rates[1]:g} Hz [N]", peak[rates[1]], TARGETS["peak_force_40hz_N"]),
        check("anisotropy, max/min peak force over x, y, z, 200-3000 N/m [1]", [a for a in aniso if math.isfinite(a)],
              TARGETS["anisotropy"]),
        check("oscillation growth over the hold, hand up to 5000 N/m [1]", _values(matrix, "growth"),
              TARGETS["growth_max"]),
        check("force ripple while held still, hand up to 5000 N/m [N]", _values(matrix, "ripple_N"),
              TARGETS["ripple_N"]),
        check("tool motion after let-go, 5 s [m]", _values(pulls, "release_motion_m"),
              TARGETS["release_motion_m"]),
        check("untouched drift, 10 s, identified 1 kg tool / 2 N m offsets, zeroed [m]",
              _values(rows, "drift_m", group="still"), TARGETS["drift_m"]),
        check("limit violations (position, speed, torque), every scenario", _values(rows, "limit_violations"),
              TARGETS["limit_violations"], reduce=sum),
        check("runs stopped early", [int(r["stop_reason"] is not None) for r in rows], 0, reduce=sum),
    ]
    return out


# --- the linearised loop -------------------------------------------------------------------------


def phase_margin_deg(mass, damping, rate_hz, hand_k, hand_d, cutoff_hz, observer_gain, servo_lag_s,
                     delay_periods: int = 0) -> float:
    r"""Phase margin [deg] of one translation axis of the Cartesian loop with a hand gripping it.

    .. math::

       L(s) = \frac{K_h + D_h s}{s (M s + D)}\, \frac{K_O}{s + K_O}\, \frac{\omega_c}{s + \omega_c}\,
              \frac{e^{-s T_d}}{T_s s + 1}, \qquad T_d = (n/2 + 1 + \text{delay})\,\Delta t_{phys}

    (:math:`n` physics periods per control period: half a period of hold, one of transport). The
    margin at the highest gain crossover; -180 where the loop gain stays above 1 at 10^4 rad/s.
    """
    return float(_phase_margins(np.atleast_1d(mass), damping, rate_hz, hand_k, hand_d, cutoff_hz, observer_gain,
                                servo_lag_s, delay_periods)[0])


def _phase_margins(masses, damping, rate_hz, hand_k, hand_d, cutoff_hz, observer_gain, servo_lag_s,
                   delay_periods: int = 0, n_freq: int = 20000):
    """:func:`phase_margin_deg` of several masses (m,) at once [deg], shape (m,)."""
    w = np.logspace(-1, 4, n_freq)
    s = 1j * w
    n = round(1000.0 / rate_hz)
    T_d = (0.5 * n + 1 + delay_periods) * 1e-3
    wc = 2 * np.pi * cutoff_hz
    rest = ((hand_k + hand_d * s) / s * observer_gain / (s + observer_gain) * wc / (s + wc)
            * np.exp(-s * T_d) / (servo_lag_s * s + 1))
    L = rest[None, :] / (np.asarray(masses, float)[:, None] * s[None, :] + damping)
    mag = np.abs(L)
    phase = np.degrees(np.unwrap(np.angle(L), axis=1))  # from -90 degrees at low frequency, falling
    out = np.full(len(masses), 180.0)
    for i in range(len(masses)):
        cross = np.flatnonzero((mag[i, :-1] >= 1) & (mag[i, 1:] < 1))
        if mag[i, -1] >= 1:
            out[i] = -180.0
        elif len(cross):
            out[i] = 180.0 + phase[i, cross[-1]]
    return out


def margins(gains_for) -> dict:
    """Phase margins [deg] of the default design at both rates over the hand stiffnesses (damping 10 and 30)."""
    from gen3jax.model import gen3
    from gen3jax.sim import servo

    model = gen3()
    out = {}
    for rate in (1000.0, 40.0):
        g = gains_for(model, round(1000.0 / rate) * 1e-3)
        cutoff, k_o = float(np.asarray(g.cutoff_hz)), float(np.asarray(g.observer_gain)[0])
        m, d = float(np.asarray(g.mass)[0]), float(np.asarray(g.damping)[0])
        out[f"{rate:g}Hz"] = {
            f"{k:g}_d{hd:g}": phase_margin_deg(m, d, rate, k, hd, cutoff, k_o, servo.TAU_LAG)
            for k in HAND_STIFFNESS for hd in (STIFF_DAMPING, HAND_DAMPING)
        }
    return out


def lightest_stable(rate_hz: float, hand_k: float, hand_d: float, cutoff_hz: float, observer_gain: float,
                    margin_deg: float = 30.0) -> tuple[float, float]:
    """(D [N s/m], M [kg]) of the lightest feel with a phase margin >= ``margin_deg``: the smallest damping
    for which some mass on a grid (0.05-20 kg) keeps it, with that mass."""
    from gen3jax.sim import servo

    masses = np.geomspace(0.05, 20.0, 40)
    for d in np.geomspace(5.0, 2000.0, 120):
        pm = _phase_margins(masses, d, rate_hz, hand_k, hand_d, cutoff_hz, observer_gain, servo.TAU_LAG,
                            n_freq=4000)
        ok = np.flatnonzero(pm >= margin_deg)
        if len(ok):
            return float(d), float(masses[ok[0]])
    return math.nan, math.nan


PULL_SPEED_M_S = 1.875 * PULL_M / PULL_S
PULL_ACCEL_M_S2 = 5.7735 * PULL_M / PULL_S**2
"""Peak speed [m/s] and acceleration [m/s^2] of the matrix's minimum-jerk pull (15/8 and 10/sqrt(3) of d/T, d/T^2)."""


def bounds(gains_for, margin_deg: float = 30.0) -> dict:
    """The lightest linearly stable feel of each rate and hand (damping 30 N s/m), with the filter and observer of
    the gains: ``{rate: {hand N/m: {"damping", "mass", "peak_N"}}}``, ``peak_N`` = D v + M a + the dead zone's
    inner edge of the matrix's pull (:data:`PULL_SPEED_M_S`, :data:`PULL_ACCEL_M_S2`): the least peak force a
    feel can have whose loop alone (no guard) keeps that hand stable with ``margin_deg`` of phase margin."""
    from gen3jax.model import gen3

    model = gen3()
    out = {}
    for rate in (1000.0, 40.0):
        g = gains_for(model, round(1000.0 / rate) * 1e-3)
        cutoff, k_o = float(np.asarray(g.cutoff_hz)), float(np.asarray(g.observer_gain)[0])
        edge = float(np.asarray(g.deadband)[0] - np.asarray(g.deadband_width)[0])
        rows = {}
        for k in HAND_STIFFNESS:
            d, m = lightest_stable(rate, k, HAND_DAMPING, cutoff, k_o, margin_deg)
            rows[f"{k:g}"] = {"damping": d, "mass": m, "peak_N": d * PULL_SPEED_M_S + m * PULL_ACCEL_M_S2 + edge}
        out[f"{rate:g}Hz"] = rows
    return out


# --- the command ---------------------------------------------------------------------------------


def _default_for(mode: str):
    from gen3jax.control.cartesian import default_cartesian_gains
    from gen3jax.control.gains import default_gains, default_paper_gains

    if mode == "cartesian":
        return default_cartesian_gains
    if mode == "paper":
        return lambda model, dt: default_paper_gains(model)
    return lambda model, dt: default_gains(model)


def _same_rate(a: float, b: float) -> bool:
    return abs(a - b) <= 1e-6 * max(a, b)


def gains_plan(mode: str, path, rates) -> tuple:
    """``(gains_for, info)``: ``gains_for(model, dt)`` gives the gains of a control period ``dt`` [s]; ``info``
    says which rates run the file (``{"file", "rates_hz" (recorded; None), "file_at_hz", "defaults_at_hz",
    "note"}``; None without a file). Module docstring for the rule.

    Raises:
      GainsRateError: the file records rates and none is one of ``rates`` [Hz].
    """
    from gen3jax.control.gains import load_gains

    defaults = _default_for(mode)
    if path is None:
        return defaults, None
    gains, meta = load_gains(path)
    recorded = gains_rates_hz(meta, path)
    if recorded is None:
        use = tuple(rates)
    else:
        use = tuple(r for r in rates if any(_same_rate(r, f) for f in recorded))
        if not use:
            raise GainsRateError(f"gains file {path} was tuned at {', '.join(f'{r:g}' for r in recorded)} Hz; "
                                 f"bench feel (mode {mode}) runs {', '.join(f'{r:g}' for r in rates)} Hz: none matches")
    rest = tuple(r for r in rates if r not in use)
    if recorded is None:
        note = f"gains {path}: no control rate recorded; used at every rate ({', '.join(f'{r:g}' for r in use)} Hz)"
    else:
        note = (f"gains {path}: tuned at {', '.join(f'{r:g}' for r in recorded)} Hz; used at "
                f"{', '.join(f'{r:g}' for r in use)} Hz" + (f"; the {', '.join(f'{r:g}' for r in rest)} Hz "
                                                           "scenarios run the hand-set defaults" if rest else ""))

    def gains_for(model, dt):
        return gains if any(_same_rate(1.0 / dt, r) for r in use) else defaults(model, dt)

    info = {"file": str(path), "rates_hz": None if recorded is None else list(recorded), "file_at_hz": list(use),
            "defaults_at_hz": list(rest), "note": note}
    return gains_for, info


def collect(mode: str = "cartesian", quick: bool = False, gains_path=None, seed: int = 0, progress=None) -> dict:
    """Run the matrix; ``{"mode", "targets", "rows", "margins", "wall_s"}`` (and ``"gains"``,
    :func:`gains_plan`'s info, with a gains file; refused before any run: :class:`GainsRateError`)."""
    rates = (20.0, 10.0) if mode == "paper" else (1000.0, 40.0)
    gains_for, gains_info = gains_plan(mode, gains_path, rates)
    controllers: dict = {}
    rows = []
    started = time.perf_counter()
    for sc in scenarios(quick, rates):
        if mode == "paper" and sc.kind == "still":
            continue
        row = run_scenario(sc, mode, gains_for, controllers, seed)
        rows.append(row)
        if progress is not None:
            progress(row)
    report = {"mode": mode, "targets": targets(rows, rates), "rows": rows, "wall_s": time.perf_counter() - started}
    if gains_info is not None:
        report["gains"] = gains_info
    if mode == "cartesian" and gains_path is None:
        report["margins"] = margins(gains_for)
        report["bounds"] = bounds(gains_for)
    return report


def _fmt(v, spec=".3g"):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return format(v, spec)


def format_report(report) -> str:
    """The tables: one row per scenario, then the targets with PASS/FAIL."""
    from gen3jax.bench.timing import target_table

    out = [f"gen3jax bench feel (mode {report['mode']}), {len(report['rows'])} scenarios, "
           f"{report['wall_s']:.0f} s"] + ([report["gains"]["note"]] if report.get("gains") else []) + [""]
    head = f"  {'scenario':<26} {'peak N':>7} {'mean N':>7} {'ripple':>7} {'band':>6} {'growth':>6} " \
           f"{'release mm':>10} {'stop s':>6} {'drift mm':>8} {'viol':>4} {'guard':>5}"
    out.append(head)
    for r in report["rows"]:
        out.append(
            f"  {r['name']:<26} {_fmt(r.get('peak_force_N')):>7} {_fmt(r.get('mean_force_N')):>7} "
            f"{_fmt(r.get('ripple_N')):>7} {_fmt(r.get('band_rms_N')):>6} {_fmt(r.get('growth')):>6} "
            f"{_fmt(None if r.get('release_motion_m') is None else 1e3 * r['release_motion_m']):>10} "
            f"{_fmt(r.get('stop_time_s')):>6} "
            f"{_fmt(None if r.get('drift_m') is None else 1e3 * r['drift_m']):>8} {r['limit_violations']:>4} "
            f"{_fmt(r.get('guard_level')):>5}" + (f"  stopped: {r['stop_reason']}" if r["stop_reason"] else ""))
    if "margins" in report:
        out += ["", "  phase margin of the linearised loop [deg] (hand N/m _ damping N s/m):"]
        for rate, m in report["margins"].items():
            out.append(f"    {rate:>7}: " + ", ".join(f"{k} {v:.0f}" for k, v in m.items()))
    if "bounds" in report:
        out += ["", "  lightest feel whose loop alone keeps the hand stable (30 deg margin, hand damping 30 N s/m):"]
        for rate, b in report["bounds"].items():
            out.append(f"    {rate:>7}: " + ", ".join(f"{k} N/m: D {v['damping']:.0f} N s/m, peak ~{v['peak_N']:.0f} N"
                                                   for k, v in b.items()))
    out += ["", *[row.replace(" pass", " PASS") for row in target_table(report["targets"], 62)]]
    return "\n".join(out)


def add_arguments(parser) -> None:
    """The options of ``gen3jax bench feel``."""
    parser.add_argument("--mode", choices=("cartesian", "admittance", "paper"), default="cartesian",
                        help="controller: Cartesian admittance (default), the joint-space law, or the report's "
                             "P-law (at 10 and 20 Hz)")
    parser.add_argument("--gains", metavar="FILE", help="gains file of the chosen mode (default: the hand-set gains)")
    parser.add_argument("--quick", action="store_true", help="8 scenarios instead of the whole matrix")
    parser.add_argument("--seed", type=int, default=0, help="sensor-noise seed of the simulated arm")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of the tables")
    parser.add_argument("--strict", action="store_true", help="exit 1 when a target is missed")


def run(args) -> int:
    """Run ``gen3jax bench feel``; 0 unless ``--strict`` and a target is missed."""
    import sys

    import gen3jax
    from gen3jax.files import json_safe
    from gen3jax.runtime.cache import enable_compilation_cache

    enable_compilation_cache()
    gen3jax.enable_float64()

    def progress(row):
        if not args.json:
            print(f"  ran {row['name']} ({row['wall_s']:.0f} s)", file=sys.stderr)

    report = collect(args.mode, args.quick, args.gains, args.seed, progress)
    print(json.dumps(json_safe(report), allow_nan=False) if args.json else format_report(report))
    missed = any(t["passed"] is False for t in report["targets"])
    return 1 if (args.strict and missed) else 0
