"""gen3jax.native: the C code generated from a jaxpr computes what XLA computes.

Agreement: float64 to 1e-12 relative (max entry error over max |entry|, as tests/test_dynamics.py),
since both evaluate the same operations in IEEE double and differ only in summation order and in
fused multiply-adds (measured: < 4e-14 for forward_dynamics, whose Cholesky solve amplifies
rounding by cond(M)); float32 to 1e-4 relative (forward_dynamics measured 3e-6: cond(M) times 6e-8).
NaN and infinity: the same entries are NaN as under XLA. Builds run at -O0 (speed is not the
point here) and are shared by the module's tests; the cache lives in a temporary directory.
"""

import functools
import hashlib
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gen3jax import dynamics, native
from gen3jax.control import step as control_step
from gen3jax.control.joint import default_gains
from gen3jax.model import gen3
from gen3jax.native import compiler
from gen3jax.types import Feedback

RTOL64 = 1e-12
RTOL32 = 1e-4
N_STATES = 12


def rel(a, b) -> float:
    """Max entry error over max |entry| (0 for two zero arrays)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    scale = np.abs(b).max() if b.size else 0.0
    return float(np.abs(a - b).max() / scale) if scale > 0 else float(np.abs(a - b).max())


def random_states(m, n, seed):
    rng = np.random.default_rng(seed)
    lo = np.where(np.isfinite(m.q_lower), np.asarray(m.q_lower), -np.pi)
    hi = np.where(np.isfinite(m.q_upper), np.asarray(m.q_upper), np.pi)
    dtype = np.dtype(m.mass.dtype)
    return (rng.uniform(lo, hi, (n, 7)).astype(dtype), rng.uniform(-1.5, 1.5, (n, 7)).astype(dtype),
            rng.uniform(-20, 20, (n, 7)).astype(dtype))


def controller_example(m):
    config = control_step.ControllerConfig()
    gains = default_gains(m)
    rng = np.random.default_rng(3)
    fb = Feedback(0.0, rng.uniform(-1, 1, 7), rng.uniform(-0.3, 0.3, 7), rng.uniform(-3, 3, 7), 0)
    state = control_step.init_state(m, config, gains, fb)
    return config, gains, state, fb


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("native-cache")


@pytest.fixture(scope="module")
def model64():
    return gen3()


@pytest.fixture(scope="module")
def built64(model64, cache):
    config, gains, state, fb = controller_example(model64)
    step_fn = functools.partial(control_step.controller_step, model64, config)
    return native.realtime_set(model64, (step_fn, gains, state, fb), opt_level="O0", cache_path=cache,
                               backend="native")


@pytest.fixture(scope="module")
def built32(cache):
    return native.realtime_set(gen3(dtype=jnp.float32), opt_level="O0", cache_path=cache, backend="native")


def xla_reference(m, name):
    form = native.realtime.DEFAULT_FORM
    return jax.jit({
        "forward_dynamics": lambda q, qd, tau: dynamics.forward_dynamics(m, q, qd, tau, form=form),
        "mass_matrix": lambda q, qd, tau: dynamics.mass_matrix(m, q, form=form),
        "bias": lambda q, qd, tau: dynamics.bias(m, q, qd, form=form),
        "gravity": lambda q, qd, tau: dynamics.gravity(m, q, form=form),
    }[name])


ARITY = {"forward_dynamics": 3, "mass_matrix": 1, "bias": 2, "gravity": 1}


@pytest.mark.parametrize("name", list(ARITY))
def test_dynamics_agree_with_xla_float64(built64, model64, name):
    fn, ref = built64[name], xla_reference(model64, name)
    default_form = jax.jit(functools.partial(getattr(dynamics, name), model64))  # the form gen3jax uses elsewhere
    assert fn.backend == "native"
    for q, qd, tau in zip(*random_states(model64, N_STATES, seed=10), strict=True):
        args = (q, qd, tau)[: ARITY[name]]
        out = fn(*args)
        expected = np.asarray(ref(q, qd, tau))
        assert out.shape == expected.shape and out.dtype == np.float64
        assert rel(out, expected) < RTOL64
        assert rel(out, default_form(*args)) < RTOL64


@pytest.mark.parametrize("name", list(ARITY))
def test_dynamics_agree_with_xla_float32(built32, name):
    m = gen3(dtype=jnp.float32)
    fn, ref = built32[name], xla_reference(m, name)
    for q, qd, tau in zip(*random_states(m, N_STATES, seed=11), strict=True):
        out = fn(*(q, qd, tau)[: ARITY[name]])
        assert out.dtype == np.float32
        assert rel(out, ref(q, qd, tau)) < RTOL32


def test_controller_step_agrees_with_xla(built64, model64):
    """50 samples of the default admittance step, the state fed back; a NaN and a faulted sample included."""
    config, gains, state, _ = controller_example(model64)
    step, xla_step = built64["step"], control_step.make_step(model64, config)
    assert step.backend == "native"
    rng = np.random.default_rng(4)
    s_native, s_xla = state, state
    for k in range(50):
        q, qd, tau = rng.uniform(-1, 1, 7), rng.uniform(-0.3, 0.3, 7), rng.uniform(-8, 8, 7)
        if k == 20:
            q[3] = np.nan
        fb = Feedback(1e-3 * k, q, qd, tau, 4 if k == 30 else 0)
        s_native, c_native = step(gains, s_native, fb)
        s_xla, c_xla = xla_step(gains, s_xla, fb)
        leaves_n, tree_n = jax.tree_util.tree_flatten((s_native, c_native))
        leaves_x, tree_x = jax.tree_util.tree_flatten((s_xla, c_xla))
        assert tree_n == tree_x
        for a, b in zip(leaves_n, leaves_x, strict=True):
            assert np.shape(a) == np.shape(b) and np.isnan(a).tolist() == np.isnan(b).tolist()
            assert rel(np.nan_to_num(a), np.nan_to_num(b)) < RTOL64, k


MODES = {
    "scaled_m": dict(inertia="scaled_m", zero_s=0.0), "torque": dict(output="torque", zero_s=0.0),
    "direct": dict(observer="direct", zero_s=0.0), "paper": dict(mode="paper", observer="direct"),
    "cartesian": dict(mode="cartesian", zero_s=0.0),
}
"""Every mode and output beside the default (velocity output, momentum observer, diagonal inertia); the
admittance laws without their start-up zeroing (which holds the command at zero for 0.4 s)."""


@pytest.mark.parametrize("mode", list(MODES))
def test_every_controller_mode_agrees_with_xla(cache, model64, mode):
    from gen3jax.control import cartesian
    from gen3jax.control.detect import SensorCheckParams
    from gen3jax.control.paper import default_paper_gains

    # random samples are no arm's motion: the sensor checks (on in the other tests) would stop the law acting
    config = control_step.ControllerConfig(**MODES[mode], sensor_checks=SensorCheckParams(on=False))
    gains = {"paper": default_paper_gains, "cartesian": cartesian.default_cartesian_gains}.get(
        config.mode, default_gains)(model64)
    rng = np.random.default_rng(7)
    fb = Feedback(0.0, rng.uniform(-1, 1, 7), rng.uniform(-0.3, 0.3, 7), rng.uniform(-3, 3, 7), 0)
    state = control_step.init_state(model64, config, gains, fb)
    step = native.step(functools.partial(control_step.controller_step, model64, config), gains, state, fb,
                       opt_level="O0", cache_path=cache, backend="native")
    xla_step = control_step.make_step(model64, config)
    s_native, s_xla = state, state
    largest = 0.0
    for k in range(8):
        fb = Feedback(1e-3 * k, rng.uniform(-1, 1, 7), rng.uniform(-0.3, 0.3, 7), rng.uniform(-8, 8, 7), 0)
        (s_native, c_native), (s_xla, c_xla) = step(gains, s_native, fb), xla_step(gains, s_xla, fb)
        for a, b in zip(jax.tree_util.tree_leaves((s_native, c_native)), jax.tree_util.tree_leaves((s_xla, c_xla)),
                        strict=True):
            assert rel(a, b) < RTOL64, (mode, k)
        largest = max(largest, float(np.abs(np.asarray(c_xla)).max()))
    assert largest > 1e-3, mode  # the law acted (no dead zone or zeroing hid it): the comparison can fail


def test_outputs_are_read_only_and_a_new_state_object_is_read(built64, model64):
    config, gains, state, fb = controller_example(model64)
    step, xla_step = built64["step"], control_step.make_step(model64, config)
    s1, _ = step(gains, state, fb)
    assert not s1.tau_ext.flags.writeable
    # an equal-structured state that is not the one returned: read leaf by leaf
    other = s1._replace(q_anchor=np.asarray(s1.q_anchor) + 0.1)
    s2, c2 = step(gains, other, fb)
    s2x, c2x = xla_step(gains, other, fb)
    assert rel(c2, c2x) < RTOL64 and rel(s2.tau_f, s2x.tau_f) < RTOL64


@pytest.mark.parametrize("name", list(ARITY))
def test_nan_and_inf_propagate_as_under_xla(built64, model64, name):
    fn, ref = built64[name], xla_reference(model64, name)
    q, qd, tau = (x[0] for x in random_states(model64, 1, seed=12))
    for bad in ("q", "qd", "tau"):
        for value in (np.nan, np.inf):
            args = {"q": q.copy(), "qd": qd.copy(), "tau": tau.copy()}
            args[bad][2] = value
            out = fn(*list(args.values())[: ARITY[name]])
            expected = np.asarray(ref(*args.values()))
            assert np.isnan(out).tolist() == np.isnan(expected).tolist(), (bad, value)
            if bad == "q":
                assert np.isnan(out).all()  # every term depends on q through the kinematics


def test_x_times_zero_and_x_minus_x_are_not_folded(cache):
    """IEEE: x * 0 and x - x are NaN for x = inf or NaN. The reference is JAX evaluated op by op: jitted,
    XLA rewrites ``y * convert(pred)`` (jacfwd's identity basis) into a select and drops that NaN."""
    def f(x):
        return {"times_zero": x * 0.0 + 1.0, "minus_self": x - x, "zero_jacobian": jax.jacfwd(jnp.sin)(x)[1, ::2]}

    fn = native.jit(f, np.zeros(3), opt_level="O0", cache_path=cache, backend="native")
    x = np.array([1.5, np.inf, np.nan])
    out, expected = fn(x), f(jnp.asarray(x))
    for k in out:
        assert np.isnan(out[k]).tolist() == np.isnan(np.asarray(expected[k])).tolist(), k
    assert out["times_zero"][0] == 1.0 and np.isnan(out["times_zero"][1:]).all()
    assert out["minus_self"][0] == 0.0 and np.isnan(out["minus_self"][1:]).all()
    assert np.isnan(out["zero_jacobian"]).tolist() == [True, True]  # d sin(x_1)/dx_j = cos(inf) * 0, j != 1


@jax.custom_vjp
def _soft(x):
    return jnp.log1p(jnp.exp(-jnp.abs(x))) + jnp.maximum(x, 0.0)


_soft.defvjp(lambda x: (_soft(x), x), lambda x, g: (g * jax.nn.sigmoid(x),))


def kitchen_sink(x, y, k):
    """Most primitives of the supported list; x (4,), y (3, 3), k an int32 scalar."""
    a = jnp.sin(x) * jnp.cos(x) + jnp.tan(0.3 * x) + jnp.arctan2(x, 1.5 - x) + jnp.exp(-x * x)
    b = jnp.log(1.0 + x * x) + jnp.sqrt(x * x + 1.0) + jax.lax.rsqrt(x * x + 2.0) + jnp.tanh(x)
    c = jnp.abs(x) ** 1.5 + x**3 + jnp.sign(x) + jnp.maximum(x, 0.1) + jnp.minimum(x, -0.1) + jnp.clip(x, -0.5, 0.5)
    d = jnp.where(((x > 0) & ~(x > 1)) | (x <= -1) | (x == 0.25), x, -x) + (x != 0.5) + (x >= 0.2)
    e = jnp.concatenate([a, b[::-1], c[1:3]]).reshape(2, 5)
    f = jnp.transpose(e) @ e[:, :3]
    g = jnp.sum(f, axis=0) + jnp.max(f, axis=1)[:3] + jnp.min(f) + jnp.prod(x)
    loop = jax.lax.fori_loop(0, 3, lambda i, acc: acc * 0.5 + x[i], 0.0)
    carry, ys = jax.lax.scan(lambda c, v: (c + v, c * v), 0.0, x)
    spd = y @ y.T + 3.0 * jnp.eye(3)
    L = jnp.linalg.cholesky(spd)
    sol = jax.scipy.linalg.cho_solve((L, True), x[:3])
    tri = jax.scipy.linalg.solve_triangular(L, x[1:], lower=True, trans=1)
    upd = x.at[jnp.array([0, 2])].add(1.0).at[1].set(-2.0)[jnp.array([3, 1, 0])]
    ds = jax.lax.dynamic_slice(x, (1,), (2,))
    cond = jax.lax.cond(x[0] > 0, lambda v: v * 2.0, lambda v: v - 1.0, x)
    ints = (x * 10.0).astype(jnp.int32) // 3 + k
    pad = jnp.pad(x[:2], (1, 2), constant_values=0.5)
    return {
        "a": a, "b": b, "c": c, "d": d, "f": f, "g": g, "loop": loop, "carry": carry, "ys": ys, "sol": sol,
        "tri": tri, "upd": upd, "ds": ds, "cond": cond, "ints": ints, "argmax": jnp.argmax(x),
        "cumsum": jnp.cumsum(x), "relu": jax.nn.relu(x), "soft": _soft(x), "sg": jax.lax.stop_gradient(x) * y[0, 0],
        "pad": pad, "pow": jnp.power(jnp.abs(x) + 0.5, y[0, :1]), "expand": jnp.expand_dims(x, 0).squeeze(0),
        "iota": jnp.arange(4) * x, "bools": jnp.logical_xor(x > 0, x > 0.5),
    }


@pytest.mark.parametrize("dtype, rtol", [(np.float64, RTOL64), (np.float32, 1e-5)])
def test_primitive_coverage_against_xla(cache, dtype, rtol):
    rng = np.random.default_rng(5)
    x, y = rng.uniform(-1.5, 1.5, 4).astype(dtype), rng.uniform(-1, 1, (3, 3)).astype(dtype)
    k = np.int32(2)
    fn = native.jit(kitchen_sink, x, y, k, opt_level="O0", cache_path=cache, backend="native")
    ref = jax.jit(kitchen_sink)
    for trial in range(3):
        x = rng.uniform(-1.5, 1.5, 4).astype(dtype)
        out, expected = fn(x, y, k), ref(x, y, k)
        assert sorted(out) == sorted(expected)
        for name in out:
            b = np.asarray(expected[name])
            assert np.asarray(out[name]).dtype == b.dtype, name
            assert rel(out[name], b) < rtol, (name, trial)


def test_kitchen_sink_nan_pattern(cache):
    x, y = np.array([0.3, np.nan, -0.7, np.inf]), np.eye(3) * 0.5
    fn = native.jit(kitchen_sink, x, y, np.int32(1), opt_level="O0", cache_path=cache, backend="native")
    out, expected = fn(x, y, np.int32(1)), jax.jit(kitchen_sink)(x, y, np.int32(1))
    for name in ("a", "b", "c", "d", "f", "g", "loop", "ys", "sol", "cumsum", "relu", "upd", "cond", "argmax"):
        assert np.isnan(out[name]).tolist() == np.isnan(np.asarray(expected[name])).tolist(), name


def test_unsupported_primitive_is_refused_by_name(cache):
    def f(a):
        return jnp.sort(a) * 2.0

    with pytest.raises(native.UnsupportedPrimitive, match="'sort'"):
        native.jit(f, np.zeros(3), opt_level="O0", cache_path=cache, backend="native")
    with pytest.warns(native.NativeFallback, match="sort"):
        fallback = native.jit(f, np.zeros(3), opt_level="O0", cache_path=cache)
    assert fallback.backend == "xla" and "'sort'" in fallback.note
    assert rel(fallback(np.array([3.0, 1.0, 2.0])), [2.0, 4.0, 6.0]) < 1e-15


def test_eigh_by_jacobi_rotations(cache):
    """Eigenvalues to rounding; eigenvectors up to sign, checked by A V = V diag(w) and V^T V = I."""
    def f(a):
        return jnp.linalg.eigh(a @ a.T)

    rng = np.random.default_rng(6)
    fn = native.jit(f, np.zeros((6, 7)), opt_level="O0", cache_path=cache, backend="native")
    for trial in range(4):
        a = rng.normal(size=(6, 7)) * rng.uniform(0.01, 1.0, (6, 1))
        if trial == 3:
            a[5] = a[4] * (1.0 + 1e-7)  # nearly singular, as a Jacobian at a singularity
        (w, v), (w_ref, _) = fn(a), f(a)
        assert rel(w, w_ref) < RTOL64
        assert np.abs(a @ a.T @ v - v * w).max() / np.abs(w_ref).max() < RTOL64
        assert rel(v.T @ v, np.eye(6)) < RTOL64


def test_a_cache_hit_skips_the_compiler(tmp_path, monkeypatch, model64):
    """The second build, traced afresh (a lambda: found by its source hash) or not traced at all (a
    gen3jax partial: found by its fingerprint), never runs the compiler."""
    def g(x):
        return jnp.sin(x) * 3.0 + x

    first = native.jit(g, np.zeros(5), opt_level="O0", cache_path=tmp_path, backend="native")
    gravity = native.gravity(model64, opt_level="O0", cache_path=tmp_path, backend="native")
    assert not first.info["cached"] and not gravity.info["cached"]

    def refuse(command):
        raise AssertionError(f"the compiler ran: {command}")

    monkeypatch.setattr(compiler, "run_compiler", refuse)
    again = native.jit(lambda x: g(x), np.zeros(5), opt_level="O0", cache_path=tmp_path, backend="native")
    assert again.info["cached"] and again.info["trace_s"] > 0  # traced, then found by its source
    gravity_again = native.gravity(model64, opt_level="O0", cache_path=tmp_path, backend="native")
    assert gravity_again.info["cached"] and gravity_again.info["trace_s"] == 0.0  # not even traced
    q = np.linspace(-1, 1, 7)
    assert rel(gravity_again(q), dynamics.gravity(model64, q)) < RTOL64
    assert rel(again(np.arange(5.0)), g(np.arange(5.0))) < RTOL64
    with pytest.raises(AssertionError, match="the compiler ran"):  # a new function does need it
        native.jit(lambda x: jnp.cos(x), np.zeros(2), opt_level="O0", cache_path=tmp_path, backend="native")


def test_a_missing_compiler_falls_back_to_xla(tmp_path, monkeypatch):
    monkeypatch.setenv("CC", "/nonexistent/gen3jax-test-cc")

    def f(x):
        return jnp.cos(x) * 2.0

    with pytest.raises(native.CompilerNotFound, match="no C compiler"):
        native.jit(f, np.zeros(3), cache_path=tmp_path, backend="native")
    with pytest.warns(native.NativeFallback):
        fn = native.jit(f, np.zeros(3), cache_path=tmp_path)
    assert fn.backend == "xla" and "no C compiler" in fn.note and "\n" not in fn.note
    assert rel(fn(np.ones(3)), 2.0 * np.cos(np.ones(3))) < 1e-15


def test_a_failed_build_falls_back_with_its_reason(tmp_path, monkeypatch):
    def broken(command):
        import subprocess

        return subprocess.CompletedProcess(command, 1, "", "x.c:1:1: error: something went wrong")

    monkeypatch.setattr(compiler, "run_compiler", broken)
    with pytest.warns(native.NativeFallback):
        fn = native.jit(lambda x: x * 2.0, np.zeros(2), opt_level="O0", cache_path=tmp_path)
    assert fn.backend == "xla" and "something went wrong" in fn.note
    with pytest.raises(native.BuildError):
        native.jit(lambda x: x * 3.0, np.zeros(2), opt_level="O0", cache_path=tmp_path, backend="native")


def test_wrong_arguments_are_refused(built64, model64):
    fd = built64["forward_dynamics"]
    with pytest.raises(native.NativeError, match="shape"):
        fd(np.zeros(6), np.zeros(7), np.zeros(7))
    with pytest.raises(native.NativeError, match="arguments"):
        fd(np.zeros(7), np.zeros(7))
    _, gains, state, fb = controller_example(model64)
    step = built64["step"]
    with pytest.raises(native.NativeError, match="shape"):
        step(gains, state, fb._replace(q=np.zeros(6)))
    with pytest.raises(native.NativeError, match="structure"):
        step(gains, state, tuple(fb))


def test_jacobian_through_the_same_path(cache, model64):
    """jax.jacfwd of a dynamics function, built natively (gravity here: its Jacobian is cheap to build;
    native.forward_dynamics_jacobian goes the same way, with a 142k-operation trace)."""
    jac = native.jit(lambda q: jax.jacfwd(lambda x: dynamics.gravity(model64, x))(q), np.zeros(7),
                     opt_level="O0", cache_path=cache, backend="native")
    q = np.linspace(-1.0, 1.2, 7)
    assert rel(jac(q), jax.jacfwd(lambda x: dynamics.gravity(model64, x))(q)) < RTOL64


def test_batch_equals_single_calls(built64, model64):
    """13 states: the SIMD loop over whole vectors of states, the scalar loop over the rest."""
    fd = built64["forward_dynamics"]
    q, qd, tau = random_states(model64, 13, seed=13)
    out = fd.batch(q, qd, tau)
    assert out.shape == (13, 7)
    for k in range(13):
        assert rel(out[k], fd(q[k], qd[k], tau[k])) < RTOL64
    config, gains, state, fb = controller_example(model64)  # a step (int and bool leaves): the scalar C loop
    stack = functools.partial(jax.tree_util.tree_map, lambda *x: np.stack(x))
    states, commands = built64["step"].batch(stack(gains, gains), stack(state, state), stack(fb, fb))
    single_state, single_command = built64["step"](gains, state, fb)
    assert rel(commands[1], single_command) < RTOL64 and rel(states.tau_f[0], single_state.tau_f) < RTOL64


def test_a_long_function_is_split_into_parts(model64, monkeypatch):
    """Parts compiled apart (here every 2000 statements) compute what the one function computes."""
    from gen3jax.native import split

    monkeypatch.setattr(split, "SPLIT_ABOVE", 1000)
    monkeypatch.setattr(split, "PART_NODES", 2000)
    config, gains, state, fb = controller_example(model64)
    step_fn = functools.partial(control_step.controller_step, model64, config)
    assert native.lower(step_fn, gains, state, fb).source.count(compiler.FILE_MARK) >= 3
    built = native.realtime_set(model64, (step_fn, gains, state, fb), opt_level="O0", cache=False, backend="native")
    q, qd, tau = (x[0] for x in random_states(model64, 1, seed=14))
    assert rel(built["forward_dynamics"](q, qd, tau), xla_reference(model64, "forward_dynamics")(q, qd, tau)) < RTOL64
    (s_native, c_native), (s_xla, c_xla) = built["step"](gains, state, fb), control_step.make_step(model64, config)(
        gains, state, fb)
    for a, b in zip(jax.tree_util.tree_leaves((s_native, c_native)), jax.tree_util.tree_leaves((s_xla, c_xla)),
                    strict=True):
        assert rel(a, b) < RTOL64


def test_background_build(cache, model64):
    future = native.start_build({"g": (lambda x: jnp.exp(x) - 1.0, (np.zeros(3),))}, opt_level="O0",
                                cache_path=cache, backend="native")
    fn = future.result(timeout=120)["g"]
    assert future.done() and fn.backend == "native"
    assert rel(fn(np.ones(3)), np.expm1(np.ones(3))) < RTOL64


def test_background_build_in_a_child_process(tmp_path, model64):
    """The child traces and compiles; this process only loads the library (no tracing here)."""
    from gen3jax.native import keys

    # this process's view of the package source is taken now, as the child's is: in a tree being
    # edited, a view from minutes ago would rightly miss the child's index entry and trace again
    keys.package_source_hash.cache_clear()
    functions = {"gravity": native.dynamics_functions(model64)["gravity"]}
    future = native.start_build(functions, process=True, opt_level="O0", cache_path=tmp_path, backend="native")
    fn = future.result(timeout=300)["gravity"]
    assert fn.backend == "native" and fn.info["cached"] and fn.info["trace_s"] == 0.0
    q = np.linspace(-1.0, 1.0, 7)
    assert rel(fn(q), dynamics.gravity(model64, q)) < RTOL64


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_total_order_comparisons_are_xla_s(cache, dtype):
    """``lt_to``, ``le_to``, ``eq_to`` (``jnp.searchsorted``'s comparisons): XLA's TOTALORDER, -NaN < -inf < -0 <
    +0 < +inf < NaN, on every pair of special values: between inputs, an input and a constant, and two constants
    (folded), each as XLA computes it between inputs. (XLA's own folding of two constants treats NaN as IEEE
    comparisons do, unequal to itself; what it computes at run time is the total order.)"""
    from jax._src.lax import lax as lax_internal  # the primitives have no public binding

    special = np.array([-np.nan, -np.inf, -1.5, -0.0, 0.0, 1e-30, 1.5, np.inf, np.nan], dtype)
    a, b = (np.ascontiguousarray(v) for v in np.meshgrid(special, special, indexing="ij"))
    for prim in (lax_internal.lt_to_p, lax_internal.le_to_p, lax_internal.eq_to_p):
        def f(x, y, prim=prim):
            return prim.bind(x, y), prim.bind(x, jnp.asarray(b)), prim.bind(jnp.asarray(a), jnp.asarray(b))

        fn = native.jit(f, a, b, opt_level="O0", cache_path=cache, backend="native")
        want = np.asarray(jax.jit(f)(a, b)[0])
        for got in fn(a, b):
            np.testing.assert_array_equal(got, want)
        if prim is lax_internal.lt_to_p:
            assert want[3, 4] and not want[4, 3] and want[0, 1] and want[7, 8]  # -0 < +0, -NaN < -inf, inf < NaN


def test_the_suite_builds_into_its_own_cache():
    """tests/conftest.py points the native cache at a test directory (default under /tmp), not ~/.cache."""
    import os
    import pathlib

    expected = pathlib.Path(os.environ.get("GEN3JAX_TEST_NATIVE_CACHE", "/tmp/gen3jax-test-native-cache")).resolve()
    assert compiler.cache_dir() == expected
    assert pathlib.Path.home() / ".cache" not in expected.parents


# --- the cache's entries are content-checked; the compiler is bounded ---------------------------------------------


def _entry(directory) -> pathlib.Path:
    """The one library of a cache folder that holds one build."""
    (lib,) = [p for p in pathlib.Path(directory).glob("*.so")]
    return lib


def _sine(x):
    return jnp.sin(x) * 3.0 + x


@pytest.mark.parametrize("damage", ["truncated", "swapped", "no digest", "empty"])
def test_a_bad_library_is_never_loaded_and_is_rebuilt(tmp_path, damage):
    """A library whose bytes do not match the digest beside it is refused by the loader and built again
    (then correct): a truncated one (a full disk, a crash mid-copy), another library's bytes, one with no
    digest (trusted by name only), an empty file."""
    other = native.jit(lambda x: jnp.cos(x) - x, np.zeros(5), opt_level="O0", cache_path=tmp_path / "other",
                       backend="native")
    first = native.jit(_sine, np.zeros(5), opt_level="O0", cache_path=tmp_path / "c", backend="native")
    lib = _entry(tmp_path / "c")
    assert compiler.library_ok(lib) and compiler.digest_path(lib).read_text().strip() == \
        hashlib.sha256(lib.read_bytes()).hexdigest()
    good = lib.read_bytes()
    if damage == "truncated":
        lib.write_bytes(good[: len(good) // 2])
    elif damage == "swapped":
        lib.write_bytes(other.path.read_bytes())
    elif damage == "no digest":
        compiler.digest_path(lib).unlink()
    else:
        lib.write_bytes(b"")
    assert not compiler.library_ok(lib)
    with pytest.raises(native.BuildError, match="does not match its SHA-256"):
        compiler.load_library(lib)
    again = native.jit(lambda x: _sine(x), np.zeros(5), opt_level="O0", cache_path=tmp_path / "c", backend="native")
    assert not again.info["cached"] and again.info["compile_s"] > 0  # built again, not taken by its name
    assert compiler.library_ok(lib)
    x = np.linspace(-2.0, 2.0, 5)
    assert rel(again(x), _sine(x)) < RTOL64 and rel(first(x), _sine(x)) < RTOL64


def test_a_bad_entry_found_by_fingerprint_is_rebuilt(tmp_path, model64):
    """The fast path (an index found without tracing) checks the library too, and a garbled index is a miss."""
    native.gravity(model64, opt_level="O0", cache_path=tmp_path, backend="native")
    lib = _entry(tmp_path)
    lib.write_bytes(lib.read_bytes()[:4096])
    q = np.linspace(-1, 1, 7)
    again = native.gravity(model64, opt_level="O0", cache_path=tmp_path, backend="native")
    assert not again.info["cached"] and rel(again(q), dynamics.gravity(model64, q)) < RTOL64
    for index in tmp_path.glob("*.idx"):
        index.write_bytes(b"\x80\x04garbage")
    third = native.gravity(model64, opt_level="O0", cache_path=tmp_path, backend="native")
    assert third.info["trace_s"] > 0 and third.info["cached"]  # traced again, then found by its (good) source
    assert rel(third(q), dynamics.gravity(model64, q)) < RTOL64


def test_an_index_copied_from_another_key_is_a_miss(tmp_path, model64):
    """Two indexes of functions of the same shapes (gravity without and with a 1 kg tool) swapped: each would
    load the other's library and answer silently wrong; bound to its key, each is a miss and found again."""
    from gen3jax.model import Payload

    tool = gen3(payload=Payload(1.0, (0.0, 0.0, 0.05)))
    native.gravity(model64, opt_level="O0", cache_path=tmp_path / "a", backend="native")
    native.gravity(tool, opt_level="O0", cache_path=tmp_path / "b", backend="native")
    (index_a,), (index_b,) = (list((tmp_path / d).glob("*.idx")) for d in "ab")
    for lib in (tmp_path / "b").glob("*.so*"):  # one folder holding both libraries, the indexes swapped
        lib.rename(tmp_path / "a" / lib.name)
    data_a, data_b = index_a.read_bytes(), index_b.read_bytes()
    index_a.write_bytes(data_b)
    (tmp_path / "a" / index_b.name).write_bytes(data_a)
    q = np.linspace(-1, 1, 7)
    assert rel(dynamics.gravity(tool, q), dynamics.gravity(model64, q)) > 1e-3  # a swap would show
    for model in (model64, tool):
        fn = native.gravity(model, opt_level="O0", cache_path=tmp_path / "a", backend="native")
        assert fn.info["trace_s"] > 0 and fn.info["cached"]  # not taken from the index: traced, found by source
        assert rel(fn(q), dynamics.gravity(model, q)) < RTOL64


def test_a_library_changed_after_loading_cannot_crash_the_process(tmp_path):
    """The loader maps the bytes it checked, not the cache file: truncating the file under a loaded library
    (which, mapped from the file, would be SIGBUS at the next call) changes nothing."""
    fn = native.jit(_sine, np.zeros(5), opt_level="O0", cache_path=tmp_path, backend="native")
    lib = _entry(tmp_path)
    with open(lib, "r+b") as f:
        f.truncate(0)
    x = np.linspace(-2.0, 2.0, 5)
    assert rel(fn(x), _sine(x)) < RTOL64


def _fake_compiler(tmp_path, hang_on_version: bool = False) -> pathlib.Path:
    """A ``cc`` that answers ``--version`` (or hangs there too) and hangs on a compile, with a child
    (``sleep``) that holds its output pipe, as a stuck compiler driver and its cc1 would."""
    script = tmp_path / "cc"
    version = 'sleep 300 & echo $! >> "$GEN3JAX_TEST_PIDS"; wait' if hang_on_version else 'echo "fake-cc 1.0"'
    script.write_text(f'#!/bin/sh\nif [ "$1" = "--version" ]; then {version}; exit 0; fi\n'
                      'sleep 300 &\necho $! >> "$GEN3JAX_TEST_PIDS"\nwait\n')
    script.chmod(0o755)
    return script


def _running(pid: int) -> bool:
    """The process exists and is not a zombie (a zombie has exited; only its parent has not reaped it)."""
    try:
        state = pathlib.Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


@pytest.mark.parametrize("backend", ["native", "auto"])
def test_a_hung_compiler_is_stopped_and_reaped(tmp_path, monkeypatch, backend):
    """A compiler that never finishes: killed with its process group after the time limit (1.5 s here), no
    process of it left; ``native`` raises CompileTimeout in one line, ``auto`` falls back to XLA with it."""
    import time

    pids = tmp_path / "pids"
    monkeypatch.setenv("CC", str(_fake_compiler(tmp_path)))
    monkeypatch.setenv("GEN3JAX_TEST_PIDS", str(pids))
    monkeypatch.setenv(compiler.TIMEOUT_ENV_VAR, "1.5")
    start = time.monotonic()
    if backend == "native":
        with pytest.raises(native.CompileTimeout, match=r"cc ran longer than 1.5 s and was stopped") as err:
            native.jit(lambda x: x * 2.0 + 1.0, np.zeros(2), opt_level="O0", cache_path=tmp_path / "c",
                       backend="native")
        assert "\n" not in str(err.value)
    else:
        with pytest.warns(native.NativeFallback, match="ran longer than 1.5 s"):
            fn = native.jit(lambda x: x * 2.0 + 1.0, np.zeros(2), opt_level="O0", cache_path=tmp_path / "c")
        assert fn.backend == "xla" and "\n" not in fn.note and rel(fn(np.ones(2)), np.full(2, 3.0)) < 1e-15
    elapsed = time.monotonic() - start
    assert 1.5 <= elapsed < 20.0, elapsed  # the limit, plus tracing on a loaded machine
    started = [int(p) for p in pids.read_text().split()]
    assert started and not any(_running(p) for p in started), started
    assert not compiler.kill_compilers()  # nothing registered is left
    assert not list((tmp_path / "c").glob("*.so"))


def test_a_compiler_that_hangs_on_its_version_falls_back_at_once_the_second_time(tmp_path, monkeypatch):
    import time

    pids = tmp_path / "pids"
    monkeypatch.setenv("CC", str(_fake_compiler(tmp_path, hang_on_version=True)))
    monkeypatch.setenv("GEN3JAX_TEST_PIDS", str(pids))
    monkeypatch.setenv(compiler.TIMEOUT_ENV_VAR, "1")
    with pytest.raises(native.CompilerNotFound, match="does not run: .*ran longer than 1 s"):
        native.jit(lambda x: x * 2.0, np.zeros(2), cache_path=tmp_path / "c", backend="native")
    start = time.monotonic()
    with pytest.warns(native.NativeFallback, match="does not run"):
        fn = native.jit(lambda x: x * 2.0, np.zeros(2), cache_path=tmp_path / "c")
    assert fn.backend == "xla" and time.monotonic() - start < 1.0  # not asked again
    assert not any(_running(int(p)) for p in pids.read_text().split())


def test_an_interrupted_build_leaves_no_compiler_running(tmp_path):
    """kill_compilers (what an interrupted build and the exit call) ends a compiler and what it started."""
    import threading
    import time

    pids = tmp_path / "pids"
    done = {}

    def compile_forever():
        done["result"] = compiler.run_bounded(["sh", "-c", f'sleep 300 & echo $! > {pids}; wait'], 120.0)

    worker = threading.Thread(target=compile_forever)
    worker.start()
    deadline = time.monotonic() + 10.0
    while not (pids.exists() and pids.read_text().strip()) and time.monotonic() < deadline:
        time.sleep(0.01)
    killed = 0
    while not killed and time.monotonic() < deadline:  # the thread registers it once Popen returns
        killed = compiler.kill_compilers()
        time.sleep(0.01)
    assert killed == 1
    worker.join(5.0)
    assert not worker.is_alive() and done["result"].returncode == -9
    assert not _running(int(pids.read_text()))


def stacks(x, y):
    """jnp.stack / jnp.unstack along each axis: the ``stack``/``unstack`` primitives under jax >= 0.7,
    broadcast_in_dim, concatenate and slices under 0.6."""
    s0, s1 = jnp.stack([x, 2.0 * x, y[0]], axis=0), jnp.stack([y, y * x], axis=2)
    parts = jnp.unstack(s1, axis=1)
    return {"s0": s0, "s1": s1, "parts": sum(p * (k + 1) for k, p in enumerate(parts)), "cols": jnp.unstack(y)[2]}


def test_stack_and_unstack_agree_with_xla(cache):
    """Also the rules themselves, on the primitives' own parameters, whatever jax version emits them."""
    rng = np.random.default_rng(11)
    x, y = rng.uniform(-1, 1, 3), rng.uniform(-1, 1, (3, 3))
    fn = native.jit(stacks, x, y, opt_level="O0", cache_path=cache, backend="native")
    out, expected = fn(x, y), jax.jit(stacks)(x, y)
    for name in expected:
        assert np.asarray(out[name]).shape == np.asarray(expected[name]).shape, name
        assert rel(out[name], expected[name]) < RTOL64, name
    names = {e.primitive.name for e in jax.make_jaxpr(stacks)(x, y).jaxpr.eqns}
    if hasattr(jax.lax, "stack_p"):  # jax >= 0.7: the primitives this test is for are in the jaxpr
        assert {"stack", "unstack"} <= names, names
    from gen3jax.native import arrays
    from gen3jax.native.graph import Graph
    from gen3jax.native.rules import RULES

    a, b = arrays.Arr(np.float64, const=np.arange(6.0).reshape(2, 3)), arrays.Arr(np.float64, const=np.ones((2, 3)))
    (st,) = RULES["stack"](Graph(), {"axis": 1}, [a, b], [jax.ShapeDtypeStruct((2, 2, 3), np.float64)])
    np.testing.assert_array_equal(st.const, np.stack([a.const, b.const], axis=1), err_msg="stack rule")
    un = RULES["unstack"](Graph(), {"axis": 1}, [a], [jax.ShapeDtypeStruct((2,), np.float64)] * 3)
    for k in range(3):
        np.testing.assert_array_equal(un[k].const, a.const[:, k], err_msg=f"unstack rule, part {k}")


def test_derivative_of_tanh_traces_as_xla_evaluates_it():
    """The jvp of tanh (jax 0.11 writes ``one_minus_square``: XLA's (1 + x) (1 - x)) and of a power, traced
    into the scalar graph and run as lanes, equals XLA's own jvp bit for bit in float32 (the same operations)."""
    from gen3jax.native import lanes

    def f(x):
        return jax.jvp(lambda y: jnp.tanh(y) * y ** 3, (x,), (jnp.ones_like(x),))[1]

    x = np.linspace(-2.5, 2.5, 11, dtype=np.float32)
    prog = lanes.program(f, x[0])
    np.testing.assert_array_equal(np.asarray(jax.jit(prog)(x)), np.asarray(jax.jit(jax.vmap(f))(x)))
