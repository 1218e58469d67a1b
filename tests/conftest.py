"""Test-wide setup. Float64 is switched on here, deliberately, for the whole suite: reference
comparisons are made at float64 tolerances; float32 tests build their models with
``dtype=jnp.float32`` explicitly."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "disable")
# XLA's CPU backend with LLVM at -O0, for this process and the subprocesses it starts (the CLI, the
# notebooks' kernels, the sharding script). The tests check values, not speed: the HLO passes (fusion,
# the float64 program) are those of a default build, and only the machine code is less optimised, which
# changes results at rounding level (the suite's tolerances are set far above it). Measured on the MJX
# rollout of 600 periods (3 scenarios, 2 cores): compiled in 79 s instead of 135 s, run 4x slower (3 s).
if "--xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
# Identical programs compiled by different test files (the same dynamics under new closures) and by
# the notebooks' kernels (which run last, on the same cache) come from the persistent cache instead
# of a second XLA compile. Every program is stored, however quick to compile: the notebooks and the
# sharding subprocess start cold otherwise.
jax.config.update("jax_compilation_cache_dir", os.environ.get("GEN3JAX_TEST_CACHE", "/tmp/gen3jax-test-jax-cache"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
# The native libraries (gen3jax.native) likewise go to a test cache, never the user's ~/.cache: set for
# this process and the subprocesses it starts (the CLI, the notebooks' kernels).
os.environ["GEN3JAX_NATIVE_CACHE_DIR"] = os.environ.get("GEN3JAX_TEST_NATIVE_CACHE", "/tmp/gen3jax-test-native-cache")

import pathlib  # noqa: E402
import signal  # noqa: E402
import sys  # noqa: E402

import pytest  # noqa: E402

REFERENCE_DIR = pathlib.Path(__file__).resolve().parents[1].parent / "shared" / "reference"


@pytest.fixture(scope="session")
def reference_dir():
    """``../shared/reference`` beside the project root; tests using it skip where it is absent."""
    if not REFERENCE_DIR.is_dir():
        pytest.skip("../shared/reference not present (it exists in CI and for developers)")
    return REFERENCE_DIR


def pytest_collection_modifyitems(config, items):
    """The notebooks run last: their kernels then load the programs the unit tests compiled (same
    shapes, same persistent cache, see test_notebooks.py) instead of compiling them again."""
    items.sort(key=lambda item: item.path.name == "test_notebooks.py")


@pytest.fixture(scope="session")
def model():
    """The default arm, ``gen3()`` (V12 parameters, float64), one object for the whole suite: jitted
    steps closed over it are cached per model object, so the tests share their compilations."""
    from gen3jax.model import gen3

    return gen3()


STANDIN = pathlib.Path(__file__).resolve().parent / "kortex_standin"
"""The stand-in ``kortex_api`` (tests only): Kinova's client surface backed by the simulated arm."""


def drop_standin_modules():
    for name in [m for m in sys.modules if m == "kortex_api" or m.startswith("kortex_api.")]:
        del sys.modules[name]


@pytest.fixture
def standin(monkeypatch):
    """``import kortex_api`` resolves to the stand-in for this test; yields its ``_device`` module."""
    drop_standin_modules()
    monkeypatch.syspath_prepend(str(STANDIN))
    import kortex_api._device as device_module

    yield device_module
    device_module.DEVICES.clear()
    drop_standin_modules()


@pytest.fixture
def signal_guard():
    """SIGTERM and SIGHUP raise here instead of ending the test process (a run without gen3jax's handlers
    would be killed); afterwards SIGINT must be as it was (run_loop restores what it installs)."""

    class Killed(Exception):
        pass

    def guard(number, frame):
        raise Killed(signal.Signals(number).name)

    old = {n: signal.signal(n, guard) for n in (signal.SIGTERM, signal.SIGHUP)}
    old_int = signal.getsignal(signal.SIGINT)
    yield guard
    for n, handler in old.items():
        signal.signal(n, handler)
    assert signal.getsignal(signal.SIGINT) is old_int  # restored by run_loop


@pytest.fixture
def jax_cache_kept(monkeypatch):
    """The commands switch the compile cache on (process-wide): keep the test session's directory and settings."""
    names = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs",
             "jax_persistent_cache_min_entry_size_bytes")
    saved = {name: jax.config.values[name] for name in names}
    if saved["jax_compilation_cache_dir"]:
        monkeypatch.setenv("GEN3JAX_CACHE_DIR", saved["jax_compilation_cache_dir"])
    yield
    for name, value in saved.items():
        jax.config.update(name, value)
