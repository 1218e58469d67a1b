"""Tune the drag gains through batched MJX rollouts: the gradient against CMA-ES and a (1+1)-ES, and resume.

A run (:func:`run`, ``gen3jax tune``; its config :class:`gen3jax.tuning.config.TuneConfig`):

1. draws a training pool and held-out validation scenarios from one :class:`ScenarioDist`
   (``problem.scenarios``; seeds ``problem.seed`` and ``seed + 1``; one pool per rate divisor in mode
   ``"cartesian"``);
2. runs the gradient method (``optimizer.method``: Adam, optax, with global-norm clipping and an optional
   warm-up + cosine schedule, or L-BFGS with a projected backtracking line search,
   :mod:`gen3jax.tuning.gradient`) on the log-space gains (:mod:`gen3jax.tuning.params`: the joint-space
   ``"admittance"`` or the ``"cartesian"`` controller, its guard included) against the batch loss
   (:mod:`gen3jax.tuning.loss`), with truncated back-propagation through time (gradient stopped every
   ``problem.chunk`` periods) and remat, the batch sharded over every visible device; checkpoints every
   ``curves.checkpoint_every`` iterations;
3. runs the derivative-free baselines with the same env-step budget (:mod:`gen3jax.tuning.baselines`):
   CMA-ES (``baselines.cmaes``) and the (1+1)-ES;
4. validates (:mod:`gen3jax.tuning.validate`: in MJX with joint limits, convergence curves and a CPU spot
   check, or on the CPU SimArm);
5. writes ``gains_tuned.json`` (the gradient's iterate a held-out selection pool picks,
   ``optimizer.select_points``, or the lowest training loss), ``gains_cmaes.json``, ``gains_random.json``
   (:func:`gen3jax.control.gains.save_gains`, loadable by ``gen3jax drag --gains`` and ``gen3jax bench
   feel --gains``; each records the control rates it was tuned at, ``meta.control_rates_hz``, and bench
   feel applies it at those only), ``checkpoint.json`` and ``results.json`` to the output directory, each
   atomically (:mod:`gen3jax.files`); ``results.json`` after every stage, so that ``--resume`` skips the
   stages a stopped run finished (and the gradient method continues from its checkpoint).

The config is checked when it is built or loaded, and ``--resume`` refuses a checkpoint another config
wrote (:meth:`gen3jax.tuning.config.TuneConfig.checkpoint_config`), both before the output directory is
created or anything is computed.
"""

from __future__ import annotations

import dataclasses
import pathlib
import time

import jax

from gen3jax.control.gains import save_gains
from gen3jax.model import gen3
from gen3jax.sim import mjx_rollout, sharding
from gen3jax.sim import scenarios as sim_scenarios
from gen3jax.sim.plant import DT
from gen3jax.tuning import baselines, gradient, heldout, params
from gen3jax.tuning.checkpoint import check_checkpoint_config
from gen3jax.tuning.config import GRADIENT_LABELS, TuneConfig
from gen3jax.tuning.curves import plot_curves
from gen3jax.tuning.results import read_json, write_results
from gen3jax.tuning.validate import add_cpu_validation, add_mjx_validation


