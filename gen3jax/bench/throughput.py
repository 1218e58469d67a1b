"""``gen3jax bench throughput``: batched dynamics throughput (states/s) on the default device.

Inputs live on the device and results stay there (``block_until_ready``, no host copy): this is
the rate a batched rollout or tuning loop sees, on the CPU or a GPU. For the latency a control
loop sees (NumPy in, NumPy out), use ``gen3jax bench dynamics``.
"""

from __future__ import annotations

import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from gen3jax import dynamics, model

FUNCTIONS = {
    "forward_dynamics": lambda m, q, qd, tau, form: dynamics.forward_dynamics(m, q, qd, tau, form=form),
    "mass_matrix": lambda m, q, qd, tau, form: dynamics.mass_matrix(m, q, form=form),
    "bias": lambda m, q, qd, tau, form: dynamics.bias(m, q, qd, form=form),
    "gravity": lambda m, q, qd, tau, form: dynamics.gravity(m, q, form=form),
}


def add_arguments(parser) -> None:
    parser.add_argument("--batch", type=int, nargs="+", default=[1024, 65536], help="vmap batch sizes")
    parser.add_argument("--dtype", nargs="+", choices=["float32", "float64"], default=["float32"])
    parser.add_argument("--functions", nargs="+", choices=sorted(FUNCTIONS), default=["forward_dynamics"])
    parser.add_argument("--form", nargs="+", choices=dynamics.FORMS, default=list(dynamics.FORMS),
                        help="formulations (gen3jax.dynamics: 'ops' for single calls, 'flops' for batches)")
    parser.add_argument("--repeats", type=int, default=10, help="timed calls per point (median)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def measure(fn_name: str, batch: int, dtype: str, repeats: int, seed: int = 0, form: str = "ops") -> dict:
    """Median states/s of ``vmap(fn)`` at one batch size and dtype, compile time apart."""
    m = model.gen3(dtype=jnp.dtype(dtype))
    rng = np.random.default_rng(seed)
    lo = np.where(np.isfinite(m.q_lower), np.asarray(m.q_lower), -np.pi)
    hi = np.where(np.isfinite(m.q_upper), np.asarray(m.q_upper), np.pi)
    q = jnp.asarray(rng.uniform(lo, hi, (batch, 7)), dtype)
    qd = jnp.asarray(rng.uniform(-1, 1, (batch, 7)), dtype)
    tau = jnp.asarray(rng.uniform(-5, 5, (batch, 7)), dtype)
    f = FUNCTIONS[fn_name]
    batched = jax.jit(jax.vmap(lambda q, qd, tau: f(m, q, qd, tau, form)))
    t0 = time.perf_counter()
    compiled = batched.lower(q, qd, tau).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(q, qd, tau))
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(compiled(q, qd, tau))
        times.append(time.perf_counter() - t)
    sec = float(np.median(times))
    try:
        temp = int(compiled.memory_analysis().temp_size_in_bytes)
    except Exception:  # not every backend reports it
        temp = None
    try:
        cost = compiled.cost_analysis()
        cost = cost[0] if isinstance(cost, list) else cost
        flops = float(cost["flops"]) / batch
    except Exception:  # not every backend reports it
        flops = None
    return {
        "function": fn_name,
        "form": form,
        "batch": batch,
        "dtype": dtype,
        "states_per_s": batch / sec,
        "seconds_per_call": sec,
        "compile_s": compile_s,
        "temp_bytes": temp,
        "flops_per_state": flops,
    }


def _out_of_memory(err: Exception) -> bool:
    text = str(err)
    return "RESOURCE_EXHAUSTED" in text or "out of memory" in text.lower()


def run(args) -> int:
    if "float64" in args.dtype:
        from gen3jax import enable_float64

        enable_float64()  # float64 on for this command only
    device = jax.devices()[0]
    rows = []
    for fn_name in args.functions:
        for form in args.form:
            for dtype in args.dtype:
                for batch in args.batch:
                    try:
                        rows.append(measure(fn_name, batch, dtype, args.repeats, form=form))
                    except Exception as err:  # a batch too large for the device: say so, go on with the rest
                        if not _out_of_memory(err):
                            raise
                        rows.append({"function": fn_name, "form": form, "batch": batch, "dtype": dtype,
                                     "error": "out of memory"})
    result = {"device": f"{device.platform}:{device.device_kind}", "jax": jax.__version__, "rows": rows}
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"device {result['device']}, jax {result['jax']} (median of {args.repeats} calls, on-device data)")
    print(f"{'function':<18} {'form':<5} {'dtype':<8} {'batch':>9} {'states/s':>12} {'ms/call':>9} {'compile s':>10} "
          f"{'temp kB/state':>13} {'flops/state':>11}")
    for r in rows:
        if "error" in r:
            print(f"{r['function']:<18} {r['form']:<5} {r['dtype']:<8} {r['batch']:>9d} {r['error']}")
            continue
        per_state = "-" if r["temp_bytes"] is None else f"{r['temp_bytes'] / r['batch'] / 1e3:.1f}"
        flops = "-" if r["flops_per_state"] is None else f"{r['flops_per_state']:.3g}"
        print(
            f"{r['function']:<18} {r['form']:<5} {r['dtype']:<8} {r['batch']:>9d} {r['states_per_s']:>12.3e} "
            f"{r['seconds_per_call'] * 1e3:>9.3f} {r['compile_s']:>10.2f} {per_state:>13} {flops:>11}"
        )
    return 0
