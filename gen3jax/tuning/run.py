"""Tune the drag gains through batched MJX rollouts: Adam against CMA-ES and a (1+1)-ES; validate at scale.

A run (:func:`run`, ``gen3jax tune``):

1. draws a training pool and held-out validation scenarios from one :class:`ScenarioDist`
   (seeds ``seed`` and ``seed + 1``; one pool per rate divisor in mode ``"cartesian"``);
2. runs the gradient method (``optimizer``: Adam, optax, with global-norm clipping and an optional
   warm-up + cosine schedule, or L-BFGS with a projected backtracking line search) on the log-space
   gains (:mod:`gen3jax.tuning.params`: the joint-space ``"admittance"`` or the ``"cartesian"``
   controller of issue 11, its guard included) against the batch loss (:mod:`gen3jax.tuning.loss`),
   with truncated back-propagation through time (gradient stopped every ``chunk`` periods) and
   remat, the batch sharded over every visible device; checkpoints every few iterations;
3. runs the derivative-free baselines with the same env-step budget: CMA-ES (``cmaes``) and the
   (1+1)-ES;
4. validates. ``validation="mjx"``: the held-out scenarios batched in MJX on the evaluation plant
   (joint limits as constraints, implicitfast: :func:`gen3jax.sim.mjx_rollout.make_plant` with
   ``limits=True``), the validation loss of each method's best-so-far theta against env-steps (the
   convergence curves, ``curves.png``), ``gradient_over_cmaes_env_steps``, the worst case over hand
   stiffness and feedback delay, then a CPU SimArm spot check of ``cpu_spot`` scenarios
   (:func:`gen3jax.tuning.evaluate.cpu_rollout`). ``validation="cpu"``: the held-out scenarios on the
   CPU SimArm one at a time (:func:`validate_on_simarm`), the hand-set defaults, the report's P-law
   and the tuned gains;
5. writes ``gains_tuned.json`` (Adam: the iterate a held-out selection pool picks, ``select_points``, or
   the lowest training loss), ``gains_cmaes.json``, ``gains_random.json``
   (:func:`gen3jax.control.gains.save_gains`, loadable by ``gen3jax drag --gains`` and ``gen3jax bench
   feel --gains``; each records the control rates it was tuned at, ``meta.control_rates_hz``, and bench
   feel applies it at those only), ``checkpoint.json`` and ``results.json`` to the output directory, each atomically
   (:mod:`gen3jax.files`); ``results.json`` after every stage, so that ``--resume`` skips the stages a
   stopped run finished (and Adam continues from its checkpoint).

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

from gen3jax import types
from gen3jax.control.cartesian import default_cartesian_gains
from gen3jax.control.gains import load_gains, save_gains
from gen3jax.control.joint import default_gains
from gen3jax.control.paper import default_paper_gains
from gen3jax.control.step import ControllerConfig
from gen3jax.files import write_text_atomic
from gen3jax.model import gen3
from gen3jax.runtime import metrics
from gen3jax.sim import mjx_rollout, sharding
from gen3jax.sim import scenarios as sim_scenarios
from gen3jax.sim.plant import DT
from gen3jax.tuning import loss, optimize, params, recovery

LOWER_IS_BETTER = ("trajectory_loss", "trajectory_loss_median", "rollout_tracking_rms_m", "effort_rms_n",
                   "oscillation_m_s", "recovery_time_capped_s", "push_deviation_m", "overshoot_m", "peak_speed_rad_s",
                   "scenarios_beyond_position_limits", "release_motion_m", "release_motion_m_max", "rest_drift_m",
                   "rest_drift_m_max", "trajectory_loss_worst_stiffness", "trajectory_loss_worst_delay",
                   "trajectory_loss_max", "peak_force_n", "peak_force_n_max")
"""Validation figures (:func:`validate_on_simarm`) where lower is better (all but ``success_rate``)."""
INERTIA_MODES = ("diagonal", "scaled_m")
"""Values of :attr:`TuneConfig.inertia` (:class:`gen3jax.control.step.ControllerConfig`)."""
MODES = ("admittance", "cartesian")
"""Values of :attr:`TuneConfig.mode`: the controller tuned."""
VALIDATIONS = ("cpu", "mjx")
"""Values of :attr:`TuneConfig.validation`."""
OPTIMIZERS = ("adam", "lbfgs")
"""Values of :attr:`TuneConfig.optimizer`: the gradient method."""
GRADIENT_LABELS = {"adam": "Adam", "lbfgs": "L-BFGS"}
"""How reports name each of :data:`OPTIMIZERS`."""
STIFFNESS_BINS_N_M = (200.0, 500.0, 1500.0, 5000.0)
"""Edges of the hand-stiffness groups of the worst-case validation figures [N/m]."""
_INTEGERS = {"n_train": 1, "n_val": 1, "seed": 0, "iterations": 1, "chunk": 1, "checkpoint_every": 1,
             "curve_points": 0, "cpu_spot": 0, "select_points": 0}
"""Integer fields of :class:`TuneConfig` and their smallest allowed value."""
_POSITIVE = ("lr", "clip", "rs_sigma", "cmaes_sigma")
_BOOLEANS = ("random_search", "validate", "cmaes", "truncate")
_CHECKPOINT_FIELDS = ("scenarios", "n_train", "seed", "lr", "clip", "batch", "chunk", "spec", "weights", "scales",
                      "inertia", "mode", "schedule", "truncate", "optimizer")
"""The fields that shape the gradient run (a checkpoint records them; the others may change on a resume)."""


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
    """Gradient evaluations (>= 1): Adam's iterations, or L-BFGS's loss-and-gradient evaluations (line-search
    trials included)."""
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
    mode: str = "admittance"
    """The controller tuned, one of :data:`MODES` (``"cartesian"``: issue 11's, with its guard)."""
    schedule: str = "constant"
    """Adam's learning rate, one of :data:`gen3jax.tuning.optimize.SCHEDULES`."""
    cmaes: bool = False
    """Run CMA-ES (the ``cmaes`` library) with the same env-step budget."""
    cmaes_sigma: float = 0.5
    """CMA-ES's initial step in log space (> 0)."""
    cmaes_popsize: int | None = None
    """CMA-ES's population (None: the library's 4 + 3 ln n)."""
    validation: str = "cpu"
    """``"cpu"``: held-out scenarios on the CPU SimArm one at a time; ``"mjx"``: batched in MJX on the plant with
    joint limits, convergence curves and a CPU spot check (module docstring)."""
    curve_points: int = 8
    """Validation losses per method along its run (``validation="mjx"``; 0: the final one only)."""
    cpu_spot: int = 2
    """Held-out scenarios rerun on the CPU SimArm (``validation="mjx"``; 0: none)."""
    curve_n_val: int | None = None
    """Held-out scenarios of the convergence curves (the first ones of the validation set; None: all n_val)."""
    select_points: int = 0
    """Adam's returned theta: 0, the lowest training loss; k >= 1, the lowest loss on a held-out selection pool
    (seed + 2, the training pool's size, not the validation set) of k iterates evenly spaced from theta = 0 (the
    defaults) to the final one (:func:`gen3jax.tuning.optimize.select_iterate`); its env-steps are reported
    apart (``adam.selection.env_steps``), not in the budget the baselines get."""
    optimizer: str = "adam"
    """The gradient method, one of :data:`OPTIMIZERS`: ``"adam"`` (``lr``, ``schedule``, ``clip``, ``batch``) or
    ``"lbfgs"`` (:func:`gen3jax.tuning.optimize.lbfgs`: the whole pool, its own step lengths). Its results
    are under ``adam`` in ``results.json`` either way, with ``optimizer`` saying which."""
    truncate: bool = True
    """Adam's gradient: truncated back-propagation through time (stopped every ``chunk`` periods; False: the
    full gradient, the same compiled function). The whole use needs the full one: its release and rest terms
    depend on the state carried over seconds, and the truncated gradient pointed uphill there (measured)."""

    def __post_init__(self):
        if self.mode == "cartesian" and self.spec == params.TuneSpec():
            object.__setattr__(self, "spec", params.cartesian_spec())
        if self.curve_n_val is not None:
            _check_integer("curve_n_val", self.curve_n_val, 1)
        if self.cmaes_popsize is not None:
            _check_integer("cmaes_popsize", self.cmaes_popsize, 4)  # below 4 CMA-ES's recombination weights fail
        for name, allowed in (("mode", MODES), ("validation", VALIDATIONS), ("schedule", optimize.SCHEDULES),
                              ("optimizer", OPTIMIZERS)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"TuneConfig: {name} must be one of {allowed}, got {getattr(self, name)!r}")
        for name, low in _INTEGERS.items():
            _check_integer(name, getattr(self, name), low)
        if self.batch is not None:
            _check_integer("batch", self.batch, 1)
            if self.optimizer == "lbfgs":
                raise ValueError("TuneConfig: optimizer 'lbfgs' evaluates the whole pool (batch null)")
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
        if len(self.scenarios.divisors) != 1 and self.mode != "cartesian":
            raise ValueError(f"TuneConfig: tuning uses one rate divisor, got scenarios.divisors "
                             f"{list(self.scenarios.divisors)} (several: mode 'cartesian')")
        if len(self.scenarios.divisors) > 1 and self.batch is not None:
            raise ValueError("TuneConfig: several rate divisors train on their whole pools (batch null)")
        try:
            self.problems()  # the rollouts' shapes (chunk) and the spec against the controller
        except ValueError as err:
            raise ValueError(f"TuneConfig: {err}") from None

    @property
    def n_steps(self) -> int:
        return round(self.scenarios.horizon_s / DT)

    def controller(self, divisor: int) -> ControllerConfig:
        """The controller config at a rate divisor."""
        if self.mode == "cartesian":
            return ControllerConfig(mode="cartesian", dt=divisor * DT)
        return ControllerConfig(inertia=self.inertia, dt=divisor * DT)

    def base_gains(self, model):
        """The gains theta = 0 stands for: the hand-set defaults (mode ``"cartesian"``: of the first divisor's rate)."""
        if self.mode == "cartesian":
            return default_cartesian_gains(model, int(self.scenarios.divisors[0]) * DT)
        return default_gains(model)

    def problems(self) -> tuple:
        """One :class:`gen3jax.tuning.optimize.Problem` per rate divisor."""
        return tuple(self._problem(int(d)) for d in self.scenarios.divisors)

    def problem(self) -> optimize.Problem:
        return self._problem(int(self.scenarios.divisors[0]))

    def _problem(self, divisor: int) -> optimize.Problem:
        chunk = min(self.chunk, self.n_steps)
        cfg = mjx_rollout.RolloutConfig(n_steps=self.n_steps, divisor=divisor, controller=self.controller(divisor),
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
            spec_doc = d["spec"]
            if d.get("mode") == "cartesian" and isinstance(spec_doc, dict) and "kind" not in spec_doc:
                spec_doc = {**spec_doc, "kind": "cartesian"}
            d["spec"] = _spec(spec_doc)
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
        d["spec"] = {"fields": [list(f) for f in self.spec.fields], "theta_max": self.spec.theta_max,
                     **({"kind": self.spec.kind} if self.spec.kind != "admittance" else {}),
                     **({"caps": {f: list(v) for f, v in self.spec.caps}} if self.spec.caps else {})}
        d["weights"] = dataclasses.asdict(self.weights)
        d["scales"] = self.scales._asdict()
        return d

    def checkpoint_config(self, pool_size: int, batch_size: int) -> dict:
        """What a checkpoint of this run records (:func:`gen3jax.tuning.optimize.save_checkpoint`): the
        fields that shape the Adam run, and the pool and batch sizes after rounding to the devices."""
        d = self.to_dict()
        keys = [k for k in _CHECKPOINT_FIELDS if k != "optimizer" or d[k] != "adam"]  # Adam's records predate it
        return {**{k: d[k] for k in keys}, "pool_size": int(pool_size), "batch_size": int(batch_size)}


def _spec(d) -> params.TuneSpec:
    if not isinstance(d, dict) or set(d) - {"fields", "theta_max", "kind", "caps"}:
        raise ValueError(f"TuneConfig: spec must be a JSON object with 'fields' (a list of [field, grouping]) and "
                         f"'theta_max' (and 'kind', 'caps'), got {d!r}")
    if "caps" in d:
        caps = d["caps"]
        if not isinstance(caps, dict) or not all(isinstance(v, list) for v in caps.values()):
            raise ValueError(f"TuneConfig: spec.caps must be a JSON object of lists (field: [cap per group or null]), "
                             f"got {caps!r}")
        d = {**d, "caps": tuple((f, tuple(v)) for f, v in caps.items())}
    fields = d.get("fields", params.TuneSpec.fields)
    if not (isinstance(fields, list | tuple)
            and all(isinstance(f, list | tuple) and all(isinstance(x, str) for x in f) for f in fields)):
        raise ValueError(f"TuneConfig: spec.fields must be a list of [field, grouping] pairs of strings, "
                         f"got {fields!r}")
    if "theta_max" in d and not _is_number(d["theta_max"]):
        raise ValueError(f"TuneConfig: spec.theta_max must be a number > 0, got {d['theta_max']!r}")
    if d.get("kind") == "cartesian" and "fields" not in d:
        d = {**d, "fields": params.CARTESIAN_FIELDS}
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


def _pools(config: TuneConfig, model, seed: int, n: int, n_dev: int) -> tuple:
    """One pool per rate divisor (n split evenly, each rounded up to the devices; the first divisor draws with
    ``seed`` as a one-divisor run does)."""
    divisors = config.scenarios.divisors
    if len(divisors) == 1:
        return (_pool(config, model, seed, n, n_dev),)
    per = -(-n // len(divisors))
    return tuple(sim_scenarios.sample(dataclasses.replace(config.scenarios, divisors=(int(d),)),
                                      -(-per // n_dev) * n_dev, seed + 1000 * k, model)
                 for k, d in enumerate(divisors))


def _controllers(config: TuneConfig, model, tuned: dict) -> dict:
    """``{name: (mode, gains)}``: the hand-set defaults (and the P-law for the CPU validation), then ``tuned``."""
    mode = "cartesian" if config.mode == "cartesian" else "admittance"
    out = {"defaults": (mode, config.base_gains(model))}
    if config.validation == "cpu":
        out["paper"] = ("paper", default_paper_gains(model))
    return {**out, **{k: (mode, g) for k, g in tuned.items()}}


def _config_for(config: TuneConfig, mode: str):
    if mode == "paper":
        return lambda divisor: ControllerConfig(mode="paper", dt=divisor * DT)
    return config.controller


def validate_on_simarm(config: TuneConfig, model, controllers: dict) -> dict:
    """Held-out CPU SimArm rollouts of each ``{name: (mode, gains)}``: ``{name: figures}``, the figures the
    trajectory loss and :func:`gen3jax.runtime.metrics.validation_summary` (means over the scenarios)."""
    scn = sim_scenarios.sample(config.scenarios, config.n_val, config.seed + 1, model)
    return {name: _figures(config, model, scn, recovery.rollout_records(
        model, config.scenarios, scn, gains, _config_for(config, mode), backend="cpu"))[0]
        for name, (mode, gains) in controllers.items()}


def _figures(config: TuneConfig, model, scn, rec) -> tuple[dict, np.ndarray]:
    """``(figures, per-scenario trajectory loss (n,))`` of records ``rec`` of the scenarios ``scn``: the mean
    loss, its median (the typical scenario: a tail of costly ones carries much of the mean), its worst
    group over hand stiffness and delay and its largest scenario, the mean split by term (``loss_<term>``,
    :func:`gen3jax.tuning.loss.term_contributions`: they sum to the mean) and every figure of
    :func:`gen3jax.runtime.metrics.validation_summary`."""
    time_left = config.scenarios.horizon_s - np.asarray(scn.push.onset_s + scn.push.duration_s, float)
    m = recovery.score_rollouts(model, scn, rec)
    recj = jax.tree.map(lambda x: jnp.asarray(x, model.dtype), rec)
    terms = loss.scenario_terms(model, DT, recj, scn, config.scales)
    per = np.asarray(loss.trajectory_loss(terms, config.weights), float)
    worst = metrics.worst_group(per, _groups_of(scn))
    split = loss.term_contributions(terms, config.weights)
    figures = dict(trajectory_loss=float(np.mean(per)), trajectory_loss_median=float(np.median(per)),
                   trajectory_loss_worst_stiffness=worst["hand_stiffness"]["mean"],
                   trajectory_loss_worst_delay=worst["delay"]["mean"], trajectory_loss_max=float(np.max(per)),
                   **{f"loss_{k}": float(np.mean(v)) for k, v in split.items()},
                   **metrics.validation_summary(m, time_left))
    return figures, per


def _groups_of(scn) -> dict:
    """Group labels of the held-out scenarios: hand stiffness (:data:`STIFFNESS_BINS_N_M`) and delay [periods]."""
    k = np.asarray(scn.hand.stiffness, float)
    edges = STIFFNESS_BINS_N_M
    i = np.clip(np.searchsorted(edges, k, side="right") - 1, 0, len(edges) - 2)
    return {"hand_stiffness": np.array([f"{edges[j]:g}-{edges[j + 1]:g} N/m" for j in i]),
            "delay": np.array([f"{int(d)} ms" for d in np.asarray(scn.delay)])}


class _MjxValidation:
    """The held-out scenarios batched in MJX on the evaluation plant (joint limits, implicitfast); forward only."""

    def __init__(self, config: TuneConfig, model, n: int | None = None):
        self.config, self.model = config, model
        self.scn = sim_scenarios.sample(config.scenarios, config.n_val, config.seed + 1, model)
        if n is not None and n < self.scn.n:
            self.scn = sim_scenarios.take(self.scn, np.arange(n))
        self.plant = mjx_rollout.make_plant(model, limits=True)
        self.wall_s = 0.0

    def records(self, mode: str, gains):
        t0 = time.perf_counter()
        rec = recovery.rollout_records(self.model, self.config.scenarios, self.scn, gains,
                                       _config_for(self.config, mode), backend="mjx", plant=self.plant)
        self.wall_s += time.perf_counter() - t0
        return rec

    def figures(self, mode: str, gains) -> tuple[dict, np.ndarray]:
        return _figures(self.config, self.model, self.scn, self.records(mode, gains))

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


def env_steps_to_reach(curve: list, target: float):
    """The env-steps of the first point of ``curve`` (``[[env_steps, loss], ...]``) at or below ``target``;
    None if none."""
    for steps, value in curve:
        if value <= target:
            return steps
    return None


def gradient_over_cmaes(results: dict):
    """``gradient_over_cmaes_env_steps``: env-steps the gradient's validation curve needs to reach CMA-ES's best
    validation loss, over the env-steps CMA-ES needed for it; None without both curves, ``inf`` if the gradient
    never reaches it; also None where CMA-ES found nothing better than the curves' common start (theta = 0
    at 0 env-steps, the defaults): there is no best of its own to reach (and the defaults reach it at 0)."""
    curves = results.get("curves", {})
    start = [v for s, v in curves.get("cmaes", []) if s == 0]
    adam = [p for p in curves.get("adam", []) if p[0] > 0]
    cmaes = [p for p in curves.get("cmaes", []) if p[0] > 0]
    if not adam or not cmaes:
        return None
    best = min(v for _, v in cmaes)
    if start and best >= start[0]:
        return None
    cm = env_steps_to_reach(cmaes, best)
    ad = env_steps_to_reach(adam, best)
    return math.inf if ad is None else ad / cm


def curve_points(trace: list, k: int) -> list[int]:
    """Indices into an optimiser's trace (``[(env_steps, best theta so far), ...]``) where its best theta
    changed, the first entry included: up to ``k`` of them (evenly spaced, the last change included, where
    there are more), so that a best-so-far curve is exact between its points."""
    changes = [i for i in range(len(trace)) if i == 0 or trace[i][1] != trace[i - 1][1]]
    if len(changes) <= max(1, k):
        return changes
    if k <= 1:
        return changes[-1:]
    return sorted({changes[round(i * (len(changes) - 1) / (k - 1))] for i in range(k)})


def _curve(config: TuneConfig, val: _MjxValidation, mode: str, base, trace: list, log, seen: dict) -> list:
    """``[[env_steps, validation loss], ...]`` of an optimiser's best theta so far: theta = 0 at 0 env-steps,
    then at :func:`curve_points` (``curve_points`` of the config), then the trace's last env-steps with the
    last point's loss. ``seen``: losses by theta (JSON text), shared by the methods: a theta is evaluated once."""
    theta0 = params.theta_to_json(config.spec.init(val.model.dtype))
    points = [(0, theta0)] + [trace[i] for i in curve_points(trace, max(1, config.curve_points))] if trace else []
    out = []
    for steps, theta_json in points:
        key = json.dumps(theta_json, sort_keys=True)
        if key not in seen:
            theta = params.theta_from_json(config.spec, theta_json, val.model.dtype)
            seen[key] = val.loss(mode, params.checked_gains(config.spec, base, theta))
        out.append([int(steps), seen[key]])
    if trace and out and int(trace[-1][0]) > out[-1][0]:
        out.append([int(trace[-1][0]), out[-1][1]])
    log(f"  curve: {', '.join(f'{s}: {v:.4g}' for s, v in out)}")
    return out


def _add_curves(config: TuneConfig, curve_val: _MjxValidation, mode: str, base, results: dict, log) -> None:
    """``curves`` (every method with a trace in ``results``), ``curve_scenarios`` and
    ``gradient_over_cmaes_env_steps`` into ``results``."""
    results["curves"], seen = {}, {}
    for name in ("adam", "cmaes", "random_search"):
        trace = results.get(name, {}).get("trace", [])
        if config.curve_points and trace:
            log(f"  {name}:")
            results["curves"][name] = _curve(config, curve_val, mode, base, trace, log, seen)
    results["curve_scenarios"] = curve_val.scn.n
    results["gradient_over_cmaes_env_steps"] = gradient_over_cmaes(results)


def recompute_curves(config: TuneConfig, out_dir, log=print, model=None) -> dict:
    """The convergence curves (:func:`_curve`) and ``gradient_over_cmaes_env_steps`` of a finished run in
    ``out_dir`` again, from the traces in its ``results.json``, on the config's ``curve_n_val`` held-out
    scenarios; the rest of ``results.json`` (the validation included) is kept. ``gen3jax tune
    --curves-only``.

    Raises:
      FileNotFoundError: no ``results.json`` in ``out_dir``.
      ValueError: it is not a JSON object, or holds no trace.
    """
    out = pathlib.Path(out_dir)
    if not (out / "results.json").exists():
        raise FileNotFoundError(f"{out / 'results.json'} not found: run gen3jax tune --out {out} first")
    results = _read_json(out / "results.json")
    if not any(results.get(k, {}).get("trace") for k in ("adam", "cmaes", "random_search")):
        raise ValueError(f"{out / 'results.json'} holds no optimiser trace to draw curves from")
    model = gen3() if model is None else model
    mode = "cartesian" if config.mode == "cartesian" else "admittance"
    log(f"convergence curves in MJX ({config.curve_n_val or config.n_val} held-out scenarios) ...")
    t0 = time.perf_counter()
    _add_curves(config, _MjxValidation(config, model, config.curve_n_val), mode, config.base_gains(model), results,
                log)
    results["curves_wall_s"] = time.perf_counter() - t0
    if jax.process_index() == 0:
        plot_curves(results, out / "curves.png")
        _write_results(out, results)
    return results


def plot_curves(results: dict, path) -> pathlib.Path:
    """Validation loss against env-steps of every method (one PNG), with Adam's returned iterate where a
    selection pool picked it (``adam.selection``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4))
    gradient = GRADIENT_LABELS.get(results.get("adam", {}).get("optimizer", "adam"), "Adam")
    labels = {"adam": f"{gradient} (gradient)", "cmaes": "CMA-ES", "random_search": "(1+1)-ES"}
    for name, curve in results.get("curves", {}).items():
        x, y = zip(*curve, strict=True)
        ax.plot(x, y, marker="o", label=labels.get(name, name))
    sel, adam, val = results.get("adam", {}).get("selection"), results.get("adam", {}), results.get("validation", {})
    if sel and "tuned" in val and adam.get("losses"):  # the returned iterate (its env-steps: iterations spent)
        ax.plot([sel["chosen"] * adam["env_steps"] / len(adam["losses"])], [val["tuned"]["trajectory_loss"]], "*",
                ms=14, color="C0", label=f"{gradient}, returned (selection pool)")
    if "validation" in results and "defaults" in results["validation"]:
        ax.axhline(results["validation"]["defaults"]["trajectory_loss"], color="gray", ls="--", label="defaults")
    ax.set(xlabel="env-steps (scenario x 1 ms periods)", ylabel="held-out validation loss",
           title="Convergence at equal env-steps")
    ax.set_yscale("log")
    ax.legend()
    fig.tight_layout()
    path = pathlib.Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def run(config: TuneConfig, out_dir, *, resume: bool = False, progress: bool = True, log=print, model=None) -> dict:
    """A tuning run (module docstring); returns the results dict also written to ``results.json``.

    ``model``: the arm (default ``gen3()``), a declared tool included: the plant and the controller both
    carry it (an undeclared tool is the scenarios' ``tool_mass``).

    Raises:
      gen3jax.tuning.optimize.CheckpointMismatchError: ``resume`` with a checkpoint in ``out_dir``
        written by another config
        (:func:`gen3jax.tuning.optimize.check_checkpoint_config`), before anything is computed or written.
    """
    out = pathlib.Path(out_dir)
    checkpoint = out / "checkpoint.json"
    model = gen3() if model is None else model
    base = config.base_gains(model)
    config.spec.bounds(base)  # a cap below the defaults: ValueError before anything is written
    mesh = sharding.batch_mesh()
    pool_size = -(-config.n_train // mesh.size) * mesh.size
    batch = None if config.batch is None else -(-config.batch // mesh.size) * mesh.size
    checkpoint_config = config.checkpoint_config(pool_size, pool_size if batch is None else batch)
    if resume and checkpoint.exists():
        optimize.check_checkpoint_config(checkpoint, checkpoint_config)
    writer = jax.process_index() == 0  # several hosts: one writes
    if writer:
        out.mkdir(parents=True, exist_ok=True)
    previous = {}
    if resume and (out / "results.json").exists() and checkpoint.exists():
        previous = _read_json(out / "results.json")  # the stages a stopped run finished (the same config)
    plant = mjx_rollout.make_plant(model)
    problems = config.problems()
    pools = _pools(config, model, config.seed, config.n_train, mesh.size)
    pools_s = tuple(sharding.shard(p, mesh) for p in pools)
    plant_r, base_r = sharding.replicate(plant, mesh), sharding.replicate(base, mesh)
    one = len(problems) == 1
    prob, pool_arg = (problems[0], pools_s[0]) if one else (problems, pools_s)
    log(f"tuning {config.mode} {[f for f, _ in config.spec.fields]} ({config.spec.size()} parameters) on "
        f"{sum(p.n for p in pools)} scenarios x {config.n_steps} periods (divisors "
        f"{list(config.scenarios.divisors)}), {mesh.size} device(s), {config.iterations} iterations")
    t0 = time.perf_counter()
    if config.optimizer == "lbfgs":
        hist = optimize.lbfgs(prob, plant_r, base_r, pool_arg, evaluations=config.iterations,
                              checkpoint=checkpoint if writer else None, resume=resume, progress=progress,
                              checkpoint_config=checkpoint_config, truncate=config.truncate)
    else:
        hist = optimize.adam(prob, plant_r, base_r, pool_arg, iterations=config.iterations, lr=config.lr,
                             clip=config.clip, batch=batch, seed=config.seed, checkpoint=checkpoint if writer else None,
                             checkpoint_every=config.checkpoint_every, resume=resume, progress=progress,
                             checkpoint_config=checkpoint_config, schedule=config.schedule, truncate=config.truncate)
    results = dict(config=config.to_dict(), devices=mesh.size, device=str(jax.devices()[0].device_kind),
                   adam=dict(_history(hist, time.perf_counter() - t0), optimizer=config.optimizer))
    if "adam" in previous and previous["adam"].get("trace") and len(previous["adam"]["losses"]) == len(hist.loss):
        results["adam"] = previous["adam"]  # a resumed run keeps the trace of the iterations before the stop
    theta_adam = hist.theta
    if config.select_points and hist.iterates:
        sel = results["adam"].get("selection")
        if not (sel and sel.get("n_iterates") == len(hist.iterates) and sel.get("points") == config.select_points):
            t1 = time.perf_counter()  # (a resumed run whose Adam stage had finished keeps its selection)
            sel_pools = tuple(sharding.shard(p, mesh) for p in _pools(config, model, config.seed + 2, config.n_train,
                                                                        mesh.size))
            sel = optimize.select_iterate(prob, plant_r, base_r, sel_pools[0] if one else sel_pools, hist.iterates,
                                          config.select_points)
            sel = dict(sel, n_iterates=len(hist.iterates), points=config.select_points,
                       wall_s=time.perf_counter() - t1)
            results["adam"]["selection"] = sel
        theta_adam = params.theta_from_json(config.spec, sel["theta"], model.dtype)
        log(f"{GRADIENT_LABELS[config.optimizer]} selection (held-out pool, seed {config.seed + 2}): iterates "
            f"{sel['iterations']} -> losses "
            f"{', '.join(f'{v:.4g}' for v in sel['losses'])}; returned iterate {sel['chosen']}")
    tuned = params.checked_gains(config.spec, base, theta_adam)
    rates = [1.0 / (int(d) * DT) for d in config.scenarios.divisors]
    if writer:
        label = GRADIENT_LABELS[config.optimizer]
        save_gains(out / "gains_tuned.json", tuned, meta=dict(source=f"gen3jax tune ({label}, {config.mode})",
                                                              best_train_loss=hist.best_loss, env_steps=hist.env_steps,
                                                              theta=params.theta_to_json(theta_adam),
                                                              control_rates_hz=rates,
                                                              selected_iterate=results["adam"].get(
                                                                  "selection", {}).get("chosen")))
        _write_results(out, results)
    tuned_all = {"tuned": tuned}
    baselines = (("cmaes", config.cmaes, "gains_cmaes.json", "CMA-ES"),
                 ("random_search", config.random_search, "gains_random.json", "(1+1)-ES"))
    for name, wanted, filename, label in baselines:
        if not wanted or hist.env_steps <= 0:
            continue
        if name in previous and previous[name].get("env_steps") == hist.env_steps:
            results[name] = previous[name]
            theta = params.theta_from_json(config.spec, results[name]["theta"], model.dtype)
        else:
            t0 = time.perf_counter()
            if name == "cmaes":
                h = optimize.cmaes_search(prob, plant_r, base_r, pool_arg, env_steps=hist.env_steps,
                                          sigma=config.cmaes_sigma, popsize=config.cmaes_popsize, seed=config.seed,
                                          progress=progress)
            else:
                h = optimize.random_search(prob, plant_r, base_r, pool_arg, env_steps=hist.env_steps,
                                           sigma=config.rs_sigma, seed=config.seed, progress=progress)
            results[name] = _history(h, time.perf_counter() - t0)
            theta = h.theta
        gains = params.checked_gains(config.spec, base, theta)
        tuned_all[name] = gains
        if writer:
            save_gains(out / filename, gains, meta=dict(source=f"gen3jax tune ({label}, {config.mode})",
                                                        best_train_loss=results[name]["best_loss"],
                                                        env_steps=results[name]["env_steps"],
                                                        control_rates_hz=rates))
            _write_results(out, results)  # before the validation: a run stopped there keeps its tuning results
    if config.validate:
        if config.validation == "mjx":
            _add_mjx_validation(config, model, base, tuned_all, results, log)
            if writer:
                plot_curves(results, out / "curves.png")
        else:
            _add_validation(config, model, _controllers(config, model, tuned_all), results, log)
        if writer:
            _write_results(out, results)
    return results


def _history(h: optimize.History, wall_s: float) -> dict:
    return dict(losses=h.loss, best_loss=h.best_loss, env_steps=h.env_steps, wall_s=wall_s,
                theta=params.theta_to_json(h.theta), trace=[[int(k), t] for k, t in h.trace])


def _add_mjx_validation(config: TuneConfig, model, base, tuned: dict, results: dict, log) -> None:
    """Curves, figures and comparison on the MJX evaluation plant, the ratio, and the CPU spot check."""
    mode = "cartesian" if config.mode == "cartesian" else "admittance"
    log(f"validating in MJX ({config.n_val} held-out scenarios, joint limits as constraints) ...")
    t0 = time.perf_counter()
    val = _MjxValidation(config, model)
    curve_val = val if config.curve_n_val is None else _MjxValidation(config, model, config.curve_n_val)
    curve_val.plant = val.plant
    _add_curves(config, curve_val, mode, base, results, log)
    figures, per, walls = {}, {}, {}
    for name, gains in {"defaults": base, **tuned}.items():
        t1 = time.perf_counter()
        figures[name], per[name] = val.figures(mode, gains)
        walls[name] = time.perf_counter() - t1
    results["validation"] = figures
    results["validation_per_scenario"] = {k: v.tolist() for k, v in per.items()}
    results["validation_groups"] = {k: v.tolist() for k, v in _groups_of(val.scn).items()}
    results["comparison"] = {k: compare(figures, k) for k in figures if k != "defaults"}
    results["validation_backend"] = "mjx, joint limits as constraints (implicitfast)"
    results["validation_wall_s"] = time.perf_counter() - t0
    results["validation_rollout_wall_s"] = val.wall_s + (curve_val.wall_s if curve_val is not val else 0.0)
    results["validation_wall_s_per_controller"] = walls  # all n_val scenarios, rollouts and figures, one controller
    if config.cpu_spot:
        t0 = time.perf_counter()
        k = min(config.cpu_spot, val.scn.n)
        spot = {name: _spot_check(config, model, val.scn, k, mode, gains, per[name])
                for name, gains in {"defaults": base, "tuned": tuned["tuned"]}.items()}
        results["cpu_spot_check"] = dict(scenarios=k, wall_s=time.perf_counter() - t0, **spot)


def _spot_check(config: TuneConfig, model, scn, k: int, mode: str, gains, mjx_loss) -> dict:
    """The first ``k`` held-out scenarios on the CPU SimArm through ``run_loop``: their trajectory losses beside
    the MJX evaluation plant's, or why the loop stopped the arm (its plausibility checks, which the MJX
    rollout does not apply)."""
    cpu, stopped = [], {}
    for i in range(k):
        part = sim_scenarios.take(scn, np.arange(i, i + 1))
        try:
            rec = recovery.rollout_records(model, config.scenarios, part, gains, _config_for(config, mode),
                                           backend="cpu")
            cpu.append(float(_figures(config, model, part, rec)[1][0]))
        except types.SafetyError as err:
            cpu.append(None)
            stopped[str(i)] = str(err)
    diffs = [abs(c - m) for c, m in zip(cpu, mjx_loss[:k], strict=True) if c is not None]
    return dict(cpu=cpu, mjx=[float(x) for x in mjx_loss[:k]], max_abs_diff=max(diffs) if diffs else None,
                stopped=stopped)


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


def validate_run(config: TuneConfig, out_dir, log=print, model=None) -> dict:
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
    model = gen3() if model is None else model
    files = {"tuned": tuned, "cmaes": out / "gains_cmaes.json", "random_search": out / "gains_random.json"}
    gains = {k: load_gains(f, model.dtype)[0] for k, f in files.items() if f.exists()}
    if config.validation == "mjx":
        _add_mjx_validation(config, model, config.base_gains(model), gains, results, log)
        if jax.process_index() == 0:
            plot_curves(results, out / "curves.png")
    else:
        _add_validation(config, model, _controllers(config, model, gains), results, log)
    if jax.process_index() == 0:
        _write_results(out, results)
    return results


def report(results: dict) -> str:
    """A text summary of :func:`run`'s results."""
    a = results["adam"]
    wall = "" if a.get("wall_s") is None else f", {a['wall_s']:.0f} s"
    gradient = GRADIENT_LABELS.get(a.get("optimizer", "adam"), "Adam")
    lines = []
    if a.get("losses"):
        lines.append(f"{gradient}: train loss {a['losses'][0]:.4g} -> best {a['best_loss']:.4g} "
                     f"({a['env_steps']} env-steps{wall})")
    if a.get("selection"):
        sel = a["selection"]
        lines.append(f"{gradient} selection (held-out pool, {sel['env_steps']} env-steps apart from the budget): "
                     f"iterates {sel['iterations']}, losses {', '.join(f'{v:.4g}' for v in sel['losses'])}; "
                     f"returned iterate {sel['chosen']}")
    for name, label in (("cmaes", "CMA-ES"), ("random_search", "random search")):
        if name in results:
            r = results[name]
            lines.append(f"{label}: train loss {r['losses'][0]:.4g} -> best {r['best_loss']:.4g} "
                         f"({r['env_steps']} env-steps, {r['wall_s']:.0f} s)")
    val = results.get("validation")
    if val:
        keys = list(next(iter(val.values())))
        backend = results.get("validation_backend", "the CPU SimArm")
        lines.append(f"validation on {backend} (held-out scenarios):")
        width = max(len(k) for k in keys)
        lines.append(f"{'metric':>{width}} " + " ".join(f"{k:>14}" for k in val))
        for k in keys:
            lines.append(f"{k:>{width}} " + " ".join(f"{val[c][k]:>14.4g}" for c in val))
        for name, c in results["comparison"].items():
            lines.append(f"{name}: validation loss {100 * c['change']['trajectory_loss']:+.1f} % vs defaults; "
                         f"worse by > 5 %: {', '.join(c['worse']) or 'none'}")
    if results.get("gradient_over_cmaes_env_steps") is not None:
        lines.append(f"gradient_over_cmaes_env_steps: {results['gradient_over_cmaes_env_steps']:.3g} (env-steps "
                     f"{gradient} needs to reach CMA-ES's best validation loss, over CMA-ES's own)")
    if "cpu_spot_check" in results:
        c = results["cpu_spot_check"]
        for name in ("defaults", "tuned"):
            d = c[name]
            diff = "--" if d["max_abs_diff"] is None else f"{d['max_abs_diff']:.3g}"
            lines.append(f"CPU SimArm spot check, {name} ({c['scenarios']} scenarios): |loss CPU - loss MJX| <= "
                         f"{diff}; the loop stopped the arm in {len(d['stopped'])}")
    return "\n".join(lines)
