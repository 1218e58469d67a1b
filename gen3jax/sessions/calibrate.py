r"""Calibrate the twin on an arm: an excitation, speed steps, the fits, the held-out report.

One run of :func:`gen3jax.runtime.loop.run_loop` (its watchdog, checks of every sample, signals and stop)
follows one table of references at the control rate, segment after segment:

1. ``move``: a minimum-jerk path from where the arm stands to the excitation's centre, slow
   (:data:`MOVE_SPEED` at most), then a still dwell;
2. ``fit``: the excitation (:func:`gen3jax.calibration.excitation.excitation_trajectory`: starts and ends at
   rest at the centre), then a dwell;
3. ``heldout``: the same excitation played backwards in time (the same poses at opposite speeds: friction,
   Coriolis and the servo's effort change sign), which the fit never sees, then a dwell;
4. ``servo``: speed steps on every joint (:func:`gen3jax.calibration.servo.servo_steps`), commanded as they
   are, without position feedback; the first half of the steps is fitted, the second half held out;
5. ``load``: a slow move to the hold's pose (:data:`LOAD_OFFSET` from the centre), then a still hold of
   :data:`LOAD_S` (zero speed commanded, no position feedback) during which a
   load the servo does not feed forward comes and goes: on a real arm a person pushes the tool and lets go
   (twice), on the simulated arm :func:`simulated_load`'s pushes; the torque sensors measure it, the
   encoders the servo's give under it.

The controller (:func:`table_controller`) commands ``qd_ref + KP (q_ref - q)`` (``KP`` 0 in the servo
segment), clipped to :data:`SPEED_FRACTION` of the speed limits, zero on a non-finite sample; the robot clips
again and refuses motion outward at a limit. A stop of any kind (Ctrl-C, a bad sample, the watchdog) stops
the arm at once and :func:`calibrate` raises :class:`CalibrationStopped`: nothing is fitted or written.

The fits: :func:`gen3jax.calibration.fit.fit_dynamics` on the ``fit`` rows, :func:`fit_servo` on the first
half of the steps, :func:`gen3jax.calibration.servo.fit_stiffness` (the servo's gains K_v, K_i per joint,
with their standard errors) on the ``load`` rows, the torque less gravity through the calibrated model. The
report compares, on the held-out rows, the measured torque with the calibrated prediction
(:func:`gen3jax.calibration.fit.predict_torque`) and with the URDF model's inverse dynamics (the same
accelerations, :func:`gen3jax.calibration.fit.estimate_acceleration`), RMS per joint [N m]; the measured
speeds of the held-out steps with the fitted servo's prediction
(:func:`gen3jax.calibration.servo.predict_speed`), RMS relative to the step size; and the joints' motion at
each let-go of the load hold with the fitted servo's spring-back
(:func:`gen3jax.calibration.servo.release_motion`).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from gen3jax.types import N_JOINTS, Gen3jaxError

MOVE_SPEED = 0.35
"""Largest joint speed of the move to the excitation's start [rad/s]."""
DWELL_S = 0.5
"""Still time after each segment [s]."""
KP = 4.0
"""Proportional correction toward the reference [1/s]."""
SPEED_FRACTION = 0.6
"""Commands are clipped to this fraction of the speed limits (the excitation runs under 0.4)."""
SERVO_AMPLITUDE = 0.06
"""Speed steps [rad/s]: under the servo's rate limit times its lag (5 rad/s^2 x 25 ms = 0.125 rad/s)."""
LOAD_S = 7.0
"""The still hold under a coming and going load [s]: 1 s still, two loads of 1.5 s each, 1.5 s apart."""
LOAD_OFFSET = (0.0, 0.3, 0.0, 0.8, 0.0, 0.8, 0.0)
"""The load hold's pose from the excitation's centre [rad]: elbow and wrist bent, so that a push at the tool loads
every joint but the 7th (at the straight centre joints 1, 3 and 5 line up through the bracelet)."""
LOAD_MARGIN = 0.15
"""The hold's pose stays this far inside the position limits [rad]."""
LOAD_WINDOWS = ((1.0, 1.5), (4.0, 1.5))
"""(start [s] into the hold, duration [s]) of each load (:func:`simulated_load`; what a person is asked to do)."""
LOAD_PROMPT = ("push the tool firmly (10-30 N, any direction) and let go, twice, 1-2 s each: that measures the "
               "servo's stiffness (without it the twin keeps the plant's servo gains)")
