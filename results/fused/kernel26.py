"""Issue 26 on the device: the closed loop as one CUDA kernel (:mod:`gen3jax.native.cuda`) against MJX.

From the repository root, with the cp312 wheels installed::

    PYTHONPATH=$PWD python results/fused/kernel26.py              # on the GPU: rows to $OUT/kernel.jsonl
    PYTHONPATH=$PWD python results/fused/kernel26.py --prebuild   # no GPU: trace, nvcc into the cache only

Kernels (float32 unless said; the forward-dynamics kernel and every MJX reference are ``kernel26_ref.py``'s, in a
process with float64 off, whose final states this one compares with through ``KERNEL_REFS``): the joint-space law's
closed loop of ``bench scale``/``lanes26.py`` (default ScenarioDist, 500 periods, batch 256 and 4096) in float32 and
float64; the Cartesian law's closed loop of ``configs/tune_gpu.json`` (256 scenarios x 2500 periods) with its 11
forward tangents (one thread a scenario and a tangent). Each timing is the median of 3 calls after a first
(compile) call; MJX rows at the tuning size once. ``--prebuild`` traces the same periods and builds the CUDA
libraries into ``$GEN3JAX_NATIVE_CACHE_DIR`` (same source, nvcc release and jaxlib: the device finds them).
"""

import concurrent.futures
import dataclasses
import json
import os
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)  # float64 parity rows; every model below names its dtype

import jax.flatten_util  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from gen3jax.control.joint import default_gains  # noqa: E402
from gen3jax.model import gen3  # noqa: E402
from gen3jax.native import cuda  # noqa: E402
from gen3jax.sim import fused_rollout, mjx_rollout, scenarios  # noqa: E402
from gen3jax.tuning.config import TuneConfig  # noqa: E402

PREBUILD = "--prebuild" in sys.argv
T0 = time.perf_counter()
OUT = open(os.path.join(os.environ.get("OUT", "."), "kernel.jsonl"), "a")


def emit(**row):
    row["device"] = str(jax.devices()[0].device_kind)
    row["t_s"] = round(time.perf_counter() - T0, 1)
    line = json.dumps(row)
    print(line, flush=True)
    OUT.write(line + "\n")
    OUT.flush()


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


def worst_rel(got, ref):
    got, ref = np.asarray(got, np.float64), np.asarray(ref, np.float64)
    scale = np.maximum(np.abs(ref).reshape(len(ref), -1).max(axis=1), 1e-30)
    rel = np.abs(got - ref).reshape(len(ref), -1).max(axis=1) / scale
    return float(rel.max()), float(np.median(rel))


# --- the problems ---------------------------------------------------------------------------------------------
m32, m64 = gen3(dtype=jnp.float32), gen3(dtype=jnp.float64)
dist = scenarios.ScenarioDist()
LOOP_STEPS = 500
joint = {}
for name, m in (("float32", m32), ("float64", m64)):
    plant = mjx_rollout.make_plant(m)
    cfg = mjx_rollout.RolloutConfig(n_steps=LOOP_STEPS, max_delay=int(dist.delay[1]), record=False)
    joint[name] = (plant, cfg, default_gains(m))
conf = TuneConfig.from_file("configs/tune_gpu.json")
prob = conf.problem
tune_plant = mjx_rollout.make_plant(m32)
tune_cfg = dataclasses.replace(prob.problems()[0].cfg, record=False, chunk=None, remat=False)
spec, base = prob.spec, prob.base_gains(m32)
theta = spec.init(jnp.float32)
flat, unravel = jax.flatten_util.ravel_pytree(theta)


def gains_of(th):
    return spec.gains(base, th)


def scn_joint(m, batch, seed=0):
    return scenarios.sample(dist, batch, seed, m)._replace(divisor=jnp.ones(batch, jnp.int32))


t0 = time.perf_counter()
ONLY = set(filter(None, os.environ.get("KERNEL_TRACES", "").split(",")))  # empty: every kernel
traces = {}
for name in ("float32", "float64"):
    if not ONLY or f"joint_loop_{name}" in ONLY:
        plant, cfg, g = joint[name]
        traces[f"joint_loop_{name}"] = fused_rollout.kernel_trace(plant, cfg, g, scn_joint(plant.model, 2))
