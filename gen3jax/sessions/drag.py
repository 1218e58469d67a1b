"""Drag-and-drop: the arm follows a person's hand (the simulated hand by default), one run of the loop.

:func:`simulate_drag` drags the simulated arm along a scripted hand path with the standard runner
and returns the run and its figures (:func:`gen3jax.runtime.metrics.summarize`); ``gen3jax demo``
and ``gen3jax drag`` (:mod:`gen3jax.cli.drag`) print them.
"""

from __future__ import annotations

HAND_PATHS = ("push", "pull", "push_pull_hold_release", "circle", "none")
KORTEX_MODES = ("high_level", "low_level_velocity", "low_level_torque")
REQUIRED_KEYS = ("effort_Ns", "peak_force_N", "tracking_rms_m", "drift_m", "oscillation_index",
                 "limit_violations", "cycle_median_us", "cycle_p99_us", "overruns")


MODES = ("admittance", "cartesian", "paper")
"""Drag controllers: joint-space admittance, Cartesian admittance at the tool, the report's P-law."""
GAINS_CLASS = {"admittance": "AdmittanceGains", "cartesian": "CartesianGains", "paper": "PaperGains"}


def drag_gains(model, mode: str, path, dt: float = 1e-3):
    """The gains of ``mode`` (one of :data:`MODES`): the file at ``path``, or the defaults when None
    (the Cartesian defaults depend on the control period ``dt`` [s]).

    Raises:
      FileNotFoundError, OSError, ValueError: from :func:`gen3jax.control.gains.load_gains` (the message
        names the file and the field), or a file holding the other mode's gains.
    """
    from gen3jax.control.cartesian import default_cartesian_gains
    from gen3jax.control.gains import default_gains, default_paper_gains, load_gains

    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if path is None:
        if mode == "cartesian":
            return default_cartesian_gains(model, dt)
        return default_gains(model) if mode == "admittance" else default_paper_gains(model)
    gains, _ = load_gains(path, dtype=model.dtype)
    if type(gains).__name__ != GAINS_CLASS[mode]:
        raise ValueError(f"gains file {path} holds {type(gains).__name__}, not gains for --mode {mode}")
    return gains


def simulate_drag(mode: str = "admittance", hand: str = "push_pull_hold_release", duration_s: float = 7.0,
                  rate_hz: float = 1000.0, gains=None, *, model=None, seed: int = 0, realtime: bool = False,
                  sim_kwargs: dict | None = None, loop_kwargs: dict | None = None):
    """Drag the simulated arm along a scripted hand path with the standard runner.

    Args:
      mode: one of :data:`MODES`.
      hand: a hand path of :data:`gen3jax.sim.hand.PATHS`.
      duration_s: simulated seconds; rate_hz: controller rate (1000 divided by an integer).
      gains: the mode's gains pytree (default: the hand-set defaults).
      model: the arm (default ``gen3()``); seed: sensor-noise seed.
      sim_kwargs: more :class:`gen3jax.robot.sim_arm.SimArm` arguments (``faults``, ``sensor``, ...).
      loop_kwargs: more :class:`gen3jax.runtime.loop.LoopConfig` fields.

    Returns:
      (result, summary): the :class:`gen3jax.runtime.loop.LoopResult` and the metrics dict of
      :func:`gen3jax.runtime.metrics.summarize`.
    """
    from gen3jax.control.admittance import ControllerConfig
    from gen3jax.model import gen3
    from gen3jax.robot.sim_arm import SimArm
    from gen3jax.runtime import metrics
    from gen3jax.runtime.loop import LoopConfig, make_controller, run_loop

    model = gen3() if model is None else model
    robot = SimArm(model, hand=hand, seed=seed, realtime=realtime, **(sim_kwargs or {}))
    config = LoopConfig(rate_hz=rate_hz, duration_s=duration_s, realtime=realtime, **(loop_kwargs or {}))
    n_phys = max(1, round(1.0 / (rate_hz * robot.dt)))
    gains = drag_gains(model, mode, None, n_phys * robot.dt) if gains is None else gains
    controller = make_controller(model, ControllerConfig(mode=mode, dt=n_phys * robot.dt))
    result = run_loop(robot, controller, gains, config, meta={"hand_path": hand, "seed": seed})
    return result, metrics.summarize(result.log, model)
