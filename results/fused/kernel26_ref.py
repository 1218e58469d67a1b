"""The float32 references of ``kernel26.py`` in a process with float64 off: MJX, XLA and the library's kernel row.

    PYTHONPATH=$PWD python results/fused/kernel26_ref.py loop     # forward dynamics 1M, closed loops, refs.npz
    PYTHONPATH=$PWD python results/fused/kernel26_ref.py fmad     # the forward-dynamics kernel built --fmad=false
    PYTHONPATH=$PWD python results/fused/kernel26_ref.py tune     # the tuning iteration, MJX and fused plants
    JAX_PLATFORMS=cpu python results/fused/kernel26_ref.py loop --prebuild   # nvcc only, into the cache

``loop``: forward dynamics, 1 048 576 states, float32: ``mjx.forward``, ``mjx.step``, gen3jax's XLA ``flops`` form and
the CUDA kernel of ``gen3jax bench throughput`` (:func:`gen3jax.bench.throughput.measure_kernel`, with its worst
difference from XLA); the joint-space law's closed loop (default ScenarioDist, 500 periods) at batch 256 and 4096:
the MJX rollout and (256) the fused xla form; final states and scenarios to $OUT/refs.npz for ``kernel26.py``
(``KERNEL_REFS``); ``tuneref`` (or ``loop`` with ``TUNE_REF=1``): the Cartesian law's MJX rollout at the
``configs/tune_gpu.json`` size (forward only), the tangent kernel's reference. ``fmad``: the
same kernel built with nvcc ``--fmad=false`` (no a*b+c contraction into FMAs), its worst difference from XLA and its
rate (run in its own process: the flags are part of the build, not of the kernel's name). ``tune``: one iteration
of ``configs/tune_gpu.json`` (value and gradient of the loss, :func:`gen3jax.tuning.optimize.value_and_grad`, the
config's full BPTT) on the MJX plant and on the fused plant (``make_plant(physics="fused")``, the xla form).
Each timing is the median of 3 calls after a first (compiling) call; rows to $OUT/kernel.jsonl as they come.
"""

import dataclasses
import json
import os
import sys
import time

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np

from gen3jax.bench import throughput
from gen3jax.control.joint import default_gains
from gen3jax.model import gen3
from gen3jax.native import cuda
from gen3jax.sim import fused_rollout, mjx_rollout, scenarios
from gen3jax.tuning import optimize
from gen3jax.tuning.config import TuneConfig

PART = sys.argv[1] if len(sys.argv) > 1 else "loop"
PREBUILD = "--prebuild" in sys.argv
OUT = os.environ.get("OUT", ".")
LOG = open(os.path.join(OUT, "kernel.jsonl"), "a")
T0 = time.perf_counter()
FD_BATCH = 1 << 20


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


def kernel_row(kind):
    """The library's kernel row (``bench throughput``): rate, build, worst relative difference from XLA."""
    row = throughput.measure_kernel("forward_dynamics", FD_BATCH, "float32", 3)
    emit(kind=kind, **{k: v for k, v in row.items() if k != "build"}, build=row.get("build"))
    return row


if PART == "fmad":
    cuda.NVCC_FLAGS = cuda.NVCC_FLAGS + ("--fmad=false",)
if PREBUILD:  # trace the rows' kernels as the device will and build them into $GEN3JAX_NATIVE_CACHE_DIR
    traced = throughput.kernel_trace("forward_dynamics", "float32")
    name, src = cuda.named_source(traced, cuda.Loop())
    emit(kind="prebuild", part=PART, kernel=name, **cuda.build(src, name, "cuda")[1])
    raise SystemExit(0)

if PART == "fmad":
    kernel_row("forward_dynamics_kernel_fmad_false")
    raise SystemExit(0)

refs = {}
m32 = gen3(dtype=jnp.float32)
if PART == "loop":
    for which in ("forward", "step"):
        row = throughput.measure_mjx(which, FD_BATCH, "float32", 3)
        emit(kind=f"mjx.{which}", batch=FD_BATCH, states_per_s=row["states_per_s"], seconds=row["seconds_per_call"],
             compile_s=row["compile_s"])
    row = throughput.measure("forward_dynamics", FD_BATCH, "float32", 3, form="flops")
    emit(kind="forward_dynamics_xla", batch=FD_BATCH, states_per_s=row["states_per_s"],
         seconds=row["seconds_per_call"])
    kernel_row("forward_dynamics_kernel")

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
        if b == 256:
            xla_fn = jax.jit(lambda p, g, s: fused_rollout.rollout_batch(p, cfg, g, s)[0].qpos)
            sec, first = timed(xla_fn, plant, g, scn)
            emit(kind="loop_fused_xla", batch=b, steps=500, env_steps_s=b * 500 / sec, seconds=sec, compile_s=first)
            refs["loop_xla_256"] = np.asarray(xla_fn(plant, g, scn))
        np.savez(os.path.join(OUT, "refs.npz"), **refs)

prob = TuneConfig.from_file("configs/tune_gpu.json").problem
problem = prob.problems()[0]
spec, base = prob.spec, prob.base_gains(m32)
theta = spec.init(jnp.float32)
tune_scn = scenarios.sample(prob.scenarios, prob.n_train, prob.seed, m32)
if PART == "tuneref" or (PART == "loop" and os.environ.get("TUNE_REF")):  # the tangent kernel's reference
    tune_cfg = dataclasses.replace(problem.cfg, record=False, chunk=None, remat=False)
    tune_plant = mjx_rollout.make_plant(m32)
    mjx_tune = jax.jit(lambda th: mjx_rollout.rollout_batch(tune_plant, tune_cfg, spec.gains(base, th), tune_scn)[0]
                       .qpos)
    sec, first = timed(mjx_tune, theta, repeats=1)
    emit(kind="tune_size_mjx_rollout_forward_only", batch=tune_scn.n, steps=tune_cfg.n_steps, seconds=sec,
         compile_s=first, env_steps_s=tune_scn.n * tune_cfg.n_steps / sec)
    refs["tune_mjx"] = np.asarray(mjx_tune(theta))
    for i, leaf in enumerate(jax.tree.leaves(tune_scn)):
        refs[f"scn_tune_{i}"] = np.asarray(leaf)
    np.savez(os.path.join(OUT, "refs.npz"), **refs)

if PART == "tune":
    for physics in os.environ.get("TUNE_PHYSICS", "mjx,fused").split(","):
        plant = mjx_rollout.make_plant(m32, physics=physics)

        def iteration(th, plant=plant):
            return optimize.value_and_grad(problem, plant, base, th, tune_scn, truncate=False)

        sec, first = timed(iteration, theta)
        (loss, _), grad = iteration(theta)
        emit(kind=f"tune_iteration_value_and_grad_{physics}", batch=tune_scn.n, steps=problem.cfg.n_steps,
             seconds=sec, first_call_s=first, loss=float(loss),
             grad=np.asarray(jax.flatten_util.ravel_pytree(grad)[0]).tolist())
