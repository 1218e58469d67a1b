"""Batched closed-loop MJX rollouts: env-steps/s against bare mjx.step, one tuning iteration, 1..N devices.

For each device count and batch size, in the same process and on the same plant
(``gen3jax.sim.mjx_rollout.make_plant``), all inside ``lax.scan`` over time and ``vmap`` over the
batch, sharded along the batch (:mod:`gen3jax.sim.sharding`):

- ``closed``: the full closed loop (servo, sensors with noise, hand, push, feedback delay buffer,
  the admittance controller every ``--divisor`` periods), final state only;
- ``bare``: ``mjx.step`` alone carrying the whole ``mjx.Data`` (what a plain MJX loop does);
- ``bare_state``: ``mjx.step`` alone carrying only qpos/qvel and rebuilding the Data from a
  template each period (as the closed loop does);

throughput = batch x steps / median wall time of a call (after a compiling call), and the ratio
closed / bare. With several devices, strong scaling keeps each ``--batch`` fixed across device
counts and weak scaling multiplies it by the device count. ``--tune-batch`` times one tuning
iteration (value and gradient of the loss over a ``--steps`` horizon, truncated BPTT with chunks of
100 periods and remat, plus the optax update). Example (GPU)::

    gen3jax bench scale --batch 1024 8192 65536 --steps 200 --dtype float32 --json
"""

from __future__ import annotations

import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np


def add_arguments(parser) -> None:
    parser.add_argument("--batch", type=int, nargs="+", default=[16, 64], help="batch sizes (default 16 64)")
    parser.add_argument("--steps", type=int, default=200, help="physics periods per rollout (default 200)")
    parser.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    parser.add_argument("--divisor", type=int, default=1, help="physics periods per control period (default 1)")
    parser.add_argument("--repeats", type=int, default=3, help="timed calls per point (median; default 3)")
    parser.add_argument("--devices", type=int, nargs="+", default=None,
                        help="device counts to run on (default: 1, 2, 4, ... up to every visible device)")
    parser.add_argument("--tune-batch", type=int, default=None,
                        help="batch of the timed tuning iteration (default: the smallest --batch; 0: skip)")
    parser.add_argument("--json", action="store_true", help="print one JSON document instead of a table")


def _time(fn, *args, repeats: int):
    """``(median seconds per call, compile seconds, temporary bytes)`` of a jitted ``fn`` compiled ahead
    of time (the timed calls run that executable; temp: XLA's memory analysis, None where not given)."""
    t0 = time.perf_counter()
    compiled = fn.lower(*args).compile()
    jax.block_until_ready(compiled(*args))
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), compile_s, _temp_bytes(compiled)


def _temp_bytes(compiled):
    try:
        return int(compiled.memory_analysis().temp_size_in_bytes)
    except Exception:  # not every backend reports it
        return None


def _peak_bytes():
    """Peak device memory of this process so far [bytes] (GPU; None where the backend does not say)."""
    stats = jax.devices()[0].memory_stats() or {}
    return stats.get("peak_bytes_in_use")


def _bare_fns(steps: int):
    """Plain mjx.step loops; the plant is an argument, as for the closed loop (nothing folded in)."""
    from mujoco import mjx

    @jax.jit
    def bare(plant, d):
        def body(x, _):
            return jax.vmap(lambda y: mjx.step(plant.mjx_model, y))(x), None

        return jax.lax.scan(body, d, None, length=steps)[0]

    @jax.jit
    def bare_state(plant, qpos, qvel):
        def body(c, _):
            d = jax.vmap(lambda q, v: mjx.step(plant.mjx_model, plant.data0.replace(qpos=q, qvel=v)))(*c)
            return (d.qpos, d.qvel), None

        return jax.lax.scan(body, (qpos, qvel), None, length=steps)[0]

    return bare, bare_state


def _device_counts(requested):
    n = jax.device_count()
    if requested:
        bad = [k for k in requested if not 1 <= k <= n]
        if bad:
            raise ValueError(f"--devices {bad}: this process sees {n} device(s)")
        return sorted(set(requested))
    counts, k = [], 1
    while k < n:
        counts.append(k)
        k *= 2
    return counts + [n]


