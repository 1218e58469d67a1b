"""native.cuda: a period's scalar graph and its time loop as one kernel, built here as host C++ behind a CPU FFI
handler (the CUDA build of the same source needs nvcc and a GPU: results/fused/).

The reference is the period itself, called period by period through ``jax.vmap`` (XLA): the kernel evaluates the
same IEEE operations in C++ (constants folded, common subexpressions shared), so float64 agrees to 1e-13 relative
(measured ~1e-16; gcc without -ffast-math contracts nothing on x86-64), integers and booleans exactly.
"""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gen3jax.native import cuda
from gen3jax.native.api import trace_graph


def period(a, x, k, noise, flag):
    """A toy closed loop: gains a (2,), state x (3,), an int32 period counter k, streamed noise (2,), a sticky bool
    flag. Returns (x', flag', 2 k)."""
    x0 = x[0] + a[0] * jnp.sin(x[1]) + noise[0] + 0.001 * k
    x1 = x[1] * a[1] + noise[1] - 0.1 * jnp.tanh(x[0])
    x2 = jnp.maximum(x[2], x0)
    x_new = jnp.stack([x0, x1, x2])
    return x_new, jnp.logical_or(flag, x0 > 1.0), k * 2


LOOP = cuda.Loop(feedback=((0, 1), (1, 4)), counter=2, counter_step=3, stream=3, log=(0,))


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    if not jax.config.jax_enable_x64:
        pytest.skip("float64 is off")
    traced = trace_graph(period, np.zeros(2), np.zeros(3), np.int32(0), np.zeros(2), np.bool_(False))
    return traced, cuda.kernel(traced, LOOP, where="cpu", cache=tmp_path_factory.mktemp("cuda"))


def reference(a, x, flag, noise, n, rows, log_every):
    xs, fs, logs = x, flag, []
    t = np.arange(len(x)) % rows
    for p in range(n):
        xs, fs, _ = jax.vmap(period)(a, xs, jnp.full(len(x), 3 * p, jnp.int32), noise[p, t], fs)
        if (p + 1) % log_every == 0:
            logs.append(np.asarray(xs))
    return np.asarray(xs), np.asarray(fs), np.stack(logs)


