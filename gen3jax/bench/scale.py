"""Batched closed-loop MJX rollouts: env-steps/s against bare mjx.step, one tuning iteration, 1..N devices.

For each device count and batch size, in the same process and on the same plant
(``gen3jax.sim.mjx_rollout.make_plant``), all inside ``lax.scan`` over time and ``vmap`` over the
batch, sharded along the batch (:mod:`gen3jax.sim.sharding`):

- ``closed``: the full closed loop (servo, sensors with noise, hand, push, feedback delay buffer,
  the admittance controller every ``divisor`` periods), final state only;
- ``bare``: ``mjx.step`` alone carrying the whole ``mjx.Data`` (what a plain MJX loop does);
- ``bare_state``: ``mjx.step`` alone carrying only qpos/qvel and rebuilding the Data from a
  template each period (as the closed loop does);

- ``fused`` (``fused=True``): the same closed loop on gen3jax's own dynamics
  (:mod:`gen3jax.sim.fused_rollout`, contacts and constraints off as in the MJX plant): the ``xla`` form
  (vmap of a scan) and the ``lanes`` form (a control period's scalar graph as a batch of scalars in
  a ``fori_loop``: one fused program per period), final state only; on a GPU also the ``kernel`` form (the
  period's scalar graph and the time loop in one CUDA kernel, :mod:`gen3jax.native.cuda`; its build info, or
  the one-line reason it could not be built);

throughput = batch x steps / median wall time of a call (after a compiling call), and the ratio
closed / bare. With several devices, strong scaling keeps each batch fixed across device
counts and weak scaling multiplies it by the device count. ``tune_batch`` times one tuning
iteration (value and gradient of the loss over a ``steps`` horizon, truncated BPTT with chunks of
100 periods and remat, plus the optax update); with ``fused``, also on the fused plant (the same rollout and loss
with ``Plant.physics="fused"``: what ``gen3jax tune --plant fused`` trains on) and, on a GPU, the
kernel's forward tangents of the final state (``tuning_iteration_kernel``: one thread a scenario and a parameter).
:func:`collect` runs it all. Example (GPU)::

    gen3jax bench scale --batch 1024 8192 65536 --steps 200 --dtype float32 --json
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np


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


def collect(batches=(16, 64), steps: int = 200, dtype: str = "float32", divisor: int = 1, repeats: int = 3,
            devices=None, tune_batch: int | None = None, plants=("mjx", "fused")) -> dict:
    """Every row (module docstring) and the tuning iteration; the report dict (``device``, ``platform``,
    ``visible_devices``, ``dtype``, ``divisor``, ``rows``, ``tuning_iteration``).

    ``batches``: batch sizes; ``steps``: physics periods per rollout; ``divisor``: physics periods per control
    period; ``repeats``: timed calls per point (median); ``devices``: device counts (None: 1, 2, 4, ... up to
    every visible device); ``tune_batch``: batch of the tuning iteration (None: the smallest batch; 0: none);
    ``plants``: the tuning iteration's plants (``"mjx"``, ``"fused"``); with ``"fused"`` the fused rows too.
    ``dtype="float64"`` turns JAX's float64 on.

    Raises:
      ValueError: a device count this process does not see.
    """
    if dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    from gen3jax.control.joint import default_gains
    from gen3jax.model import gen3
    from gen3jax.runtime.cache import enable_compilation_cache
    from gen3jax.sim import mjx_rollout, scenarios, sharding

    bad = [p for p in plants if p not in ("mjx", "fused")]
    if bad or not plants:
        raise ValueError(f"plants must be some of mjx, fused, got {list(plants)!r}")
    fused = "fused" in plants
    enable_compilation_cache()
    jdtype = jnp.float32 if dtype == "float32" else jnp.float64
    model = gen3(dtype=jdtype)
    plant = mjx_rollout.make_plant(model)
    dist = scenarios.ScenarioDist()
    cfg = mjx_rollout.RolloutConfig(n_steps=steps, divisor=divisor, max_delay=int(dist.delay[1]), record=False)
    gains = default_gains(model)
    bare, bare_state = _bare_fns(steps)
    closed = jax.jit(lambda p, g, s: mjx_rollout.rollout_batch(p, cfg, g, s)[0].qpos)
    counts = _device_counts(devices)
    rows = []
    for n_dev in counts:
        mesh = sharding.batch_mesh(jax.devices()[:n_dev])
        kinds = (("strong", 1), ("weak", n_dev)) if len(counts) > 1 and n_dev > 1 else (("strong", 1),)
        for scaling, factor in kinds:
            for b in batches:
                batch = b * factor
                scn = scenarios.sample(dist, batch, 0, model)._replace(divisor=jnp.full(batch, divisor, jnp.int32))
                scn, _ = sharding.pad(scn, n_dev)
                batch = scn.n
                scn = sharding.shard(scn, mesh)
                p, g = sharding.replicate(plant, mesh), sharding.replicate(gains, mesh)
                t_closed, c_closed, m_closed = _time(closed, p, g, scn, repeats=repeats)
                d = jax.vmap(lambda q: plant.data0.replace(qpos=q))(scn.q0)
                t_bare, c_bare, m_bare = _time(bare, p, d, repeats=repeats)
                t_state, _, _ = _time(bare_state, p, scn.q0, jnp.zeros_like(scn.q0), repeats=repeats)
                env = batch * steps
                extra = _fused_row(plant, cfg, g, scn, repeats, env) if fused else {}
                rows.append(dict(**extra, devices=n_dev, scaling=scaling, batch=batch, steps=steps,
                                 closed_env_steps_s=env / t_closed, bare_env_steps_s=env / t_bare,
                                 bare_state_env_steps_s=env / t_state, ratio_closed_bare=t_bare / t_closed,
                                 ratio_closed_bare_state=t_state / t_closed,
                                 compile_closed_s=c_closed, compile_bare_s=c_bare, temp_closed_bytes=m_closed,
                                 temp_bare_bytes=m_bare, peak_device_bytes=_peak_bytes()))
    tune = _tune_iteration(tune_batch or min(batches), steps, divisor, repeats, model, plant, dist, counts[-1]) \
        if "mjx" in plants and (tune_batch or tune_batch is None) else None
    tune_fused = _tune_iteration(tune_batch or min(batches), steps, divisor, repeats, model, plant, dist, 1,
                                 plant_kind="fused") if fused and (tune_batch or tune_batch is None) else None
    tune_kernel = _tune_kernel(tune_batch or min(batches), steps, divisor, repeats, model, plant, dist) \
        if fused and (tune_batch or tune_batch is None) else None
    return dict(device=str(jax.devices()[0].device_kind), platform=jax.default_backend(),
                visible_devices=jax.device_count(), dtype=dtype, divisor=divisor, rows=rows, tuning_iteration=tune,
                tuning_iteration_fused=tune_fused, tuning_iteration_kernel=tune_kernel)


def _fused_row(plant, cfg, gains, scn, repeats: int, env: int) -> dict:
    """The fused closed loop's env-steps/s, both forms, on the batch of the MJX row (module docstring)."""
    from gen3jax.sim import fused_rollout

    xla = jax.jit(lambda p, g, s: fused_rollout.rollout_batch(p, cfg, g, s)[0].qpos)
    t_xla, c_xla, _ = _time(xla, plant, gains, scn, repeats=repeats)
    t0 = time.perf_counter()
    prog = fused_rollout.lanes_program(plant, cfg, gains, scn)
    trace_s = time.perf_counter() - t0
    lanes = jax.jit(lambda p, g, s: fused_rollout.rollout_lanes(p, cfg, g, s, prog).qpos)
    t_lanes, c_lanes, m_lanes = _time(lanes, plant, gains, scn, repeats=repeats)
    row = dict(fused_xla_env_steps_s=env / t_xla, fused_lanes_env_steps_s=env / t_lanes, compile_fused_xla_s=c_xla,
               compile_fused_lanes_s=c_lanes, trace_lanes_s=trace_s, lanes_nodes=prog.nodes,
               temp_fused_lanes_bytes=m_lanes)
    return {**row, **_kernel_row(plant, cfg, gains, scn, repeats, env)}


