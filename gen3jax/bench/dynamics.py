"""``gen3jax bench dynamics``: latency, throughput, compile and start-up time of the dynamics on the CPU.

In one run, on one seeded state of the V12 arm: the median and p99 latency per call (NumPy in,
NumPy out, after warm-up; see :mod:`gen3jax.bench.timing`) of the jitted gen3jax functions, side
by side with the report's finite-difference cycle, pyKinovaGen3, Pinocchio (called from Python)
and MuJoCo ``mj_forward`` on the same parameters; ratios to Pinocchio ``aba``; jit(vmap)
throughput of forward_dynamics; the cold compile time of forward_dynamics in a fresh process and
the start-up time of a second process with the persistent compilation cache; and the number of
top-level XLA ops per function (:mod:`gen3jax.bench.hlo`). The report holds the targets beside the
figures (``targets``: name, value, target, passed).

The native backend (:mod:`gen3jax.native`) runs in the same process: ``latency_us`` rows named
``gen3jax native <function>`` beside the XLA ones (built from the user cache, or built there first),
and two fresh processes time the first build of the real-time set (forward_dynamics, mass_matrix,
bias, gravity and the default admittance step, from an empty cache) and its cached load.
"""

from __future__ import annotations

import functools
import importlib.util
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

TARGETS = {
    "forward_dynamics_ops": 40,
    "forward_dynamics_median_us": 100.0,
    "forward_dynamics_over_aba": 8.0,
    "cold_compile_s": 5.0,
    "second_process_ready_s": 1.0,
    "native_forward_dynamics_over_aba": 2.0,
    "native_first_build_s": 30.0,
    "native_cached_load_s": 0.05,
}

# A fresh interpreter builds the native real-time set with the cache directory argv[1] and prints
# one JSON line: the seconds of the build call and whether every function came back native.
_NATIVE_BUILD_SCRIPT = r"""
import functools, json, sys, time
import numpy as np
import gen3jax
gen3jax.enable_float64()
from gen3jax import native
from gen3jax.control import step
from gen3jax.control.joint import default_gains
from gen3jax.model import gen3
from gen3jax.types import Feedback
model = gen3()
config = step.ControllerConfig()
gains = default_gains(model)
fb = Feedback(0.0, np.full(7, 0.3), np.zeros(7), np.zeros(7), 0)
state = step.init_state(model, config, gains, fb)
controller = (functools.partial(step.controller_step, model, config), gains, state, fb)
t = time.perf_counter()
fns = native.realtime_set(model, controller, cache_path=sys.argv[1], opt_level=sys.argv[2])
seconds = time.perf_counter() - t
notes = [f.note for f in fns.values() if f.backend != "native"]
print(json.dumps({"seconds": seconds, "native": not notes, "notes": notes,
                  "nodes": {k: f.info.get("nodes") for k, f in fns.items()}}))
"""

# A fresh interpreter: import, build the model, first forward_dynamics result. argv[1] is the
# cache directory ("" for none). It prints one JSON line with wall-clock timestamps.
_STARTUP_SCRIPT = r"""
import json, sys, time
t_start = time.time()
import jax
cache = sys.argv[1]
if cache:
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
else:
    jax.config.update("jax_enable_compilation_cache", False)
import numpy as np
import gen3jax
gen3jax.enable_float64()
from gen3jax import dynamics
from gen3jax.model import gen3
model = gen3()
q, qd, tau = np.full(7, 0.3), np.full(7, 0.2), np.zeros(7)
t_import = time.time()
lowered = jax.jit(dynamics.forward_dynamics).lower(model, q, qd, tau)  # trace + lower to StableHLO
t_lower = time.time()
compiled = lowered.compile()  # XLA compile, or a persistent-cache hit
t_compile = time.time()
out = np.asarray(compiled(model, q, qd, tau))
t_ready = time.time()
ok = bool(np.isfinite(out).all())
times = {"t_start": t_start, "t_import": t_import, "t_lower": t_lower, "t_compile": t_compile, "t_ready": t_ready}
print(json.dumps({**times, "finite": ok}))
"""


