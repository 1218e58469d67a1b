"""``gen3jax bench throughput``: batched dynamics throughput (states/s) on the default device.

Inputs live on the device and results stay there (``block_until_ready``, no host copy): this is
the rate a batched rollout or tuning loop sees, on the CPU or a GPU. For the latency a control
loop sees (NumPy in, NumPy out), use ``gen3jax bench dynamics``.

Beside them, on the same device and batch (``fused=True``): ``mjx.forward`` and ``mjx.step`` of the MJX plant
(:func:`gen3jax.sim.mjx_rollout.make_plant`: no contacts, no constraints; qpos, qvel random, qfrc_applied the
same torques) and each function as a batch of scalars (:mod:`gen3jax.native.lanes`: its native scalar graph,
every operation one elementwise XLA operation on a (B,) vector; backend ``lanes``) and, on a GPU, as one CUDA kernel
(:mod:`gen3jax.native.cuda`: the same scalar graph as straight-line code, one thread a state; backend ``kernel``;
on a CPU the row says why it is skipped, as does a GPU without nvcc).

Beside the XLA rows, on the CPU: the native backend (:mod:`gen3jax.native`, the C loop over a batch
on one core, NumPy in and out, the packing of the inputs included) and, for forward_dynamics,
Pinocchio's ``abaInParallel`` with one thread (float64) where Pinocchio is installed; each native
forward_dynamics float64 row gives its rate over Pinocchio's at the same batch (``over_pinocchio``).
"""

from __future__ import annotations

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


def _timed(compiled, args, repeats: int) -> float:
    jax.block_until_ready(compiled(*args))
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def measure_lanes(fn_name: str, batch: int, dtype: str, repeats: int, seed: int = 0, form: str = "flops") -> dict:
    """Median states/s of the function's scalar graph as a batch of scalars (:mod:`gen3jax.native.lanes`),
    on-device data, trace and compile apart."""
    from gen3jax.native import lanes

    m = model.gen3(dtype=jnp.dtype(dtype))
    f = FUNCTIONS[fn_name]
    n_args = NATIVE_ARGS[fn_name]
    t0 = time.perf_counter()
    zero = np.zeros(7, np.dtype(dtype))
    prog = lanes.program(lambda *a: f(m, *(a + (zero,) * (3 - n_args)), form), *(zero,) * n_args)
    trace_s = time.perf_counter() - t0
    args = tuple(jnp.asarray(x) for x in _states(m, batch, seed)[:n_args])
    t0 = time.perf_counter()
    compiled = jax.jit(prog).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    sec = _timed(compiled, args, repeats)
    return {"function": fn_name, "form": form, "batch": batch, "dtype": dtype, "backend": "lanes",
            "states_per_s": batch / sec, "seconds_per_call": sec, "compile_s": compile_s, "trace_s": trace_s,
            "nodes": prog.nodes, "temp_bytes": _temp(compiled), "flops_per_state": _flops(compiled, batch)}


def measure_mjx(which: str, batch: int, dtype: str, repeats: int, seed: int = 0) -> dict:
    """Median states/s of ``vmap(mjx.forward)`` or ``vmap(mjx.step)`` (``which``) on the MJX plant, on-device data."""
    from mujoco import mjx

    from gen3jax.sim import mjx_rollout

    m = model.gen3(dtype=jnp.dtype(dtype))
    plant = mjx_rollout.make_plant(m)
    q, qd, tau = (jnp.asarray(x) for x in _states(m, batch, seed))
    fn = mjx.forward if which == "forward" else mjx.step

    @jax.jit
    def run(plant, q, qd, tau):
        d = jax.vmap(lambda a, b, c: fn(plant.mjx_model, plant.data0.replace(qpos=a, qvel=b, qfrc_applied=c)))(
            q, qd, tau)
        return d.qacc if which == "forward" else d.qvel

    t0 = time.perf_counter()
    compiled = run.lower(plant, q, qd, tau).compile()
    compile_s = time.perf_counter() - t0
    sec = _timed(compiled, (plant, q, qd, tau), repeats)
    return {"function": f"mjx.{which}", "form": "-", "batch": batch, "dtype": dtype, "backend": "MJX",
            "states_per_s": batch / sec, "seconds_per_call": sec, "compile_s": compile_s,
            "temp_bytes": _temp(compiled), "flops_per_state": _flops(compiled, batch)}


def kernel_trace(fn_name: str, dtype: str, form: str = "flops"):
    """The :class:`gen3jax.native.api.Traced` scalar graph of one state of ``fn_name`` (its arguments (7,) each)
    that :func:`measure_kernel` builds (a script can build the same kernel ahead, with nvcc and no GPU)."""
    from gen3jax.native.api import trace_graph

    m = model.gen3(dtype=jnp.dtype(dtype))
    f = FUNCTIONS[fn_name]
    n_args = NATIVE_ARGS[fn_name]
    zero = np.zeros(7, np.dtype(dtype))
    return trace_graph(lambda *a: f(m, *(a + (zero,) * (3 - n_args)), form), *(zero,) * n_args)


