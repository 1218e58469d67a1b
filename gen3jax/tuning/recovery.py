"""Disturbance-recovery studies: seeded pushes on the hand-held arm, per-scenario metrics, a summary, plots.

A study draws ``n`` scenarios from :data:`RECOVERY_DIST` (the hand grips the tool and holds it
still; one push of 5-40 N for 20-200 ms on one of links 3-7 at 0.2-0.5 s; feedback delay 0-3 ms;
torque noise and drift), runs them in batched MJX rollouts (or one by one on the CPU SimArm,
``backend="cpu"``) with the chosen controller and scores each with
:func:`gen3jax.tuning.figures.rollout_metrics`: largest deviation of the tool from the hand after
the push onset, time to come back within ``eps`` of it after the push, overshoot, peak joint speed,
periods beyond a position limit and success; :func:`gen3jax.tuning.figures.recovery_summary` is
what ``gen3jax recover`` prints. The same ``(dist, n, seed)`` always gives the same scenarios, hence the same study.

Example::

    result = run_study(gen3(), n=64, seed=0)
    result.summary["success_rate"]
"""

from __future__ import annotations

import math
import pathlib
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from gen3jax.control.laws import DEFAULT_LAW, LAWS, get_law
from gen3jax.control.step import ControllerConfig, make_step
from gen3jax.model.types import Model
from gen3jax.sim import mjx_rollout, sharding
from gen3jax.sim import scenarios as sim_scenarios
from gen3jax.sim.plant import DT
from gen3jax.tuning import evaluate, figures

RECOVERY_DIST = sim_scenarios.ScenarioDist(
    horizon_s=1.5, q0_spread=0.15, hand_stiffness=(500.0, 2000.0), hand_damping=(10.0, 40.0),
    hand_amplitude=(0.0, 0.0), hand_start_s=0.0, hand_move_s=0.01, push_force=(5.0, 40.0),
    push_duration=(0.02, 0.2), push_onset=(0.2, 0.5), push_links=(2, 3, 4, 5, 6), divisors=(1,),
    delay=(0, 3), noise_std=(0.0, 0.2), offset_std=(0.0, 0.1),
)
"""The default recovery distribution (module docstring)."""


class StudyResult(NamedTuple):
    scenarios: sim_scenarios.Scenarios
    metrics: dict
    """Per-scenario figures: :class:`gen3jax.tuning.figures.RolloutMetrics` field, ``push_force_n``,
    ``push_link`` -> numpy array (n,)."""
    summary: dict


MODES = tuple(LAWS)
"""The laws a study runs (:data:`gen3jax.control.laws.LAWS`)."""


def controller_for(model: Model, mode: str, gains=None, inertia: str = "diagonal"):
    """``(gains, config_factory)`` of a controller: the law ``mode`` (one of :data:`MODES`) with its 1 kHz defaults
    (``LAW.default_gains``) or the given gains of its type."""
    if mode not in LAWS:
        raise ValueError(f"mode: must be one of {tuple(LAWS)}, got {mode!r}")
    law = get_law(mode)
    if gains is None:
        gains = law.default_gains(model, DT)
    if not isinstance(gains, law.gains_type):
        raise ValueError(f"mode {mode!r} does not match gains of kind {type(gains).__name__}")

    def config(divisor: int) -> ControllerConfig:
        return mjx_rollout.rollout_controller(mode, inertia, divisor * DT)

    return gains, config


