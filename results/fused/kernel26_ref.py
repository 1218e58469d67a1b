"""The MJX (and fused xla) references of ``kernel26.py`` in float32, in a process without float64: the MJX rollout's
float32 scan does not run with ``jax_enable_x64`` on (a Python float promotes its carry to float64), while the
kernels of ``kernel26.py`` were traced with it on. Writes timings to $OUT/kernel.jsonl and final states to
$OUT/refs.npz, which ``kernel26.py`` compares with (``KERNEL_REFS``).

    PYTHONPATH=$PWD python results/fused/kernel26_ref.py
"""

import dataclasses
import json
import os
import time

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np

from gen3jax.control.joint import default_gains
from gen3jax.model import gen3
from gen3jax.sim import fused_rollout, mjx_rollout, scenarios
from gen3jax.tuning.config import TuneConfig

OUT = os.environ.get("OUT", ".")
LIGHT = bool(os.environ.get("REF_LIGHT"))
"""Only the MJX rows (no fused xla loop, no jacfwd): for a short device call."""
LOG = open(os.path.join(OUT, "kernel.jsonl"), "a")
T0 = time.perf_counter()


def emit(**row):
    row["device"] = str(jax.devices()[0].device_kind)
    row["t_s"] = round(time.perf_counter() - T0, 1)
    print(json.dumps(row), flush=True)
    LOG.write(json.dumps(row) + "\n")
    LOG.flush()


def timed(fn, *args, repeats=3):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)), first


refs = {}
m32 = gen3(dtype=jnp.float32)
dist = scenarios.ScenarioDist()
plant = mjx_rollout.make_plant(m32)
cfg = mjx_rollout.RolloutConfig(n_steps=500, max_delay=int(dist.delay[1]), record=False)
g = default_gains(m32)
mjx_fn = jax.jit(lambda p, g, s: mjx_rollout.rollout_batch(p, cfg, g, s)[0].qpos)
for b in (256, 4096):
    scn = scenarios.sample(dist, b, 0, m32)._replace(divisor=jnp.ones(b, jnp.int32))
    sec, first = timed(mjx_fn, plant, g, scn)
    emit(kind="loop_mjx_rollout", batch=b, steps=500, env_steps_s=b * 500 / sec, seconds=sec, compile_s=first)
    refs[f"loop_mjx_{b}"] = np.asarray(mjx_fn(plant, g, scn))
    for i, leaf in enumerate(jax.tree.leaves(scn)):
        refs[f"scn_{b}_{i}"] = np.asarray(leaf)
    if b == 256 and not LIGHT:
        xla_fn = jax.jit(lambda p, g, s: fused_rollout.rollout_batch(p, cfg, g, s)[0].qpos)
        sec, first = timed(xla_fn, plant, g, scn)
        emit(kind="loop_fused_xla", batch=b, steps=500, env_steps_s=b * 500 / sec, seconds=sec, compile_s=first)
        refs["loop_xla_256"] = np.asarray(xla_fn(plant, g, scn))

if os.environ.get("REF_LOOP_ONLY"):  # the closed-loop rows alone
    np.savez(os.path.join(OUT, "refs.npz"), **refs)
    raise SystemExit(0)
prob = TuneConfig.from_file("configs/tune_gpu.json").problem
tune_plant = mjx_rollout.make_plant(m32)
tune_cfg = dataclasses.replace(prob.problems()[0].cfg, record=False, chunk=None, remat=False)
spec, base = prob.spec, prob.base_gains(m32)
theta = spec.init(jnp.float32)
tune_scn = scenarios.sample(prob.scenarios, prob.n_train, prob.seed, m32)
mjx_tune = jax.jit(lambda th: mjx_rollout.rollout_batch(tune_plant, tune_cfg, spec.gains(base, th), tune_scn)[0].qpos)
sec, first = timed(mjx_tune, theta, repeats=1)
emit(kind="tune_size_mjx_rollout_forward_only", batch=tune_scn.n, steps=tune_cfg.n_steps, seconds=sec,
     compile_s=first, env_steps_s=tune_scn.n * tune_cfg.n_steps / sec)
refs["tune_mjx"] = np.asarray(mjx_tune(theta))
for i, leaf in enumerate(jax.tree.leaves(tune_scn)):
    refs[f"scn_tune_{i}"] = np.asarray(leaf)
if not LIGHT:
    short = dataclasses.replace(tune_cfg, n_steps=1000)
    scn16 = jax.tree.map(lambda x: x[:16], tune_scn)
    t0 = time.perf_counter()
    q_x, dq_x = fused_rollout.final_sensitivities(tune_plant, short, lambda th: spec.gains(base, th), theta, scn16,
                                                  engine="xla")
    emit(kind="fused_xla_jacfwd_16x1000", seconds_with_compile=time.perf_counter() - t0,
         dq_max=float(jnp.abs(dq_x).max()))
    refs["tang_q"], refs["tang_dq"] = np.asarray(q_x), np.asarray(dq_x)
np.savez(os.path.join(OUT, "refs.npz"), **refs)