def measure_kernel(fn_name: str, batch: int, dtype: str, repeats: int, seed: int = 0, form: str = "flops") -> dict:
    """Median states/s of the function's scalar graph as one CUDA kernel (:func:`gen3jax.native.cuda.kernel`, one
    thread a state), on-device data, trace and build apart; its worst relative difference from :func:`measure`'s
    XLA function on the same states (``worst_relative_vs_xla``: max over states of the max entry error over the
    state's largest |entry|). On a CPU, or where nvcc cannot build it, the row's ``skipped`` says why (one line)."""
    from gen3jax.native import cuda

    label = {"function": fn_name, "form": form, "batch": batch, "dtype": dtype, "backend": "kernel"}
    if cuda.platform() != "cuda":
        return {**label, "skipped": "no GPU (the CUDA kernel row runs on a GPU only)"}
    m = model.gen3(dtype=jnp.dtype(dtype))
    f = FUNCTIONS[fn_name]
    n_args = NATIVE_ARGS[fn_name]
    t0 = time.perf_counter()
    traced = kernel_trace(fn_name, dtype, form)
    trace_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    try:
        kern = cuda.kernel(traced, cuda.Loop())
    except cuda.KernelUnavailable as err:
        return {**label, "skipped": str(err)}
    build_s = time.perf_counter() - t0
    args = tuple(jnp.asarray(x) for x in _states(m, batch, seed)[:n_args])
    run = jax.jit(lambda *a: kern.unpack(kern(kern.pack(list(a))))[0])
    compiled = run.lower(*args).compile()
    sec = _timed(compiled, args, repeats)
    ref = jax.jit(jax.vmap(lambda *a: f(m, *(a + (jnp.zeros(7, dtype),) * (3 - n_args)), form)))(*args)
    got = np.asarray(compiled(*args), np.float64).reshape(batch, -1)
    ref = np.asarray(ref, np.float64).reshape(batch, -1)
    worst = np.abs(got - ref).max(axis=1) / np.maximum(np.abs(ref).max(axis=1), 1e-30)
    return {**label, "states_per_s": batch / sec, "seconds_per_call": sec, "compile_s": build_s, "trace_s": trace_s,
            "nodes": traced.nodes, "build": kern.build_info, "worst_relative_vs_xla": float(worst.max()),
            "temp_bytes": None, "flops_per_state": None}


def _temp(compiled):
    try:
        return int(compiled.memory_analysis().temp_size_in_bytes)
    except Exception:  # not every backend reports it
        return None


def _flops(compiled, batch: int):
    try:
        cost = compiled.cost_analysis()
        cost = cost[0] if isinstance(cost, list) else cost
        return float(cost["flops"]) / batch
    except Exception:  # not every backend reports it
        return None


def fused_rows(functions, dtypes, batches, repeats: int) -> list:
    """``mjx.forward`` and ``mjx.step`` rows (when forward_dynamics is asked for), the lanes rows and the CUDA
    kernel rows (:func:`measure_kernel`: skipped, with the reason, where there is no GPU or nvcc)."""
    rows = []
    for dtype in dtypes:
        for batch in batches:
            for which in ("forward", "step") if "forward_dynamics" in functions else ():
                rows.append(_guarded(measure_mjx, which, batch, dtype, repeats,
                                     label=dict(function=f"mjx.{which}", form="-", batch=batch, dtype=dtype)))
            for fn_name in functions:
                rows.append(_guarded(measure_lanes, fn_name, batch, dtype, repeats,
                                     label=dict(function=fn_name, form="flops", batch=batch, dtype=dtype)))
                rows.append(_guarded(measure_kernel, fn_name, batch, dtype, repeats,
                                     label=dict(function=fn_name, form="flops", batch=batch, dtype=dtype)))
    for r in rows:  # the kernel against mjx.forward at the same batch and dtype
        ref = [x for x in rows if x["function"] == "mjx.forward" and x["batch"] == r["batch"]
               and x["dtype"] == r["dtype"] and "states_per_s" in x]
        if r.get("backend") == "kernel" and r["function"] == "forward_dynamics" and "states_per_s" in r and ref:
            r["over_mjx_forward"] = r["states_per_s"] / ref[0]["states_per_s"]
    return rows


def _guarded(fn, *args, label: dict) -> dict:
    """``fn(*args)``, or the label with ``"error": "out of memory"`` where the device ran out of memory."""
    try:
        return fn(*args)
    except Exception as err:
        if not _out_of_memory(err):
            raise
        return {**label, "error": "out of memory"}


def _states(m, batch: int, seed: int):
    rng = np.random.default_rng(seed)
    lo = np.where(np.isfinite(m.q_lower), np.asarray(m.q_lower), -np.pi)
    hi = np.where(np.isfinite(m.q_upper), np.asarray(m.q_upper), np.pi)
    dtype = np.dtype(m.mass.dtype)
    return (rng.uniform(lo, hi, (batch, 7)).astype(dtype), rng.uniform(-1, 1, (batch, 7)).astype(dtype),
            rng.uniform(-5, 5, (batch, 7)).astype(dtype))


