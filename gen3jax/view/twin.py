"""The live twin: the SimArm guided by a live hand, run by :func:`gen3jax.runtime.loop.run_loop` on its own thread.

A :class:`Twin` owns one thread, the loop's: it builds the arm and the controller of its :class:`TwinSettings`,
then runs ``run_loop`` paced on the wall clock (the one loop; that thread owns the stop) in segments of
:data:`SEGMENT_S` (each run's log is preallocated), the next starting where the last ended. Other threads
(a page) only

- move the hand (:meth:`Twin.set_hand`: the SimArm's live hand target, one assignment),
- ask for a stop (:meth:`Twin.stop`: :meth:`gen3jax.runtime.realtime.Signals.request`, the same request a
  signal makes: the loop stops the arm at its next check), or for new settings (:meth:`Twin.configure`: a stop,
  then the next run with them),
- read :meth:`Twin.snapshot`, references the loop thread swapped in after its controller step (never a lock
  the loop waits on).
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from typing import Any, NamedTuple

import numpy as np

from gen3jax.control.laws import DEFAULT_LAW, LAWS, get_law
from gen3jax.runtime.realtime import Signals
from gen3jax.types import Gen3jaxError

RATES_HZ = (1000.0, 40.0, 20.0, 10.0)
"""The control rates the page offers [Hz] (the SimArm's 1 kHz divided by an integer)."""
SEGMENT_S = 60.0
"""Length of one ``run_loop`` call [s] (its log, preallocated, is 22 MB at 1 kHz)."""
HAND_SPEED_M_S = 0.5
"""The virtual hand's peak speed following the handle [m/s] (a person's hand guiding an arm; a mouse jump would
otherwise be a hand that teleports, a force no hand makes)."""
HAND_ACCEL_M_S2 = 10.0
"""The virtual hand's peak acceleration [m/s^2] (a brisk human reach)."""
MIN_BLEND_S = 0.02
"""The shortest move of the virtual hand to a new handle position [s]."""
WATCHDOG_PERIODS = 200.0
"""The loop's watchdog at 1 kHz [periods] (``LoopConfig.max_cycle_periods``: 0.2 s; 10 periods at the slower
rates): the page shares the interpreter and a busy machine with the loop, and a simulated arm loses nothing by
a late cycle."""
FAULTS = {
    "none": {},
    "torque gain 1.3": {"torque_gain": 1.3},
    "torque sign reversed": {"torque_gain": -1.0},
    "offset step 3 N m, joint 2": {"offset_step_nm": 3.0, "offset_step_joint": 1},
    "encoder offset 0.05 rad, joint 4": {"encoder_offset_rad": 0.05, "encoder_joint": 3},
    "near-frozen readings": {"near_frozen": True},
    "torque spikes (1 %)": {"spike_prob": 0.01},
    "NaN readings (0.1 %)": {"nan_prob": 0.001},
    "dropped packets (20 %)": {"drop_prob": 0.2},
}
"""Sensor faults the page injects: name -> :class:`gen3jax.sim.faults.FaultConfig` fields (acting from
:data:`FAULT_ONSET_S` after the twin starts)."""
SESSIONS = ("drag", "track", "replay")
"""What the twin's arm can do (:attr:`TwinSettings.session`)."""
SESSION_TAIL_S = 10.0
"""A track or replay session runs this long after its planned end [s] (room for pushes: each one yields, holds
and returns), then the arm is dragged again."""
TEACH_FILE = "runs/view/teach.npz"
"""Where the page's recording is written (a fixed path under the git-ignored ``runs/``, never one from a page)."""
FAULT_ONSET_S = 3.0
"""When an injected fault starts, after the (re)start of the arm [s] (zeroing is done by then)."""
NOISE_RANGE_NM = (0.0, 2.0)
"""Torque-sensor noise the page allows, standard deviation [N m]."""
TOOL_MASS_RANGE_KG = (0.0, 2.0)
"""Tool mass the page allows [kg] (a point mass at the flange)."""
FACTOR_RANGE = (0.25, 4.0)
"""How far the page scales a law's default gain [1] (within the field's bound)."""


class TwinError(Gen3jaxError, ValueError):
    """A setting of the twin that is out of range or unknown (one line; the twin keeps its settings)."""


@dataclasses.dataclass(frozen=True)
class TwinSettings:
    """What the twin runs (plain values; :func:`check_settings` says what is allowed)."""

    law: str = DEFAULT_LAW
    """Control law, a name of :data:`gen3jax.control.laws.LAWS`."""
    rate_hz: float = 1000.0
    """Control rate [Hz], one of :data:`RATES_HZ`."""
    factors: tuple = ()
    """``(field, factor)`` pairs: the law's tunable field times its default (the rest at their defaults)."""
    gains_path: str | None = None
    """A gains file of the law (it replaces the defaults; ``factors`` then scale its values)."""
    hand_stiffness: float = 1000.0
    """The virtual hand's spring [N/m], in :data:`gen3jax.sim.hand.STIFFNESS_RANGE`."""
    tool_mass_kg: float = 0.0
    """A tool at the flange, point mass [kg], in :data:`TOOL_MASS_RANGE_KG`."""
    tool_declared: bool = True
    """Whether the controller's model carries the tool (False: an undeclared tool)."""
    sensor_noise_nm: float = 0.2
    """Torque-sensor white noise, standard deviation [N m], in :data:`NOISE_RANGE_NM`."""
    fault: str = "none"
    """A sensor fault, a name of :data:`FAULTS`."""
    seed: int = 0
    """Seed of the sensor noise and the faults."""
    backend: str = "auto"
    """Compute backend of the controller and the arm (``auto``, ``native``, ``xla``)."""
    realtime_priority: int | None = None
    """The loop thread under ``SCHED_FIFO`` at this priority (``LoopConfig.realtime_priority``); None: normal."""
    session: str = "drag"
    """What the arm does, one of :data:`SESSIONS`: be dragged (the law), track the default task
    (:func:`gen3jax.sessions.track.default_task`) or replay the teach file ``replay_path``, both through the
    interrupt machine (:mod:`gen3jax.control.interrupt`: a push of the hand makes it yield, hold and return)."""
    replay_path: str | None = None
    """The teach file a ``"replay"`` session plays (:func:`gen3jax.control.teach.load_teach`)."""


def check_settings(s: TwinSettings) -> None:
    """TwinError (one line) for a setting out of range or unknown."""
    from gen3jax.sim.hand import STIFFNESS_RANGE

    if s.law not in LAWS:
        raise TwinError(f"law: must be one of {tuple(LAWS)}, got {s.law!r}")
    if s.rate_hz not in RATES_HZ:
        raise TwinError(f"rate: must be one of {RATES_HZ} Hz, got {s.rate_hz!r}")
    for name, value, (lo, hi), unit in (("hand stiffness", s.hand_stiffness, STIFFNESS_RANGE, "N/m"),
                                        ("tool mass", s.tool_mass_kg, TOOL_MASS_RANGE_KG, "kg"),
                                        ("sensor noise", s.sensor_noise_nm, NOISE_RANGE_NM, "N m")):
        if not (isinstance(value, int | float) and math.isfinite(value) and lo <= value <= hi):
            raise TwinError(f"{name}: must be in [{lo:g}, {hi:g}] {unit}, got {value!r}")
    if s.fault not in FAULTS:
        raise TwinError(f"fault: must be one of {tuple(FAULTS)}, got {s.fault!r}")
    if s.session not in SESSIONS:
        raise TwinError(f"session: must be one of {SESSIONS}, got {s.session!r}")
    if s.session == "replay" and not s.replay_path:
        raise TwinError("replay: nothing recorded yet (record a motion first)")
    tunable = tunable_fields(s.law)
    for field, factor in s.factors:
        if field not in tunable:
            raise TwinError(f"gain {field!r}: the {s.law} law tunes {tuple(tunable) or 'nothing'}")
        lo, hi = tunable[field]
        if not (isinstance(factor, int | float) and math.isfinite(factor) and lo <= factor <= hi):
            raise TwinError(f"gain {field}: factor must be in [{lo:g}, {hi:g}], got {factor!r}")


def tunable_fields(law: str, rate_hz: float = 1000.0) -> dict:
    """``{field: (lowest, highest factor)}`` of a law's tunable fields (``LAW.tuning``) with a non-zero default:
    :data:`FACTOR_RANGE`, narrowed so that every entry times the factor stays within the field's bound."""
    from gen3jax.model import gen3

    rec = get_law(law)
    if rec.tuning is None:
        return {}
    gains = rec.default_gains(gen3(), 1.0 / rate_hz)
    out = {}
    for field in rec.tuning.fields:
        v = np.abs(np.asarray(getattr(gains, field), dtype=float)).ravel()
        if not np.all(v > 0):
            continue
        bound = rec.bounds[field]
        lo = max(FACTOR_RANGE[0], bound.lo / v.min())
        hi = min(FACTOR_RANGE[1], bound.hi / v.max())
        if lo < hi:
            out[field] = (float(lo), float(hi))
    return out


class Snapshot(NamedTuple):
    """What the page shows, read without waiting on the loop (numpy; world frame; NaN where not known yet)."""

    running: bool
    """Whether a run of the loop is in progress."""
    phase: str
    """``"building"`` (compiling, making the arm), ``"running"``, ``"stopped"`` or ``"error"``."""
    t_s: float
    """Simulated time of the arm [s]."""
    q: np.ndarray
    """Joint positions [rad], shape (7,)."""
    W_p_T: np.ndarray
    """Tool-flange position [m], shape (3,)."""
    W_p_H: np.ndarray
    """The hand point [m], shape (3,)."""
    W_F_H: np.ndarray
    """The hand's force on the tool [N], shape (3,) (zero when not gripping)."""
    guard_level: float
    """The oscillation guard's damping multiplier [1] (NaN: the law has none)."""
    guiding: bool
    """Whether zeroing is done and the law guides."""
    sensor_fault: int
    """The controller's sticky sensor-check code (0: none)."""
    step_us: float
    """The controller step of the last cycle [us]."""
    cycle_max_us: float
    """The longest interval between two cycles' steps since the last snapshot [us]."""
    cycles: int
    """Cycles run in this segment."""
    stop_reason: str | None
    """Why the last run stopped (None: it ran its length or is running)."""
    overrun_pct: float
    """Overruns of the last finished run [%] (NaN before one finished)."""
    message: str | None
    """The last error or note, one line."""
    session: str = "drag"
    """What the arm does (:data:`SESSIONS`), with the interrupt machine's mode in a session (``"track: yield"``)."""
    recording: bool = False
    """Whether the run is being recorded (teach)."""


class _Probe:
    """The controller step as the loop calls it, keeping references to its last state (the loop thread writes,
    the page reads; plain attribute swaps, no lock)."""

    def __init__(self, step, period_ns: int):
        self.step, self.period_ns = step, period_ns
        self.state, self.n, self.step_ns, self.last_ns, self.max_gap_ns = None, 0, 0, 0, 0

    def __call__(self, gains, state, feedback):
        t0 = time.perf_counter_ns()
        out = self.step(gains, state, feedback)
        t1 = time.perf_counter_ns()
        if self.last_ns:
            self.max_gap_ns = max(self.max_gap_ns, t0 - self.last_ns)
        self.last_ns, self.step_ns, self.state = t0, t1 - t0, out[0]
        self.n += 1
        return out

    def take_gap_us(self) -> float:
        """The longest gap since the last call [us] (then reset)."""
        gap, self.max_gap_ns = self.max_gap_ns, 0
        return gap * 1e-3


class Twin:
    """The live SimArm (module docstring). ``start()`` it, then drive it from any thread; ``close()`` ends it."""

    def __init__(self, settings: TwinSettings = TwinSettings(), notify=None):  # noqa: B008 (frozen)
        check_settings(settings)
        self.settings = settings
        self.notify = notify or (lambda line: None)
        self.arm = None
        self._signals: Signals | None = None
        self._probe: _Probe | None = None
        self._pending: TwinSettings | None = None
        self._reset = False
        self._recording = False  # this run is a recording (teach) ...
        self._save_recording = False  # ... to be saved when it ends
        self._carry_on = False  # the last stop was the twin's own (a recording's start or end): no hold
        self._trace: list | None = None  # the interrupt machine's trace in a session
        self._resume = threading.Event()
        self._resume.set()
        self._closing = False
        self._thread = threading.Thread(target=self._run, name="gen3jax-view-loop", daemon=True)
        self.phase, self.stop_reason, self.message = "building", None, None
        self.overrun_pct = math.nan
        self.results: list = []  # (settings, LoopResult.stats) of the finished runs

    # --- from any thread ---------------------------------------------------------------------------
    def start(self) -> Twin:
        self._thread.start()
        return self

    def set_hand(self, W_p_H, grip: bool = True) -> None:
        """Move the virtual hand to ``W_p_H`` (world frame [m], shape (3,)), gripping or not.

        Raises:
          HandTargetError: a target that is not a finite 3-vector (nothing changes).
        """
        arm = self.arm
        if arm is not None:  # the arm moves the hand in its own (simulated) time, speed and acceleration bounded
            arm.set_hand_target(W_p_H, grip, stiffness=self.settings.hand_stiffness, blend_s=MIN_BLEND_S,
                                max_speed_m_s=HAND_SPEED_M_S, max_accel_m_s2=HAND_ACCEL_M_S2)

    def stop(self, reason: str = "stopped from the page") -> None:
        """Ask the loop to stop the arm (a signal's request) and to wait for :meth:`resume`."""
        self._resume.clear()
        signals = self._signals
        if signals is not None:
            signals.request(reason)

    def resume(self) -> None:
        """Run again after :meth:`stop` (from where the arm is)."""
        self._resume.set()

    def configure(self, settings: TwinSettings, reset: bool = False) -> None:
        """Run with ``settings`` from the next run on (the current one is stopped); ``reset``: a new arm at home.

        Raises:
          TwinError: a setting out of range (the twin keeps its settings).
        """
        check_settings(settings)
        self._pending, self._reset = settings, self._reset or reset
        signals = self._signals
        if signals is not None:
            signals.request("settings changed from the page")
        self._resume.set()

    def start_recording(self) -> None:
        """Record from now (teach): the run restarts, dragged, and is saved at :meth:`stop_recording` (or when it
        ends, after at most :data:`SEGMENT_S`) to :data:`TEACH_FILE` (:func:`gen3jax.sessions.teach.save_recording`).
        """
        if self.settings.session != "drag":
            raise TwinError("record: the arm must be dragged (stop the track or replay first: apply)")
        self._recording, self._save_recording = True, False
        self._restart("recording started")

    def stop_recording(self) -> None:
        """End the recording: the run stops, its log is saved, the arm goes on being dragged."""
        if self._recording:
            self._save_recording = True
            self._restart("recording done")

    def start_session(self, session: str, replay_path: str | None = None) -> None:
        """Track the default task or replay a teach file (:data:`SESSIONS`) from where the arm is (an approach move
        first), then drag again; a push of the hand interrupts it (yield, hold, return).

        Raises:
          TwinError: an unknown session, or a replay with no file.
        """
        self.configure(dataclasses.replace(self.settings, session=session,
                                           replay_path=replay_path or self.settings.replay_path))

    def _restart(self, reason: str) -> None:
        self._carry_on = True
        signals = self._signals
        if signals is not None:
            signals.request(reason)
        self._resume.set()

    def close(self, timeout_s: float = 10.0) -> None:
        """Stop the arm (the loop's own stop), end the thread and wait for it (at most ``timeout_s``)."""
        self._closing = True
        signals = self._signals
        if signals is not None:
            signals.request("view closed")
        self._resume.set()
        if self._thread.is_alive():
            self._thread.join(timeout_s)

    def snapshot(self) -> Snapshot:
        """What the page shows now (never blocks the loop)."""
        arm, probe = self.arm, self._probe
        nan3 = np.full(3, np.nan)
        if arm is None:
            return Snapshot(False, self.phase, math.nan, np.full(7, np.nan), nan3, nan3, nan3, math.nan, False, 0,
                            math.nan, math.nan, 0, self.stop_reason, self.overrun_pct, self.message)
        state = probe.state if probe is not None else None
        level, guiding, fault = math.nan, False, 0
        zero = getattr(state, "zero", None)  # a drag controller's state; the interrupt machine's is a flat vector
        if zero is not None:
            guiding = float(zero.guiding) > 0.5
            fault = int(float(getattr(zero, "fault", 0.0)))
            guard = getattr(getattr(state, "law_state", None), "guard", None)
            if guard is not None:
                level = float(np.exp(float(guard.log_level)))
        session, trace = self.settings.session, self._trace
        if session != "drag" and trace:
            from gen3jax.control.interrupt import MODE_NAMES

            session = f"{session}: {MODE_NAMES[int(trace[-1][0])]}"
            guiding = True
        q, _ = arm.true_state()
        phase = "building" if self.phase == "running" and probe is not None and probe.n == 0 else self.phase
        return Snapshot(
            running=phase == "running", phase=phase, t_s=arm.sim_time, q=q, W_p_T=arm.tool_position(),
            W_p_H=arm.hand_target(), W_F_H=arm.hand_force, guard_level=level, guiding=guiding, sensor_fault=fault,
            step_us=probe.step_ns * 1e-3 if probe else math.nan,
            cycle_max_us=probe.take_gap_us() if probe else math.nan, cycles=probe.n if probe else 0,
            stop_reason=self.stop_reason, overrun_pct=self.overrun_pct, message=self.message, session=session,
            recording=self._recording)

    # --- the loop thread ---------------------------------------------------------------------------
    def _run(self) -> None:
        from gen3jax.runtime.loop import RunInterrupted

        while not self._closing:
            if not self._resume.wait(0.1):
                continue
            if self._pending is not None:
                new, self._pending = self._pending, None
                rebuild = self._reset or _arm_changes(self.settings, new)
                self.settings, self._reset = new, False
                if rebuild:
                    self.arm = None
            try:
                self._one_run()
            except RunInterrupted:  # a request came while the run started up: nothing moved
                self._interrupted()
            except Exception as err:  # noqa: BLE001 (one line on the page; the arm was stopped by the loop)
                self.phase, self.message = "error", f"{type(err).__name__}: {err}".splitlines()[0]
                self.notify(self.message)
                self._resume.clear()  # wait for new settings or a resume

    def _one_run(self) -> None:
        from gen3jax.runtime.backend import resolved
        from gen3jax.runtime.loop import LoopConfig, run_loop

        s = self.settings
        self.phase = "building"
        arm_model, ctrl_model = _models(s)
        dt = max(1, round(1.0 / (s.rate_hz * 1e-3))) * 1e-3
        if self.arm is None:
            self.arm = _make_arm(arm_model, s)
            self.arm.set_hand_target(self.arm.tool_position(), False, stiffness=s.hand_stiffness)
        if s.session == "drag":
            from gen3jax.sessions.drag import drag_controller

            controller, gains, duration_s, trace = drag_controller(ctrl_model, s.law, dt=dt, backend=s.backend), \
                _gains(ctrl_model, s, dt), SEGMENT_S, None
        else:
            controller, gains, duration_s, trace = _session(ctrl_model, s, dt)
        probe = _Probe(resolved(controller.step), round(dt * 1e9))
        controller = controller._replace(step=probe)
        checks = {"plausibility": get_law(s.law).plausibility} if s.session == "drag" else {}  # else the loop's
        config = LoopConfig(rate_hz=1.0 / dt, duration_s=duration_s, realtime=True,
                            max_cycle_periods=max(10.0, min(WATCHDOG_PERIODS, 0.2 / dt)),
                            realtime_priority=s.realtime_priority, **checks)
        signals = Signals()
        self._signals, self._probe, self._trace, self._carry_on = signals, probe, trace, False
        if self._closing or self._pending is not None:
            return
        self.phase, self.stop_reason, self.message = "running", None, None
        result = run_loop(self.arm, controller, gains, config, meta={"view": True, "law": s.law,
                                                                     "session": s.session}, signals=signals)
        self._signals = None
        self.overrun_pct, self.stop_reason = float(result.stats.overrun_pct), result.stop_reason
        self.results.append((s, result.stats))
        self.phase = "stopped" if result.stop_reason else "running"
        own = self._carry_on and self._pending is None
        if self._recording and (self._save_recording or not result.stop_reason):
            self._save(ctrl_model, result)
        if s.session != "drag" and self._pending is None and not result.stop_reason:
            self._pending = dataclasses.replace(s, session="drag")  # the task is done: drag again
        if own:
            self.phase, self.stop_reason = "running", None
        elif result.stop_reason and self._pending is None and not self._closing:
            self._recording = False
            self.notify(f"stopped: {result.stop_reason}")
            self._resume.clear()  # a stop holds until resume, new settings or a reset

    def _interrupted(self) -> None:
        """A request before the run opened the arm (its start-up: the controller's build and warm-up). New settings,
        a recording's start or end and a close are taken by the next turn of :meth:`_run`, as after a run; a stop
        from the page holds as a run's stop does."""
        signals, self._signals = self._signals, None
        reason = signals.reason if signals is not None else None
        if self._save_recording:  # the recording's run never started: nothing to save
            self._recording = self._save_recording = False
            self.message = "recording: nothing recorded (its run had not started)"
            self.notify(self.message)
        if self._carry_on or self._pending is not None or self._closing:
            self.phase = "running" if self.arm is not None else "building"
            return
        self.phase, self.stop_reason = "stopped", reason
        self._recording = False
        self.notify(f"stopped: {reason}")
        self._resume.clear()

    def _save(self, model, result) -> None:
        """The recording's end (the loop thread): its run's log saved as a teach file, one line either way."""
        from gen3jax.sessions.teach import save_recording

        self._recording = self._save_recording = False
        try:
            report = save_recording(model, result.log, TEACH_FILE, {"robot": "SimArm (gen3jax view)",
                                                                      "mode": self.settings.law})
        except (OSError, ValueError) as err:
            self.message = f"recording not saved: {err}".splitlines()[0]
        else:
            self.settings = dataclasses.replace(self.settings, replay_path=report["file"])
            self.message = (f"recorded {report['samples']} samples ({report['recorded_s']:.1f} s): "
                            f"{report['file']}")
        self.notify(self.message)


def _session(model, s: TwinSettings, dt: float):
    """``(controller, params, duration [s], trace)`` of a track or replay session (the interrupt machine, as
    ``gen3jax track`` and ``gen3jax replay`` run it, from where the arm is: approach first).

    Raises:
      TwinError: a teach file that cannot be read or replayed (one line).
    """
    from gen3jax.control import interrupt, teach, trajectory
    from gen3jax.control.step import ControllerConfig
    from gen3jax.sessions.track import default_task, interrupt_controller

    try:
        if s.session == "track":
            traj = trajectory.from_waypoints(model, default_task(), trajectory.limits(model))
        else:
            traj, _, _ = teach.load_teach(s.replay_path, model)
            traj, _ = teach.replay_trajectory(traj, 1.0, trajectory.limits(model))
    except (OSError, ValueError) as err:
        raise TwinError(f"{s.session}: {err}".splitlines()[0]) from None
    # zero_s=0: the machine moves the arm from the first sample (as the track and replay commands run it)
    config = interrupt.InterruptConfig(ControllerConfig(dt=dt, output="velocity", zero_s=0.0))
    params = interrupt.interrupt_params(model, config, traj)
    controller, trace = interrupt_controller(model, config, True, params=params, backend=s.backend)
    return controller, params, float(traj.t[-1]) + SESSION_TAIL_S, trace


def _arm_changes(old: TwinSettings, new: TwinSettings) -> bool:
    """Whether new settings need a new arm (its tool, sensors, faults or seed)."""
    return any(getattr(old, f) != getattr(new, f) for f in ("tool_mass_kg", "sensor_noise_nm", "fault", "seed",
                                                            "backend"))


def _models(s: TwinSettings):
    """(the simulated arm's model, the controller's) of the settings: the tool on both, or on the arm only."""
    from gen3jax.model import Payload, gen3

    if s.tool_mass_kg <= 0.0:
        bare = gen3()
        return bare, bare
    tool = gen3(payload=Payload(mass=float(s.tool_mass_kg)))
    return tool, (tool if s.tool_declared else gen3())


def _make_arm(model, s: TwinSettings):
    """The paced SimArm of the settings (its sensor noise and fault)."""
    from gen3jax.robot.sim_arm import SimArm
    from gen3jax.sim.faults import FaultConfig
    from gen3jax.sim.sensors import SensorParams

    fields = FAULTS[s.fault]
    faults = FaultConfig(onset_s=FAULT_ONSET_S, **fields) if fields else FaultConfig()
    return SimArm(model, hand="none", sensor=SensorParams(noise_std=float(s.sensor_noise_nm)), faults=faults,
                  seed=s.seed, realtime=True, backend=s.backend)


def _gains(model, s: TwinSettings, dt: float) -> Any:
    """The law's gains at period ``dt`` [s]: the file's or the defaults, times the factors; TwinError if invalid."""
    from gen3jax.sessions.drag import drag_gains

    try:
        gains = drag_gains(model, s.law, s.gains_path, dt)
        if s.factors:
            gains = gains._replace(**{f: np.asarray(getattr(gains, f)) * k for f, k in s.factors})
            get_law(s.law).validate(gains)
    except (OSError, ValueError) as err:
        raise TwinError(f"gains: {err}") from None
    import jax.numpy as jnp

    return type(gains)(*(jnp.asarray(v, model.dtype) for v in gains))
