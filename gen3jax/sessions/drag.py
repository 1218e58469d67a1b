"""Drag-and-drop: the arm follows a person's hand (the simulated hand by default), one run of the loop.

:func:`simulate_drag` drags the simulated arm along a scripted hand path with the standard runner
and returns the run and its figures (:func:`gen3jax.runtime.metrics.summarize`); :func:`guide`
runs the same loop on any arm (the real one through ``KortexArm``); :func:`feel_figures` adds the
per-run feel figures (release motion, ripple, band RMS and growth while held, mean force).
``gen3jax demo`` and ``gen3jax drag`` (:mod:`gen3jax.cli.drag`) print them.
"""

from __future__ import annotations

import math

import numpy as np

from gen3jax.control.laws import DEFAULT_LAW, LAWS, get_law, torque_laws
from gen3jax.robot.base import SimulatedRobot

HAND_PATHS = ("push", "pull", "push_pull_hold_release", "circle", "none")
KORTEX_MODES = ("high_level", "low_level_velocity", "low_level_torque")
REQUIRED_KEYS = ("effort_Ns", "peak_force_N", "tracking_rms_m", "drift_m", "oscillation_index",
                 "limit_violations", "cycle_median_us", "cycle_p99_us", "overruns")


MODES = tuple(LAWS)
"""Drag controllers, the laws of :data:`gen3jax.control.laws.LAWS`: Cartesian admittance at the tool, joint-space
admittance, the report's P-law."""
DEFAULT_MODE = DEFAULT_LAW
"""The drag mode of every session and command that does not name one: the same feel in every direction."""
HOLD_WINDOW_S = 1.0
"""The end of the grip before the release over which :func:`feel_figures` takes ripple, band RMS and growth [s]
(the last second of ``push_pull_hold_release``'s 1.5 s hold)."""
WATCH_S = 5.0
"""How long after the release :func:`feel_figures` watches the tool [s] (less when the run ends sooner)."""
FEEL_KEYS = ("mean_force_N", "ripple_N", "band_rms_N", "growth", "release_motion_m", "release_watch_s")


def controller_output(mode: str, kortex_mode: str | None) -> str:
    """The controller output a drag in ``mode`` needs on the Kortex path ``kortex_mode`` (None: the simulated arm):
    ``"torque"`` for ``low_level_torque``, else ``"velocity"``.

    Raises:
      ValueError: a mode that commands joint speeds on the torque path (one line, naming the way out).
    """
    if kortex_mode != "low_level_torque":
        return "velocity"
    if "torque" not in get_law(mode).outputs:
        raise ValueError(f"--mode {mode} commands joint speeds; it cannot run in --kortex-mode low_level_torque "
                         f"(use --mode {' or '.join(torque_laws())}, or a velocity --kortex-mode)")
    return "torque"


def drag_gains(model, mode: str, path, dt: float = 1e-3):
    """The gains of ``mode`` (one of :data:`MODES`): the file at ``path``, or the defaults when None
    (the Cartesian defaults depend on the control period ``dt`` [s]).

    Raises:
      FileNotFoundError, OSError, ValueError: from :func:`gen3jax.control.gains.load_gains` (the message
        names the file and the field), or a file holding another law's gains;
        :class:`gen3jax.control.gains.GainsRateError`: a file tuned at other control rates than ``1 / dt``.
    """
    from gen3jax.control.gains import check_gains_rate, load_gains

    if mode not in LAWS:
        raise ValueError(f"mode must be one of {tuple(LAWS)}, got {mode!r}")
    law = get_law(mode)
    if path is None:
        return law.default_gains(model, dt)
    gains, meta = load_gains(path, dtype=model.dtype)
    if not isinstance(gains, law.gains_type):
        raise ValueError(f"gains file {path} holds {type(gains).__name__}, not gains for --mode {mode}")
    check_gains_rate(meta, path, 1.0 / dt)
    return gains