def _kernel_row(plant, cfg, gains, scn, repeats: int, env: int) -> dict:
    """On a GPU, the closed loop as one CUDA kernel (``fused_rollout`` engine ``"kernel"``): env-steps/s, first call,
    build (nvcc time or cached, ptxas's registers and stack); where it cannot be built, its one-line reason. Not
    on a CPU (its host build is a check, not a benchmark)."""
    from gen3jax.native import cuda
    from gen3jax.sim import fused_rollout

    if cuda.platform() != "cuda":
        return {}
    try:
        kern = fused_rollout.kernel_program(plant, cfg, gains, scn)
    except cuda.KernelUnavailable as err:
        return dict(fused_kernel_error=str(err))
    fn = jax.jit(lambda p, g, s: fused_rollout.rollout_kernel(p, cfg, g, s, kern).qpos)
    t, c, _ = _time(fn, plant, gains, scn, repeats=repeats)
    return dict(fused_kernel_env_steps_s=env / t, first_call_fused_kernel_s=c, fused_kernel_build=kern.build_info)


def _tune_iteration(batch: int, steps: int, divisor: int, repeats: int, model, plant, dist, n_dev: int,
                    plant_kind: str = "mjx") -> dict:
    """One tuning iteration at ``batch`` (value and gradient of the loss over ``steps`` periods, the optax
    update) on ``n_dev`` devices, timed: seconds per call, compile seconds, env-steps/s, memory."""
    import optax

    from gen3jax.control.joint import default_gains
    from gen3jax.sim import mjx_rollout, scenarios, sharding
    from gen3jax.tuning import loss as tuning_loss
    from gen3jax.tuning import params

    chunk = 100 if steps % 100 == 0 and 100 % divisor == 0 else steps
    cfg = mjx_rollout.RolloutConfig(n_steps=steps, divisor=divisor, max_delay=int(dist.delay[1]), chunk=chunk,
                           remat=True)
    spec = params.TuneSpec()
    base = default_gains(model)
    opt = optax.chain(optax.clip_by_global_norm(1.0), optax.adam(0.05))
    mesh = sharding.batch_mesh(jax.devices()[:n_dev])
    scn = scenarios.sample(dist, batch, 1, model)._replace(divisor=jnp.full(batch, divisor, jnp.int32))
    scn, _ = sharding.pad(scn, n_dev)
    scn = sharding.shard(scn, mesh)
    theta = sharding.replicate(spec.init(model.dtype), mesh)

    plant = dataclasses.replace(plant, physics=plant_kind)  # the one rollout: mjx.step or the fused step

    def loss(th):
        return tuning_loss.batch_loss(plant, cfg, spec.gains(base, th), scn, tuning_loss.Weights(), carry_grad=0.0)

    @jax.jit
    def iteration(theta, state, scn):
        (loss_value, _), grad = jax.value_and_grad(loss, has_aux=True)(theta)
        updates, state = opt.update(grad, state, theta)
        return spec.clip(optax.apply_updates(theta, updates)), state, loss_value

    state = opt.init(theta)
    seconds, compile_s, temp = _time(iteration, theta, state, scn, repeats=repeats)
    return dict(plant=plant_kind, batch=scn.n, steps=steps, devices=n_dev, seconds=seconds, compile_s=compile_s,
                env_steps_s=scn.n * steps / seconds, temp_bytes=temp, peak_device_bytes=_peak_bytes())