"""What a person at a real arm is asked to do during the load hold."""
SIM_LOAD_N = 25.0
"""The simulated arm's pushes on the bracelet [N] (a firm hand's; 2-17 N m on joints 1-6)."""
SIM_LOAD_CANDIDATES = 400
"""Seeded random directions among which :func:`simulated_load` picks its pushes' pair."""
SEGMENTS = ("move", "fit", "heldout", "servo", "load")
PROGRESS_EVERY_S = 0.5
"""Run time between calls of ``progress`` [s]."""


class CalibrationStopped(Gen3jaxError):
    """The calibration run stopped before its end (its reason); the arm was stopped, nothing was fitted."""


class Plan(NamedTuple):
    """The references of one run at the control rate (N rows)."""

    q_ref: np.ndarray
    """Joint positions [rad], (N, 7)."""
    qd_ref: np.ndarray
    """Joint speeds [rad/s], (N, 7)."""
    kp: np.ndarray
    """Position correction [1/s], (N,)."""
    segment: np.ndarray
    """Index into :data:`SEGMENTS` of each row, (N,) (-1: a dwell)."""
    servo_split: int
    """Row of the servo segment's half (the steps before are fitted, after held out)."""
    load_start: int = -1
    """First row of the load hold (-1: none)."""


def _minimum_jerk(q_a, q_b, rate_hz):
    """(q, qd) of a minimum-jerk path from ``q_a`` to ``q_b`` [rad] under :data:`MOVE_SPEED` (>= 1 s)."""
    d = np.asarray(q_b, float) - np.asarray(q_a, float)
    T = max(1.0, 1.875 * float(np.abs(d).max()) / MOVE_SPEED)
    u = np.arange(int(np.ceil(T * rate_hz)) + 1) / rate_hz / T
    u = np.clip(u, 0.0, 1.0)[:, None]
    s = u**3 * (10 - 15 * u + 6 * u * u)
    ds = 30 * u * u * (1 - u) ** 2 / T
    return q_a + s * d, ds * d


