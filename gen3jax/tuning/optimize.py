"""What every tuning optimiser shares: the problem, its batch loss and gradient, the run history.

The optimisers (:mod:`gen3jax.tuning.gradient`: Adam and L-BFGS; :mod:`gen3jax.tuning.baselines`:
CMA-ES and the (1+1)-ES) work on theta (:mod:`gen3jax.tuning.params`) against the same batch loss
(:func:`gen3jax.tuning.loss.batch_loss`) and count their simulation budget in env-steps (one
env-step: one scenario advanced one physics period): a gradient iteration costs
``batch x n_steps`` env-steps (its backward pass is extra compute, reported as wall time, not as
env-steps), and so does one candidate evaluation of a derivative-free baseline.

Every optimiser keeps the bounds of :meth:`gen3jax.tuning.params.TuneSpec.bounds` (so each theta is a
valid gains file) and returns in :attr:`History.trace` the best theta so far after each
iteration or generation with the env-steps spent, from which the run draws validation curves.

Several rate divisors: ``problem`` and ``scn`` may be tuples (one problem and pool per divisor, each
its own compiled rollout); the loss is then the mean over the scenarios of all pools (each pool's
batch loss weighted by its size), and one iteration costs the sum of the pools' env-steps.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from gen3jax.sim import mjx_rollout
from gen3jax.sim.scenarios import Scenarios
from gen3jax.tuning import loss as tuning_loss
from gen3jax.tuning import params
from gen3jax.tuning.terms import LossScales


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


def groups(problem, scn):
    """``(problems, pools)`` as tuples (one per rate divisor)."""
    if isinstance(problem, Problem):
        return (problem,), (scn,)
    if len(problem) != len(scn) or not problem:
        raise ValueError("optimize: one scenario pool per problem (rate divisor) required")
    return tuple(problem), tuple(scn)


def group_loss(problems, plant, base, theta, pools, grad: bool, truncate: bool = True):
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


def placed(tree, like):
    """``tree`` on the devices, with the sharding, of ``like``'s first leaf (replicated gains give a
    replicated theta): every iteration then calls the compiled step with the same input shardings."""
    sharding = getattr(jax.tree.leaves(like)[0], "sharding", None)
    if sharding is None or len(sharding.device_set) == 1:  # one device: leave it (same jit cache entry)
        return tree
    return jax.device_put(tree, sharding)


def progress(total: int, desc: str):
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
