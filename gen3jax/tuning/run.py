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
   and every figure of :func:`gen3jax.runtime.metrics.validation_summary`, relative to the defaults
   (:func:`validate_on_simarm`, :func:`compare`);
5. writes ``gains_tuned.json`` and ``gains_random.json`` (:func:`gen3jax.control.gains.save_gains`,
   loadable by ``gen3jax drag --gains``), ``checkpoint.json`` and ``results.json`` to the output
   directory, each atomically (:mod:`gen3jax.files`).

The config is checked when it is built or loaded (:class:`TuneConfig`), and ``--resume`` refuses a
checkpoint another config wrote (:meth:`TuneConfig.checkpoint_config`), both before the output
directory is created or anything is computed.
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
from gen3jax.files import write_text_atomic
from gen3jax.model import gen3
from gen3jax.runtime import metrics
from gen3jax.sim import mjx_rollout, sharding
from gen3jax.sim import scenarios as sim_scenarios
from gen3jax.sim.plant import DT
from gen3jax.tuning import loss, optimize, params, recovery

LOWER_IS_BETTER = ("trajectory_loss", "rollout_tracking_rms_m", "effort_rms_n", "oscillation_m_s",
                   "recovery_time_capped_s", "push_deviation_m", "overshoot_m", "peak_speed_rad_s",
                   "scenarios_beyond_position_limits")
"""Validation figures (:func:`validate_on_simarm`) where lower is better (all but ``success_rate``)."""
INERTIA_MODES = ("diagonal", "scaled_m")
"""Values of :attr:`TuneConfig.inertia` (:class:`gen3jax.control.admittance.ControllerConfig`)."""
_INTEGERS = {"n_train": 1, "n_val": 1, "seed": 0, "iterations": 1, "chunk": 1, "checkpoint_every": 1}
"""Integer fields of :class:`TuneConfig` and their smallest allowed value."""
_POSITIVE = ("lr", "clip", "rs_sigma")
_BOOLEANS = ("random_search", "validate")
_CHECKPOINT_FIELDS = ("scenarios", "n_train", "seed", "lr", "clip", "batch", "chunk", "spec", "weights", "scales",
                      "inertia")
"""The fields that shape the Adam run (a checkpoint records them; the others may change on a resume)."""