def control_period(robot, rate_hz: float) -> float:
    """The control period [s] at ``rate_hz`` on ``robot``: whole physics periods on a simulated arm."""
    if isinstance(robot, SimulatedRobot):  # whole physics periods per control period
        return max(1, round(1.0 / (rate_hz * robot.dt))) * robot.dt
    return 1.0 / rate_hz


def drag_controller(model, mode: str = DEFAULT_MODE, *, dt: float, output: str = "velocity",
                    backend: str = "auto"):
    """The :class:`gen3jax.runtime.controller.Controller` of a drag in ``mode`` at period ``dt`` [s]; its native build
    starts now, in the background (:func:`gen3jax.runtime.controller.make_controller`)."""
    from gen3jax.control.step import ControllerConfig
    from gen3jax.runtime.controller import make_controller

    return make_controller(model, ControllerConfig(mode=mode, output=output, dt=dt), backend=backend)


def guide(robot, model, mode: str = DEFAULT_MODE, gains=None, *, rate_hz: float, duration_s: float,
             output: str = "velocity", backend: str = "auto", realtime: bool = True, loop_kwargs: dict | None = None,
             meta: dict | None = None, controller=None, signals=None):
    """Hand guiding of ``robot`` (a :class:`gen3jax.robot.base.Robot`: the SimArm or ``KortexArm``) in ``mode``
    with the standard runner; returns the :class:`gen3jax.runtime.result.LoopResult`.

    Args:
      model: the arm the controller uses (its payload included); gains: the mode's gains (default: the
        defaults at the control period).
      rate_hz: control rate [Hz]; a SimArm runs round(1000 / rate_hz) physics periods per cycle, at
        1000 / round(1000 / rate_hz) Hz.
      output: ``"velocity"`` or ``"torque"`` (:func:`controller_output`).
      backend: ``"auto"``, ``"native"`` or ``"xla"``, of the controller step
        (:func:`gen3jax.runtime.controller.make_controller`).
      loop_kwargs: more :class:`gen3jax.runtime.loop.LoopConfig` fields; meta: more run-log metadata.
      controller: the :func:`drag_controller` made beforehand, of this mode, output and period (its build then
        overlaps what came between); None: made here.
      signals: the run's :class:`gen3jax.runtime.realtime.Signals` (a page's stop button keeps it); None: a new one.
    """
    from gen3jax.runtime.loop import LoopConfig, run_loop

    dt = control_period(robot, rate_hz)
    gains = drag_gains(model, mode, None, dt) if gains is None else gains
    if controller is None:
        controller = drag_controller(model, mode, dt=dt, output=output, backend=backend)
    config = LoopConfig(rate_hz=1.0 / dt, duration_s=duration_s, realtime=realtime, **(loop_kwargs or {}))
    return run_loop(robot, controller, gains, config, meta=meta or {}, signals=signals)