def test_kernel_loop_matches_the_period_called_period_by_period(toy):
    """Feedback of a float and a bool leaf, the counter, a stream of 2 rows shared by 5 threads, a log every 2 of
    7 periods, an output left out of the feedback (2 k of the last period)."""
    _, kern = toy
    rng = np.random.default_rng(3)
    n_threads, n, rows = 5, 7, 2
    a, x = rng.uniform(0.5, 1.0, (n_threads, 2)), rng.normal(size=(n_threads, 3))
    flag = np.zeros(n_threads, bool)
    noise = rng.normal(size=(n, rows, 2))
    inputs = kern.pack([a, x, np.zeros(n_threads, np.int32), np.zeros((n_threads, 2)), flag])
    outs = jax.jit(lambda i, s: kern(i, s, n_periods=n, log_every=2))(inputs, noise)
    x_k, flag_k, k2 = kern.unpack(outs[:-1])
    x_r, flag_r, log_r = reference(a, x, flag, noise, n, rows, 2)
    assert flag_r.any() and not flag_r.all(), "the flag is set in some threads only"
    assert np.abs(np.asarray(x_k) - x_r).max() <= 1e-13 * np.abs(x_r).max()
    np.testing.assert_array_equal(np.asarray(flag_k), flag_r)
    np.testing.assert_array_equal(np.asarray(k2), np.full(n_threads, 2 * 3 * (n - 1)))
    assert outs[-1].shape == (n // 2, n_threads, 3)
    assert np.abs(np.asarray(outs[-1]) - log_r).max() <= 1e-13 * np.abs(log_r).max()


def test_kernel_carries_a_tangent_in_the_same_loop(toy):
    """The jvp of the period traced into the graph (one tangent a thread) gives jax.jvp of the whole loop."""
    traced, _ = toy

    def period_jvp(a, da, x, dx, k, noise, flag):
        (x1, f1, _), (dx1, _, _) = jax.jvp(lambda a, x: period(a, x, k, noise, flag), (a, x), (da, dx))
        return x1, dx1, f1

    z2, z3 = np.zeros(2), np.zeros(3)
    tr = trace_graph(period_jvp, z2, z2, z3, z3, np.int32(0), z2, np.bool_(False))
    kern = cuda.kernel(tr, cuda.Loop(feedback=((0, 2), (1, 3), (2, 6)), counter=4, counter_step=3, stream=5),
                       where="cpu")
    rng = np.random.default_rng(5)
    a, x, noise = rng.uniform(0.5, 1.0, 2), rng.normal(size=3), rng.normal(size=(4, 1, 2))
    da = np.eye(2)  # two threads: d/da0 and d/da1
    outs = kern(kern.pack([np.tile(a, (2, 1)), da, np.tile(x, (2, 1)), np.zeros((2, 3)), np.zeros(2, np.int32),
                           np.zeros((2, 2)), np.zeros(2, bool)]), noise, n_periods=4)
    _, dx_k, _ = kern.unpack(outs)

    def final(a):
        xs, fs = x, np.bool_(False)
        for p in range(4):
            xs, fs, _ = period(a, xs, jnp.int32(3 * p), noise[p, 0], fs)
        return xs

    jac = jax.jacfwd(final)(a)  # (3, 2)
    assert np.abs(np.asarray(dx_k).T - jac).max() <= 1e-12 * np.abs(jac).max()


def test_a_loop_that_does_not_fit_the_graph_is_refused(toy):
    traced, kern = toy
    with pytest.raises(ValueError, match="feedback output 0 .* does not fit input 0"):
        cuda.source(traced, cuda.Loop(feedback=((0, 0),)), "bad")
    with pytest.raises(ValueError, match="counter leaf 1 must be a scalar integer"):
        cuda.source(traced, cuda.Loop(counter=1), "bad")
    with pytest.raises(ValueError, match="n_periods must be >= 1"):
        kern(kern.pack([np.zeros((1, 2)), np.zeros((1, 3)), np.zeros(1, np.int32), np.zeros((1, 2)),
                        np.zeros(1, bool)]), np.zeros((1, 1, 2)), n_periods=0, log_every=1)
    with pytest.raises(ValueError, match=r"the stream must be \(>= 3, rows, 2\)"):
        kern(kern.pack([np.zeros((1, 2)), np.zeros((1, 3)), np.zeros(1, np.int32), np.zeros((1, 2)),
                        np.zeros(1, bool)]), np.zeros((2, 1, 2)), n_periods=3, log_every=1)


def test_no_nvcc_is_one_line(monkeypatch, toy):
    traced, _ = toy
    monkeypatch.setenv("NVCC", "/nonexistent/nvcc")
    with pytest.raises(cuda.KernelUnavailable, match=r"^native.cuda: /nonexistent/nvcc does not run") as err:
        cuda.kernel(traced, cuda.Loop(feedback=((0, 1),)), where="cuda")
    assert "\n" not in str(err.value)


def test_the_cuda_source_compiles_under_nvcc(toy, tmp_path):
    """The same source as the device's: nvcc -arch=sm_90 builds it (no GPU needed to compile)."""
    import shutil
    import subprocess

    nvcc = shutil.which("nvcc")
    if nvcc is None:
        pytest.skip("no nvcc here")
    traced, _ = toy
    src = tmp_path / "k.cu"
    src.write_text(cuda.source(traced, LOOP, "k"))
    with warnings.catch_warnings():
        res = subprocess.run([nvcc, *cuda.NVCC_FLAGS, "-I", jax.ffi.include_dir(), str(src), "-o",
                              str(tmp_path / "k.so")], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    assert any("registers" in ln for ln in res.stderr.splitlines()), "ptxas -v reported the kernel's registers"