def _pool(config: TuneConfig, model, seed: int, n: int, n_dev: int) -> sim_scenarios.Scenarios:
    """n scenarios, rounded up to a multiple of the device count (more scenarios, not repeats)."""
    return sim_scenarios.sample(config.problem.scenarios, -(-n // n_dev) * n_dev, seed, model)


def _pools(config: TuneConfig, model, seed: int, n: int, n_dev: int) -> tuple:
    """One pool per rate divisor (n split evenly, each rounded up to the devices; the first divisor draws with
    ``seed`` as a one-divisor run does)."""
    divisors = config.problem.scenarios.divisors
    if len(divisors) == 1:
        return (_pool(config, model, seed, n, n_dev),)
    per = -(-n // len(divisors))
    return tuple(sim_scenarios.sample(dataclasses.replace(config.problem.scenarios, divisors=(int(d),)),
                                      -(-per // n_dev) * n_dev, seed + 1000 * k, model)
                 for k, d in enumerate(divisors))


@dataclasses.dataclass
class _Stage:
    """What the stages of one run share: the config, the arm, the output, and the sharded problem and pools."""

    config: TuneConfig
    model: object
    out: pathlib.Path
    writer: bool
    base: object
    plant: object
    base_r: object
    prob: object
    pools: object
    rates: list
    progress: bool
    log: object
    calibration: object = None

    def write(self, results: dict) -> None:
        if self.writer:
            write_results(self.out, results)


def run(config: TuneConfig, out_dir, *, resume: bool = False, progress: bool = True, log=print, model=None,
        quick: bool = False, calibration=None, plant: str = "mjx") -> dict:
    """A tuning run (module docstring); returns the results dict also written to ``results.json``.

    ``model``: the arm (default ``gen3()``), a declared tool included: the plant and the controller both
    carry it (an undeclared tool is the scenarios' ``tool_mass``). ``quick``: the config was shrunk to a
    smoke run (``gen3jax tune --quick``), recorded as ``"quick": true`` in ``results.json``. ``calibration``: a
    :class:`gen3jax.calibration.file.Calibration`; the training and evaluation plants and the CPU check are its
    twin (``mjx_rollout.make_plant(model, calibration=...)``; ``model``: the calibrated arm), its arm and date
    recorded in ``results.json``. ``plant``: the training plant's physics (:data:`gen3jax.sim.mjx_rollout.PHYSICS`;
    the validation stays on the MJX evaluation plant), said in one line of ``log`` and in ``results.json``.

    Raises:
      gen3jax.tuning.checkpoint.CheckpointMismatchError: ``resume`` with a checkpoint in ``out_dir``
        written by another config (:func:`gen3jax.tuning.checkpoint.check_checkpoint_config`), before
        anything is computed or written.
    """
    out = pathlib.Path(out_dir)
    checkpoint = out / "checkpoint.json"
    model = gen3() if model is None else model
    base = config.problem.base_gains(model)
    config.problem.spec.bounds(base)  # a cap below the defaults: ValueError before anything is written
    mesh = sharding.batch_mesh()
    pool_size = -(-config.problem.n_train // mesh.size) * mesh.size
    batch = None if config.optimizer.batch is None else -(-config.optimizer.batch // mesh.size) * mesh.size
    checkpoint_config = config.checkpoint_config(pool_size, pool_size if batch is None else batch)
    if resume and checkpoint.exists():
        check_checkpoint_config(checkpoint, checkpoint_config)
    writer = jax.process_index() == 0  # several hosts: one writes
    if writer:
        out.mkdir(parents=True, exist_ok=True)
    previous = {}
    if resume and (out / "results.json").exists() and checkpoint.exists():
        previous = read_json(out / "results.json")  # the stages a stopped run finished (the same config)
    problems = config.problem.problems()
    pools = _pools(config, model, config.problem.seed, config.problem.n_train, mesh.size)
    pools_s = tuple(sharding.shard(p, mesh) for p in pools)
    one = len(problems) == 1
    physics = plant
    plant = mjx_rollout.make_plant(model, calibration=calibration, physics=physics)  # a calibration: its twin
    log(mjx_rollout.plant_line(physics))
    stage = _Stage(config, model, out, writer, base, sharding.replicate(plant, mesh),
                   sharding.replicate(base, mesh), problems[0] if one else problems, pools_s[0] if one else pools_s,
                   [1.0 / (int(d) * DT) for d in config.problem.scenarios.divisors], progress, log, calibration)
    log(f"tuning {config.problem.mode} {[f for f, _ in config.problem.spec.fields]} ({config.problem.spec.size()} "
        f"parameters) on {sum(p.n for p in pools)} scenarios x {config.problem.n_steps} periods (divisors "
        f"{list(config.problem.scenarios.divisors)}), {mesh.size} device(s), {config.optimizer.iterations} iterations")
    t0 = time.perf_counter()
    hist = _gradient(stage, checkpoint if writer else None, resume, checkpoint_config, batch)
    results = dict(config=config.to_dict(), **({"quick": True} if quick else {}), devices=mesh.size, plant=physics,
                   device=str(jax.devices()[0].device_kind),
                   adam=dict(_history(hist, time.perf_counter() - t0), optimizer=config.optimizer.method))
    if calibration is not None:  # the twin it was tuned on
        results["calibration"] = dict(arm=dict(calibration.arm), date=str(calibration.date))
    if "adam" in previous and previous["adam"].get("trace") and len(previous["adam"]["losses"]) == len(hist.loss):
        results["adam"] = previous["adam"]  # a resumed run keeps the trace of the iterations before the stop
    theta_adam = _selected(stage, hist, results, mesh, one) if config.optimizer.select_points and hist.iterates \
        else hist.theta
    tuned = params.checked_gains(config.problem.spec, base, theta_adam)
    if writer:
        label = GRADIENT_LABELS[config.optimizer.method]
        save_gains(out / "gains_tuned.json", tuned, meta=dict(
            source=f"gen3jax tune ({label}, {config.problem.mode})", best_train_loss=hist.best_loss,
            env_steps=hist.env_steps, theta=params.theta_to_json(theta_adam), control_rates_hz=stage.rates,
            selected_iterate=results["adam"].get("selection", {}).get("chosen")))
    stage.write(results)
    tuned_all = {"tuned": tuned, **_baselines(stage, hist.env_steps, previous, results)}
    if config.validation.enabled:
        _validation(stage, tuned_all, results)
    return results


def _gradient(stage: _Stage, checkpoint, resume: bool, checkpoint_config: dict, batch):
    """The gradient method's :class:`gen3jax.tuning.optimize.History` (Adam or L-BFGS, from its checkpoint on a
    resume)."""
    c, args = stage.config, (stage.prob, stage.plant, stage.base_r, stage.pools)
    if c.optimizer.method == "lbfgs":
        return gradient.lbfgs(*args, evaluations=c.optimizer.iterations, checkpoint=checkpoint, resume=resume,
                              progress=stage.progress, checkpoint_config=checkpoint_config,
                              truncate=c.optimizer.truncate)
    return gradient.adam(*args, iterations=c.optimizer.iterations, lr=c.optimizer.lr, clip=c.optimizer.clip,
                         batch=batch, seed=c.problem.seed, checkpoint=checkpoint,
                         checkpoint_every=c.curves.checkpoint_every, resume=resume, progress=stage.progress,
                         checkpoint_config=checkpoint_config, schedule=c.optimizer.schedule,
                         truncate=c.optimizer.truncate)


def _selected(stage: _Stage, hist, results: dict, mesh, one: bool):
    """The gradient method's returned theta, picked on the held-out selection pool (seed + 2) among
    ``optimizer.select_points`` iterates; its record into ``results["adam"]["selection"]`` (a resumed run whose
    gradient stage had finished keeps its selection)."""
    c = stage.config
    sel = results["adam"].get("selection")
    if not (sel and sel.get("n_iterates") == len(hist.iterates) and sel.get("points") == c.optimizer.select_points):
        t1 = time.perf_counter()
        pools = tuple(sharding.shard(p, mesh) for p in _pools(c, stage.model, c.problem.seed + 2, c.problem.n_train,
                                                             mesh.size))
        sel = gradient.select_iterate(stage.prob, stage.plant, stage.base_r, pools[0] if one else pools,
                                      hist.iterates, c.optimizer.select_points)
        sel = dict(sel, n_iterates=len(hist.iterates), points=c.optimizer.select_points,
                   wall_s=time.perf_counter() - t1)
        results["adam"]["selection"] = sel
    stage.log(f"{GRADIENT_LABELS[c.optimizer.method]} selection (held-out pool, seed {c.problem.seed + 2}): "
              f"iterates {sel['iterations']} -> losses {', '.join(f'{v:.4g}' for v in sel['losses'])}; "
              f"returned iterate {sel['chosen']}")
    return params.theta_from_json(c.problem.spec, sel["theta"], stage.model.dtype)


BASELINES = (("cmaes", "gains_cmaes.json", "CMA-ES"), ("random_search", "gains_random.json", "(1+1)-ES"))
"""The derivative-free baselines of a run: ``(name in results.json, gains file, label)``."""


def _baselines(stage: _Stage, env_steps: int, previous: dict, results: dict) -> dict:
    """``{name: gains}`` of the baselines the config asks for, each at the gradient's ``env_steps`` (a resumed
    run keeps those a stopped run finished), their records into ``results`` and their gains files."""
    c, tuned = stage.config, {}
    for name, filename, label in BASELINES:
        if not getattr(c.baselines, name) or env_steps <= 0:
            continue
        if name in previous and previous[name].get("env_steps") == env_steps:
            results[name] = previous[name]
            theta = params.theta_from_json(c.problem.spec, results[name]["theta"], stage.model.dtype)
        else:
            t0 = time.perf_counter()
            if name == "cmaes":
                h = baselines.cmaes_search(stage.prob, stage.plant, stage.base_r, stage.pools, env_steps=env_steps,
                                           sigma=c.baselines.cmaes_sigma, popsize=c.baselines.cmaes_popsize,
                                           seed=c.problem.seed, progress=stage.progress)
            else:
                h = baselines.random_search(stage.prob, stage.plant, stage.base_r, stage.pools, env_steps=env_steps,
                                            sigma=c.baselines.rs_sigma, seed=c.problem.seed, progress=stage.progress)
            results[name] = _history(h, time.perf_counter() - t0)
            theta = h.theta
        tuned[name] = params.checked_gains(c.problem.spec, stage.base, theta)
        if stage.writer:
            save_gains(stage.out / filename, tuned[name], meta=dict(
                source=f"gen3jax tune ({label}, {c.problem.mode})", best_train_loss=results[name]["best_loss"],
                env_steps=results[name]["env_steps"], control_rates_hz=stage.rates))
        stage.write(results)  # before the validation: a run stopped there keeps its tuning results
    return tuned


def _validation(stage: _Stage, tuned: dict, results: dict) -> None:
    """The validation stage (:mod:`gen3jax.tuning.validate`) into ``results``, ``curves.png`` and results.json."""
    c = stage.config
    if c.validation.backend == "mjx":
        add_mjx_validation(c, stage.model, stage.base, tuned, results, stage.log, stage.calibration)
        if stage.writer:
            plot_curves(results, stage.out / "curves.png")
    else:
        add_cpu_validation(c, stage.model, heldout.controllers_of(c, stage.model, tuned), results, stage.log,
                           stage.calibration)
    stage.write(results)


def _history(h, wall_s: float) -> dict:
    """The record of an optimiser's :class:`gen3jax.tuning.optimize.History` in ``results.json``."""
    return dict(losses=h.loss, best_loss=h.best_loss, env_steps=h.env_steps, wall_s=wall_s,
                theta=params.theta_to_json(h.theta), trace=[[int(k), t] for k, t in h.trace])