def _is_number(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _check_integer(name: str, v, low: int) -> None:
    if isinstance(v, bool) or not isinstance(v, int) or v < low:
        raise ValueError(f"TuneConfig: {name} must be an integer >= {low}, got {v!r}")


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    """A tuning run (``configs/tune_*.json`` hold these as JSON objects).

    Checked at construction (and so when loaded, :meth:`from_dict`, :meth:`from_file`, before a run
    creates anything): ValueError naming the field and what it allows.
    """

    scenarios: sim_scenarios.ScenarioDist = sim_scenarios.ScenarioDist()
    """Training and validation scenarios (one rate divisor)."""
    n_train: int = 8
    """Training pool (>= 1; rounded up to a multiple of the device count)."""
    n_val: int = 16
    """Held-out validation scenarios (>= 1)."""
    seed: int = 0
    """Seed of the training pool and batches (>= 0); the validation draws with seed + 1."""
    iterations: int = 30
    """Adam iterations (>= 1)."""
    lr: float = 0.05
    """Adam learning rate (> 0)."""
    clip: float = 1.0
    """Global-norm gradient clip (> 0)."""
    batch: int | None = None
    """Scenarios per iteration, 1..n_train; None: the whole pool."""
    chunk: int = 100
    """Physics periods per chunk of truncated BPTT (>= 1; must divide the horizon's periods)."""
    spec: params.TuneSpec = params.TuneSpec()
    weights: loss.Weights = loss.Weights()
    scales: metrics.LossScales = metrics.LossScales()
    inertia: str = "diagonal"
    """Virtual inertia of the controller, one of :data:`INERTIA_MODES`."""
    random_search: bool = True
    """Run the derivative-free baseline with the same env-step budget."""
    rs_sigma: float = 0.3
    """Initial step of the random search in log space (> 0)."""
    validate: bool = True
    """Validate on the CPU SimArm after tuning."""
    checkpoint_every: int = 5
    """Iterations between checkpoints (>= 1)."""

    def __post_init__(self):
        for name, low in _INTEGERS.items():
            _check_integer(name, getattr(self, name), low)
        if self.batch is not None:
            _check_integer("batch", self.batch, 1)
            if self.batch > self.n_train:
                raise ValueError(f"TuneConfig: batch must be at most n_train ({self.n_train}) or null (the whole "
                                 f"pool), got {self.batch}")
        for name in _POSITIVE:
            v = getattr(self, name)
            if not (_is_number(v) and math.isfinite(v) and v > 0):
                raise ValueError(f"TuneConfig: {name} must be a finite number > 0, got {v!r}")
        for name in _BOOLEANS:
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"TuneConfig: {name} must be true or false, got {getattr(self, name)!r}")
        if self.inertia not in INERTIA_MODES:
            raise ValueError(f"TuneConfig: inertia must be one of {INERTIA_MODES}, got {self.inertia!r}")
        for name, kind in (("scenarios", sim_scenarios.ScenarioDist), ("spec", params.TuneSpec),
                           ("weights", loss.Weights), ("scales", metrics.LossScales)):
            if not isinstance(v := getattr(self, name), kind):
                raise ValueError(f"TuneConfig: {name} must be a {kind.__name__}, got {type(v).__name__}")
        for name, v in self.scales._asdict().items():
            if not (_is_number(v) and math.isfinite(v) and v > 0):
                raise ValueError(f"TuneConfig: scales.{name} must be a finite number > 0, got {v!r}")
        if len(self.scenarios.divisors) != 1:
            raise ValueError(f"TuneConfig: tuning uses one rate divisor, got scenarios.divisors "
                             f"{list(self.scenarios.divisors)}")
        try:
            self.problem()  # the rollout's shape (chunk) and the spec against the controller
        except ValueError as err:
            raise ValueError(f"TuneConfig: {err}") from None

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
        """From a JSON object (:meth:`to_dict`'s keys, all optional, and ``"comment"``); ValueError
        naming the field on an unknown key, a wrong type (``true`` as a number included) or a bad value."""
        if not isinstance(d, dict):
            raise ValueError(f"TuneConfig: a config is a JSON object, got {type(d).__name__}")
        d = dict(d)
        names = [f.name for f in dataclasses.fields(cls)]
        if unknown := sorted(set(d) - set(names) - {"comment"}):
            raise ValueError(f"TuneConfig: unknown field(s) {unknown}; allowed: {names + ['comment']}")
        d.pop("comment", None)
        if "scenarios" in d:
            d["scenarios"] = recovery.checked_scenario_dist(d["scenarios"], "TuneConfig: scenarios")
        if "spec" in d:
            d["spec"] = _spec(d["spec"])
        if "weights" in d:
            weights = _numbers("weights", d["weights"], [f.name for f in dataclasses.fields(loss.Weights)])
            try:
                d["weights"] = loss.Weights(**weights)
            except ValueError as err:
                raise ValueError(f"TuneConfig: weights: {str(err).removeprefix('Weights: ')}") from None
        if "scales" in d:
            d["scales"] = metrics.LossScales(**_numbers("scales", d["scales"], list(metrics.LossScales._fields)))
        return cls(**d)

    @classmethod
    def from_file(cls, path) -> TuneConfig:
        """:meth:`from_dict` of a JSON file; ValueError for a file that is not JSON (OSError as raised)."""
        try:
            doc = json.loads(pathlib.Path(path).read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"TuneConfig: {path} is not valid JSON ({err})") from None
        return cls.from_dict(doc)

    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["scenarios"] = self.scenarios.to_dict()
        d["spec"] = {"fields": [list(f) for f in self.spec.fields], "theta_max": self.spec.theta_max}
        d["weights"] = dataclasses.asdict(self.weights)
        d["scales"] = self.scales._asdict()
        return d

    def checkpoint_config(self, pool_size: int, batch_size: int) -> dict:
        """What a checkpoint of this run records (:func:`gen3jax.tuning.optimize.save_checkpoint`): the
        fields that shape the Adam run, and the pool and batch sizes after rounding to the devices."""
        d = self.to_dict()
        return {**{k: d[k] for k in _CHECKPOINT_FIELDS}, "pool_size": int(pool_size), "batch_size": int(batch_size)}