def _startup_run(cache_dir: str) -> dict:
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    t_spawn = time.time()
    proc = subprocess.run(
        [sys.executable, "-c", _STARTUP_SCRIPT, cache_dir], env=env, capture_output=True, text=True, check=True
    )
    r = json.loads(proc.stdout.strip().splitlines()[-1])
    if not r["finite"]:
        raise RuntimeError("start-up run: forward_dynamics returned non-finite values")
    return {
        "spawn_to_ready_s": r["t_ready"] - t_spawn,
        "import_s": r["t_import"] - r["t_start"],
        "first_result_s": r["t_ready"] - r["t_import"],
        "trace_lower_s": r["t_lower"] - r["t_import"],
        "compile_s": r["t_compile"] - r["t_lower"],
        "first_run_s": r["t_ready"] - r["t_compile"],
    }


def startup_times() -> dict:
    """Cold compile (fresh process, no persistent cache) and a second process with the cache on.

    ``cold``: ``first_result_s`` is trace + compile + first run of forward_dynamics after the
    imports. ``cached``: a first process fills a fresh cache directory, a second one is timed from
    its spawn to its first result (``spawn_to_ready_s``, interpreter start and imports included).
    """
    cold = _startup_run("")
    with tempfile.TemporaryDirectory(prefix="gen3jax-cache-") as cache:
        _startup_run(cache)
        cached = _startup_run(cache)
    return {"cold": cold, "cached": cached}


def native_build_times(opt_level: str) -> dict:
    """First build of the native real-time set in a fresh process and an empty cache, then its load in a
    second fresh process from that cache (seconds of the build call each; imports apart)."""
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    runs = {}
    with tempfile.TemporaryDirectory(prefix="gen3jax-native-") as cache:
        for label in ("first_build", "cached_load"):
            proc = subprocess.run([sys.executable, "-c", _NATIVE_BUILD_SCRIPT, cache, opt_level], env=env,
                                  capture_output=True, text=True, check=True)
            runs[label] = json.loads(proc.stdout.strip().splitlines()[-1])
    return {"first_build_s": runs["first_build"]["seconds"], "cached_load_s": runs["cached_load"]["seconds"],
            "native": runs["first_build"]["native"] and runs["cached_load"]["native"],
            "notes": runs["first_build"]["notes"], "nodes": runs["first_build"]["nodes"], "opt_level": opt_level}


def _coriolis(model, q, qd):
    from gen3jax import dynamics

    return dynamics.coriolis(model, q, qd)


def _inverse_dynamics(model, q, qd, qdd):
    from gen3jax import dynamics

    return dynamics.inverse_dynamics(model, q, qd, qdd, form="flops")


def _native_functions(model, opt_level: str) -> dict:
    """Native builds (the user cache) of the functions timed against XLA, name -> callable.

    forward_dynamics, mass_matrix, bias and gravity are :func:`gen3jax.native.realtime_set` (form
    ``"flops"``: the fewest scalar operations; equal to the XLA rows' form ``"ops"`` to rounding).
    """
    from gen3jax import native

    v = np.zeros(7, np.dtype(model.mass.dtype))
    extra = native.build({"coriolis": (functools.partial(_coriolis, model), (v, v)),
                          "inverse_dynamics": (functools.partial(_inverse_dynamics, model), (v, v, v))},
                         opt_level=opt_level)
    return {**native.realtime_set(model, opt_level=opt_level), **extra}


def _latencies(model, q, qd, tau, n_calls: int, budget_s: float, native_opt: str | None = "fast") -> tuple[dict, dict]:
    """Latency of every implementation available, and the top-level ops (by opcode) of the gen3jax ones."""
    lat, ops = _gen3jax_latencies(model, q, qd, tau, n_calls, budget_s, native_opt)
    lat.update(_library_latencies(model, q, qd, tau, n_calls, budget_s))
    return lat, ops


def _gen3jax_latencies(model, q, qd, tau, n_calls: int, budget_s: float, native_opt: str | None) -> tuple[dict, dict]:
    """Latency of the jitted gen3jax functions (and their native builds, ``native_opt`` not None) and the
    top-level ops (by opcode) of the jitted ones."""
    import jax

    from gen3jax import dynamics
    from gen3jax.bench import hlo
    from gen3jax.bench.timing import latency

    lat, ops = {}, {}
    jax_fns = {
        "mass_matrix": (dynamics.mass_matrix, (q,)),
        "coriolis": (dynamics.coriolis, (q, qd)),
        "gravity": (dynamics.gravity, (q,)),
        "forward_dynamics": (dynamics.forward_dynamics, (q, qd, tau)),
        "inverse_dynamics": (dynamics.inverse_dynamics, (q, qd, tau)),
    }
    for name, (fn, args) in jax_fns.items():
        jitted = jax.jit(fn)
        ops[name] = dict(hlo.op_breakdown(fn, model, *args).most_common())
        lat[f"gen3jax {name}"] = latency(jitted, model, *args, n_calls=n_calls, budget_s=budget_s)

    if native_opt is not None:
        natives = _native_functions(model, native_opt)
        native_args = {"forward_dynamics": (q, qd, tau), "mass_matrix": (q,), "bias": (q, qd), "gravity": (q,),
                       "coriolis": (q, qd), "inverse_dynamics": (q, qd, tau)}
        for name, args in native_args.items():
            fn = natives[name]
            if fn.backend == "native":
                lat[f"gen3jax native {name}"] = latency(fn, *args, n_calls=n_calls, budget_s=budget_s)
    return lat, ops