tune_scn = scenarios.sample(prob.scenarios, prob.n_train, prob.seed, m32)
if not ONLY or "cartesian_tangents_f32" in ONLY:
    traces["cartesian_tangents_f32"] = fused_rollout.kernel_trace(tune_plant, tune_cfg, gains_of(theta), tune_scn,
                                                                  tangents=True)
emit(kind="traces", seconds=time.perf_counter() - t0, nodes={k: v[0].nodes for k, v in traces.items()})

# --- build every kernel at once (nvcc processes in parallel; cached ones load) ---------------------------------
where = "cuda" if PREBUILD else cuda.platform()


cuda.NVCC_TIMEOUT_S = float(os.environ.get("KERNEL_NVCC_TIMEOUT_S", cuda.NVCC_TIMEOUT_S))


def build(item):
    name, (traced, loop) = item
    kname, src = cuda.named_source(traced, loop)
    t = time.perf_counter()
    try:
        _, info = cuda.build(src, kname, where)
    except cuda.KernelUnavailable as err:  # a miss that would not build in time: the rows that need it say so
        info = {"error": str(err)}
    return name, dict(info, wall_s=round(time.perf_counter() - t, 1), kernel=kname)


with concurrent.futures.ThreadPoolExecutor(int(os.environ.get("KERNEL_JOBS", "4"))) as pool:
    for name, info in pool.map(build, traces.items()):
        emit(kind="build", which=name, **info)
if PREBUILD:
    sys.exit(0)

SKIP = set(os.environ.get("KERNEL_SKIP", "").split(","))
REFS = dict(np.load(os.environ["KERNEL_REFS"])) if os.environ.get("KERNEL_REFS") else {}


def same_scenarios(scn, tag):
    """The reference process's scenarios (``tag``) where it wrote them, in the dtypes of ``scn``."""
    if f"scn_{tag}_0" not in REFS:
        return scn
    leaves = jax.tree.leaves(scn)
    return jax.tree.unflatten(jax.tree.structure(scn), [jnp.asarray(REFS[f"scn_{tag}_{i}"], x.dtype)
                                                         for i, x in enumerate(leaves)])


def section(fn):
    if fn.__name__ in SKIP:
        return fn
    try:
        fn()
    except Exception as err:  # one section's failure is a row; the others still run
        emit(kind="error", section=fn.__name__, error=f"{type(err).__name__}: {str(err)[:400]}")
    return fn


# --- the closed loop, joint-space law, 500 periods ---------------------------------------------------------------
@section
def closed_loop():
    plant, cfg, g = joint["float32"]
    mjx_fn = jax.jit(lambda p, g, s: mjx_rollout.rollout_batch(p, cfg, g, s)[0].qpos)
    for b in (256, 4096):
        scn = same_scenarios(scn_joint(m32, b), b)
        kern = fused_rollout.kernel_program(plant, cfg, g, scn)
        k_fn = jax.jit(lambda p, g, s: fused_rollout.rollout_kernel(p, cfg, g, s, kern).qpos)
        sec, first = timed(k_fn, plant, g, scn)
        emit(kind="loop_kernel", batch=b, steps=LOOP_STEPS, env_steps_s=b * LOOP_STEPS / sec, seconds=sec,
             first_call_s=first)
        noise_fn = jax.jit(lambda s: fused_rollout.noise_stream(mjx_rollout.with_plant_latency(
            plant, cfg, s)[0], s, jnp.float32))
        sec_n, _ = timed(noise_fn, scn)
        emit(kind="loop_kernel_noise_stream_only", batch=b, seconds=sec_n)
        got = k_fn(plant, g, scn)
        if f"loop_mjx_{b}" in REFS:
            for which in ("mjx", "xla"):
                if f"loop_{which}_{b}" in REFS:
                    w, med = worst_rel(got, REFS[f"loop_{which}_{b}"])
                    emit(kind=f"parity_kernel_vs_{which}_final_qpos_f32", batch=b, steps=LOOP_STEPS,
                         worst_relative=w, median_relative=med)
            continue
        sec_m, first_m = timed(mjx_fn, plant, g, scn)
        emit(kind="loop_mjx_rollout", batch=b, steps=LOOP_STEPS, env_steps_s=b * LOOP_STEPS / sec_m, seconds=sec_m,
             compile_s=first_m, kernel_over_mjx=sec_m / sec)
        ref = mjx_fn(plant, g, scn)
        w, med = worst_rel(got, ref)
        emit(kind="parity_kernel_vs_mjx_final_qpos_f32", batch=b, steps=LOOP_STEPS, worst_relative=w,
             median_relative=med)
        if b == 256:
            xla_fn = jax.jit(lambda p, g, s: fused_rollout.rollout_batch(p, cfg, g, s)[0].qpos)
            sec_x, first_x = timed(xla_fn, plant, g, scn)
            emit(kind="loop_fused_xla", batch=b, steps=LOOP_STEPS, env_steps_s=b * LOOP_STEPS / sec_x, seconds=sec_x,
                 compile_s=first_x)
            w, med = worst_rel(got, xla_fn(plant, g, scn))
            emit(kind="parity_kernel_vs_fused_xla_final_qpos_f32", batch=b, worst_relative=w, median_relative=med)


