"""The config of a tuning run: nested frozen records, checked when built or loaded, and their JSON form.

A :class:`TuneConfig` is five records, and its JSON object (``configs/tune_*.json``) nests the same way:

- ``problem`` (:class:`ProblemConfig`): the controller tuned, the scenarios, the tuned parameters, the loss's
  weights and scales, the training pool's size, the seed and the rollouts' chunk;
- ``optimizer`` (:class:`OptimizerConfig`): the gradient method, Adam's or L-BFGS's options, the selection of
  its returned iterate;
- ``baselines`` (:class:`BaselineConfig`): CMA-ES and the (1+1)-ES;
- ``validation`` (:class:`ValidationConfig`): the held-out scenarios, where they run, the CPU spot check;
- ``curves`` (:class:`CurveConfig`): the convergence curves and the checkpoints.

The older, flat form (every field at the top level, as the runs committed under ``results/tuning/`` record
it) still loads: :func:`nest_flat` converts it, :meth:`TuneConfig.to_flat` is its inverse, and a
checkpoint records the flat names (:meth:`TuneConfig.checkpoint_config`), so a committed run resumes.
A bad field: ValueError ``"TuneConfig: <record>.<field> must be ..."``, before anything is computed.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import sys

from gen3jax.control.laws import get_law, tunable_laws
from gen3jax.control.step import ControllerConfig
from gen3jax.sim import mjx_rollout
from gen3jax.sim import scenarios as sim_scenarios
from gen3jax.sim.plant import DT
from gen3jax.tuning import gradient, loss, optimize, params
from gen3jax.tuning.terms import LossScales


def default_config_path() -> pathlib.Path:
    """``configs/tune_default.json`` of a source checkout, else the copy ``pip install`` puts under
    ``<prefix>/share/gen3jax/configs`` (``data-files`` in ``pyproject.toml``)."""
    checkout = pathlib.Path(__file__).resolve().parents[2] / "configs" / "tune_default.json"
    installed = pathlib.Path(sys.prefix) / "share" / "gen3jax" / "configs" / "tune_default.json"
    return checkout if checkout.is_file() or not installed.is_file() else installed


DEFAULT_CONFIG = default_config_path()
"""The committed default run (the Cartesian law, guard included): what ``gen3jax tune`` runs without ``--config``."""
INERTIA_MODES = ("diagonal", "scaled_m")
"""Values of :attr:`ProblemConfig.inertia` (:class:`gen3jax.control.step.ControllerConfig`)."""
MODES = tunable_laws()
"""Values of :attr:`ProblemConfig.mode`: the law tuned (those with a ``tuning`` record)."""
VALIDATIONS = ("cpu", "mjx")
"""Values of :attr:`ValidationConfig.backend`."""
OPTIMIZERS = ("adam", "lbfgs")
"""Values of :attr:`OptimizerConfig.method`: the gradient method."""
GRADIENT_LABELS = {"adam": "Adam", "lbfgs": "L-BFGS"}
"""How reports name each of :data:`OPTIMIZERS`."""


def _is_number(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _check_integer(name: str, v, low: int) -> None:
    if isinstance(v, bool) or not isinstance(v, int) or v < low:
        raise ValueError(f"TuneConfig: {name} must be an integer >= {low}, got {v!r}")


def _check(record, group: str, integers=None, positive=(), booleans=(), choices=None, optional=None) -> None:
    """The checks of one record's fields: ``integers`` and ``optional`` (integers or None) ``{field: lowest}``,
    ``positive`` and ``booleans`` field names, ``choices`` ``{field: allowed values}``; ValueError
    ``"TuneConfig: <group>.<field> ..."`` naming the first bad one."""
    integers, choices, optional = integers or {}, choices or {}, optional or {}
    for name, allowed in choices.items():
        if getattr(record, name) not in allowed:
            raise ValueError(f"TuneConfig: {group}.{name} must be one of {allowed}, got {getattr(record, name)!r}")
    for name, low in integers.items():
        _check_integer(f"{group}.{name}", getattr(record, name), low)
    for name, low in optional.items():
        if getattr(record, name) is not None:
            _check_integer(f"{group}.{name}", getattr(record, name), low)
    for name in positive:
        v = getattr(record, name)
        if not (_is_number(v) and math.isfinite(v) and v > 0):
            raise ValueError(f"TuneConfig: {group}.{name} must be a finite number > 0, got {v!r}")
    for name in booleans:
        if not isinstance(getattr(record, name), bool):
            raise ValueError(f"TuneConfig: {group}.{name} must be true or false, got {getattr(record, name)!r}")


@dataclasses.dataclass(frozen=True)
class ProblemConfig:
    """What is tuned against what: the controller, the scenarios, the parameters, the loss, the pool, the seed."""

    mode: str = "admittance"
    """The law tuned, one of :data:`MODES` (``"cartesian"``: the Cartesian admittance, its guard included)."""
    scenarios: sim_scenarios.ScenarioDist = sim_scenarios.ScenarioDist()
    """Training and validation scenarios (one rate divisor; several for a law with ``tuning.multirate``, the
    Cartesian one)."""
    spec: params.TuneSpec = params.TuneSpec()
    """The tuned parameters (left at the joint-space default: the law's own, :func:`params.law_spec`)."""
    weights: loss.Weights = loss.Weights()
    scales: LossScales = LossScales()
    inertia: str = "diagonal"
    """Virtual inertia of the joint-space controller, one of :data:`INERTIA_MODES`."""
    n_train: int = 8
    """Training pool (>= 1; rounded up to a multiple of the device count)."""
    seed: int = 0
    """Seed of the training pool and batches (>= 0); the validation draws with seed + 1, the selection seed + 2."""
    chunk: int = 100
    """Physics periods per chunk of truncated BPTT (>= 1; must divide the horizon's periods)."""

    def __post_init__(self):
        _check(self, "problem", integers={"n_train": 1, "seed": 0, "chunk": 1},
               choices={"mode": tunable_laws(), "inertia": INERTIA_MODES})
        if self.spec == params.TuneSpec():
            object.__setattr__(self, "spec", params.law_spec(self.mode))
        for name, kind in (("scenarios", sim_scenarios.ScenarioDist), ("spec", params.TuneSpec),
                           ("weights", loss.Weights), ("scales", LossScales)):
            if not isinstance(v := getattr(self, name), kind):
                raise ValueError(f"TuneConfig: problem.{name} must be a {kind.__name__}, got {type(v).__name__}")
        for name, v in self.scales._asdict().items():
            if not (_is_number(v) and math.isfinite(v) and v > 0):
                raise ValueError(f"TuneConfig: problem.scales.{name} must be a finite number > 0, got {v!r}")
        if len(self.scenarios.divisors) != 1 and not get_law(self.mode).tuning.multirate:
            several = [name for name in MODES if get_law(name).tuning.multirate]
            raise ValueError(f"TuneConfig: tuning uses one rate divisor, got problem.scenarios.divisors "
                             f"{list(self.scenarios.divisors)} (several: mode {' or '.join(map(repr, several))})")
        try:
            self.problems()  # the rollouts' shapes (chunk) and the spec against the controller
        except ValueError as err:
            raise ValueError(f"TuneConfig: problem: {err}") from None

    @property
    def n_steps(self) -> int:
        """Physics periods of the horizon."""
        return round(self.scenarios.horizon_s / DT)

    def controller(self, divisor: int) -> ControllerConfig:
        """The controller config at a rate divisor."""
        return mjx_rollout.rollout_controller(self.mode, self.inertia, divisor * DT)

    def base_gains(self, model):
        """The gains theta = 0 stands for: the law's hand-set defaults at the first divisor's rate."""
        return get_law(self.mode).default_gains(model, int(self.scenarios.divisors[0]) * DT)

    def problems(self) -> tuple:
        """One :class:`gen3jax.tuning.optimize.Problem` per rate divisor."""
        return tuple(self._problem(int(d)) for d in self.scenarios.divisors)

    def _problem(self, divisor: int) -> optimize.Problem:
        chunk = min(self.chunk, self.n_steps)
        cfg = mjx_rollout.RolloutConfig(n_steps=self.n_steps, divisor=divisor, controller=self.controller(divisor),
                                        max_delay=int(self.scenarios.delay[1]), chunk=chunk, remat=True)
        return optimize.Problem(cfg=cfg, spec=self.spec, weights=self.weights, scales=self.scales)


@dataclasses.dataclass(frozen=True)
class OptimizerConfig:
    """The gradient method and its options."""

    method: str = "adam"
    """One of :data:`OPTIMIZERS`: ``"adam"`` (``lr``, ``schedule``, ``clip``, ``batch``) or ``"lbfgs"``
    (:func:`gen3jax.tuning.gradient.lbfgs`: the whole pool, its own step lengths). Its results are under
    ``adam`` in ``results.json`` either way, with ``optimizer`` saying which."""
    iterations: int = 30
    """Gradient evaluations (>= 1): Adam's iterations, or L-BFGS's loss-and-gradient evaluations (line-search
    trials included)."""
    lr: float = 0.05
    """Adam learning rate (> 0)."""
    clip: float = 1.0
    """Global-norm gradient clip (> 0)."""
    batch: int | None = None
    """Scenarios per iteration, 1..n_train; None: the whole pool."""
    schedule: str = "constant"
    """Adam's learning rate, one of :data:`gen3jax.tuning.gradient.SCHEDULES`."""
    truncate: bool = True
    """Truncated back-propagation through time (stopped every ``problem.chunk`` periods; False: the full
    gradient, the same compiled function). The whole use needs the full one: its release and rest terms
    depend on the state carried over seconds, and the truncated gradient pointed uphill there (measured)."""
    select_points: int = 0
    """The returned theta: 0, the lowest training loss; k >= 1, the lowest loss on a held-out selection pool
    (seed + 2, the training pool's size, not the validation set) of k iterates evenly spaced from theta = 0 (the
    defaults) to the final one (:func:`gen3jax.tuning.gradient.select_iterate`); its env-steps are reported
    apart (``adam.selection.env_steps``), not in the budget the baselines get."""

    def __post_init__(self):
        _check(self, "optimizer", integers={"iterations": 1, "select_points": 0}, optional={"batch": 1},
               positive=("lr", "clip"), booleans=("truncate",),
               choices={"method": OPTIMIZERS, "schedule": gradient.SCHEDULES})
        if self.batch is not None and self.method == "lbfgs":
            raise ValueError("TuneConfig: optimizer.method 'lbfgs' evaluates the whole pool (optimizer.batch null)")


@dataclasses.dataclass(frozen=True)
class BaselineConfig:
    """The derivative-free baselines, run at the gradient's env-step budget."""

    cmaes: bool = False
    """Run CMA-ES (the ``cmaes`` library)."""
    cmaes_sigma: float = 0.5
    """CMA-ES's initial step in log space (> 0)."""
    cmaes_popsize: int | None = None
    """CMA-ES's population (>= 4; None: the library's 4 + 3 ln n)."""
    random_search: bool = True
    """Run the (1+1)-ES."""
    rs_sigma: float = 0.3
    """The (1+1)-ES's initial step in log space (> 0)."""

    def __post_init__(self):  # below 4, CMA-ES's recombination weights fail
        _check(self, "baselines", optional={"cmaes_popsize": 4}, positive=("cmaes_sigma", "rs_sigma"),
               booleans=("cmaes", "random_search"))


@dataclasses.dataclass(frozen=True)
class ValidationConfig:
    """The held-out validation after tuning."""

    enabled: bool = True
    """Validate after tuning."""
    backend: str = "cpu"
    """``"cpu"``: the held-out scenarios on the CPU SimArm one at a time; ``"mjx"``: batched in MJX on the plant
    with joint limits, convergence curves and a CPU spot check (:mod:`gen3jax.tuning.validate`)."""
    n_val: int = 16
    """Held-out validation scenarios (>= 1)."""
    cpu_spot: int = 2
    """Held-out scenarios rerun on the CPU SimArm (``backend="mjx"``; 0: none)."""

    def __post_init__(self):
        _check(self, "validation", integers={"n_val": 1, "cpu_spot": 0}, booleans=("enabled",),
               choices={"backend": VALIDATIONS})


@dataclasses.dataclass(frozen=True)
class CurveConfig:
    """The convergence curves (validation ``backend="mjx"``) and the gradient run's checkpoints."""

    points: int = 8
    """Validation losses per method along its run (0: the final one only)."""
    n_val: int | None = None
    """Held-out scenarios of the curves (the first ones of the validation set; None: all of them)."""
    checkpoint_every: int = 5
    """Iterations between checkpoints (>= 1)."""

    def __post_init__(self):
        _check(self, "curves", integers={"points": 0, "checkpoint_every": 1}, optional={"n_val": 1})


GROUPS = {"problem": ProblemConfig, "optimizer": OptimizerConfig, "baselines": BaselineConfig,
          "validation": ValidationConfig, "curves": CurveConfig}
"""The records of a :class:`TuneConfig`, by the key of its JSON object."""
FLAT_FIELDS = {
    "scenarios": ("problem", "scenarios"), "n_train": ("problem", "n_train"), "n_val": ("validation", "n_val"),
    "seed": ("problem", "seed"), "iterations": ("optimizer", "iterations"), "lr": ("optimizer", "lr"),
    "clip": ("optimizer", "clip"), "batch": ("optimizer", "batch"), "chunk": ("problem", "chunk"),
    "spec": ("problem", "spec"), "weights": ("problem", "weights"), "scales": ("problem", "scales"),
    "inertia": ("problem", "inertia"), "random_search": ("baselines", "random_search"),
    "rs_sigma": ("baselines", "rs_sigma"), "validate": ("validation", "enabled"),
    "checkpoint_every": ("curves", "checkpoint_every"), "mode": ("problem", "mode"),
    "schedule": ("optimizer", "schedule"), "cmaes": ("baselines", "cmaes"), "cmaes_sigma": ("baselines", "cmaes_sigma"),
    "cmaes_popsize": ("baselines", "cmaes_popsize"), "validation": ("validation", "backend"),
    "curve_points": ("curves", "points"), "cpu_spot": ("validation", "cpu_spot"), "curve_n_val": ("curves", "n_val"),
    "select_points": ("optimizer", "select_points"), "optimizer": ("optimizer", "method"),
    "truncate": ("optimizer", "truncate")}
"""Every field of the flat form: ``{flat name: (record, field)}``."""
CHECKPOINT_FIELDS = ("scenarios", "n_train", "seed", "lr", "clip", "batch", "chunk", "spec", "weights", "scales",
                     "inertia", "mode", "schedule", "truncate", "optimizer")
"""The fields that shape the gradient run, by their flat names (a checkpoint records them; the others may
change on a resume)."""


def is_flat(d: dict) -> bool:
    """Whether the JSON object ``d`` is a config of the flat form (a flat field, not a record, at its top)."""
    return any(k in FLAT_FIELDS and not (k in GROUPS and isinstance(v, dict)) for k, v in d.items())


def nest_flat(d: dict) -> dict:
    """The nested JSON object of a flat config ``d`` (``"comment"`` kept at the top).

    Raises:
      ValueError: a key that is no flat field (a record beside flat fields included), naming it.
    """
    if unknown := sorted(set(d) - set(FLAT_FIELDS) - {"comment"}):
        raise ValueError(f"TuneConfig: unknown field(s) {unknown} in a flat config; a config holds either the records "
                         f"{list(GROUPS)} or, in the older flat form, the fields {list(FLAT_FIELDS)}")
    out = {k: d[k] for k in ("comment",) if k in d}
    for k, v in d.items():
        if k in FLAT_FIELDS:
            group, name = FLAT_FIELDS[k]
            out.setdefault(group, {})[name] = v
    return out


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    """A tuning run (``configs/tune_*.json`` hold these as JSON objects, nested as the records are).

    Checked at construction (and so when loaded, :meth:`from_dict`, :meth:`from_file`, before a run
    creates anything): ValueError naming the field and what it allows.
    """

    problem: ProblemConfig = ProblemConfig()
    optimizer: OptimizerConfig = OptimizerConfig()
    baselines: BaselineConfig = BaselineConfig()
    validation: ValidationConfig = ValidationConfig()
    curves: CurveConfig = CurveConfig()

    def __post_init__(self):
        for name, kind in GROUPS.items():
            if not isinstance(v := getattr(self, name), kind):
                raise ValueError(f"TuneConfig: {name} must be a {kind.__name__}, got {type(v).__name__}")
        batch, n_train = self.optimizer.batch, self.problem.n_train
        if batch is not None and batch > n_train:
            raise ValueError(f"TuneConfig: optimizer.batch must be at most problem.n_train ({n_train}) or null "
                             f"(the whole pool), got {batch}")
        if len(self.problem.scenarios.divisors) > 1 and batch is not None:
            raise ValueError("TuneConfig: several rate divisors train on their whole pools (optimizer.batch null)")

    def replace(self, **changes: dict) -> TuneConfig:
        """A copy with fields of its records replaced, checked as at construction:
        ``config.replace(problem={"n_train": 4}, optimizer={"iterations": 2})``."""
        return dataclasses.replace(self, **{g: dataclasses.replace(getattr(self, g), **c) for g, c in changes.items()})

    @classmethod
    def from_dict(cls, d: dict) -> TuneConfig:
        """From a JSON object: the records of :data:`GROUPS` (each with :meth:`to_dict`'s keys, all optional) and
        ``"comment"``, or the flat form (:func:`nest_flat`); ValueError naming the field on an unknown key, a
        wrong type (``true`` as a number included) or a bad value."""
        if not isinstance(d, dict):
            raise ValueError(f"TuneConfig: a config is a JSON object, got {type(d).__name__}")
        d = nest_flat(d) if is_flat(d) else d
        if unknown := sorted(set(d) - set(GROUPS) - {"comment"}):
            raise ValueError(f"TuneConfig: unknown field(s) {unknown}; allowed: {list(GROUPS) + ['comment']}")
        records = {}
        for group, kind in GROUPS.items():
            doc = d.get(group, {})
            names = [f.name for f in dataclasses.fields(kind)]
            if not isinstance(doc, dict):
                raise ValueError(f"TuneConfig: {group} must be a JSON object with keys among {names}, got {doc!r}")
            if unknown := sorted(set(doc) - set(names)):
                raise ValueError(f"TuneConfig: {group}: unknown field(s) {unknown}; allowed: {names}")
            records[group] = kind(**(_problem_fields(doc) if group == "problem" else doc))
        return cls(**records)

    @classmethod
    def from_file(cls, path) -> TuneConfig:
        """:meth:`from_dict` of a JSON file; ValueError for a file that is not JSON (OSError as raised)."""
        from gen3jax.files import read_json

        return cls.from_dict(read_json(path, "TuneConfig: tuning config"))  # regular file, bounded, strict

    def to_dict(self) -> dict:
        """The nested JSON object (:meth:`from_dict` of it gives this config back)."""
        out = {g: {f.name: getattr(getattr(self, g), f.name) for f in dataclasses.fields(kind)}
               for g, kind in GROUPS.items()}
        p = self.problem
        out["problem"].update(
            scenarios=p.scenarios.to_dict(), weights=_without_defaults(dataclasses.asdict(p.weights), NEW_WEIGHTS),
            scales=_without_defaults(p.scales._asdict(), NEW_SCALES),
            spec={"fields": [list(f) for f in p.spec.fields], "theta_max": p.spec.theta_max,
                  **({"kind": p.spec.kind} if p.spec.kind != params.TuneSpec.kind else {}),
                  **({"caps": {f: list(v) for f, v in p.spec.caps}} if p.spec.caps else {})})
        return out

    def to_flat(self) -> dict:
        """The flat form of :meth:`to_dict` (:data:`FLAT_FIELDS`; :func:`nest_flat` is its inverse)."""
        d = self.to_dict()
        return {k: d[group][name] for k, (group, name) in FLAT_FIELDS.items()}

    def checkpoint_config(self, pool_size: int, batch_size: int) -> dict:
        """What a checkpoint of this run records (:func:`gen3jax.tuning.checkpoint.save_checkpoint`): the
        fields that shape the gradient run by their flat names (:data:`CHECKPOINT_FIELDS`; ``optimizer`` only
        where it is not Adam, whose records predate it), and the pool and batch sizes after rounding to the
        devices."""
        d = self.to_flat()
        keys = [k for k in CHECKPOINT_FIELDS if k != "optimizer" or d[k] != "adam"]
        return {**{k: d[k] for k in keys}, "pool_size": int(pool_size), "batch_size": int(batch_size)}


NEW_WEIGHTS = {"ripple": 0.0}
NEW_SCALES = {"ripple_n": LossScales().ripple_n}
"""Loss weights and scales added after runs were committed: left out of :meth:`TuneConfig.to_dict` at these
values (the terms they weight off, or their default scale), so a committed run's checkpoint still matches."""


def _without_defaults(d: dict, new: dict) -> dict:
    return {k: v for k, v in d.items() if not (k in new and v == new[k])}


def _problem_fields(d: dict) -> dict:
    """The ``problem`` object's values as the record's types (scenarios, spec, weights, scales parsed)."""
    d = dict(d)
    if "scenarios" in d:
        d["scenarios"] = sim_scenarios.checked_scenario_dist(d["scenarios"], "TuneConfig: problem.scenarios")
    if "spec" in d:
        spec_doc = d["spec"]
        if isinstance(spec_doc, dict) and "kind" not in spec_doc and d.get("mode") in MODES:
            spec_doc = {**spec_doc, "kind": d["mode"]}  # a spec tunes the gains of the config's law
        d["spec"] = _spec(spec_doc)
    if "weights" in d:
        weights = _numbers("weights", d["weights"], [f.name for f in dataclasses.fields(loss.Weights)])
        try:
            d["weights"] = loss.Weights(**weights)
        except ValueError as err:
            raise ValueError(f"TuneConfig: problem.weights: {str(err).removeprefix('Weights: ')}") from None
    if "scales" in d:
        d["scales"] = LossScales(**_numbers("scales", d["scales"], list(LossScales._fields)))
    return d


def _spec(d) -> params.TuneSpec:
    if not isinstance(d, dict) or set(d) - {"fields", "theta_max", "kind", "caps"}:
        raise ValueError(f"TuneConfig: problem.spec must be a JSON object with 'fields' (a list of [field, "
                         f"grouping]) and 'theta_max' (and 'kind', 'caps'), got {d!r}")
    if "caps" in d:
        caps = d["caps"]
        if not isinstance(caps, dict) or not all(isinstance(v, list) for v in caps.values()):
            raise ValueError(f"TuneConfig: problem.spec.caps must be a JSON object of lists (field: [cap per group "
                             f"or null]), got {caps!r}")
        d = {**d, "caps": tuple((f, tuple(v)) for f, v in caps.items())}
    fields = d.get("fields", params.TuneSpec.fields)
    if not (isinstance(fields, list | tuple)
            and all(isinstance(f, list | tuple) and all(isinstance(x, str) for x in f) for f in fields)):
        raise ValueError(f"TuneConfig: problem.spec.fields must be a list of [field, grouping] pairs of strings, "
                         f"got {fields!r}")
    if "theta_max" in d and not _is_number(d["theta_max"]):
        raise ValueError(f"TuneConfig: problem.spec.theta_max must be a number > 0, got {d['theta_max']!r}")
    if d.get("kind") in MODES and "fields" not in d:
        d = {**d, "fields": get_law(d["kind"]).tuning.spec}
    try:
        return params.TuneSpec(**d)
    except ValueError as err:
        raise ValueError(f"TuneConfig: problem.spec: {str(err).removeprefix('TuneSpec: ')}") from None


def _numbers(name: str, d, allowed: list) -> dict:
    """``d`` if it is a JSON object of numbers with keys in ``allowed``; ValueError naming the key otherwise."""
    if not isinstance(d, dict):
        raise ValueError(f"TuneConfig: problem.{name} must be a JSON object with keys among {allowed}, got {d!r}")
    if unknown := sorted(set(d) - set(allowed)):
        raise ValueError(f"TuneConfig: problem.{name}: unknown field(s) {unknown}; allowed: {allowed}")
    for k, v in d.items():
        if not _is_number(v):
            raise ValueError(f"TuneConfig: problem.{name}.{k} must be a number, got {v!r}")
    return d
