"""Issue 26 on the device: the closed loop as one fused period (lanes) against the MJX rollout, f32."""
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from gen3jax.control.joint import default_gains
from gen3jax.model import gen3
from gen3jax.runtime.cache import enable_compilation_cache
from gen3jax.sim import fused_rollout, mjx_rollout, scenarios

out = open(os.path.join(os.environ.get("OUT", "."), "lanes.jsonl"), "a")


def emit(**row):
    row["device"] = str(jax.devices()[0].device_kind)
    line = json.dumps(row)
    print(line, flush=True)
    out.write(line + "\n")
    out.flush()


def timed(fn, *args, repeats=3):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    compile_s = time.perf_counter() - t0
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)), compile_s


enable_compilation_cache()
steps = int(sys.argv[1])
model = gen3(dtype=jnp.float32)
plant = mjx_rollout.make_plant(model)
dist = scenarios.ScenarioDist()
cfg = mjx_rollout.RolloutConfig(n_steps=steps, max_delay=int(dist.delay[1]), record=False)
gains = default_gains(model)
mjx_fn = jax.jit(lambda p, g, s: mjx_rollout.rollout_batch(p, cfg, g, s)[0].qpos)
for batch in (int(b) for b in sys.argv[2:]):
    scn = scenarios.sample(dist, batch, 0, model)._replace(divisor=jnp.ones(batch, jnp.int32))
    t0 = time.perf_counter()
    prog = fused_rollout.lanes_program(plant, cfg, gains, scn)
    trace_s = time.perf_counter() - t0
    lanes_fn = jax.jit(lambda p, g, s: fused_rollout.rollout_lanes(p, cfg, g, s, prog).qpos)
    sec, comp = timed(lanes_fn, plant, gains, scn)
    emit(kind="fused_lanes", batch=batch, steps=steps, env_steps_s=batch * steps / sec, seconds=sec,
         compile_s=comp, trace_s=trace_s, nodes=prog.nodes)
    sec, comp = timed(mjx_fn, plant, gains, scn)
    emit(kind="mjx_rollout", batch=batch, steps=steps, env_steps_s=batch * steps / sec, seconds=sec, compile_s=comp)
    ref = np.asarray(mjx_fn(plant, gains, scn), np.float64)
    got = np.asarray(lanes_fn(plant, gains, scn), np.float64)
    scale = np.maximum(np.abs(ref).max(axis=1), 1e-30)
    rel = np.abs(got - ref).max(axis=1) / scale
    emit(kind="parity_lanes_vs_mjx_final_qpos_f32", batch=batch, steps=steps, worst_relative=float(rel.max()),
         median_relative=float(np.median(rel)))
