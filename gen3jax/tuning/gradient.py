"""The gradient methods: Adam (optax, with global-norm clipping and an optional schedule) and projected
L-BFGS with a backtracking line search, on theta from 0 (the defaults) through the differentiated rollouts.

Adam may follow a warm-up + cosine schedule (``schedule="cosine"``: ``optax.warmup_cosine_decay_schedule``,
a tenth of the iterations of warm-up, decay to 5 % of lr). L-BFGS (:func:`lbfgs`) takes the quasi-Newton
direction of ``optax.scale_by_lbfgs`` and a projected backtracking (Armijo) line search; every trial point
is one loss-and-gradient evaluation, counted like an Adam iteration, so both gradient methods spend the
same env-steps per evaluation (:mod:`gen3jax.tuning.optimize`). :func:`select_iterate` picks the returned
theta of either on a held-out selection pool.

**L-BFGS.** With f the batch loss, g its gradient and P_k the L-BFGS inverse-Hessian estimate of the last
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
"""

from __future__ import annotations

import math
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from gen3jax.sim import mjx_rollout
from gen3jax.sim.scenarios import Scenarios, take
from gen3jax.tuning import optimize, params
from gen3jax.tuning.checkpoint import load_checkpoint, read_checkpoint, save_checkpoint

SCHEDULES = ("constant", "cosine")
"""Adam's learning-rate schedules (:func:`learning_rate`)."""