def rollout_records(model: Model, dist: sim_scenarios.ScenarioDist, scn: sim_scenarios.Scenarios, gains,
                    config_for, *, backend: str = "mjx", noise: bool = True, plant: mjx_rollout.Plant | None = None,
                    calibration=None, physics: str = "mjx"):
    """Records of every scenario (numpy, leading axes scenario and time), grouped by rate divisor.

    ``backend="mjx"``: one sharded, batched rollout per divisor over every visible device;
    ``"cpu"``: the SimArm, scenario by scenario (:func:`gen3jax.tuning.evaluate.cpu_rollout`).
    ``calibration``: both run that calibration's twin (``model``: the calibrated arm); ``plant``, when given, is
    used as it is; else ``physics`` picks it (:data:`gen3jax.sim.mjx_rollout.PHYSICS`; mjx backend only).
    """
    if backend == "cpu" and physics != "mjx":
        raise mjx_rollout.PlantChoiceError(f"plant {physics!r}: the cpu backend runs the SimArm's own MuJoCo step")
    n_steps = round(dist.horizon_s / DT)
    out = [None] * scn.n
    for divisor, idx in sim_scenarios.by_divisor(scn).items():
        cfg = mjx_rollout.RolloutConfig(n_steps=n_steps, divisor=divisor, controller=config_for(divisor),
                                        max_delay=int(dist.delay[1]), noise=noise)
        part = sim_scenarios.take(scn, idx)
        if backend == "cpu":
            step = make_step(model, cfg.controller)
            recs = [evaluate.cpu_rollout(model, cfg, gains, part, i, step=step, calibration=calibration)
                    for i in range(part.n)]
        elif backend == "mjx":
            plant = mjx_rollout.make_plant(model, calibration=calibration, physics=physics) if plant is None else plant
            mesh = sharding.batch_mesh()
            padded, n = sharding.pad(part, mesh.size)
            _, rec = mjx_rollout.simulate(sharding.replicate(plant, mesh), cfg, sharding.replicate(gains, mesh),
                                          sharding.shard(padded, mesh))
            rec = jax.tree.map(lambda x: np.asarray(x)[:n], rec)
            recs = [jax.tree.map(lambda x, i=i: x[i], rec) for i in range(n)]
        else:
            raise ValueError(f"backend: must be 'mjx' or 'cpu', got {backend!r}")
        for j, i in enumerate(idx):
            out[i] = recs[j]
    return jax.tree.map(lambda *xs: np.stack(xs), *out)


def score_rollouts(model: Model, scn: sim_scenarios.Scenarios, rec, eps: float = figures.RECOVERY_EPS_M) -> dict:
    """Per-scenario :class:`gen3jax.tuning.figures.RolloutMetrics` of the records ``rec`` (leading axes
    scenario and time) of the scenarios ``scn``: ``{field: numpy array (n,)}``."""
    rec = jax.tree.map(lambda x: jnp.asarray(x, model.dtype), rec)
    m = jax.vmap(lambda r, s: figures.rollout_metrics(model, r, s.hand.W_p_knots[0], s.push, DT, eps))(rec, scn)
    return {k: np.asarray(v, dtype=float) for k, v in m._asdict().items()}


def run_study(model: Model, *, n: int = 64, seed: int = 0, dist: sim_scenarios.ScenarioDist = RECOVERY_DIST,
              mode: str = DEFAULT_LAW, gains=None, backend: str = "mjx", eps: float = figures.RECOVERY_EPS_M,
              noise: bool = True, calibration=None, physics: str = "mjx") -> StudyResult:
    """Draw, simulate and score a study (module docstring); ``calibration``: on that calibration's twin
    (:func:`rollout_records`; ``model``: the calibrated arm); ``physics``: the rollouts' plant (mjx, fused)."""
    if not (math.isfinite(eps) and eps > 0):
        raise ValueError(f"eps: must be a positive distance [m], got {eps!r}")
    scn = sim_scenarios.sample(dist, n, seed, model)
    gains, config_for = controller_for(model, mode, gains)
    rec = rollout_records(model, dist, scn, gains, config_for, backend=backend, noise=noise,
                          calibration=calibration, physics=physics)
    m = score_rollouts(model, scn, rec, eps)
    m["push_force_n"] = np.asarray(scn.push.force_n, float)
    m["push_link"] = np.asarray(scn.push.link)
    summary = figures.recovery_summary(m)
    summary.update(seed=seed, mode=mode, backend=backend, eps_m=eps, horizon_s=dist.horizon_s)
    return StudyResult(scn, m, summary)


