"""Tune the admittance gains by gradient descent through batched MJX rollouts; validate on the CPU SimArm.

A run (:func:`run`, ``gen3jax tune``):

1. draws a training pool and held-out validation scenarios from one :class:`ScenarioDist`
   (seeds ``seed`` and ``seed + 1``);
2. runs Adam with global-norm clipping on the log-space gains (:mod:`gen3jax.tuning.params`)
   against the batch loss (:mod:`gen3jax.tuning.loss`), with truncated back-propagation through
   time (gradient stopped every ``chunk`` periods) and remat, the batch sharded over every visible
   device; checkpoints every few iterations;
3. runs the derivative-free baseline, a (1+1)-ES in log space, on the same pool with the same
   env-step budget;
4. validates on the CPU SimArm (not MJX), held-out scenarios, four controllers: the hand-set
   defaults, the report's P-law, the tuned gains and the random-search gains; the trajectory loss
   and every metric, relative to the defaults;
5. writes ``gains_tuned.json`` and ``gains_random.json`` (:func:`gen3jax.control.gains.save_gains`,
   loadable by ``gen3jax drag --gains``), ``checkpoint.json`` and ``results.json`` to the output
   directory.
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np

from gen3jax.control.admittance import ControllerConfig
from gen3jax.control.gains import default_gains, default_paper_gains, load_gains, save_gains
from gen3jax.model import gen3
from gen3jax.sim import mjx_rollout, sharding
from gen3jax.sim import scenarios as sim_scenarios
from gen3jax.sim.plant import DT
from gen3jax.tuning import loss, metrics, optimize, params

LOWER_IS_BETTER = ("trajectory_loss", "tracking_rms_m", "effort_rms_n", "oscillation_m_s", "recovery_time_capped_s",
                   "max_deviation_m", "overshoot_m", "peak_speed_rad_s", "limit_violations")


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    """A tuning run (``tuning/*.json`` holds these as JSON objects)."""

    scenarios: sim_scenarios.ScenarioDist = sim_scenarios.ScenarioDist()
    n_train: int = 8
    n_val: int = 16
    seed: int = 0
    iterations: int = 30
    lr: float = 0.05
    clip: float = 1.0
    batch: int | None = None
    chunk: int = 100
    spec: params.TuneSpec = params.TuneSpec()
    weights: loss.Weights = loss.Weights()
    scales: metrics.Scales = metrics.Scales()
    inertia: str = "diagonal"
    random_search: bool = True
    rs_sigma: float = 0.3
    validate: bool = True
    checkpoint_every: int = 5

    def __post_init__(self):
        for name in ("n_train", "n_val", "iterations", "chunk", "checkpoint_every"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < (0 if name == "iterations" else 1):
                raise ValueError(f"TuneConfig: {name} must be a positive integer, got {v!r}")
        if len(self.scenarios.divisors) != 1:
            raise ValueError(f"TuneConfig: tuning uses one rate divisor, got {self.scenarios.divisors}")

    @property
    def n_steps(self) -> int:
        return round(self.scenarios.horizon_s / DT)

    def problem(self) -> optimize.Problem:
        divisor = int(self.scenarios.divisors[0])
        controller = ControllerConfig(inertia=self.inertia, dt=divisor * DT)
        chunk = min(self.chunk, self.n_steps)
        cfg = mjx_rollout.RolloutConfig(n_steps=self.n_steps, divisor=divisor, controller=controller,
                               max_delay=int(self.scenarios.delay[1]), chunk=chunk, remat=True)
        return optimize.Problem(cfg=cfg, spec=self.spec, weights=self.weights, scales=self.scales)

    @classmethod
    def from_dict(cls, d: dict) -> TuneConfig:
        d = dict(d)
        names = {f.name for f in dataclasses.fields(cls)}
        if unknown := sorted(set(d) - names - {"comment"}):
            raise ValueError(f"TuneConfig: unknown field(s) {unknown}")
        d.pop("comment", None)
        if "scenarios" in d:
            d["scenarios"] = sim_scenarios.ScenarioDist.from_dict(d["scenarios"])
        if "spec" in d:
            d["spec"] = params.TuneSpec(**d["spec"])
        if "weights" in d:
            d["weights"] = loss.Weights(**d["weights"])
        if "scales" in d:
            d["scales"] = metrics.Scales(**d["scales"])
        return cls(**d)

    @classmethod
    def from_file(cls, path) -> TuneConfig:
        return cls.from_dict(json.loads(pathlib.Path(path).read_text()))

    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["scenarios"] = self.scenarios.to_dict()
        d["spec"] = {"fields": [list(f) for f in self.spec.fields], "theta_max": self.spec.theta_max}
        d["weights"] = dataclasses.asdict(self.weights)
        d["scales"] = self.scales._asdict()
        return d


def _pool(config: TuneConfig, model, seed: int, n: int, n_dev: int) -> sim_scenarios.Scenarios:
    """n scenarios, rounded up to a multiple of the device count (more scenarios, not repeats)."""
    return sim_scenarios.sample(config.scenarios, -(-n // n_dev) * n_dev, seed, model)


def validation(config: TuneConfig, model, controllers: dict) -> dict:
    """Held-out CPU SimArm rollouts of each ``{name: (mode, gains)}``: mean metrics and trajectory loss."""
    from gen3jax.tuning.recovery import controller_for, rollout_records, score

    scn = sim_scenarios.sample(config.scenarios, config.n_val, config.seed + 1, model)
    t_end = np.asarray(scn.push.onset_s + scn.push.duration_s, float)
    out = {}
    for name, (mode, gains) in controllers.items():
        gains, config_for = controller_for(model, mode, gains, config.inertia)
        rec = rollout_records(model, config.scenarios, scn, gains, config_for, backend="cpu")
        m = score(model, scn, rec)
        recj = jax.tree.map(lambda x: jnp.asarray(x, model.dtype), rec)
        terms = jax.vmap(lambda r, s: metrics.terms(model, r, s.hand.W_p_knots[0], s.push, DT, config.scales))(
            recj, scn)
        capped = np.minimum(m["recovery_time_s"], config.scenarios.horizon_s - t_end)
        out[name] = dict(
            trajectory_loss=float(jnp.mean(loss.trajectory_loss(terms, config.weights))),
            tracking_rms_m=float(np.mean(m["tracking_rms_m"])),
            effort_rms_n=float(np.mean(m["effort_rms_n"])),
            oscillation_m_s=float(np.mean(m["oscillation_m_s"])),
            recovery_time_capped_s=float(np.mean(capped)),
            max_deviation_m=float(np.mean(m["max_deviation_m"])),
            overshoot_m=float(np.mean(m["overshoot_m"])),
            peak_speed_rad_s=float(np.mean(m["peak_speed_rad_s"])),
            limit_violations=int(np.sum(m["limit_violations"] > 0)),
            success_rate=float(np.mean(m["success"])),
        )
    return out


def compare(val: dict, name: str, reference: str = "defaults", tolerance: float = 0.05) -> dict:
    """Relative change of every metric of ``name`` against ``reference`` and the metrics worse by > tolerance."""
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
        if k in LOWER_IS_BETTER and (v - r) > tolerance * abs(r) + (1e-12 if r else 0.0):
            worse.append(k)
    return dict(change=change, worse=worse)


def run(config: TuneConfig, out_dir, *, resume: bool = False, progress: bool = True, log=print) -> dict:
    """A tuning run (module docstring); returns the results dict also written to ``results.json``."""
    out = pathlib.Path(out_dir)
    writer = jax.process_index() == 0  # several hosts: one writes
    if writer:
        out.mkdir(parents=True, exist_ok=True)
    model = gen3()
    plant = mjx_rollout.make_plant(model)
    base = default_gains(model)
    problem = config.problem()
    mesh = sharding.batch_mesh()
    pool = _pool(config, model, config.seed, config.n_train, mesh.size)
    pool_s, plant_r, base_r = sharding.shard(pool, mesh), sharding.replicate(plant, mesh), sharding.replicate(base, mesh)
    batch = None if config.batch is None else -(-config.batch // mesh.size) * mesh.size
    log(f"tuning {[f for f, _ in config.spec.fields]} on {pool.n} scenarios x {config.n_steps} periods, "
        f"{mesh.size} device(s), {config.iterations} iterations")
    t0 = time.perf_counter()
    hist = optimize.adam(problem, plant_r, base_r, pool_s, iterations=config.iterations, lr=config.lr, clip=config.clip,
                    batch=batch, seed=config.seed, checkpoint=out / "checkpoint.json" if writer else None,
                    checkpoint_every=config.checkpoint_every, resume=resume, progress=progress)
    tuned = params.checked_gains(config.spec, base, hist.theta)
    results = dict(config=config.to_dict(), devices=mesh.size, device=str(jax.devices()[0].device_kind),
                   adam=dict(losses=hist.loss, best_loss=hist.best_loss, env_steps=hist.env_steps,
                             wall_s=time.perf_counter() - t0, theta=params.theta_to_json(hist.theta)))
    if writer:
        save_gains(out / "gains_tuned.json", tuned, meta=dict(source="gen3jax tune (Adam)",
                                                              best_train_loss=hist.best_loss, env_steps=hist.env_steps,
                                                              theta=params.theta_to_json(hist.theta)))
    controllers = {"defaults": ("admittance", base), "paper": ("paper", default_paper_gains(model)),
                   "tuned": ("admittance", tuned)}
    if config.random_search and hist.env_steps > 0:
        t0 = time.perf_counter()
        rs = optimize.random_search(problem, plant_r, base_r, pool_s, env_steps=hist.env_steps, sigma=config.rs_sigma,
                               seed=config.seed, progress=progress)
        rs_gains = params.checked_gains(config.spec, base, rs.theta)
        results["random_search"] = dict(losses=rs.loss, best_loss=rs.best_loss, env_steps=rs.env_steps,
                                        wall_s=time.perf_counter() - t0, theta=params.theta_to_json(rs.theta))
        if writer:
            save_gains(out / "gains_random.json", rs_gains, meta=dict(source="gen3jax tune (random search)",
                                                                      best_train_loss=rs.best_loss,
                                                                      env_steps=rs.env_steps))
        controllers["random_search"] = ("admittance", rs_gains)
    if writer:  # before the validation, so that a run stopped there keeps its tuning results
        _write_results(out, results)
    if config.validate:
        _validate(config, model, controllers, results, log)
        if writer:
            _write_results(out, results)
    return results


def _write_results(out: pathlib.Path, results: dict) -> None:
    (out / "results.json").write_text(json.dumps(results, indent=1, default=float) + "\n")


def _validate(config: TuneConfig, model, controllers: dict, results: dict, log) -> None:
    log(f"validating on the CPU SimArm ({config.n_val} held-out scenarios x {len(controllers)} controllers) ...")
    t0 = time.perf_counter()
    val = validation(config, model, controllers)
    results["validation"] = val
    results["comparison"] = {k: compare(val, k) for k in val if k != "defaults"}
    results["validation_wall_s"] = time.perf_counter() - t0


def validate_run(config: TuneConfig, out_dir, log=print) -> dict:
    """Validate the gains files a run left in ``out_dir`` (``gains_tuned.json``, and
    ``gains_random.json`` where present) as :func:`run` does, and add the result to its
    ``results.json``: for a run stopped during its validation, or tuned on one machine and
    validated on another. Raises FileNotFoundError when the run's files are missing."""
    out = pathlib.Path(out_dir)
    tuned = out / "gains_tuned.json"
    if not tuned.exists():
        raise FileNotFoundError(f"{tuned} not found: run gen3jax tune with --out {out} first")
    if (out / "results.json").exists():
        results = json.loads((out / "results.json").read_text())
    else:  # stopped before results.json existed: what the checkpoint has
        doc = json.loads((out / "checkpoint.json").read_text()) if (out / "checkpoint.json").exists() else {}
        results = dict(config=config.to_dict(), adam=dict(losses=doc.get("losses", []), best_loss=doc.get("best_loss"),
                                                          env_steps=doc.get("env_steps"), wall_s=None))
    model = gen3()
    controllers = {"defaults": ("admittance", default_gains(model)), "paper": ("paper", default_paper_gains(model)),
                   "tuned": ("admittance", load_gains(tuned)[0])}
    if (out / "gains_random.json").exists():
        controllers["random_search"] = ("admittance", load_gains(out / "gains_random.json")[0])
    _validate(config, model, controllers, results, log)
    if jax.process_index() == 0:
        _write_results(out, results)
    return results


def report(results: dict) -> str:
    """A text summary of :func:`run`'s results."""
    a = results["adam"]
    wall = "" if a.get("wall_s") is None else f", {a['wall_s']:.0f} s"
    lines = []
    if a.get("losses"):
        lines.append(f"Adam: train loss {a['losses'][0]:.4g} -> best {a['best_loss']:.4g} ({a['env_steps']} env-steps"
                     f"{wall})")
    if "random_search" in results:
        r = results["random_search"]
        lines.append(f"random search: train loss {r['losses'][0]:.4g} -> best {r['best_loss']:.4g} "
                     f"({r['env_steps']} env-steps, {r['wall_s']:.0f} s)")
    val = results.get("validation")
    if val:
        keys = list(next(iter(val.values())))
        lines.append("validation on the CPU SimArm (held-out scenarios):")
        lines.append(f"{'metric':>24} " + " ".join(f"{k:>14}" for k in val))
        for k in keys:
            lines.append(f"{k:>24} " + " ".join(f"{val[c][k]:>14.4g}" for c in val))
        for name, c in results["comparison"].items():
            lines.append(f"{name}: validation loss {100 * c['change']['trajectory_loss']:+.1f} % vs defaults; "
                         f"worse by > 5 %: {', '.join(c['worse']) or 'none'}")
    return "\n".join(lines)