def simulate_drag(mode: str = DEFAULT_MODE, hand: str = "push_pull_hold_release", duration_s: float = 7.0,
                  rate_hz: float = 1000.0, gains=None, *, model=None, arm_model=None, seed: int = 0,
                  realtime: bool = False, backend: str = "auto", sim_kwargs: dict | None = None,
                  loop_kwargs: dict | None = None):
    """Drag the simulated arm along a scripted hand path with the standard runner.

    Args:
      mode: one of :data:`MODES` (default :data:`DEFAULT_MODE`).
      hand: a hand path of :data:`gen3jax.sim.hand.PATHS`.
      duration_s: simulated seconds; rate_hz: controller rate (1000 divided by an integer).
      gains: the mode's gains pytree (default: the hand-set defaults at the control period).
      model: the arm the controller knows (default ``gen3()``), its payload included; arm_model: the arm
        that is simulated (default ``model``; another payload: a tool the controller is not told about).
      seed: sensor-noise seed.
      backend: ``"auto"``, ``"native"`` or ``"xla"``, of the controller step and the simulated arm.
      sim_kwargs: more :class:`gen3jax.robot.sim_arm.SimArm` arguments (``faults``, ``sensor``, ...).
      loop_kwargs: more :class:`gen3jax.runtime.loop.LoopConfig` fields.

    Returns:
      (result, summary): the :class:`gen3jax.runtime.result.LoopResult` and the metrics dict of
      :func:`gen3jax.runtime.metrics.summarize` with :func:`feel_figures`.
    """
    from gen3jax.model import gen3
    from gen3jax.robot import sim_arm
    from gen3jax.runtime import metrics

    model = gen3() if model is None else model
    dt = max(1, round(1.0 / (rate_hz * sim_arm.DT))) * sim_arm.DT  # control_period of the SimArm
    controller = drag_controller(model, mode, dt=dt, backend=backend)  # built while the arm is made
    robot = sim_arm.SimArm(model if arm_model is None else arm_model, hand=hand, seed=seed, realtime=realtime,
                           backend=backend, **(sim_kwargs or {}))
    result = guide(robot, model, mode, gains, rate_hz=rate_hz, duration_s=duration_s, backend=backend,
                   realtime=realtime, loop_kwargs=loop_kwargs, meta={"hand_path": hand, "seed": seed},
                   controller=controller)
    return result, {**metrics.summarize(result.log, model), **feel_figures(result.log)}


def feel_figures(log) -> dict:
    """The per-run feel figures of a drag log (:class:`gen3jax.runtime.log.RunLog`), as
    :mod:`gen3jax.bench.feel` takes them, from the last release (the last sample gripped):

    - ``mean_force_N``: mean hand force while gripped [N] (:func:`gen3jax.runtime.metrics.mean_force_N`);
    - ``ripple_N``: force ripple over the last :data:`HOLD_WINDOW_S` before the release [N]
      (:func:`~gen3jax.runtime.metrics.force_ripple_N`);
    - ``band_rms_N``: band RMS of the force there, band :func:`~gen3jax.runtime.metrics.feel_band_hz` of the
      log's rate [N], and ``growth``: its second half over its first [1]
      (:func:`~gen3jax.runtime.metrics.oscillation_growth`);
    - ``release_motion_m``: the tool's largest distance from where it was let go, over :data:`WATCH_S` or what
      the run has of them (``release_watch_s`` [s]) [m] (:func:`~gen3jax.runtime.metrics.release_motion_m`).

    NaN where there is nothing to measure: no grip, a hand force the backend cannot know (the real arm), no
    release (``release_*``), a grip shorter than the window (``ripple_N``, ``band_rms_N``, ``growth``).
    """
    from gen3jax.runtime import metrics

    out = dict.fromkeys(FEEL_KEYS, math.nan)
    a = log.arrays
    t = np.asarray(a["t"], float)
    attached = np.nan_to_num(np.asarray(a["hand_attached"], float), nan=0.0) > 0.5
    force = np.asarray(a["hand_force"], float)
    grips = metrics.runs_of(attached)
    if not grips or not np.isfinite(force[attached]).all():
        return out
    fs = metrics.sample_rate_hz(t, float(log.meta.get("period_s", 1e-3)))
    out["mean_force_N"] = metrics.mean_force_N(force[attached])
    start, end = grips[-1]
    window = round(HOLD_WINDOW_S * fs)
    if end - start >= window:
        held = force[end - window:end]
        band = metrics.feel_band_hz(fs)
        out["ripple_N"] = metrics.force_ripple_N(held)
        out["band_rms_N"] = metrics.band_rms_N(held, fs, band)
        out["growth"] = metrics.oscillation_growth(held, fs, band)
    if end < len(t):  # released: row ``end`` is the first not gripped
        n = min(len(t) - end, round(WATCH_S * fs) + 1)
        out["release_motion_m"] = metrics.release_motion_m(a["tool_position"], end, n)
        out["release_watch_s"] = float(t[end + n - 1] - t[end])
    return out