def learning_rate(schedule: str, lr: float, iterations: int):
    """The learning rate of ``schedule`` (:data:`SCHEDULES`) over ``iterations``: a float or an optax schedule."""
    if schedule == "constant":
        return lr
    if schedule == "cosine":
        return optax.warmup_cosine_decay_schedule(0.1 * lr, lr, max(1, iterations // 10), max(2, iterations),
                                                  end_value=0.05 * lr)
    raise ValueError(f"adam: schedule must be one of {SCHEDULES}, got {schedule!r}")


def _batches(scn: Scenarios, batch: int, seed: int):
    """An endless stream of batches of size ``batch`` drawn from the pool without replacement per epoch."""
    rng = np.random.default_rng(seed)
    n = scn.n
    while True:
        order = rng.permutation(n)
        for i in range(0, n - batch + 1, batch):
            yield take(scn, np.sort(order[i:i + batch]))


def adam(problem, plant: mjx_rollout.Plant, base, scn, *, iterations: int, lr: float = 0.05,
         clip: float = 1.0, batch: int | None = None, seed: int = 0, checkpoint=None, checkpoint_every: int = 5,
         resume: bool = False, truncate: bool = True, progress: bool = True, on_iteration=None,
         checkpoint_config: dict | None = None, schedule: str = "constant") -> optimize.History:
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
    problems, pools = optimize.groups(problem, scn)
    if len(pools) > 1 and batch is not None:
        raise ValueError("adam: several rate divisors train on their whole pools (batch None)")
    spec = problems[0].spec
    batch = pools[0].n if batch is None else int(batch)
    if not 1 <= batch <= pools[0].n:
        raise ValueError(f"adam: batch must be in 1..{pools[0].n} (the pool), got {batch}")
    opt = optax.chain(optax.clip_by_global_norm(clip), optax.adam(learning_rate(schedule, lr, iterations)))
    dtype = plant.model.dtype
    bounds = spec.bounds(base)
    theta = optimize.placed(spec.init(dtype), base)
    state = opt.init(theta)
    start, best_theta, best_loss, losses, env_steps = 0, theta, math.inf, [], 0
    if resume and checkpoint is not None and pathlib.Path(checkpoint).exists():
        theta, state, start, best_theta, best_loss, losses, env_steps = load_checkpoint(
            checkpoint, spec, state, dtype, checkpoint_config)
        theta, state = optimize.placed(theta, base), optimize.placed(state, base)
    trace, iterates = [], []
    if start and checkpoint is not None:
        iterates = list(read_checkpoint(checkpoint).get("iterates", []))[:start]
    stream = _batches(pools[0], batch, seed)
    for _ in range(start):  # the same batch sequence as an uninterrupted run
        next(stream)
    bar = optimize.progress(iterations, "tune") if progress else None
    if bar is not None:
        bar.update(start)
    t0 = time.perf_counter()
    for it in range(start, iterations):
        b = (next(stream),) + pools[1:]
        loss, aux, grad = optimize.group_loss(problems, plant, base, theta, b, grad=True, truncate=truncate)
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
    return optimize.History(best_theta, losses, best_loss, env_steps, time.perf_counter() - t0, trace, iterates)


def lbfgs(problem, plant: mjx_rollout.Plant, base, scn, *, evaluations: int, memory: int = 5,
          shrink: float = 0.3, armijo: float = 1e-4, trials: int = 4, min_step: float = 1e-4,
          simple_decrease: bool = True, checkpoint=None, resume: bool = False, truncate: bool = True,
          progress: bool = True, checkpoint_config: dict | None = None) -> optimize.History:
    """Projected L-BFGS with a backtracking line search on the whole pool, from theta = 0 (the defaults).

    The iteration, its free set, line search and fallbacks: the module docstring.

    ``checkpoint``: written after every accepted step (the accepted theta, no optimiser state); ``resume``
    continues from it with an empty memory, evaluating the accepted theta again (counted).
    History: ``loss`` per evaluation, ``trace`` the best theta after each, ``iterates`` the evaluated thetas
    then the best one (``evaluations + 1``, the selection's candidates).
    """
    if evaluations < 1 or memory < 1 or trials < 1 or not (0 < shrink < 1) or not (0 < armijo < 1) or not (
            min_step > 0):
        raise ValueError(f"lbfgs: evaluations, memory, trials >= 1, 0 < shrink < 1, 0 < armijo < 1 and min_step > 0 "
                         f"required, got {evaluations}, {memory}, {trials}, {shrink}, {armijo}, {min_step}")
    problems, pools = optimize.groups(problem, scn)
    spec = problems[0].spec
    bounds = spec.bounds(base)
    direction = optax.scale_by_lbfgs(memory_size=memory)
    theta, ev, stopped = _lbfgs_start(problems, plant, base, pools, checkpoint if resume else None,
                                      checkpoint_config, truncate)
    ev.bar = optimize.progress(evaluations, "tune (L-BFGS)") if progress else None
    if ev.bar is not None:
        ev.bar.update(ev.done)
    t0 = time.perf_counter()
    f, g = ev(theta) if ev.done < evaluations and not stopped else (ev.best_loss, None)
    state, fresh, a_start, free_was = direction.init(theta), True, 1.0, None
    while ev.done < evaluations and not stopped:
        free = _free_set(theta, g, bounds)
        key = tuple(bool(b) for k in sorted(free) for b in np.asarray(free[k]).reshape(-1))
        if key != free_was:  # another free set: the memory's pairs are of other coordinates
            state, fresh, free_was = direction.init(theta), True, key
        g_free = _on(free, g)
        if _dot(g_free, g_free) == 0:  # stationary on the free coordinates: a KKT point of the box
            stopped = True
            break
        d, state, reset = _lbfgs_direction(direction, state, theta, g, free)
        if reset:  # lost curvature: steepest descent from an empty memory
            fresh, a_start = True, 1.0
        accepted, lowest, a = _line_search(ev, spec, bounds, theta, f, g, d, a_start, trials=trials, shrink=shrink,
                                           armijo=armijo, evaluations=evaluations)
        fallback = accepted is None and simple_decrease and lowest is not None
        accepted = lowest if fallback else accepted
        if accepted is None:
            # from an empty memory, the next search goes on shrinking (the same steps again would repeat
            # themselves); it stops where the step is below min_step: no descent along -g (a kink)
            a_start = a if fresh else 1.0
            state, fresh = direction.init(theta), True
            stopped = ev.done < evaluations and a_start * math.sqrt(_dot(d, d)) < min_step  # (not: budget spent)
            continue
        trial, f_t, g_t, step = accepted
        fresh, a_start = False, 1.0
        if fallback or _dot(step, jax.tree.map(lambda x, y: x - y, g_t, g)) <= 0:
            state, fresh = direction.init(trial), True
        theta, f, g = trial, f_t, g_t
        if checkpoint is not None:
            ev.save(checkpoint, theta, checkpoint_config)
    if ev.bar is not None:
        ev.bar.close()
    if checkpoint is not None:
        ev.save(checkpoint, theta, checkpoint_config, finished=stopped)
    return optimize.History(ev.best_theta, ev.losses, ev.best_loss, ev.done * ev.per_eval, time.perf_counter() - t0,
                            ev.trace, ev.iterates + [params.theta_to_json(ev.best_theta)])


class _Evaluations:
    """The loss-and-gradient evaluations of an L-BFGS run: how many, their losses and thetas, the best so far."""

    def __init__(self, problems, plant, base, pools, truncate: bool, theta, done: int = 0, best_loss=math.inf,
                 losses=(), iterates=()):
        self.problems, self.plant, self.base, self.pools, self.truncate = problems, plant, base, pools, truncate
        self.per_eval = sum(b.n * p.cfg.n_steps for b, p in zip(pools, problems, strict=True))
        self.done, self.best_theta, self.best_loss = done, theta, best_loss
        self.losses, self.iterates = list(losses), list(iterates)
        self.bar = None
        # before a resume: the best so far of the evaluated thetas and their losses, as they were
        self.trace = [((i + 1) * self.per_eval, self.iterates[int(np.argmin(self.losses[:i + 1]))])
                      for i in range(min(done, len(self.iterates)))]

    def __call__(self, x):
        """``(loss, gradient)`` at theta ``x``, recorded."""
        f, _, g = optimize.group_loss(self.problems, self.plant, self.base, x, self.pools, grad=True,
                                      truncate=self.truncate)
        self.done += 1
        if not math.isfinite(f):
            raise FloatingPointError(f"lbfgs: loss is {f} at evaluation {self.done}")
        if f < self.best_loss:
            self.best_loss, self.best_theta = f, x
        self.losses.append(f)
        self.iterates.append(params.theta_to_json(x))
        self.trace.append((self.done * self.per_eval, params.theta_to_json(self.best_theta)))
        if self.bar is not None:
            self.bar.update(1)
            self.bar.set_postfix_str(f"loss {f:.4g} best {self.best_loss:.4g}")
        return f, g

    def save(self, path, theta, config, finished: bool = False) -> None:
        """A checkpoint of the accepted ``theta`` (no optimiser state) and the history (:func:`save_checkpoint`)."""
        save_checkpoint(path, theta, (), self.done, self.best_theta, self.best_loss, self.losses,
                        self.done * self.per_eval, config, self.iterates, finished=finished)


def _lbfgs_start(problems, plant, base, pools, checkpoint, checkpoint_config, truncate: bool):
    """``(theta, evaluations, stopped)``: theta = 0, or the accepted theta and history of ``checkpoint`` where it
    exists (None: a fresh run); ``stopped``: that run had stopped before its budget."""
    spec, dtype = problems[0].spec, plant.model.dtype
    theta = optimize.placed(spec.init(dtype), base)
    if checkpoint is None or not pathlib.Path(checkpoint).exists():
        return theta, _Evaluations(problems, plant, base, pools, truncate, theta), False
    theta, _, done, best_theta, best_loss, losses, _ = load_checkpoint(checkpoint, spec, (), dtype, checkpoint_config)
    doc = read_checkpoint(checkpoint)
    ev = _Evaluations(problems, plant, base, pools, truncate, optimize.placed(best_theta, base), done, best_loss,
                      losses, list(doc.get("iterates", []))[:done])
    return optimize.placed(theta, base), ev, bool(doc.get("finished"))


def _dot(a, b) -> float:
    return float(sum(jnp.vdot(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)))


def _free_set(x, grad, bounds) -> dict:
    """False where ``x`` sits on a bound and ``-grad`` points out of the box."""
    return {k: ~(((v <= jnp.asarray(bounds[0][k], v.dtype)) & (grad[k] > 0))
                 | ((v >= jnp.asarray(bounds[1][k], v.dtype)) & (grad[k] < 0))) for k, v in x.items()}


def _on(mask, tree) -> dict:
    return {k: jnp.where(mask[k], v, 0) for k, v in tree.items()}


def _lbfgs_direction(direction, state, theta, g, free):
    """``(d, state, reset)``: the quasi-Newton direction of the free coordinates, or (``reset``: it does not
    descend) the scaled steepest descent from an empty memory."""
    g_free = _on(free, g)
    d, new_state = direction.update(g_free, state, theta)
    d = _on(free, jax.tree.map(lambda x: -x, d))
    if _dot(g, d) < 0:
        return d, new_state, False
    d, new_state = direction.update(g_free, direction.init(theta), theta)
    return _on(free, jax.tree.map(lambda x: -x, d)), new_state, True


def _line_search(evaluate: _Evaluations, spec, bounds, theta, f, g, d, a: float, *, trials: int, shrink: float,
                 armijo: float, evaluations: int):
    """Backtracking along ``d`` from step ``a``: ``(accepted, lowest, a)``, ``accepted`` the first trial
    ``(theta, loss, grad, step)`` that meets Armijo's condition (None if none), ``lowest`` the lowest trial
    below ``f`` otherwise, ``a`` the last step tried (shrunk after each refused trial)."""
    lowest = None
    for _ in range(trials):
        if evaluate.done >= evaluations:
            break
        trial = spec.clip(jax.tree.map(lambda x, y: x + a * y, theta, d), bounds)
        step = jax.tree.map(lambda x, y: x - y, trial, theta)
        f_t, g_t = evaluate(trial)
        if f_t <= f + armijo * _dot(g, step):
            return (trial, f_t, g_t, step), lowest, a
        if f_t < f and (lowest is None or f_t < lowest[1]):
            lowest = (trial, f_t, g_t, step)
        a *= shrink
    return None, lowest, a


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
    problems, pools = optimize.groups(problem, scn)
    spec = problems[0].spec
    idx = selection_points(len(iterates), points)
    per_eval = sum(b.n * p.cfg.n_steps for b, p in zip(pools, problems, strict=True))
    losses = []
    for i in idx:
        theta = optimize.placed(params.theta_from_json(spec, iterates[i], plant.model.dtype), base)
        losses.append(optimize.group_loss(problems, plant, base, theta, pools, grad=False)[0])
    k = int(np.argmin([v if math.isfinite(v) else math.inf for v in losses]))
    return dict(iterations=idx, losses=losses, chosen=idx[k], theta=iterates[idx[k]], env_steps=len(idx) * per_eval)