def _spec(d) -> params.TuneSpec:
    if not isinstance(d, dict) or set(d) - {"fields", "theta_max"}:
        raise ValueError(f"TuneConfig: spec must be a JSON object with 'fields' (a list of [field, grouping]) and "
                         f"'theta_max', got {d!r}")
    fields = d.get("fields", params.TuneSpec.fields)
    if not (isinstance(fields, list | tuple)
            and all(isinstance(f, list | tuple) and all(isinstance(x, str) for x in f) for f in fields)):
        raise ValueError(f"TuneConfig: spec.fields must be a list of [field, grouping] pairs of strings, "
                         f"got {fields!r}")
    if "theta_max" in d and not _is_number(d["theta_max"]):
        raise ValueError(f"TuneConfig: spec.theta_max must be a number > 0, got {d['theta_max']!r}")
    try:
        return params.TuneSpec(**d)
    except ValueError as err:
        raise ValueError(f"TuneConfig: spec: {str(err).removeprefix('TuneSpec: ')}") from None


def _numbers(name: str, d, allowed: list) -> dict:
    """``d`` if it is a JSON object of numbers with keys in ``allowed``; ValueError naming the key otherwise."""
    if not isinstance(d, dict):
        raise ValueError(f"TuneConfig: {name} must be a JSON object with keys among {allowed}, got {d!r}")
    if unknown := sorted(set(d) - set(allowed)):
        raise ValueError(f"TuneConfig: {name}: unknown field(s) {unknown}; allowed: {allowed}")
    for k, v in d.items():
        if not _is_number(v):
            raise ValueError(f"TuneConfig: {name}.{k} must be a number, got {v!r}")
    return d