def table(result: StudyResult, rows: int = 10) -> str:
    """A text table: the summary and the first ``rows`` scenarios."""
    m, s = result.metrics, result.summary
    lines = [f"{s['n']} scenarios, seed {s['seed']}, mode {s['mode']} ({s['backend']}): "
             f"success {s['success_rate']:.0%}, recovered {s['recovered']}/{s['n']}, "
             f"scenarios beyond a position limit {s['scenarios_beyond_position_limits']}"]

    def f(v, unit=""):
        return "  --" if v is None else f"{v:.3g}{unit}"

    lines.append(f"recovery time p50 {f(s['recovery_time_s_p50'], ' s')}, p95 {f(s['recovery_time_s_p95'], ' s')}; "
                 f"push deviation p50 {f(s['push_deviation_m_p50'], ' m')}, p95 {f(s['push_deviation_m_p95'], ' m')}; "
                 f"peak joint speed {s['peak_speed_rad_s_max']:.3g} rad/s")
    lines.append(f"{'#':>3} {'push N':>7} {'link':>4} {'dev mm':>7} {'rec s':>6} {'over mm':>7} {'qd max':>6} "
                 f"{'ok':>3}")
    for i in range(min(rows, s["n"])):
        rt = m["recovery_time_s"][i]
        lines.append(f"{i:>3} {m['push_force_n'][i]:>7.1f} {int(m['push_link'][i]) + 1:>4} "
                     f"{1e3 * m['push_deviation_m'][i]:>7.1f} {rt if np.isfinite(rt) else float('nan'):>6.3f} "
                     f"{1e3 * m['overshoot_m'][i]:>7.1f} {m['peak_speed_rad_s'][i]:>6.2f} "
                     f"{'yes' if m['success'][i] else 'no':>3}")
    return "\n".join(lines)


def plots(result: StudyResult, directory) -> list[pathlib.Path]:
    """Recovery time against push magnitude, and histograms of recovery time and deviation (PNG files)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = pathlib.Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    m = result.metrics
    rt = m["recovery_time_s"]
    ok = np.isfinite(rt)
    top = (np.max(rt[ok]) if ok.any() else 0.0) * 1.1 + 0.05
    fig, ax = plt.subplots(figsize=(6, 4))
    sc_ = ax.scatter(m["push_force_n"][ok], rt[ok], c=m["push_link"][ok] + 1, cmap="viridis", vmin=1, vmax=7, s=18)
    ax.scatter(m["push_force_n"][~ok], np.full((~ok).sum(), top), marker="x", color="red", label="not recovered")
    ax.set(xlabel="push magnitude [N]", ylabel="recovery time [s]", title="Recovery time vs push")
    fig.colorbar(sc_, label="pushed link")
    if (~ok).any():
        ax.legend()
    paths = [d / "recovery_vs_push.png"]
    fig.tight_layout()
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
    axes[0].hist(rt[ok], bins=20)
    axes[0].set(xlabel="recovery time [s]", ylabel="scenarios", title=f"recovered {ok.sum()}/{len(rt)}")
    axes[1].hist(1e3 * m["push_deviation_m"], bins=20)
    axes[1].set(xlabel="push deviation [mm]", title="largest deviation from the hand")
    paths.append(d / "histograms.png")
    fig.tight_layout()
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)
    return paths


def dist_from_file(path) -> sim_scenarios.ScenarioDist:
    """A :class:`ScenarioDist` from a JSON file whose ``"scenarios"`` object overrides :data:`RECOVERY_DIST`.

    Raises:
      ValueError: not JSON, not an object, or a bad ``"scenarios"``
        (:func:`gen3jax.sim.scenarios.checked_scenario_dist`).
    """
    from gen3jax.files import read_json

    doc = read_json(path, "recovery config")  # a regular file, bounded and strict
    if not isinstance(doc, dict):
        raise ValueError(f"{path} must hold a JSON object with a 'scenarios' object")
    return sim_scenarios.checked_scenario_dist(doc.get("scenarios", {}), f"{path}: scenarios", RECOVERY_DIST.to_dict())