def plan(model, exc, q_start, rate_hz: float, *, servo_amplitude=SERVO_AMPLITUDE, servo_hold_s: float = 0.3,
         servo_steps_n: int = 16, seed: int = 0) -> Plan:
    """The references of :func:`calibrate` (module docstring) from ``q_start`` [rad] (7,) at ``rate_hz``."""
    from gen3jax.calibration.excitation import excitation_trajectory
    from gen3jax.calibration.servo import servo_steps

    dt = 1.0 / rate_hz
    center = np.asarray(exc.q_center, float)
    start = np.asarray(q_start, float)
    continuous = ~np.isfinite(np.asarray(model.q_upper, float))
    d = center - start
    center = np.where(continuous, start + np.angle(np.exp(1j * d)), center)  # the short way round
    parts = []

    def add(q, qd, kp, seg):
        parts.append((np.asarray(q, float), np.asarray(qd, float), np.full(len(q), kp), np.full(len(q), seg)))

    def dwell(q):
        n = int(round(DWELL_S * rate_hz))
        add(np.repeat(q[None], n, 0), np.zeros((n, N_JOINTS)), KP, -1)

    q, qd = _minimum_jerk(start, center, rate_hz)
    add(q, qd, KP, 0)
    dwell(center)
    t = np.arange(int(np.ceil(float(exc.duration_s) * rate_hz)) + 1) * dt
    q, qd, _ = (np.asarray(x, float) for x in excitation_trajectory(exc, t))
    q = q - np.asarray(exc.q_center, float) + center
    add(q, qd, KP, 1)
    dwell(center)
    add(q[::-1], -qd[::-1], KP, 2)
    dwell(center)
    cmd = servo_steps(rate_hz, amplitude_rad_s=servo_amplitude, hold_s=servo_hold_s, n_steps=servo_steps_n,
                      seed=seed)
    q_servo = center + np.concatenate([np.zeros((1, N_JOINTS)), np.cumsum(cmd, axis=0)[:-1] * dt])
    rows_before = sum(len(p[0]) for p in parts)
    quiet = int(round(0.4 * rate_hz))
    split = rows_before + quiet + (servo_steps_n // 2) * int(round(servo_hold_s * rate_hz))
    add(q_servo, cmd, 0.0, 3)
    dwell(q_servo[-1])
    lower, upper = (np.asarray(x, float) for x in (model.q_lower, model.q_upper))
    q_load = np.clip(center + np.asarray(LOAD_OFFSET), lower + LOAD_MARGIN, upper - LOAD_MARGIN)
    q, qd = _minimum_jerk(q_servo[-1], q_load, rate_hz)
    add(q, qd, KP, 0)
    dwell(q_load)
    load_start = sum(len(p[0]) for p in parts)
    n_load = int(round(LOAD_S * rate_hz))
    add(np.repeat(q_load[None], n_load, 0), np.zeros((n_load, N_JOINTS)), 0.0, 4)
    dwell(q_load)
    q_ref, qd_ref, kp, seg = (np.concatenate([p[k] for p in parts]) for k in range(4))
    return Plan(q_ref=q_ref, qd_ref=qd_ref, kp=kp, segment=seg.astype(int), servo_split=split,
                load_start=load_start)


def simulated_load(model, exc, rate_hz: float, q_start, *, force_n: float = SIM_LOAD_N, seed: int = 0):
    """The pushes of the simulated arm's load hold in :func:`calibrate`'s run from ``q_start`` [rad] (7,) with
    the excitation ``exc`` at ``rate_hz`` (a :class:`gen3jax.sim.scenarios.Push` for
    :class:`gen3jax.robot.sim_arm.SimArm`): ``force_n`` [N] on the bracelet's centre of mass in each of
    :data:`LOAD_WINDOWS` (times from the run's start [s], the arm's clock), along the pair of directions (of
    :data:`SIM_LOAD_CANDIDATES`, seeded) whose smaller joint torque over joints 1-6 at the hold's pose is the
    largest (the 7th turns about the bracelet's centre of mass: a force there cannot load it); the stand-in of a
    person pushing the tool and letting go."""
    import jax

    from gen3jax import kinematics
    from gen3jax.sim.scenarios import Push

    p = plan(model, exc, q_start, rate_hz, seed=seed)
    J = np.asarray(jax.jit(kinematics.com_jacobians)(model, p.q_ref[p.load_start]))[N_JOINTS - 1, :3]  # (3, 7)
    rng = np.random.default_rng(seed)
    cand = rng.normal(size=(SIM_LOAD_CANDIDATES, 3))
    cand /= np.linalg.norm(cand, axis=1, keepdims=True)
    tau = np.abs(cand @ J)[:, :N_JOINTS - 1]  # (C, 6) per unit force
    pair = np.maximum(tau[:, None, :], tau[None, :, :]).min(axis=2)  # (C, C): the least-loaded joint of each pair
    a, b = np.unravel_index(np.argmax(pair), pair.shape)
    W_u = cand[[a, b]]
    start = p.load_start / rate_hz
    n = len(LOAD_WINDOWS)
    return Push(force_n=np.full(n, float(force_n)), W_u=W_u,
                onset_s=np.array([start + a for a, _ in LOAD_WINDOWS]),
                duration_s=np.array([d for _, d in LOAD_WINDOWS]), link=np.full(n, N_JOINTS - 1, np.int32))


class TableState(NamedTuple):
    """State of :func:`table_controller`."""

    t0: float
    """Time stamp of the first sample [s]."""
    next_progress: float
    """Run time of the next ``progress`` call [s]."""


def table_controller(model, p: Plan, rate_hz: float, progress=None):
    """A :class:`gen3jax.runtime.controller.Controller` (NumPy, nothing to compile) that follows the plan by the
    samples' time stamps: ``qd_ref + kp (q_ref - q)`` (continuous joints the short way), clipped to
    :data:`SPEED_FRACTION` of the speed limits; zero on a non-finite sample and after the last row.
    ``progress(fraction)`` is called every :data:`PROGRESS_EVERY_S` of run time (from the loop's thread)."""
    from gen3jax.control.step import ControllerConfig
    from gen3jax.runtime.controller import Controller

    limit = SPEED_FRACTION * np.asarray(model.qd_max, float)
    continuous = ~np.isfinite(np.asarray(model.q_upper, float))
    n = len(p.kp)
    duration = n / rate_hz

    def init(gains, fb):
        del gains
        return TableState(t0=float(fb.t), next_progress=0.0)

    def step(gains, state: TableState, fb):
        del gains
        q = np.asarray(fb.q, float)
        tau = float(fb.t) - state.t0
        k = int(round(tau * rate_hz))
        if progress is not None and tau >= state.next_progress:
            progress(min(1.0, tau / duration))
            state = state._replace(next_progress=tau + PROGRESS_EVERY_S)
        if not (0 <= k < n and np.all(np.isfinite(q)) and np.isfinite(tau)):
            return state, np.zeros(N_JOINTS)
        e = p.q_ref[k] - q
        e = np.where(continuous, np.angle(np.exp(1j * e)), e)
        return state, np.clip(p.qd_ref[k] + p.kp[k] * e, -limit, limit)

    config = ControllerConfig(dt=1.0 / rate_hz, zero_s=0.0)  # the period only: it runs from the first sample
    return Controller(config=config, step=step, init=init)


def urdf_torque(model, q, qd, qdd):
    """The model's inverse dynamics M qdd + C qd + G [N m], (T, 7) (the URDF's prediction of the sensors)."""
    import jax
    import jax.numpy as jnp

    from gen3jax import dynamics

    f = jax.jit(jax.vmap(lambda a, b, c: dynamics.inverse_dynamics(model, a, b, c)))
    return np.asarray(f(*(jnp.asarray(x, model.dtype) for x in (q, qd, qdd))))


def rms(x, axis=0):
    """Root mean square along ``axis``."""
    return np.sqrt(np.mean(np.square(x), axis=axis))


def step_curves(t, cmd, qd, amplitude, rate_hz, window_s: float = 0.3):
    """The mean response to the steps of ``cmd`` (T, 7) [rad/s], signed and scaled to one step, over ``window_s``
    after each change of command, per joint: (times [s] (W,), response [1] (W, 7))."""
    w = int(round(window_s * rate_hz))
    out = np.zeros((w, N_JOINTS))
    for j in range(N_JOINTS):
        changes = np.flatnonzero(np.diff(cmd[:, j]) != 0) + 1
        curves = []
        for c in changes:
            if c + w <= len(cmd) and c >= 1:
                du = cmd[c, j] - cmd[c - 1, j]
                curves.append((qd[c:c + w, j] - qd[c - 1, j]) / du)
        out[:, j] = np.mean(curves, axis=0) if curves else np.nan
    return np.arange(w) / rate_hz, out


def calibrate(robot, model=None, *, excitation=None, rate_hz: float = 1000.0, realtime: bool = False,
              progress=None, start_q=None, seed: int = 0, servo_amplitude=SERVO_AMPLITUDE, arm=None,
              fit_options=None):
    """Run the calibration on ``robot`` and fit it (module docstring).

    Args:
      robot: a :class:`gen3jax.robot.base.Robot` (simulated: not paced; a real one: ``realtime``).
      model: the arm's nominal model (the URDF's; default ``gen3()``).
      excitation: an :class:`gen3jax.calibration.excitation.Excitation` (default ``design_excitation(model)``),
        checked against the model's limits first.
      rate_hz: control rate [Hz] (the robot's: 1000 low level, 10-100 high level).
      progress: ``progress(fraction)`` with the fraction of the run done, every 0.5 s of run time.
      start_q: where the arm stands [rad] (7,) (default: read from the robot, opened and closed for it).
      seed: seed of the servo steps' order.
      servo_amplitude: size of the speed steps [rad/s], scalar or (7,).
      arm: ``{"robot", "serial", "firmware"}`` strings for the file (default ``{"robot": type name}``).
      fit_options: more keyword arguments of ``fit_dynamics`` (default ``drive_seen=False``: the Gen3's torque
        sensors sit on the link side of the drive, so its rotor inertia and friction stay at their priors, the
        simulated arm's :data:`gen3jax.sim.plant.ARMATURE` and no friction, and are listed as unidentified).

    Returns:
      (cal, result): the :class:`gen3jax.calibration.file.Calibration` and the run's
      :class:`gen3jax.runtime.result.LoopResult`.

    Raises:
      Gen3jaxError: an excitation outside the limits (before anything moves); CalibrationStopped: the run
      stopped early (Ctrl-C, a bad sample, the watchdog): the arm was stopped, nothing fitted.
    """
    import gen3jax
    from gen3jax.calibration.excitation import check_excitation, design_excitation
    from gen3jax.calibration.file import Calibration, now_utc
    from gen3jax.calibration.fit import estimate_acceleration, fit_dynamics, predict_torque
    from gen3jax.calibration.servo import fit_servo, predict_speed, step_response
    from gen3jax.model import gen3
    from gen3jax.runtime.loop import LoopConfig, run_loop
    from gen3jax.sim.plant import ARMATURE

    model = gen3() if model is None else model
    exc = design_excitation(model) if excitation is None else excitation
    check_excitation(model, exc)
    if start_q is None:
        with robot:
            start_q = robot.read().q
    p = plan(model, exc, start_q, rate_hz, servo_amplitude=servo_amplitude, seed=seed)
    controller = table_controller(model, p, rate_hz, progress)
    duration = len(p.kp) / rate_hz
    result = run_loop(robot, controller, None, LoopConfig(rate_hz=rate_hz, duration_s=duration, realtime=realtime),
                      meta={"session": "calibrate"})
    if result.stop_reason is not None:
        raise CalibrationStopped(f"calibrate: the run stopped, the arm was stopped and nothing was fitted or "
                                 f"written: {result.stop_reason}")
    if progress is not None:
        progress(1.0)
    a = result.log.arrays
    t, q, qd, tau, cmd = (np.asarray(a[k], float) for k in ("t", "q", "qd", "tau", "command"))
    k = np.clip(np.round((t - t[0]) * rate_hz).astype(int), 0, len(p.kp) - 1)
    seg = p.segment[k]
    fit_rows, held_rows = seg == 1, seg == 2
    options = {"drive_seen": False, "armature": ARMATURE, **(fit_options or {})}
    dyn = fit_dynamics(model, t[fit_rows], q[fit_rows], qd[fit_rows], tau[fit_rows], **options)
    qdd = estimate_acceleration(t, qd)  # as the fit estimates them
    h = held_rows
    err_cal = tau[h] - np.asarray(predict_torque(model, dyn, q[h], qd[h], qdd[h]))
    err_urdf = tau[h] - urdf_torque(model, q[h], qd[h], qdd[h])

    servo_rows = np.flatnonzero(seg == 3)
    first, second = servo_rows[servo_rows < p.servo_split], servo_rows[servo_rows >= p.servo_split]
    servo = fit_servo(t[first], cmd[first], qd[first])
    pred = predict_speed(servo, t[second], cmd[second], qd[second[0]])
    amp = np.broadcast_to(np.asarray(servo_amplitude, float), (N_JOINTS,))
    step_t, measured = step_curves(t[servo_rows], cmd[servo_rows], qd[servo_rows], amp, rate_hz)
    predicted = step_response(servo, step_t)
    load = load_figures(model, dyn, servo, t, q, qd, tau, cmd, seg == 4, rate_hz)
    servo = load.pop("fit")
    report = {
        "heldout_tau_rms_nm": {"calibrated": rms(err_cal).tolist(), "urdf": rms(err_urdf).tolist()},
        "heldout_samples": int(h.sum()),
        "fit_samples": int(fit_rows.sum()),
        "servo_heldout_rms_relative": (rms(qd[second] - pred) / amp).tolist(),
        "servo_step": {"t_s": step_t.tolist(), "measured": measured.tolist(), "predicted": predicted.tolist()},
        "step_response_error_relative": float(np.nanmax(np.abs(measured - predicted))),
        **load,
        "rate_hz": float(rate_hz),
        "duration_s": float(t[-1] - t[0]),
    }
    cal = Calibration(dynamics=dyn, servo=servo, report=report, arm=dict(arm or {"robot": type(robot).__name__}),
                      date=now_utc(), gen3jax_version=gen3jax.__version__)
    return cal, result


def release_instants(tau_load, rate_hz: float, settle_s: float = 1.0, held_s: float = 0.3) -> list[int]:
    """Rows of ``tau_load`` [N m] (T, 7) where a load went: its 50 ms average's norm, less the median, falls
    through a fifth of its largest value (and 1 N m) after ``held_s`` [s] above, followed by ``settle_s`` [s]."""
    w = max(1, int(round(0.05 * rate_hz)))
    smooth = np.stack([np.convolve(tau_load[:, j], np.ones(w) / w, mode="same") for j in range(N_JOINTS)], axis=1)
    size = np.linalg.norm(smooth - np.median(smooth, axis=0), axis=1)
    above = size > max(0.2 * size.max(), 1.0)
    out, run = [], 0
    for k in range(1, len(above)):
        run = run + 1 if above[k - 1] else 0
        if run >= held_s * rate_hz and not above[k] and k + settle_s * rate_hz <= len(above):
            out.append(k)
    return out


def load_figures(model, dyn, servo, t, q, qd, tau, cmd, rows, rate_hz: float) -> dict:
    """The servo's stiffness from the load hold's ``rows`` (bool (T,)), and its spring-back at each let-go,
    measured against predicted: ``{"fit": the ServoFit with its stiffness, "servo_stiffness": {...},
    "spring_back": {...}}`` (module docstring): each joint's motion over 1 s after the let-go [rad] (R, 7), and
    the twin's prediction (its gains: :func:`gen3jax.calibration.servo.servo_gains`, ``twin_source`` the words
    of whence, per joint, space-separated);
    the largest error over the joints whose stiffness was seen. Arrays: the run's log (T, 7), ``tau`` [N m]."""
    import jax
    import jax.numpy as jnp

    from gen3jax import dynamics
    from gen3jax.calibration.fit import model_with_fit
    from gen3jax.calibration.servo import fit_stiffness, release_motion, servo_gains, stiffness_seen
    from gen3jax.sim import servo as servo_model

    cal_model = model_with_fit(model, dyn)
    r = np.flatnonzero(rows)
    qr = jnp.asarray(q[r], cal_model.dtype)
    G = np.asarray(jax.jit(jax.vmap(lambda x: dynamics.gravity(cal_model, x)))(qr))
    tau_load = (tau[r] - np.asarray(dyn.sensor_offset)) / np.asarray(dyn.sensor_scale) - G
    scale_std = np.asarray(dyn.sensor_scale_std, float) / np.asarray(dyn.sensor_scale, float)
    fit = fit_stiffness(t[r], cmd[r], q[r], qd[r], tau_load, servo, scale_std=scale_std)
    seen = stiffness_seen(fit)
    M = np.asarray(jax.jit(jax.vmap(lambda x: dynamics.mass_matrix(cal_model, x)))(qr[::50]))
    inertia = np.median(np.diagonal(M, axis1=1, axis2=2), axis=0) + np.asarray(dyn.armature, float)
    before, after = int(round(0.05 * rate_hz)), int(round(1.0 * rate_hz))
    measured, predicted = [], []
    kv, ki, source = servo_gains(fit, servo_model.KV, servo_model.KI)  # the twin's
    for k in release_instants(tau_load, rate_hz):
        # the load: the torque before the let-go less the settled one after (the offsets wander between holds)
        load = tau_load[k - 2 * before:k - before].mean(axis=0) - tau_load[k + after - before:k + after].mean(axis=0)
        qu = np.unwrap(q[r], axis=0)
        measured.append(qu[k + after - before:k + after].mean(axis=0) - qu[k - 2 * before:k - before].mean(axis=0))
        # the servo opposes the load: the external torque is minus the drive's change
        predicted.append(release_motion(-load, kv, ki, inertia, [after / rate_hz])[0])
    measured, predicted = np.asarray(measured).reshape(-1, N_JOINTS), np.asarray(predicted).reshape(-1, N_JOINTS)
    err = np.abs(measured - predicted)[:, seen]
    return {
        "fit": fit,
        "servo_stiffness": {"kv": fit.kv.tolist(), "kv_std": fit.kv_std.tolist(), "ki": fit.ki.tolist(),
                            "ki_std": fit.ki_std.tolist(), "load_nm": fit.load_nm.tolist(),
                            "seen": seen.tolist(), "inertia_kgm2": inertia.tolist(), "twin_kv": kv.tolist(),
                            "twin_ki": ki.tolist(), "twin_source": " ".join(source)},
        "spring_back": {"measured_rad": measured.tolist(), "predicted_rad": predicted.tolist(),
                        "largest_error_rad": float(err.max()) if err.size else None},
    }


UNKNOWN_ARM = {"mass_spread": 0.2, "inertia_spread": 0.2, "com_shift_m": 0.01, "armature_scale": 1.3,
               "damping": (0.6, 0.6, 0.6, 0.6, 0.2, 0.2, 0.2), "offset_nm": 0.5, "tau_lag_s": 0.035,
               "latency_ms": 3, "Kv": (50.0, 50.0, 50.0, 50.0, 5.0, 5.0, 5.0),
               "Ki": (600.0, 600.0, 600.0, 600.0, 60.0, 60.0, 60.0)}
"""The simulated "unknown arm" of ``gen3jax calibrate`` (:func:`unknown_arm`): link masses and inertias within
+-20 % of the URDF's, centres of mass shifted up to 1 cm, 30 % more rotor inertia, viscous joint friction
[N m s/rad], torque-sensor offsets up to 0.5 N m, a 35 ms servo lag, a softer servo (speed gain ``Kv``
[N m s/rad], integral stiffness ``Ki`` [N m/rad], against the plant's 60 / 6 and 900 / 90) and 3 ms of feedback
latency. No dry friction:
MuJoCo's ``frictionloss`` is a constraint force, which the simulated sensors would see on the link side (they take
only ``qfrc_passive`` as the drive's), unlike a real drive's."""


def unknown_arm(model, seed: int = 0):
    """A simulated arm that differs from ``model`` as :data:`UNKNOWN_ARM` says, drawn with ``seed``:
    ``(truth, sim_options)``, the true model and the :class:`gen3jax.robot.sim_arm.SimArm` arguments of the rest."""
    import dataclasses

    import jax.numpy as jnp

    from gen3jax.sim import servo as servo_model
    from gen3jax.sim.faults import FaultConfig
    from gen3jax.sim.sensors import SensorParams

    u = UNKNOWN_ARM
    rng = np.random.default_rng(seed)
    mass = np.asarray(model.mass, float) * (1 + rng.uniform(-u["mass_spread"], u["mass_spread"], N_JOINTS))
    inertia = np.asarray(model.L_I, float) * (1 + rng.uniform(-u["inertia_spread"], u["inertia_spread"],
                                                              (N_JOINTS, 1, 1)))
    com = np.asarray(model.L_c, float) + rng.uniform(-u["com_shift_m"], u["com_shift_m"], (N_JOINTS, 3))
    dtype = model.dtype
    truth = dataclasses.replace(model, mass=jnp.asarray(mass, dtype), L_I=jnp.asarray(inertia, dtype),
                                L_c=jnp.asarray(com, dtype))
    options = {
        "armature": u["armature_scale"] * np.asarray(servo_model.ROTOR_INERTIA),
        "damping": np.asarray(u["damping"]),
        "sensor": SensorParams(offset0=rng.uniform(-u["offset_nm"], u["offset_nm"], N_JOINTS)),
        "servo": servo_model.servo_params(truth, tau_lag=u["tau_lag_s"], Kv=u["Kv"], Ki=u["Ki"]),
        "faults": FaultConfig(latency=u["latency_ms"]),
    }
    return truth, options


def plot_calibration(cal, path) -> None:
    """A PNG of the report: each joint's step response, measured against predicted, the held-out torque error
    per joint, calibrated against the URDF model, and the servo's integral stiffness per joint with its
    standard error."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from gen3jax.files import write_atomic

    r = cal.report
    fig, (ax1, ax2, ax3) = plt.subplots(1, 3, figsize=(16, 4))
    t = np.asarray(r["servo_step"]["t_s"]) * 1e3
    for j, (m, pr) in enumerate(zip(np.asarray(r["servo_step"]["measured"]).T,
                                    np.asarray(r["servo_step"]["predicted"]).T, strict=True)):
        ax1.plot(t, m, color=f"C{j}", label=f"joint {j + 1}")
        ax1.plot(t, pr, color=f"C{j}", linestyle="--")
    ax1.set(xlabel="time after the step [ms]", ylabel="speed / step [1]", title="servo: measured (-), predicted (--)")
    ax1.legend(fontsize=7)
    x = np.arange(1, N_JOINTS + 1)
    ax2.bar(x - 0.2, r["heldout_tau_rms_nm"]["urdf"], 0.4, label="URDF model")
    ax2.bar(x + 0.2, r["heldout_tau_rms_nm"]["calibrated"], 0.4, label="calibrated")
    ax2.set(xlabel="joint", ylabel="RMS [N m]", title="held-out torque prediction error")
    ax2.legend()
    st = r.get("servo_stiffness")
    if st is not None:  # the stiffness with its standard error; joints the hold's load did not show, hollow
        ki, std, seen = (np.asarray(st[k], float) for k in ("ki", "ki_std", "seen"))
        seen = seen.astype(bool)
        ax3.errorbar(x[seen], ki[seen], yerr=std[seen], fmt="o", capsize=3, label="measured (+- std)")
        ax3.plot(x[~seen], np.abs(ki[~seen]), "o", mfc="none", color="grey", label="not seen (|fit|)")
        ax3.set_yscale("log")
        ax3.legend(fontsize=7)
    ax3.set(xlabel="joint", ylabel="K_i [N m/rad]", title="servo integral stiffness, from the load hold")
    fig.tight_layout()
    write_atomic(path, lambda f: fig.savefig(f, format="png", dpi=90))
    plt.close(fig)