# float64: the kernel against the MJX rollout
@section
def float64_parity():
    plant64, cfg64, g64 = joint["float64"]
    scn64 = scn_joint(m64, 64)
    got = fused_rollout.simulate(plant64, cfg64, g64, scn64, engine="kernel")[0]
    ref = mjx_rollout.simulate(plant64, cfg64, g64, scn64)[0]
    for field in ("qpos", "qvel", "cmd"):
        w, med = worst_rel(getattr(got, field), getattr(ref, field))
        emit(kind=f"parity_kernel_vs_mjx_final_{field}_f64", batch=64, steps=LOOP_STEPS, worst_relative=w,
             median_relative=med)


# --- one tuning iteration's rollouts with the 11 tangents: configs/tune_gpu.json size -----------------------------
@section
def tune_iteration():
    scn = same_scenarios(tune_scn, "tune")
    kt = fused_rollout.kernel_program(tune_plant, tune_cfg, gains_of(theta), scn, tangents=True)
    sens = jax.jit(lambda th: fused_rollout.sensitivities_kernel(tune_plant, tune_cfg, gains_of, th, unravel, scn, kt))
    sec, first = timed(sens, flat)
    n = scn.n * tune_cfg.n_steps
    emit(kind="tune_iteration_kernel_q_and_dq_dtheta", batch=scn.n, steps=tune_cfg.n_steps,
         tangents=int(flat.size), seconds=sec, first_call_s=first, env_steps_s=n / sec)
    q_k, dq_k = sens(flat)
    emit(kind="tune_kernel_dq", dq_max=float(jnp.abs(dq_k).max()), finite=bool(jnp.all(jnp.isfinite(dq_k))))
    if "tune_mjx" in REFS:
        w, med = worst_rel(q_k, REFS["tune_mjx"])
        emit(kind="parity_tune_kernel_vs_mjx_final_qpos_f32", batch=scn.n, steps=tune_cfg.n_steps, worst_relative=w,
             median_relative=med)


# tangents against the XLA fused rollout's jacfwd (float32, 16 scenarios x 1000 periods: the same kernel)
@section
def tangents_vs_xla():
    if "tang_dq" not in REFS:
        return
    scn = same_scenarios(tune_scn, "tune")
    kt = fused_rollout.kernel_program(tune_plant, tune_cfg, gains_of(theta), scn, tangents=True)
    short = dataclasses.replace(tune_cfg, n_steps=1000)
    scn16 = jax.tree.map(lambda x: x[:16], scn)
    q_s, dq_s = jax.jit(lambda th: fused_rollout.sensitivities_kernel(tune_plant, short, gains_of, th, unravel, scn16,
                                                                      kt))(flat)
    dq_x = REFS["tang_dq"]
    scale = float(np.abs(dq_x).max())
    emit(kind="tangents_kernel_vs_fused_xla_jacfwd_f32", batch=16, steps=1000,
         worst_relative_to_max=float(np.abs(np.asarray(dq_s) - dq_x).max()) / max(scale, 1e-30), dq_max=scale,
         dq_kernel_max=float(jnp.abs(dq_s).max()), q_worst_relative=worst_rel(q_s, REFS["tang_q"])[0])


emit(kind="done")
