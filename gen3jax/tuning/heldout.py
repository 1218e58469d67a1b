"""The held-out scenarios of a tuning run and their figures: in MJX on the evaluation plant, or on the CPU SimArm.

Per controller: the mean trajectory loss, its median, its worst group over hand stiffness and delay and its
largest scenario, the mean split by loss term and the figures of
:func:`gen3jax.tuning.figures.validation_summary` (:func:`scenario_figures`); :func:`compare` sets them
against the hand-set defaults. The held-out scenarios draw with the config's seed + 1.
"""

from __future__ import annotations

import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from gen3jax import types
from gen3jax.control import paper
from gen3jax.sim import mjx_rollout
from gen3jax.sim import scenarios as sim_scenarios
from gen3jax.sim.plant import DT
from gen3jax.tuning import loss, recovery
from gen3jax.tuning.config import TuneConfig
from gen3jax.tuning.figures import validation_summary, worst_group

LOWER_IS_BETTER = ("trajectory_loss", "trajectory_loss_median", "rollout_tracking_rms_m", "effort_rms_n",
                   "oscillation_m_s", "recovery_time_capped_s", "push_deviation_m", "overshoot_m", "peak_speed_rad_s",
                   "scenarios_beyond_position_limits", "release_motion_m", "release_motion_m_max", "rest_drift_m",
                   "rest_drift_m_max", "trajectory_loss_worst_stiffness", "trajectory_loss_worst_delay",
                   "trajectory_loss_max", "peak_force_n", "peak_force_n_max")
"""Validation figures (:func:`validate_on_simarm`) where lower is better (all but ``success_rate``)."""
STIFFNESS_BINS_N_M = (200.0, 500.0, 1500.0, 5000.0)
"""Edges of the hand-stiffness groups of the worst-case validation figures [N/m]."""


def controllers_of(config: TuneConfig, model, tuned: dict) -> dict:
    """``{name: (mode, gains)}``: the hand-set defaults (and the report's P-law for the CPU validation), then
    ``tuned``."""
    mode = config.problem.mode
    out = {"defaults": (mode, config.problem.base_gains(model))}
    if config.validation.backend == "cpu":
        out[paper.LAW.name] = (paper.LAW.name, paper.LAW.default_gains(model, DT))
    return {**out, **{k: (mode, g) for k, g in tuned.items()}}


def config_for(config: TuneConfig, mode: str):
    """The controller config of ``mode`` (of :func:`controllers_of`) as a function of the rate divisor: the tuned
    law's of the run, another law's defaults."""
    if mode != config.problem.mode:
        return lambda divisor: mjx_rollout.rollout_controller(mode, dt=divisor * DT)
    return config.problem.controller


def validate_on_simarm(config: TuneConfig, model, controllers: dict, calibration=None) -> dict:
    """Held-out CPU SimArm rollouts of each ``{name: (mode, gains)}``: ``{name: figures}``, the figures the
    trajectory loss and :func:`gen3jax.tuning.figures.validation_summary` (means over the scenarios).
    ``calibration``: on that calibration's twin (``model``: the calibrated arm)."""
    scn = sim_scenarios.sample(config.problem.scenarios, config.validation.n_val, config.problem.seed + 1, model)
    return {name: scenario_figures(config, model, scn, recovery.rollout_records(
        model, config.problem.scenarios, scn, gains, config_for(config, mode), backend="cpu",
        calibration=calibration))[0]
        for name, (mode, gains) in controllers.items()}


def scenario_figures(config: TuneConfig, model, scn, rec) -> tuple[dict, np.ndarray]:
    """``(figures, per-scenario trajectory loss (n,))`` of records ``rec`` of the scenarios ``scn``: the mean
    loss, its median (the typical scenario: a tail of costly ones carries much of the mean), its worst
    group over hand stiffness and delay and its largest scenario, the mean split by term (``loss_<term>``,
    :func:`gen3jax.tuning.loss.term_contributions`: they sum to the mean) and every figure of
    :func:`gen3jax.tuning.figures.validation_summary`."""
    time_left = config.problem.scenarios.horizon_s - np.asarray(scn.push.onset_s + scn.push.duration_s, float)
    m = recovery.score_rollouts(model, scn, rec)
    recj = jax.tree.map(lambda x: jnp.asarray(x, model.dtype), rec)
    terms = loss.scenario_terms(model, DT, recj, scn, config.problem.scales)
    per = np.asarray(loss.trajectory_loss(terms, config.problem.weights), float)
    worst = worst_group(per, groups_of(scn))
    split = loss.term_contributions(terms, config.problem.weights)
    figures = dict(trajectory_loss=float(np.mean(per)), trajectory_loss_median=float(np.median(per)),
                   trajectory_loss_worst_stiffness=worst["hand_stiffness"]["mean"],
                   trajectory_loss_worst_delay=worst["delay"]["mean"], trajectory_loss_max=float(np.max(per)),
                   **{f"loss_{k}": float(np.mean(v)) for k, v in split.items()},
                   **validation_summary(m, time_left))
    return figures, per