def run(args) -> int:
    if args.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    from gen3jax.control.joint import default_gains
    from gen3jax.model import gen3
    from gen3jax.runtime.cache import enable_compilation_cache
    from gen3jax.sim import mjx_rollout, scenarios, sharding

    enable_compilation_cache()
    dtype = jnp.float32 if args.dtype == "float32" else jnp.float64
    model = gen3(dtype=dtype)
    plant = mjx_rollout.make_plant(model)
    dist = scenarios.ScenarioDist()
    cfg = mjx_rollout.RolloutConfig(n_steps=args.steps, divisor=args.divisor, max_delay=int(dist.delay[1]),
                                    record=False)
    gains = default_gains(model)
    bare, bare_state = _bare_fns(args.steps)
    closed = jax.jit(lambda p, g, s: mjx_rollout.rollout_batch(p, cfg, g, s)[0].qpos)
    counts = _device_counts(args.devices)
    rows = []
    for n_dev in counts:
        mesh = sharding.batch_mesh(jax.devices()[:n_dev])
        kinds = (("strong", 1), ("weak", n_dev)) if len(counts) > 1 and n_dev > 1 else (("strong", 1),)
        for scaling, factor in kinds:
            for b in args.batch:
                batch = b * factor
                scn = scenarios.sample(dist, batch, 0, model)._replace(divisor=jnp.full(batch, args.divisor, jnp.int32))
                scn, _ = sharding.pad(scn, n_dev)
                batch = scn.n
                scn = sharding.shard(scn, mesh)
                p, g = sharding.replicate(plant, mesh), sharding.replicate(gains, mesh)
                t_closed, c_closed, m_closed = _time(closed, p, g, scn, repeats=args.repeats)
                d = jax.vmap(lambda q: plant.data0.replace(qpos=q))(scn.q0)
                t_bare, c_bare, m_bare = _time(bare, p, d, repeats=args.repeats)
                t_state, _, _ = _time(bare_state, p, scn.q0, jnp.zeros_like(scn.q0), repeats=args.repeats)
                env = batch * args.steps
                rows.append(dict(devices=n_dev, scaling=scaling, batch=batch, steps=args.steps,
                                 closed_env_steps_s=env / t_closed, bare_env_steps_s=env / t_bare,
                                 bare_state_env_steps_s=env / t_state, ratio_closed_bare=t_bare / t_closed,
                                 ratio_closed_bare_state=t_state / t_closed,
                                 compile_closed_s=c_closed, compile_bare_s=c_bare, temp_closed_bytes=m_closed,
                                 temp_bare_bytes=m_bare, peak_device_bytes=_peak_bytes()))
    tune = _tune_iteration(args, model, plant, dist, counts[-1]) if (args.tune_batch or args.tune_batch is None) \
        else None
    doc = dict(device=str(jax.devices()[0].device_kind), platform=jax.default_backend(),
               visible_devices=jax.device_count(), dtype=args.dtype, divisor=args.divisor, rows=rows,
               tuning_iteration=tune)
    if args.json:
        json.dump(doc, sys.stdout, indent=1)
        print()
        return 0
    print(f"{doc['device']} ({doc['platform']}), {args.dtype}, {args.steps} steps, divisor {args.divisor}")
    print(f"{'dev':>3} {'scaling':>7} {'batch':>7} {'closed/s':>11} {'bare/s':>11} {'bare_state/s':>12} "
          f"{'closed/bare':>11} {'compile s':>9} {'temp MB':>8}")
    for r in rows:
        print(f"{r['devices']:>3} {r['scaling']:>7} {r['batch']:>7} {r['closed_env_steps_s']:>11.4g} "
              f"{r['bare_env_steps_s']:>11.4g} {r['bare_state_env_steps_s']:>12.4g} {r['ratio_closed_bare']:>11.3f} "
              f"{r['compile_closed_s']:>9.1f} {_mb(r['temp_closed_bytes']):>8}")
    if tune:
        print(f"tuning iteration: batch {tune['batch']}, {tune['steps']} steps on {tune['devices']} device(s): "
              f"{tune['seconds']:.3g} s ({tune['env_steps_s']:.4g} env-steps/s incl. gradient), "
              f"compile {tune['compile_s']:.1f} s, temp {_mb(tune['temp_bytes'])} MB")
    return 0


def _mb(n):
    return "-" if n is None else f"{n / 2**20:.0f}"


def _tune_iteration(args, model, plant, dist, n_dev):
    import optax

    from gen3jax.control.joint import default_gains
    from gen3jax.sim import mjx_rollout, scenarios, sharding
    from gen3jax.tuning import loss as tuning_loss
    from gen3jax.tuning import params

    batch = args.tune_batch or min(args.batch)
    chunk = 100 if args.steps % 100 == 0 and 100 % args.divisor == 0 else args.steps
    cfg = mjx_rollout.RolloutConfig(n_steps=args.steps, divisor=args.divisor, max_delay=int(dist.delay[1]), chunk=chunk,
                           remat=True)
    spec = params.TuneSpec()
    base = default_gains(model)
    opt = optax.chain(optax.clip_by_global_norm(1.0), optax.adam(0.05))
    mesh = sharding.batch_mesh(jax.devices()[:n_dev])
    scn = scenarios.sample(dist, batch, 1, model)._replace(divisor=jnp.full(batch, args.divisor, jnp.int32))
    scn, _ = sharding.pad(scn, n_dev)
    scn = sharding.shard(scn, mesh)
    theta = sharding.replicate(spec.init(model.dtype), mesh)

    @jax.jit
    def iteration(theta, state, scn):
        (loss, _), grad = jax.value_and_grad(
            lambda th: tuning_loss.batch_loss(plant, cfg, spec.gains(base, th), scn, tuning_loss.Weights(),
                                              carry_grad=0.0),
            has_aux=True)(theta)
        updates, state = opt.update(grad, state, theta)
        return spec.clip(optax.apply_updates(theta, updates)), state, loss

    state = opt.init(theta)
    seconds, compile_s, temp = _time(iteration, theta, state, scn, repeats=args.repeats)
    return dict(batch=scn.n, steps=args.steps, devices=n_dev, seconds=seconds, compile_s=compile_s,
                env_steps_s=scn.n * args.steps / seconds, temp_bytes=temp, peak_device_bytes=_peak_bytes())