def _library_latencies(model, q, qd, tau, n_calls: int, budget_s: float) -> dict:
    """Latency of the report's finite-difference cycle and, where installed, of pyKinovaGen3, Pinocchio and
    MuJoCo on the same state."""
    from gen3jax.bench.timing import latency
    from gen3jax.verify import reference

    lat = {}
    body = reference.bodies(model)
    lat["FD reference cycle (report's method)"] = latency(
        lambda: reference.fd_control_cycle(model, q, qd, tau, body=body).qdd, n_calls=n_calls, budget_s=budget_s,
        warmup=3,
    )

    if importlib.util.find_spec("kinova_gen3") is not None:
        from kinova_gen3.dynamics import coriolis, gravity, mass_matrix

        def pyk_cycle():
            rhs = tau - coriolis.coriolis(q, qd) - gravity.gravity(q)
            return np.linalg.solve(mass_matrix.mass_matrix(q), rhs)

        for name, fn in (
            ("mass_matrix", lambda: mass_matrix.mass_matrix(q)),
            ("coriolis", lambda: coriolis.coriolis(q, qd)),
            ("gravity", lambda: gravity.gravity(q)),
            ("cycle (M, C qd, G, solve)", pyk_cycle),
        ):
            lat[f"pyKinovaGen3 {name}"] = latency(fn, n_calls=n_calls, budget_s=budget_s, warmup=3)

    if importlib.util.find_spec("pinocchio") is not None:
        import pinocchio as pin

        from gen3jax.verify.compare import pinocchio_model

        pm = pinocchio_model(model)
        data = pm.createData()
        for name, fn in (
            ("aba", lambda: pin.aba(pm, data, q, qd, tau)),
            ("crba", lambda: pin.crba(pm, data, q)),
            ("nonLinearEffects", lambda: pin.nonLinearEffects(pm, data, q, qd)),
            ("rnea", lambda: pin.rnea(pm, data, q, qd, tau)),
        ):
            lat[f"Pinocchio {name}"] = latency(lambda f=fn: f().copy(), n_calls=n_calls, budget_s=budget_s)

    if importlib.util.find_spec("mujoco") is not None:
        import mujoco

        from gen3jax.model.mjcf import to_mjmodel

        m = to_mjmodel(model, actuators=None)
        d = mujoco.MjData(m)

        def mj():
            d.qpos[:], d.qvel[:], d.qfrc_applied[:] = q, qd, tau
            mujoco.mj_forward(m, d)
            return d.qacc.copy()

        lat["MuJoCo mj_forward"] = latency(mj, n_calls=n_calls, budget_s=budget_s)
    return lat