def groups_of(scn) -> dict:
    """Group labels of the held-out scenarios: hand stiffness (:data:`STIFFNESS_BINS_N_M`) and delay [periods]."""
    k = np.asarray(scn.hand.stiffness, float)
    edges = STIFFNESS_BINS_N_M
    i = np.clip(np.searchsorted(edges, k, side="right") - 1, 0, len(edges) - 2)
    return {"hand_stiffness": np.array([f"{edges[j]:g}-{edges[j + 1]:g} N/m" for j in i]),
            "delay": np.array([f"{int(d)} ms" for d in np.asarray(scn.delay)])}


class MjxValidation:
    """The held-out scenarios batched in MJX on the evaluation plant (joint limits, implicitfast); forward only."""

    def __init__(self, config: TuneConfig, model, n: int | None = None, calibration=None):
        self.config, self.model = config, model  # calibration: its twin (model: the calibrated arm)
        self.scn = sim_scenarios.sample(config.problem.scenarios, config.validation.n_val, config.problem.seed + 1,
                                        model)
        if n is not None and n < self.scn.n:
            self.scn = sim_scenarios.take(self.scn, np.arange(n))
        self.plant = mjx_rollout.make_plant(model, limits=True, calibration=calibration)
        self.wall_s = 0.0

    def records(self, mode: str, gains):
        t0 = time.perf_counter()
        rec = recovery.rollout_records(self.model, self.config.problem.scenarios, self.scn, gains,
                                       config_for(self.config, mode), backend="mjx", plant=self.plant)
        self.wall_s += time.perf_counter() - t0
        return rec

    def figures(self, mode: str, gains) -> tuple[dict, np.ndarray]:
        return scenario_figures(self.config, self.model, self.scn, self.records(mode, gains))

    def loss(self, mode: str, gains) -> float:
        return self.figures(mode, gains)[0]["trajectory_loss"]


def compare(val: dict, name: str, reference: str = "defaults", tolerance: float = 0.05) -> dict:
    """Relative change of every metric of ``name`` against ``reference`` and the metrics worse by > tolerance
    (an absolute 0.1 mm on the distances below 1 mm: they are at the simulation's resolution)."""
    ref, new = val[reference], val[name]
    change, worse = {}, []
    for k, v in new.items():
        r = ref[k]
        if k == "success_rate":
            change[k] = v - r
            if v < r - tolerance:
                worse.append(k)
            continue
        change[k] = (v - r) / r if r else (0.0 if v == r else math.inf)
        floor = 1e-4 if k.endswith("_m") or k.endswith("_m_max") else 0.0
        if k in LOWER_IS_BETTER and (v - r) > max(tolerance * abs(r), floor) + (1e-12 if r else 0.0):
            worse.append(k)
    return dict(change=change, worse=worse)


def spot_check(config: TuneConfig, model, scn, k: int, mode: str, gains, mjx_loss, calibration=None) -> dict:
    """The first ``k`` held-out scenarios on the CPU SimArm through ``run_loop``: their trajectory losses beside
    the MJX evaluation plant's, or why the loop stopped the arm (its plausibility checks, which the MJX
    rollout does not apply). ``calibration``: on that calibration's twin, as the MJX plant."""
    cpu, stopped = [], {}
    for i in range(k):
        part = sim_scenarios.take(scn, np.arange(i, i + 1))
        try:
            rec = recovery.rollout_records(model, config.problem.scenarios, part, gains, config_for(config, mode),
                                           backend="cpu", calibration=calibration)
            cpu.append(float(scenario_figures(config, model, part, rec)[1][0]))
        except types.SafetyError as err:
            cpu.append(None)
            stopped[str(i)] = str(err)
    diffs = [abs(c - m) for c, m in zip(cpu, mjx_loss[:k], strict=True) if c is not None]
    return dict(cpu=cpu, mjx=[float(x) for x in mjx_loss[:k]], max_abs_diff=max(diffs) if diffs else None,
                stopped=stopped)