def _pool(config: TuneConfig, model, seed: int, n: int, n_dev: int) -> sim_scenarios.Scenarios:
    """n scenarios, rounded up to a multiple of the device count (more scenarios, not repeats)."""
    return sim_scenarios.sample(config.scenarios, -(-n // n_dev) * n_dev, seed, model)


def validate_on_simarm(config: TuneConfig, model, controllers: dict) -> dict:
    """Held-out CPU SimArm rollouts of each ``{name: (mode, gains)}``: ``{name: figures}``, the figures the
    trajectory loss and :func:`gen3jax.runtime.metrics.validation_summary` (means over the scenarios)."""
    scn = sim_scenarios.sample(config.scenarios, config.n_val, config.seed + 1, model)
    time_left = config.scenarios.horizon_s - np.asarray(scn.push.onset_s + scn.push.duration_s, float)
    out = {}
    for name, (mode, gains) in controllers.items():
        gains, config_for = recovery.controller_for(model, mode, gains, config.inertia)
        rec = recovery.rollout_records(model, config.scenarios, scn, gains, config_for, backend="cpu")
        m = recovery.score_rollouts(model, scn, rec)
        recj = jax.tree.map(lambda x: jnp.asarray(x, model.dtype), rec)
        terms = jax.vmap(lambda r, s: metrics.rollout_loss_terms(model, r, s.hand.W_p_knots[0], s.push, DT,
                                                                 config.scales))(recj, scn)
        out[name] = dict(trajectory_loss=float(jnp.mean(loss.trajectory_loss(terms, config.weights))),
                         **metrics.validation_summary(m, time_left))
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
    """A tuning run (module docstring); returns the results dict also written to ``results.json``.

    Raises:
      gen3jax.tuning.optimize.CheckpointMismatchError: ``resume`` with a checkpoint in ``out_dir``
        written by another config
        (:func:`gen3jax.tuning.optimize.check_checkpoint_config`), before anything is computed or written.
    """
    out = pathlib.Path(out_dir)
    checkpoint = out / "checkpoint.json"
    mesh = sharding.batch_mesh()
    pool_size = -(-config.n_train // mesh.size) * mesh.size
    batch = None if config.batch is None else -(-config.batch // mesh.size) * mesh.size
    checkpoint_config = config.checkpoint_config(pool_size, pool_size if batch is None else batch)
    if resume and checkpoint.exists():
        optimize.check_checkpoint_config(checkpoint, checkpoint_config)
    writer = jax.process_index() == 0  # several hosts: one writes
    if writer:
        out.mkdir(parents=True, exist_ok=True)
    model = gen3()
    plant = mjx_rollout.make_plant(model)
    base = default_gains(model)
    problem = config.problem()
    pool = _pool(config, model, config.seed, config.n_train, mesh.size)
    pool_s = sharding.shard(pool, mesh)
    plant_r, base_r = sharding.replicate(plant, mesh), sharding.replicate(base, mesh)
    log(f"tuning {[f for f, _ in config.spec.fields]} on {pool.n} scenarios x {config.n_steps} periods, "
        f"{mesh.size} device(s), {config.iterations} iterations")
    t0 = time.perf_counter()
    hist = optimize.adam(problem, plant_r, base_r, pool_s, iterations=config.iterations, lr=config.lr,
                         clip=config.clip, batch=batch, seed=config.seed, checkpoint=checkpoint if writer else None,
                         checkpoint_every=config.checkpoint_every, resume=resume, progress=progress,
                         checkpoint_config=checkpoint_config)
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
        rs = optimize.random_search(problem, plant_r, base_r, pool_s, env_steps=hist.env_steps,
                                    sigma=config.rs_sigma, seed=config.seed, progress=progress)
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
        _add_validation(config, model, controllers, results, log)
        if writer:
            _write_results(out, results)
    return results


def _write_results(out: pathlib.Path, results: dict) -> None:
    write_text_atomic(out / "results.json", json.dumps(results, indent=1, default=float) + "\n")


def _read_json(path: pathlib.Path) -> dict:
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path} is not valid JSON ({err})") from None
    if not isinstance(doc, dict):
        raise ValueError(f"{path} is not a JSON object")
    return doc


def _add_validation(config: TuneConfig, model, controllers: dict, results: dict, log) -> None:
    """:func:`validate_on_simarm` and :func:`compare` into ``results`` (``validation``, ``comparison``)."""
    log(f"validating on the CPU SimArm ({config.n_val} held-out scenarios x {len(controllers)} controllers) ...")
    t0 = time.perf_counter()
    val = validate_on_simarm(config, model, controllers)
    results["validation"] = val
    results["comparison"] = {k: compare(val, k) for k in val if k != "defaults"}
    results["validation_wall_s"] = time.perf_counter() - t0


def validate_run(config: TuneConfig, out_dir, log=print) -> dict:
    """Validate the gains files a run left in ``out_dir`` (``gains_tuned.json``, and
    ``gains_random.json`` where present) as :func:`run` does, and add the result to its
    ``results.json``: for a run stopped during its validation, or tuned on one machine and
    validated on another.

    Raises:
      FileNotFoundError: the run's gains file is missing.
      ValueError: its results.json or checkpoint.json is not a JSON object.
    """
    out = pathlib.Path(out_dir)
    tuned = out / "gains_tuned.json"
    if not tuned.exists():
        raise FileNotFoundError(f"{tuned} not found: run gen3jax tune with --out {out} first")
    if (out / "results.json").exists():
        results = _read_json(out / "results.json")
    else:  # stopped before results.json existed: what the checkpoint has
        doc = _read_json(out / "checkpoint.json") if (out / "checkpoint.json").exists() else {}
        results = dict(config=config.to_dict(), adam=dict(losses=doc.get("losses", []), best_loss=doc.get("best_loss"),
                                                          env_steps=doc.get("env_steps"), wall_s=None))
    model = gen3()
    controllers = {"defaults": ("admittance", default_gains(model)), "paper": ("paper", default_paper_gains(model)),
                   "tuned": ("admittance", load_gains(tuned)[0])}
    if (out / "gains_random.json").exists():
        controllers["random_search"] = ("admittance", load_gains(out / "gains_random.json")[0])
    _add_validation(config, model, controllers, results, log)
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
        width = max(len(k) for k in keys)
        lines.append(f"{'metric':>{width}} " + " ".join(f"{k:>14}" for k in val))
        for k in keys:
            lines.append(f"{k:>{width}} " + " ".join(f"{val[c][k]:>14.4g}" for c in val))
        for name, c in results["comparison"].items():
            lines.append(f"{name}: validation loss {100 * c['change']['trajectory_loss']:+.1f} % vs defaults; "
                         f"worse by > 5 %: {', '.join(c['worse']) or 'none'}")
    return "\n".join(lines)