NATIVE_ARGS = {"forward_dynamics": 3, "mass_matrix": 1, "bias": 2, "gravity": 1}


def measure_native(fn_name: str, batch: int, dtype: str, repeats: int, seed: int = 0, form: str = "flops") -> dict:
    """Median states/s of the native function's C loop over a batch, on this thread (one core), build apart."""
    from gen3jax import native

    m = model.gen3(dtype=jnp.dtype(dtype))
    t0 = time.perf_counter()
    fn = getattr(native, fn_name)(m, form=form, backend="native")
    build_s = time.perf_counter() - t0
    args = _states(m, batch, seed)[: NATIVE_ARGS[fn_name]]
    fn.batch(*args)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn.batch(*args)
        times.append(time.perf_counter() - t)
    sec = float(np.median(times))
    return {"function": fn_name, "form": form, "batch": batch, "dtype": dtype, "backend": "native (1 core)",
            "states_per_s": batch / sec, "seconds_per_call": sec, "compile_s": build_s,
            "nodes": fn.info.get("nodes"), "temp_bytes": None, "flops_per_state": None}


def measure_pinocchio(batch: int, repeats: int, seed: int = 0) -> dict | None:
    """Median states/s of ``pin.abaInParallel`` with one thread (float64), None without Pinocchio."""
    import importlib.util

    if importlib.util.find_spec("pinocchio") is None:
        return None
    import pinocchio as pin

    from gen3jax.verify.compare import pinocchio_model

    m = model.gen3(dtype=jnp.float64)
    pool = pin.ModelPool(pinocchio_model(m))
    q, qd, tau = (np.asfortranarray(x.T) for x in _states(m, batch, seed))  # (7, batch), Eigen's layout
    out = np.asfortranarray(np.zeros((7, batch)))
    pin.abaInParallel(1, pool, q, qd, tau, out)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        pin.abaInParallel(1, pool, q, qd, tau, out)
        times.append(time.perf_counter() - t)
    sec = float(np.median(times))
    return {"function": "forward_dynamics", "form": "aba", "batch": batch, "dtype": "float64",
            "backend": "Pinocchio abaInParallel (1 thread)", "states_per_s": batch / sec, "seconds_per_call": sec,
            "compile_s": 0.0, "temp_bytes": None, "flops_per_state": None}


def cpu_rows(functions, forms, dtypes, batches, repeats: int) -> list:
    """The native rows (per function, form, dtype, batch) and Pinocchio's (forward_dynamics), with ratios."""
    rows, pin_rate = [], {}
    if "forward_dynamics" in functions:
        for batch in batches:
            r = measure_pinocchio(batch, repeats)
            if r is not None:
                rows.append(r)
                pin_rate[batch] = r["states_per_s"]
    for fn_name in functions:
        for form in forms:
            for dtype in dtypes:
                for batch in batches:
                    r = measure_native(fn_name, batch, dtype, repeats, form=form)
                    if fn_name == "forward_dynamics" and dtype == "float64" and batch in pin_rate:
                        r["over_pinocchio"] = r["states_per_s"] / pin_rate[batch]
                    rows.append(r)
    return rows


def _out_of_memory(err: Exception) -> bool:
    text = str(err)
    return "RESOURCE_EXHAUSTED" in text or "out of memory" in text.lower()


def collect(functions=("forward_dynamics",), forms=dynamics.FORMS, dtypes=("float32",), batches=(1024, 65536),
            repeats: int = 10, native: bool = True, fused: bool = True) -> dict:
    """Every XLA row (function x form x dtype x batch: :func:`measure`; a batch too large for the device is a
    row with ``"error": "out of memory"``), with ``fused`` the MJX and lanes rows (:func:`fused_rows`) and, with
    ``native``, the CPU rows (:func:`cpu_rows`; a native build
    that fails is one row with its error); ``{"device", "jax", "rows"}``. A float64 dtype turns float64 on."""
    if "float64" in dtypes:
        from gen3jax import enable_float64

        enable_float64()  # only where a float64 row is asked for
    device = jax.devices()[0]
    rows = []
    for fn_name in functions:
        for form in forms:
            for dtype in dtypes:
                for batch in batches:
                    try:
                        rows.append(measure(fn_name, batch, dtype, repeats, form=form))
                    except Exception as err:  # a batch too large for the device: say so, go on with the rest
                        if not _out_of_memory(err):
                            raise
                        rows.append({"function": fn_name, "form": form, "batch": batch, "dtype": dtype,
                                     "error": "out of memory"})
    if fused:
        rows += fused_rows(functions, dtypes, batches, repeats)
    if native:
        from gen3jax.native import NativeError

        try:
            rows += cpu_rows(functions, forms, dtypes, batches, repeats)
        except NativeError as err:  # no compiler, or a build that failed: say so, keep the XLA rows
            rows.append({"function": "native", "form": "-", "batch": 0, "dtype": "-", "error": str(err)})
    return {"device": f"{device.platform}:{device.device_kind}", "jax": jax.__version__, "rows": rows}