def _tune_kernel(batch: int, steps: int, divisor: int, repeats: int, model, plant, dist) -> dict | None:
    """On a GPU, the tuning iteration's rollouts through the tangent kernel (``fused_rollout`` engine ``"kernel"``,
    one thread a scenario and a tuned parameter): final q and dq/dtheta over ``steps`` periods, timed like
    :func:`_tune_iteration` (forward tangents of the final state: not the loss and its gradient, which need the
    records); where it cannot be built, its one-line reason. None on a CPU."""
    from gen3jax.control.joint import default_gains
    from gen3jax.native import cuda
    from gen3jax.sim import fused_rollout, mjx_rollout, scenarios
    from gen3jax.tuning import params

    if cuda.platform() != "cuda":
        return None
    cfg = mjx_rollout.RolloutConfig(n_steps=steps, divisor=divisor, max_delay=int(dist.delay[1]), record=False)
    spec, base = params.TuneSpec(), default_gains(model)
    scn = scenarios.sample(dist, batch, 1, model)._replace(divisor=jnp.full(batch, divisor, jnp.int32))
    theta = spec.init(model.dtype)
    flat, unravel = jax.flatten_util.ravel_pytree(theta)

    def gains_of(th):
        return spec.gains(base, th)

    try:
        kern = fused_rollout.kernel_program(plant, cfg, gains_of(theta), scn, tangents=True)
    except cuda.KernelUnavailable as err:
        return dict(plant="fused kernel", error=str(err))
    fn = jax.jit(lambda th: fused_rollout.sensitivities_kernel(plant, cfg, gains_of, th, unravel, scn, kern))
    seconds, compile_s, _ = _time(fn, flat, repeats=repeats)
    return dict(plant="fused kernel", what="final q and dq/dtheta (forward tangents)", batch=scn.n, steps=steps,
                tangents=int(flat.size), seconds=seconds, compile_s=compile_s, env_steps_s=scn.n * steps / seconds,
                build=kern.build_info)


