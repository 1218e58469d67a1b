"""The derivative-free baselines, at the gradient's env-step budget: CMA-ES and a (1+1)-ES.

The random search is a (1+1) evolution strategy in log space with the 1/5th success rule: a
candidate ``theta + sigma * N(0, I)`` replaces theta when its loss is lower, and sigma grows by
``1.5`` on success and shrinks by ``1.5 ** -0.25`` on failure (stationary at a success rate of 1/5).

CMA-ES (:func:`cmaes_search`) is the ``cmaes`` library's (Nomura and Shibata's maintained
implementation of Hansen's CMA-ES, with box bounds): per generation ``popsize`` candidates, each one
evaluation of the batch loss (forward only, :func:`gen3jax.tuning.optimize.value`).
"""

from __future__ import annotations

import math
import time

import jax.numpy as jnp
import numpy as np

from gen3jax.sim import mjx_rollout
from gen3jax.tuning import optimize, params


def random_search(problem, plant: mjx_rollout.Plant, base, scn, *, env_steps: int,
                  sigma: float = 0.3, seed: int = 0, progress: bool = True) -> optimize.History:
    """(1+1)-ES in log space (module docstring) on the whole pool, within ``env_steps`` env-steps, from theta = 0."""
    problems, pools = optimize.groups(problem, scn)
    spec = problems[0].spec
    per_eval = sum(b.n * p.cfg.n_steps for b, p in zip(pools, problems, strict=True))
    n_evals = env_steps // per_eval
    if n_evals < 1:
        raise ValueError(f"random_search: a budget of {env_steps} env-steps is less than one evaluation ({per_eval})")
    rng = np.random.default_rng(seed)
    bounds = spec.bounds(base)
    theta = optimize.placed(spec.init(plant.model.dtype), base)
    best = optimize.group_loss(problems, plant, base, theta, pools, grad=False)[0]
    losses = [best]
    trace = [(per_eval, params.theta_to_json(theta))]
    bar = optimize.progress(n_evals, "random search") if progress else None
    t0 = time.perf_counter()
    for i in range(n_evals - 1):
        # sorted: device_put returns dicts in key order, so theta's order differs between 1 and N devices
        step = {k: sigma * jnp.asarray(rng.normal(size=theta[k].shape), theta[k].dtype) for k in sorted(theta)}
        cand = spec.clip({k: theta[k] + step[k] for k in theta}, bounds)
        loss = optimize.group_loss(problems, plant, base, cand, pools, grad=False)[0]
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
    return optimize.History(theta, losses, best, n_evals * per_eval, time.perf_counter() - t0, trace)


def cmaes_search(problem, plant: mjx_rollout.Plant, base, scn, *, env_steps: int, sigma: float = 0.5,
                 popsize: int | None = None, seed: int = 0, progress: bool = True) -> optimize.History:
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
    problems, pools = optimize.groups(problem, scn)
    spec = problems[0].spec
    per_eval = sum(b.n * p.cfg.n_steps for b, p in zip(pools, problems, strict=True))
    like = spec.init(plant.model.dtype)
    lo, hi = spec.bounds(base)
    box = np.stack([optimize.flatten(spec, lo), optimize.flatten(spec, hi)], axis=1)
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
    bar = optimize.progress(generations, "cma-es") if progress else None
    t0 = time.perf_counter()
    for _ in range(generations):
        told = []
        for _ in range(opt.population_size):
            x = opt.ask()
            theta = optimize.placed(optimize.unflatten(spec, x, like), base)
            loss = optimize.group_loss(problems, plant, base, theta, pools, grad=False)[0]
            spent += per_eval
            losses.append(loss)
            told.append((x, loss if math.isfinite(loss) else 1e30))
            if loss < best:
                best, best_x = loss, x
        opt.tell(told)
        trace.append((spent, params.theta_to_json(optimize.unflatten(spec, best_x, like))))
        if bar is not None:
            bar.update(1)
            bar.set_postfix_str(f"best {best:.4g}")
    if bar is not None:
        bar.close()
    theta = optimize.placed(optimize.unflatten(spec, best_x, like), base)
    return optimize.History(theta, losses, best, spent, time.perf_counter() - t0, trace)
