"""Gradient tuning with optax (Adam, or L-BFGS with a line search; truncated BPTT) and derivative-free baselines.

Both optimisers work on theta (:mod:`gen3jax.tuning.params`) against the same batch loss
(:func:`gen3jax.tuning.loss.batch_loss`) and count their simulation budget in env-steps (one
env-step: one scenario advanced one physics period): a gradient iteration costs
``batch x n_steps`` env-steps (its backward pass is extra compute, reported as wall time, not as
env-steps), and so does one candidate evaluation of the random search.

The random search is a (1+1) evolution strategy in log space with the 1/5th success rule: a
candidate ``theta + sigma * N(0, I)`` replaces theta when its loss is lower, and sigma grows by
``1.5`` on success and shrinks by ``1.5 ** -0.25`` on failure (stationary at a success rate of 1/5).

CMA-ES (:func:`cmaes_search`) is the ``cmaes`` library's (Nomura and Shibata's maintained
implementation of Hansen's CMA-ES, with box bounds): per generation ``popsize`` candidates, each one
evaluation of the batch loss. Adam may follow a warm-up + cosine schedule (``schedule="cosine"``:
``optax.warmup_cosine_decay_schedule``, a tenth of the iterations of warm-up, decay to 5 % of lr).

L-BFGS (:func:`lbfgs`) takes the quasi-Newton direction of ``optax.scale_by_lbfgs`` and a projected
backtracking (Armijo) line search; every trial point is one loss-and-gradient evaluation, counted
like an Adam iteration, so both gradient methods spend the same env-steps per evaluation.

Every optimiser keeps the bounds of :meth:`gen3jax.tuning.params.TuneSpec.bounds` (so each theta is a
valid gains file) and returns in :attr:`History.trace` the best theta so far after each
iteration or generation with the env-steps spent, from which the run draws validation curves.

Several rate divisors: ``problem`` and ``scn`` may be tuples (one problem and pool per divisor, each
its own compiled rollout); the loss is then the mean over the scenarios of all pools (each pool's
batch loss weighted by its size), and one iteration costs the sum of the pools' env-steps.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import pathlib
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from gen3jax.files import write_text_atomic
from gen3jax.sim import mjx_rollout
from gen3jax.sim.scenarios import Scenarios, take
from gen3jax.tuning import loss as tuning_loss
from gen3jax.tuning import params
from gen3jax.tuning.terms import LossScales
from gen3jax.types import Gen3jaxError


class CheckpointMismatchError(Gen3jaxError, ValueError):
    """A checkpoint that another tuning config wrote (or one with no config record): not resumable."""


@dataclasses.dataclass(frozen=True)
class Problem:
    """What is tuned against what (static: hashable, part of the jit cache key)."""

    cfg: mjx_rollout.RolloutConfig
    spec: params.TuneSpec = params.TuneSpec()
    weights: tuning_loss.Weights = tuning_loss.Weights()
    scales: LossScales = LossScales()

    def __post_init__(self):
        if not self.cfg.record:
            raise ValueError("Problem: the rollout config must record (record=True) for the loss")
        self.spec.check(self.cfg.controller)


def _loss(problem: Problem, plant: mjx_rollout.Plant, base, theta, scn: Scenarios, carry_grad=1.0):
    return tuning_loss.batch_loss(plant, problem.cfg, problem.spec.gains(base, theta), scn, problem.weights,
                                  problem.scales, carry_grad)


_value_and_grad = jax.jit(jax.value_and_grad(_loss, argnums=3, has_aux=True), static_argnums=0)
_value = jax.jit(_loss, static_argnums=0)


def value_and_grad(problem: Problem, plant: mjx_rollout.Plant, base, theta, scn: Scenarios, truncate: bool = True):
    """``((loss, LossAux), grad)`` at theta, jitted (one compilation per problem and batch shape).

    ``truncate``: truncated BPTT every ``problem.cfg.chunk`` periods (False: the full gradient; the
    same compiled function, see :func:`gen3jax.sim.mjx_rollout.rollout`).
    """
    mjx_rollout.check_batch(problem.cfg, scn)
    return _value_and_grad(problem, plant, base, _committed(theta), scn, 0.0 if truncate else 1.0)


def value(problem: Problem, plant: mjx_rollout.Plant, base, theta, scn: Scenarios):
    """``(loss, LossAux)`` at theta, forward only."""
    mjx_rollout.check_batch(problem.cfg, scn)
    return _value(problem, plant, base, _committed(theta), scn)


def _committed(theta):
    """theta with every leaf committed to a device. Fresh arrays (``spec.init``) are uncommitted,
    optax's outputs committed, and jit keys its cache on that: without this, the first update
    retraces and recompiles the whole differentiated rollout (measured: +30 s tracing on the CPU)."""
    def one(x):
        x = jnp.asarray(x)
        return x if getattr(x, "committed", True) else jax.device_put(x, jax.devices()[0])

    return jax.tree.map(one, theta)


class History(NamedTuple):
    """What an optimiser run returns."""

    theta: dict
    """Best theta seen (lowest training loss)."""
    loss: list
    """Training loss per iteration (at the theta of that iteration, before its update)."""
    best_loss: float
    env_steps: int
    wall_s: float
    trace: list = []
    """``(env_steps, best theta so far as JSON)`` after every iteration / generation."""
    iterates: list = []
    """Adam: theta as JSON at every iteration (before its update), then the final theta (iterations + 1);
    L-BFGS: every evaluated theta, then the best one."""


def _groups(problem, scn):
    """``(problems, pools)`` as tuples (one per rate divisor)."""
    if isinstance(problem, Problem):
        return (problem,), (scn,)
    if len(problem) != len(scn) or not problem:
        raise ValueError("optimize: one scenario pool per problem (rate divisor) required")
    return tuple(problem), tuple(scn)


def _group_loss(problems, plant, base, theta, pools, grad: bool, truncate: bool = True):
    """The size-weighted mean of the pools' batch losses (and its gradient): ``(loss, aux of the first, grad)``."""
    total = sum(b.n for b in pools)
    loss, grad_sum, aux0 = 0.0, None, None
    for prob, b in zip(problems, pools, strict=True):
        w = b.n / total
        if grad:
            (lv, aux), g = value_and_grad(prob, plant, base, theta, b, truncate)
            grad_sum = jax.tree.map(lambda x: w * x, g) if grad_sum is None else jax.tree.map(
                lambda a, x: a + w * x, grad_sum, g)
        else:
            lv, aux = value(prob, plant, base, theta, b)
        loss = loss + w * float(lv)
        aux0 = aux if aux0 is None else aux0
    return loss, aux0, grad_sum