def fused_parity(batch: int = 64, steps: int = 2500, dtype: str = "float32", seed: int = 0) -> dict:
    """The fused plant against the MJX rollout, scenario for scenario, on the default device: the largest
    relative difference (max entry error over max |entry| of each scenario) of the final q, qd and command, for
    the ``xla`` and ``lanes`` forms, and of lanes against xla (same equations, same algorithm)."""
    if dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    from gen3jax.control.joint import default_gains
    from gen3jax.model import gen3
    from gen3jax.sim import fused_rollout, mjx_rollout, scenarios

    model = gen3(dtype=jnp.float32 if dtype == "float32" else jnp.float64)
    plant = mjx_rollout.make_plant(model)
    dist = scenarios.ScenarioDist()
    scn = scenarios.sample(dist, batch, seed, model)._replace(divisor=jnp.ones(batch, jnp.int32))
    cfg = mjx_rollout.RolloutConfig(n_steps=steps, max_delay=int(dist.delay[1]), record=False)
    gains = default_gains(model)
    ref = mjx_rollout.simulate(plant, cfg, gains, scn)[0]
    xla = fused_rollout.simulate(plant, cfg, gains, scn, engine="xla")[0]
    lanes = fused_rollout.simulate(plant, cfg, gains, scn, engine="lanes")[0]

    def worst(a, b):
        a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
        scale = np.maximum(np.abs(b).max(axis=1), 1e-300)
        return float((np.abs(a - b).max(axis=1) / scale).max())

    out = dict(device=str(jax.devices()[0].device_kind), batch=batch, steps=steps, dtype=dtype)
    for name in ("qpos", "qvel", "cmd"):
        out[f"xla_vs_mjx_{name}"] = worst(getattr(xla, name), getattr(ref, name))
        out[f"lanes_vs_mjx_{name}"] = worst(getattr(lanes, name), getattr(ref, name))
        out[f"lanes_vs_xla_{name}"] = worst(getattr(lanes, name), getattr(xla, name))
    return out
