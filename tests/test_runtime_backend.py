"""The runner's backends: the controller step and the simulated arm's plant cycle compiled to C
(gen3jax.native) or jitted by XLA give the same closed-loop run; the choice is validated, recorded in
the run log and falls back (or refuses) cleanly without a C compiler; a delayed simulated arm runs.

Agreement: the closed-loop metrics of a 3 s drag to 1e-9 relative. Both backends evaluate the same
operations in IEEE double, differing only in summation order and fused multiply-adds (per step ~1e-16
relative, tests/test_native.py); the loop is stable (the admittance step contracts), so the
difference stays at that level instead of growing. The native builds use the default cache
($GEN3JAX_NATIVE_CACHE_DIR): one build per configuration, then loads in milliseconds.
"""

import math

import jax
import numpy as np
import pytest

from gen3jax import native
from gen3jax.control.joint import default_gains
from gen3jax.control.step import ControllerConfig
from gen3jax.robot.sim_arm import SimArm
from gen3jax.runtime import metrics
from gen3jax.runtime.controller import make_controller
from gen3jax.runtime.loop import LoopConfig, run_loop
from gen3jax.sim.faults import FaultConfig

RTOL = 1e-9
TIMING = {"cycle_median_us", "cycle_p99_us", "cycle_max_us", "overruns", "overrun_pct"}
"""Wall-clock figures of a run: they differ between backends by design (that is the point of one)."""


@pytest.fixture(scope="module")
def runs(model):
    """A 3 s demo-like drag (the default hand path, push-pull-hold-release) on each backend."""
    out = {}
    for backend in ("native", "xla"):
        controller = make_controller(model, ControllerConfig(), backend)
        arm = SimArm(model, seed=3, backend=backend)
        out[backend] = run_loop(arm, controller, default_gains(model), LoopConfig(duration_s=3.0))
    return out


def test_native_and_xla_runs_give_the_same_metrics(runs, model):
    native_run, xla_run = runs["native"], runs["xla"]
    assert native_run.stop_reason is None and xla_run.stop_reason is None
    a, b = metrics.summarize(native_run.log, model), metrics.summarize(xla_run.log, model)
    assert a["peak_force_N"] > 5.0  # the hand pushed: the law was exercised, not just zeros
    for key in a.keys() - TIMING:
        x, y = a[key], b[key]
        if isinstance(y, float) and math.isnan(y):
            assert math.isnan(x), key
        elif isinstance(y, str):
            assert x == y, key
        else:
            assert abs(x - y) <= RTOL * max(1.0, abs(y)), (key, x, y)
    np.testing.assert_allclose(native_run.log.arrays["command"], xla_run.log.arrays["command"], rtol=0, atol=1e-9)


def test_the_log_says_which_backend_ran(runs):
    meta = runs["native"].log.meta
    assert (meta["backend"], meta["plant_backend"], meta["backend_note"]) == ("native", "native", None)
    meta = runs["xla"].log.meta
    assert (meta["backend"], meta["plant_backend"], meta["backend_note"]) == ("xla", "xla", None)


def test_the_native_step_returns_read_only_numpy_state(runs):
    state = runs["native"].state
    assert isinstance(state.tau_ext, np.ndarray) and not state.tau_ext.flags.writeable


@pytest.mark.parametrize("name", ["fast", "", None, "XLA"])
def test_a_bad_backend_name_is_one_line(model, name):
    with pytest.raises(native.UnknownBackend, match="backend must be one of auto, native, xla") as err:
        make_controller(model, ControllerConfig(), name)
    assert "\n" not in str(err.value)
    with pytest.raises(native.UnknownBackend, match="backend must be one of"):
        SimArm(model, backend=name)


def test_without_a_compiler_native_refuses_and_auto_falls_back(model, monkeypatch, tmp_path):
    monkeypatch.setenv("CC", "/nonexistent/gen3jax-test-cc")
    monkeypatch.setenv("GEN3JAX_NATIVE_CACHE_DIR", str(tmp_path))
    with pytest.raises(native.CompilerNotFound, match="no C compiler") as err:
        make_controller(model, ControllerConfig(), "native")
    assert "\n" not in str(err.value)
    with pytest.raises(native.CompilerNotFound, match="no C compiler"):
        SimArm(model, hand="none", backend="native")
    with pytest.warns(native.NativeFallback, match="no C compiler"):
        arm = SimArm(model, hand="none", backend="auto")
    assert arm.backend == "xla" and "no C compiler" in arm.backend_note and "\n" not in arm.backend_note
    with pytest.warns(native.NativeFallback, match="no C compiler"):  # issued by the build's thread
        controller = make_controller(model, ControllerConfig(), "auto")
        res = run_loop(arm, controller, default_gains(model), LoopConfig(duration_s=0.05))
    assert res.stop_reason is None and controller.backend == "xla"
    note = res.log.meta["backend_note"]
    assert res.log.meta["backend"] == "xla" and "no C compiler" in note and "\n" not in note