def _available_bytes() -> float:
    """MemAvailable from /proc/meminfo [bytes]; inf where it cannot be read."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024.0
    except OSError:
        pass
    return float("inf")


def _throughput(batches, seed: int = 0, budget_s: float = 10.0) -> list[dict]:
    """jit(vmap(forward_dynamics)) states/s per dtype and batch (compiled ahead, compile time apart).

    A batch whose temporaries (XLA's memory analysis) would exceed half the available memory
    runs as consecutive chunks of the largest power-of-two size that fits; the row says so.
    """
    import jax
    import jax.numpy as jnp

    from gen3jax import dynamics
    from gen3jax.bench.timing import throughput
    from gen3jax.model import gen3
    from gen3jax.verify.compare import random_states

    fd = jax.jit(jax.vmap(dynamics.forward_dynamics, in_axes=(None, 0, 0, 0)))
    rows = []
    for dtype in (jnp.float32, jnp.float64):
        model = gen3(dtype=dtype)
        for b in batches:
            args = [np.asarray(x, dtype) for x in random_states(model, b, seed)]
            t = time.perf_counter()
            compiled = fd.lower(model, *args).compile()
            analysis = compiled.memory_analysis()
            temp = float(analysis.temp_size_in_bytes) if analysis is not None else 0.0
            chunk = b
            while chunk > 1 and temp * chunk / b > 0.5 * _available_bytes():
                chunk //= 2
            if chunk < b:
                compiled = fd.lower(model, *(a[:chunk] for a in args)).compile()
            compile_s = time.perf_counter() - t

            def run_batch(*a, c=compiled, m=model, k=chunk):
                return [np.asarray(c(m, *(x[i : i + k] for x in a))) for i in range(0, len(a[0]), k)]

            r = throughput(run_batch, *args, repeats=3, warmup=0, budget_s=budget_s)
            rows.append(
                {
                    "dtype": np.dtype(dtype).name,
                    "batch": b,
                    "chunk": chunk,
                    "temp_bytes_full_batch": temp,
                    "states_per_s": r.states_per_s,
                    "seconds_per_call": r.seconds_per_call,
                    "compile_s": compile_s,
                }
            )
    return rows


def collect(
    n_calls: int = 2000, batches=(1024, 65536), dtype: str = "float64", startup: bool = True, budget_s: float = 3.0,
    native_opt: str | None = "fast",
) -> dict:
    """Run the whole benchmark on the CPU; returns a JSON-ready dict (``device``, ``dtype``, ``latency_us``,
    ``ops``, ``ops_breakdown``, ``throughput``, ``startup``, ``native_build``, ``targets``).

    ``native_opt``: the native backend's optimisation level (:data:`gen3jax.native.OPT_LEVELS`), None: no native rows.
    """
    import jax
    import jax.numpy as jnp

    import gen3jax

    gen3jax.enable_float64()  # float64 must be available; the float32 model is built explicitly
    from gen3jax.model import gen3
    from gen3jax.verify.compare import random_states

    with jax.default_device(jax.devices("cpu")[0]):
        model = gen3(dtype=jnp.dtype(dtype))
        s = random_states(model, 1, seed=0)
        q, qd, tau = (np.asarray(x[0], dtype) for x in s)
        lat, ops = _latencies(model, q, qd, tau, n_calls, budget_s, native_opt)
        thr = _throughput(batches)
    aba = lat.get("Pinocchio aba")
    report = {
        "device": f"CPU ({os.cpu_count()} cores), jax {jax.__version__}",
        "dtype": dtype,
        "latency_us": {
            k: {**v._asdict(), "over_aba": v.median_us / aba.median_us if aba else None} for k, v in lat.items()
        },
        "ops": {k: sum(v.values()) for k, v in ops.items()},
        "ops_breakdown": ops,
        "throughput": thr,
        "startup": startup_times() if startup else None,
        "native_build": native_build_times(native_opt) if (startup and native_opt is not None) else None,
    }
    report["targets"] = _targets(report)
    return report


def _targets(report: dict) -> list[dict]:
    fd = report["latency_us"]["gen3jax forward_dynamics"]
    rows = [
        ("forward_dynamics top-level ops", report["ops"]["forward_dynamics"], TARGETS["forward_dynamics_ops"], ""),
        ("forward_dynamics median [us]", fd["median_us"], TARGETS["forward_dynamics_median_us"], ""),
        ("forward_dynamics / Pinocchio aba", fd["over_aba"], TARGETS["forward_dynamics_over_aba"], "x"),
    ]
    if report["startup"]:
        rows += [
            (
                "cold compile of forward_dynamics [s]",
                report["startup"]["cold"]["first_result_s"],
                TARGETS["cold_compile_s"],
                "",
            ),
            (
                "second process ready (cache on) [s]",
                report["startup"]["cached"]["spawn_to_ready_s"],
                TARGETS["second_process_ready_s"],
                "",
            ),
        ]
    native_fd = report["latency_us"].get("gen3jax native forward_dynamics")
    if native_fd is not None:
        rows.append(("native forward_dynamics / Pinocchio aba", native_fd["over_aba"],
                     TARGETS["native_forward_dynamics_over_aba"], "x"))
    build = report.get("native_build")
    if build:
        rows += [
            ("native first build of the real-time set [s]", build["first_build_s"], TARGETS["native_first_build_s"],
             ""),
            ("native cached load of the real-time set [s]", build["cached_load_s"], TARGETS["native_cached_load_s"],
             ""),
        ]
    return [{"name": n, "value": v, "target": t, "passed": None if v is None else bool(v <= t)} for n, v, t, _ in rows]