def flatten(spec: params.TuneSpec, theta: dict) -> np.ndarray:
    """theta as one vector, the spec's field order."""
    return np.concatenate([np.asarray(theta[f], float).reshape(-1) for f, _ in spec.fields])


def unflatten(spec: params.TuneSpec, x, like: dict) -> dict:
    """The theta (the dtypes of ``like``) of a vector of :func:`flatten`."""
    out, i = {}, 0
    for f, _ in spec.fields:
        n = int(np.size(like[f]))
        out[f] = jnp.asarray(np.asarray(x[i:i + n]), like[f].dtype)
        i += n
    return out


SCHEDULES = ("constant", "cosine")


def learning_rate(schedule: str, lr: float, iterations: int):
    """The learning rate of ``schedule`` (:data:`SCHEDULES`) over ``iterations``: a float or an optax schedule."""
    if schedule == "constant":
        return lr
    if schedule == "cosine":
        return optax.warmup_cosine_decay_schedule(0.1 * lr, lr, max(1, iterations // 10), max(2, iterations),
                                                  end_value=0.05 * lr)
    raise ValueError(f"adam: schedule must be one of {SCHEDULES}, got {schedule!r}")


def _placed(tree, like):
    """``tree`` on the devices, with the sharding, of ``like``'s first leaf (replicated gains give a
    replicated theta): every iteration then calls the compiled step with the same input shardings."""
    sharding = getattr(jax.tree.leaves(like)[0], "sharding", None)
    if sharding is None or len(sharding.device_set) == 1:  # one device: leave it (same jit cache entry)
        return tree
    return jax.device_put(tree, sharding)


def _progress(total: int, desc: str):
    try:
        from tqdm.auto import tqdm

        return tqdm(total=total, desc=desc, leave=False)
    except ImportError:  # pragma: no cover - tqdm is optional
        class _Print:
            def __init__(self):
                self.n = 0

            def update(self, k=1):
                self.n += k

            def set_postfix_str(self, s):
                print(f"{desc} {self.n}/{total} {s}", flush=True)

            def close(self):
                pass

        return _Print()


def _batches(scn: Scenarios, batch: int, seed: int):
    """An endless stream of batches of size ``batch`` drawn from the pool without replacement per epoch."""
    rng = np.random.default_rng(seed)
    n = scn.n
    while True:
        order = rng.permutation(n)
        for i in range(0, n - batch + 1, batch):
            yield take(scn, np.sort(order[i:i + batch]))


def config_hash(config: dict) -> str:
    """SHA-256 (hex) of a JSON object, keys sorted: how a checkpoint names the run config that wrote it."""
    return hashlib.sha256(json.dumps(config, sort_keys=True).encode("utf-8")).hexdigest()


def save_checkpoint(path, theta, opt_state, it: int, best_theta, best_loss: float, losses: list, env_steps: int,
                    config: dict | None = None, iterates: list | None = None, finished: bool = False):
    """Write the optimiser state to ``path`` atomically (JSON: theta, Adam moments as flat lists, history).

    ``config``: a JSON object of what shapes the run (:meth:`gen3jax.tuning.run.TuneConfig.checkpoint_config`),
    stored with its :func:`config_hash` so that a resume with another config is refused. ``iterates``: the
    thetas (JSON) of the iterations so far (:attr:`History.iterates`), for the selection of a resumed run.
    ``finished``: the optimiser stopped before its budget (:func:`lbfgs`); a resume evaluates nothing more.
    """
    leaves = [np.asarray(x).tolist() for x in jax.tree.leaves(opt_state)]
    doc = dict(iteration=it, theta=params.theta_to_json(theta), best_theta=params.theta_to_json(best_theta),
               best_loss=best_loss, losses=losses, env_steps=env_steps, opt_state=leaves,
               iterates=list(iterates or []), finished=bool(finished))
    if config is not None:
        doc.update(config=config, config_sha256=config_hash(config))
    write_text_atomic(path, json.dumps(doc))


def _read_checkpoint(path) -> dict:
    try:
        doc = json.loads(pathlib.Path(path).read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"checkpoint {path}: not valid JSON ({err})") from None
    if not isinstance(doc, dict):
        raise ValueError(f"checkpoint {path}: not a tuning checkpoint (a JSON object)")
    return doc


def check_checkpoint_config(path, config: dict) -> None:
    """Return if the checkpoint at ``path`` was written with ``config`` (:func:`save_checkpoint`).

    Raises:
      CheckpointMismatchError: it records another config (the message names the fields that differ), or none
        (written by an older gen3jax: its config is unknown).
    """
    doc = _read_checkpoint(path)
    config = json.loads(json.dumps(config))  # tuples as lists, as stored
    if doc.get("config_sha256") == config_hash(config):
        return
    hint = "resume with the config that wrote it, or tune into another output folder"
    if "config_sha256" not in doc:
        raise CheckpointMismatchError(f"checkpoint {path} records no tuning config (written by an older gen3jax), "
                                      f"so it cannot be checked against this one; {hint}")
    theirs = doc.get("config") if isinstance(doc.get("config"), dict) else {}
    differ = sorted(k for k in set(config) | set(theirs) if config.get(k) != theirs.get(k)) or ["(unknown)"]
    raise CheckpointMismatchError(f"checkpoint {path} was written by another tuning config "
                                  f"(different {', '.join(differ)}); {hint}")


def load_checkpoint(path, spec: params.TuneSpec, opt_state_like, dtype, config: dict | None = None):
    """``(theta, opt_state, iteration, best_theta, best_loss, losses, env_steps)`` from :func:`save_checkpoint`.

    Raises:
      ValueError: not a checkpoint of this optimiser state; with ``config``, one written by another
        config (:func:`check_checkpoint_config`).
    """
    if config is not None:
        check_checkpoint_config(path, config)
    doc = _read_checkpoint(path)
    treedef = jax.tree.structure(opt_state_like)
    like = jax.tree.leaves(opt_state_like)
    try:
        if len(like) != len(doc["opt_state"]):
            raise ValueError(f"checkpoint {path}: optimiser state does not match this configuration")
        leaves = [jnp.asarray(np.asarray(v), jnp.asarray(x).dtype).reshape(jnp.shape(x))
                  for v, x in zip(doc["opt_state"], like, strict=True)]
        return (params.theta_from_json(spec, doc["theta"], dtype), jax.tree.unflatten(treedef, leaves),
                int(doc["iteration"]), params.theta_from_json(spec, doc["best_theta"], dtype), float(doc["best_loss"]),
                list(doc["losses"]), int(doc["env_steps"]))
    except (KeyError, TypeError) as err:
        raise ValueError(f"checkpoint {path}: not a tuning checkpoint ({type(err).__name__}: {err})") from None


def adam(problem, plant: mjx_rollout.Plant, base, scn, *, iterations: int, lr: float = 0.05,
         clip: float = 1.0, batch: int | None = None, seed: int = 0, checkpoint=None, checkpoint_every: int = 5,
         resume: bool = False, truncate: bool = True, progress: bool = True, on_iteration=None,
         checkpoint_config: dict | None = None, schedule: str = "constant") -> History:
    """Adam on theta from 0 (the defaults), ``iterations`` steps over batches of the scenario pool.

    Args:
      problem, scn: a :class:`Problem` and its pool, or tuples of them (one per rate divisor; whole pools).
      schedule: the learning rate, :func:`learning_rate` (``"constant"`` or ``"cosine"``).
      batch: scenarios per iteration (default: the whole pool, the same every iteration).
      checkpoint: a JSON path written every ``checkpoint_every`` iterations and at the end;
        ``resume`` continues from it when it exists.
      checkpoint_config: stored in the checkpoint (:func:`save_checkpoint`); a resume from a
        checkpoint of another config raises ValueError before any iteration.
      truncate: truncated BPTT (gradient stopped every ``problem.cfg.chunk`` periods).
      on_iteration: optional ``f(it, loss, aux)`` called after each iteration.
    """
    if iterations < 0 or not (lr > 0) or not (clip > 0):
        raise ValueError(f"adam: iterations >= 0, lr > 0 and clip > 0 required, got {iterations}, {lr}, {clip}")
    problems, pools = _groups(problem, scn)
    if len(pools) > 1 and batch is not None:
        raise ValueError("adam: several rate divisors train on their whole pools (batch None)")
    spec = problems[0].spec
    batch = pools[0].n if batch is None else int(batch)
    if not 1 <= batch <= pools[0].n:
        raise ValueError(f"adam: batch must be in 1..{pools[0].n} (the pool), got {batch}")
    opt = optax.chain(optax.clip_by_global_norm(clip), optax.adam(learning_rate(schedule, lr, iterations)))
    dtype = plant.model.dtype
    bounds = spec.bounds(base)
    theta = _placed(spec.init(dtype), base)
    state = opt.init(theta)
    start, best_theta, best_loss, losses, env_steps = 0, theta, math.inf, [], 0
    if resume and checkpoint is not None and pathlib.Path(checkpoint).exists():
        theta, state, start, best_theta, best_loss, losses, env_steps = load_checkpoint(
            checkpoint, spec, state, dtype, checkpoint_config)
        theta, state = _placed(theta, base), _placed(state, base)
    trace, iterates = [], []
    if start and checkpoint is not None:
        iterates = list(_read_checkpoint(checkpoint).get("iterates", []))[:start]
    stream = _batches(pools[0], batch, seed)
    for _ in range(start):  # the same batch sequence as an uninterrupted run
        next(stream)
    bar = _progress(iterations, "tune") if progress else None
    if bar is not None:
        bar.update(start)
    t0 = time.perf_counter()
    for it in range(start, iterations):
        b = (next(stream),) + pools[1:]
        loss, aux, grad = _group_loss(problems, plant, base, theta, b, grad=True, truncate=truncate)
        if not math.isfinite(loss):
            raise FloatingPointError(f"adam: loss is {loss} at iteration {it}")
        if loss < best_loss:
            best_loss, best_theta = loss, theta
        losses.append(loss)
        iterates.append(params.theta_to_json(theta))
        env_steps += sum(x.n * p.cfg.n_steps for x, p in zip(b, problems, strict=True))
        trace.append((env_steps, params.theta_to_json(best_theta)))
        updates, state = opt.update(grad, state, theta)
        theta = spec.clip(optax.apply_updates(theta, updates), bounds)
        if on_iteration is not None:
            on_iteration(it, loss, aux)
        if bar is not None:
            bar.update(1)
            bar.set_postfix_str(f"loss {loss:.4g} best {best_loss:.4g}")
        if checkpoint is not None and ((it + 1) % checkpoint_every == 0 or it + 1 == iterations):
            save_checkpoint(checkpoint, theta, state, it + 1, best_theta, best_loss, losses, env_steps,
                            checkpoint_config, iterates)
    if bar is not None:
        bar.close()
    iterates.append(params.theta_to_json(theta))
    return History(best_theta, losses, best_loss, env_steps, time.perf_counter() - t0, trace, iterates)


def lbfgs(problem, plant: mjx_rollout.Plant, base, scn, *, evaluations: int, memory: int = 5,
          shrink: float = 0.3, armijo: float = 1e-4, trials: int = 4, min_step: float = 1e-4,
          simple_decrease: bool = True, checkpoint=None, resume: bool = False, truncate: bool = True,
          progress: bool = True, checkpoint_config: dict | None = None) -> History:
    """Projected L-BFGS with a backtracking line search on the whole pool, from theta = 0 (the defaults).

    With f the batch loss, g its gradient and P_k the L-BFGS inverse-Hessian estimate of the last
    ``memory`` accepted steps (``optax.scale_by_lbfgs``; with an empty memory P = min(1, 1/|g|F|) I, a
    first step of length at most 1 in log space):

        F_k = {i : not (theta_i = lo_i and g_i > 0 or theta_i = hi_i and g_i < 0)}   (the free set)
        d_k = -P_k g_k|F,   d_k,i = 0 outside F_k,
        theta(a) = clip(theta_k + a d_k),   a = 1, shrink, shrink^2, ...  (``trials``)
        accept the first a with  f(theta(a)) <= f(theta_k) + armijo * g_k . (theta(a) - theta_k).

    g|F is g with the components outside the free set zeroed: a coordinate held at its bound by a gradient
    pointing out of the box takes no part in the direction nor in the curvature pairs (the memory is
    emptied where the free set changes), so the quasi-Newton model is of the free coordinates only (a
    two-metric projection; without it a cap the loss presses on, the damping's feel bound, fills the memory
    with steps the clip undid). A point where g|F = 0 satisfies the bounds' optimality conditions: the run
    stops there.

    Where no trial meets that but one lowers the loss, ``simple_decrease`` takes the lowest (the linear
    model was wrong: a gradient blown up by a switch or by the long horizon's sensitivity predicted far
    more than the loss gave: on the GPU pool, 2026-12-23, a step of 0.3 that lowered it by 4.6 was refused).
    A direction that does not descend (g . d >= 0), a step whose curvature s . y is not positive (s, y:
    the changes of theta and g), such a fallback step or a line search without a lower point empties the
    memory, so the next direction is the scaled steepest descent; a failed search along that one goes on
    from its last, shrunk step, and the run stops once the trial step is shorter than ``min_step`` (no
    descent along -g). Every trial is one loss-and-gradient evaluation
    (an Adam iteration's env-steps); ``evaluations`` bounds them, and ``History.env_steps`` says what was
    spent (the baselines' budget).

    ``checkpoint``: written after every accepted step (the accepted theta, no optimiser state); ``resume``
    continues from it with an empty memory, evaluating the accepted theta again (counted).
    History: ``loss`` per evaluation, ``trace`` the best theta after each, ``iterates`` the evaluated thetas
    then the best one (``evaluations + 1``, the selection's candidates).
    """
    if evaluations < 1 or memory < 1 or trials < 1 or not (0 < shrink < 1) or not (0 < armijo < 1) or not (
            min_step > 0):
        raise ValueError(f"lbfgs: evaluations, memory, trials >= 1, 0 < shrink < 1, 0 < armijo < 1 and min_step > 0 "
                         f"required, got {evaluations}, {memory}, {trials}, {shrink}, {armijo}, {min_step}")
    problems, pools = _groups(problem, scn)
    spec = problems[0].spec
    dtype = plant.model.dtype
    bounds = spec.bounds(base)
    per_eval = sum(b.n * p.cfg.n_steps for b, p in zip(pools, problems, strict=True))
    direction = optax.scale_by_lbfgs(memory_size=memory)
    theta = _placed(spec.init(dtype), base)
    done, best_theta, best_loss, losses, iterates = 0, theta, math.inf, [], []
    if resume and checkpoint is not None and pathlib.Path(checkpoint).exists():
        theta, _, done, best_theta, best_loss, losses, _ = load_checkpoint(checkpoint, spec, (), dtype,
                                                                           checkpoint_config)
        theta, best_theta = _placed(theta, base), _placed(best_theta, base)
        doc = _read_checkpoint(checkpoint)
        iterates = list(doc.get("iterates", []))[:done]
        stopped = bool(doc.get("finished"))
    else:
        stopped = False
    trace = []  # before a resume: the best so far of the evaluated thetas and their losses, as they were
    for i in range(min(done, len(iterates))):
        trace.append(((i + 1) * per_eval, iterates[int(np.argmin(losses[:i + 1]))]))
    bar = _progress(evaluations, "tune (L-BFGS)") if progress else None
    if bar is not None:
        bar.update(done)
    t0 = time.perf_counter()

    def evaluate(x):
        nonlocal done, best_loss, best_theta
        f, _, g = _group_loss(problems, plant, base, x, pools, grad=True, truncate=truncate)
        done += 1
        if not math.isfinite(f):
            raise FloatingPointError(f"lbfgs: loss is {f} at evaluation {done}")
        if f < best_loss:
            best_loss, best_theta = f, x
        losses.append(f)
        iterates.append(params.theta_to_json(x))
        trace.append((done * per_eval, params.theta_to_json(best_theta)))
        if bar is not None:
            bar.update(1)
            bar.set_postfix_str(f"loss {f:.4g} best {best_loss:.4g}")
        return f, g

    def dot(a, b):
        return float(sum(jnp.vdot(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)))

    def free_set(x, grad):  # False where x sits on a bound and -grad points out of the box
        return {k: ~(((v <= jnp.asarray(bounds[0][k], v.dtype)) & (grad[k] > 0))
                     | ((v >= jnp.asarray(bounds[1][k], v.dtype)) & (grad[k] < 0))) for k, v in x.items()}

    def on(mask, tree):
        return {k: jnp.where(mask[k], v, 0) for k, v in tree.items()}

    f, g = evaluate(theta) if done < evaluations and not stopped else (best_loss, None)
    state, fresh, a_start, free_was = direction.init(theta), True, 1.0, None
    while done < evaluations and not stopped:
        free = free_set(theta, g)
        key = tuple(bool(b) for k in sorted(free) for b in np.asarray(free[k]).reshape(-1))
        if key != free_was:  # another free set: the memory's pairs are of other coordinates
            state, fresh, free_was = direction.init(theta), True, key
        g_free = on(free, g)
        if dot(g_free, g_free) == 0:  # stationary on the free coordinates: a KKT point of the box
            stopped = True
            break
        d, new_state = direction.update(g_free, state, theta)
        d = on(free, jax.tree.map(lambda x: -x, d))
        if dot(g, d) >= 0:  # lost curvature: steepest descent from an empty memory
            d, new_state = direction.update(g_free, direction.init(theta), theta)
            d, fresh, a_start = on(free, jax.tree.map(lambda x: -x, d)), True, 1.0
        state, a, accepted, lowest = new_state, a_start, None, None
        for _ in range(trials):
            if done >= evaluations:
                break
            trial = spec.clip(jax.tree.map(lambda x, y: x + a * y, theta, d), bounds)
            step = jax.tree.map(lambda x, y: x - y, trial, theta)
            f_t, g_t = evaluate(trial)
            if f_t <= f + armijo * dot(g, step):
                accepted = (trial, f_t, g_t, step)
                break
            if simple_decrease and f_t < f and (lowest is None or f_t < lowest[1]):
                lowest = (trial, f_t, g_t, step)
            a *= shrink
        fallback = accepted is None and lowest is not None
        accepted = lowest if fallback else accepted
        if accepted is None:
            # from an empty memory, the next search goes on shrinking (the same steps again would repeat
            # themselves); it stops where the step is below min_step: no descent along -g (a kink)
            a_start = a if fresh else 1.0
            state, fresh = direction.init(theta), True
            stopped = done < evaluations and a_start * math.sqrt(dot(d, d)) < min_step  # (not: budget spent)
            continue
        trial, f_t, g_t, step = accepted
        fresh, a_start = False, 1.0
        if fallback or dot(step, jax.tree.map(lambda x, y: x - y, g_t, g)) <= 0:
            state, fresh = direction.init(trial), True
        theta, f, g = trial, f_t, g_t
        if checkpoint is not None:
            save_checkpoint(checkpoint, theta, (), done, best_theta, best_loss, losses, done * per_eval,
                            checkpoint_config, iterates)
    if bar is not None:
        bar.close()
    if checkpoint is not None:
        save_checkpoint(checkpoint, theta, (), done, best_theta, best_loss, losses, done * per_eval,
                        checkpoint_config, iterates, finished=stopped)
    return History(best_theta, losses, best_loss, done * per_eval, time.perf_counter() - t0, trace,
                   iterates + [params.theta_to_json(best_theta)])


def selection_points(n_iterates: int, points: int) -> list[int]:
    """Indices into :attr:`History.iterates` (``n_iterates`` long) of ``points`` candidates for the selection:
    evenly spaced, the first (theta = 0, the defaults) and the last (the final theta) included."""
    if points < 2 or n_iterates < 2:
        return list(range(n_iterates))[-max(1, points):]
    return sorted({round(i * (n_iterates - 1) / (points - 1)) for i in range(points)})


def select_iterate(problem, plant: mjx_rollout.Plant, base, scn, iterates: list, points: int) -> dict:
    """Pick Adam's returned theta by the loss on a held-out selection pool ``scn`` (not the validation set).

    ``iterates``: :attr:`History.iterates`; ``points`` of them (:func:`selection_points`) are evaluated, forward
    only, with the batch loss of the training problem (margin included), and the lowest wins. theta = 0 is a
    candidate, so the returned theta's selection loss is never above the defaults'. The cost,
    ``points x pool x n_steps`` env-steps, is reported apart from the optimisers' budgets (``env_steps``).
    ``scn``: a pool (or a tuple, one per rate divisor) of the training pool's shapes: the compiled forward
    loss of the derivative-free baselines serves it.

    Returns:
      ``{"iterations": [index into iterates], "losses": [selection loss], "chosen": index, "theta": JSON,
      "env_steps": int}``.
    """
    problems, pools = _groups(problem, scn)
    spec = problems[0].spec
    idx = selection_points(len(iterates), points)
    per_eval = sum(b.n * p.cfg.n_steps for b, p in zip(pools, problems, strict=True))
    losses = []
    for i in idx:
        theta = _placed(params.theta_from_json(spec, iterates[i], plant.model.dtype), base)
        losses.append(_group_loss(problems, plant, base, theta, pools, grad=False)[0])
    k = int(np.argmin([v if math.isfinite(v) else math.inf for v in losses]))
    return dict(iterations=idx, losses=losses, chosen=idx[k], theta=iterates[idx[k]], env_steps=len(idx) * per_eval)


def random_search(problem, plant: mjx_rollout.Plant, base, scn, *, env_steps: int,
                  sigma: float = 0.3, seed: int = 0, progress: bool = True) -> History:
    """(1+1)-ES in log space (module docstring) on the whole pool, within ``env_steps`` env-steps, from theta = 0."""
    problems, pools = _groups(problem, scn)
    spec = problems[0].spec
    per_eval = sum(b.n * p.cfg.n_steps for b, p in zip(pools, problems, strict=True))
    n_evals = env_steps // per_eval
    if n_evals < 1:
        raise ValueError(f"random_search: a budget of {env_steps} env-steps is less than one evaluation ({per_eval})")
    rng = np.random.default_rng(seed)
    bounds = spec.bounds(base)
    theta = _placed(spec.init(plant.model.dtype), base)
    best = _group_loss(problems, plant, base, theta, pools, grad=False)[0]
    losses = [best]
    trace = [(per_eval, params.theta_to_json(theta))]
    bar = _progress(n_evals, "random search") if progress else None
    t0 = time.perf_counter()
    for i in range(n_evals - 1):
        # sorted: device_put returns dicts in key order, so theta's order differs between 1 and N devices
        step = {k: sigma * jnp.asarray(rng.normal(size=theta[k].shape), theta[k].dtype) for k in sorted(theta)}
        cand = spec.clip({k: theta[k] + step[k] for k in theta}, bounds)
        loss = _group_loss(problems, plant, base, cand, pools, grad=False)[0]
        if loss < best:
            theta, best, sigma = cand, loss, sigma * 1.5
        else:
            sigma *= 1.5**-0.25
        losses.append(loss)
        trace.append(((i + 2) * per_eval, params.theta_to_json(theta)))
        if bar is not None:
            bar.update(1)
            bar.set_postfix_str(f"best {best:.4g} sigma {sigma:.3g}")
    if bar is not None:
        bar.close()
    return History(theta, losses, best, n_evals * per_eval, time.perf_counter() - t0, trace)


def cmaes_search(problem, plant: mjx_rollout.Plant, base, scn, *, env_steps: int, sigma: float = 0.5,
                 popsize: int | None = None, seed: int = 0, progress: bool = True) -> History:
    """CMA-ES (``cmaes.CMA``, box-bounded to :meth:`~gen3jax.tuning.params.TuneSpec.bounds`) from theta = 0 on the
    whole pool within ``env_steps`` env-steps: as many whole generations of ``popsize`` evaluations as fit
    (``popsize`` None: the library's default, 4 + 3 ln n, or fewer (>= 4) where the budget holds fewer
    evaluations: one generation then).

    Raises:
      ValueError: a budget below one generation.
    """
    import cmaes

    if popsize is not None and popsize < 4:
        raise ValueError(f"cmaes_search: popsize must be >= 4 (CMA-ES's recombination weights), got {popsize}")
    problems, pools = _groups(problem, scn)
    spec = problems[0].spec
    per_eval = sum(b.n * p.cfg.n_steps for b, p in zip(pools, problems, strict=True))
    like = spec.init(plant.model.dtype)
    lo, hi = spec.bounds(base)
    box = np.stack([flatten(spec, lo), flatten(spec, hi)], axis=1)
    box[:, 1] = np.maximum(box[:, 1], box[:, 0] + 1e-9)  # CMA wants lo < hi
    x0 = np.clip(np.zeros(len(box)), box[:, 0] + 1e-12, box[:, 1] - 1e-12)
    if popsize is None:
        default = 4 + int(3 * math.log(len(box)))  # the library's default
        popsize = max(4, min(default, env_steps // per_eval))
    opt = cmaes.CMA(mean=x0, sigma=sigma, bounds=box, seed=seed, population_size=popsize)
    generations = env_steps // (per_eval * opt.population_size)
    if generations < 1:
        raise ValueError(f"cmaes_search: a budget of {env_steps} env-steps is less than one generation "
                         f"({opt.population_size} x {per_eval})")
    best, best_x, losses, trace, spent = math.inf, x0, [], [], 0
    bar = _progress(generations, "cma-es") if progress else None
    t0 = time.perf_counter()
    for _ in range(generations):
        told = []
        for _ in range(opt.population_size):
            x = opt.ask()
            theta = _placed(unflatten(spec, x, like), base)
            loss = _group_loss(problems, plant, base, theta, pools, grad=False)[0]
            spent += per_eval
            losses.append(loss)
            told.append((x, loss if math.isfinite(loss) else 1e30))
            if loss < best:
                best, best_x = loss, x
        opt.tell(told)
        trace.append((spent, params.theta_to_json(unflatten(spec, best_x, like))))
        if bar is not None:
            bar.update(1)
            bar.set_postfix_str(f"best {best:.4g}")
    if bar is not None:
        bar.close()
    return History(_placed(unflatten(spec, best_x, like), base), losses, best, spent, time.perf_counter() - t0,
                   trace)