def test_a_fallback_reason_is_shown_once(model, monkeypatch, tmp_path):
    """Under Python's default warning filter, the controller's build and the simulated arm's falling back
    for one reason give one warning, not one per build; another reason is shown too."""
    import warnings

    monkeypatch.setenv("CC", "/nonexistent/gen3jax-test-cc-once")
    monkeypatch.setenv("GEN3JAX_NATIVE_CACHE_DIR", str(tmp_path))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("default")
        controller = make_controller(model, ControllerConfig(), "auto")
        arm = SimArm(model, hand="none", backend="auto")
        assert controller.backend == "xla" and arm.backend == "xla"  # waits for the controller's build
        monkeypatch.setenv("CC", "/nonexistent/gen3jax-test-cc-other")
        assert SimArm(model, hand="none", backend="auto").backend == "xla"
    shown = [str(w.message) for w in caught if issubclass(w.category, native.NativeFallback)]
    assert len(shown) == 2 and "cc-once" in shown[0] and "cc-other" in shown[1]
    assert controller.note == arm.backend_note  # each build still carries its reason


@pytest.mark.parametrize("latency, jitter, backend", [(3, 0, "xla"), (4, 2, "native")])
def test_a_delayed_arm_runs_from_the_start(model, latency, jitter, backend):
    """The delay line starts with a history at rest of distinct time stamps: no repeated samples at the
    start (the runner stopped at cycle 3 on them), each delivered sample ``latency`` or more periods old."""
    faults = FaultConfig(latency=latency, jitter=jitter, seed=5)
    arm = SimArm(model, faults=faults, seed=1, backend=backend)
    assert arm.backend == backend
    res = run_loop(arm, make_controller(model, ControllerConfig(), "xla"), default_gains(model),
                   LoopConfig(duration_s=0.5, stale_cycles=3))
    assert res.stop_reason is None and len(res.log) == 500
    t = res.log.arrays["t"]
    k = np.arange(len(t))
    lag = np.rint((k * 1e-3 - t) / 1e-3)
    assert lag.min() >= latency and lag.max() <= latency + jitter
    if jitter == 0:
        assert np.all(np.diff(t) > 0) and res.log.meta["repeated_samples"] == 0


@pytest.mark.parametrize("config", [ControllerConfig(mode="cartesian", zero_s=0.0), ControllerConfig(output="torque"),
                                    ControllerConfig(mode="paper", observer="direct")],
                         ids=["cartesian", "torque", "paper"])
def test_every_mode_and_output_runs_native_in_the_loop(model, config):
    """make_controller's native init and step against XLA's on 30 cycles of a SimArm drag (1e-12 relative
    per cycle, as tests/test_native.py); the runner takes either unchanged.

    The C of these steps is built at -O0 (``opt_level="O0"``, as tests/test_native.py builds it): the same
    generated code and the same path through make_controller, in seconds instead of minutes of the
    C compiler's optimiser; the default level is built and run by the ``runs`` fixture above."""
    from gen3jax.runtime.backend import example_gains

    gains = example_gains(model, config)
    runs = {}
    for backend in ("native", "xla"):
        options = {"opt_level": "O0"} if backend == "native" else {}
        controller = make_controller(model, config, backend, **options)
        arm = SimArm(model, hand="push", seed=2, backend="xla")
        runs[backend] = run_loop(arm, controller, gains, LoopConfig(duration_s=0.03))
        assert runs[backend].log.meta["backend"] == backend
    a, b = runs["native"].log.arrays["command"], runs["xla"].log.arrays["command"]
    assert np.abs(a - b).max() <= 1e-12 * max(1.0, np.abs(b).max())
    leaves = [jax.tree_util.tree_leaves(runs[k].state) for k in ("native", "xla")]
    for x, y in zip(*leaves, strict=True):
        y = np.asarray(y, float)
        assert np.abs(np.asarray(x, float) - y).max() <= 1e-12 * max(1.0, np.abs(y).max())
    assert np.abs(np.asarray(runs["xla"].state.tau_ext)).max() > 0.01  # not all zeros: the estimate sees the noise
