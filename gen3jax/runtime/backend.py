"""The controller's backend: its step and init compiled to C by :mod:`gen3jax.native`, or XLA.

:func:`gen3jax.runtime.controller.make_controller` with ``backend="auto"`` or ``"native"`` starts a
:class:`ControllerBuild` in a background thread at once (tracing, the compiler, or a load from the
disk cache ``$GEN3JAX_NATIVE_CACHE_DIR`` in milliseconds), so that the build overlaps what the
start-up does next (the simulated arm's own build, a robot's connection); the first call of the
step or init (the runner's warm-up, before the robot opens) waits for it. :class:`NativeBuild` is the
same for any set of functions (the interrupt machine's step, :mod:`gen3jax.sessions.track`).

``"auto"``: the native step where a C compiler builds it, else the XLA one; the one-line reason is
the build's ``note`` (also issued as a :class:`gen3jax.native.NativeFallback` warning on stderr, once
per reason in a process) and goes into the run log's metadata. ``"native"``: no compiler raises
:class:`gen3jax.native.CompilerNotFound` in ``make_controller``; a failed build raises its
:class:`gen3jax.native.NativeError` at the first call. The native step returns read-only NumPy
leaves; the XLA one JAX arrays: the runner treats both alike.
"""

from __future__ import annotations

import concurrent.futures
import functools
import threading

import jax
import numpy as np

from gen3jax import native
from gen3jax.control.step import ControllerConfig, controller_step, init_state
from gen3jax.model.types import N_JOINTS, Model
from gen3jax.types import Feedback


def example_feedback(model: Model) -> Feedback:
    """A sample at rest of the shapes and dtypes the runner sends (float t, float64 arrays, int fault)."""
    q = np.clip(np.zeros(N_JOINTS), np.asarray(model.q_lower, float), np.asarray(model.q_upper, float))
    return Feedback(0.0, q, np.zeros(N_JOINTS), np.zeros(N_JOINTS), 0)


def example_gains(model: Model, config: ControllerConfig):
    """The default gains of ``config``'s law (their structure and shapes are those of any valid gains)."""
    return config.law.default_gains(model, config.dt)


class NativeBuild:
    """Native callables built in a background thread by ``work(backend, options) -> {name: callable}``.

    ``work`` calls :func:`gen3jax.native.build` (with ``backend``, ``**options``); with ``"auto"`` an
    entry may be an XLA fallback carrying its ``note``.

    Attributes:
      requested: the backend asked for, ``"auto"`` or ``"native"``.
    """

    def __init__(self, backend: str, work, name: str = "gen3jax-native-build", **options):
        self.requested = native.check_backend(backend)
        if backend == "xla":
            raise ValueError(f"{type(self).__name__}: backend 'xla' needs no build")
        if backend == "native":  # no compiler: one line now, before anything starts
            native.compiler.compiler_identity(native.find_compiler())
        self._future: concurrent.futures.Future = concurrent.futures.Future()
        self._work_fn, self._options = work, options
        threading.Thread(target=self._work, name=name, daemon=True).start()

    def _work(self) -> None:
        if not self._future.set_running_or_notify_cancel():
            return
        try:
            self._future.set_result(self._work_fn(self.requested, self._options))
        except BaseException as err:  # noqa: BLE001  (raised by result(), in the caller's thread)
            self._future.set_exception(err)

    def result(self, timeout: float | None = None) -> dict:
        """``{name: callable}``: native callables, or XLA ones with their ``note`` (``"auto"``); waits."""
        return self._future.result(timeout)

    def done(self) -> bool:
        return self._future.done()

    @property
    def backend(self) -> str:
        """``"native"`` or ``"xla"`` (a fallback); waits for the build."""
        built = self.result()
        return "native" if all(f.backend == "native" for f in built.values()) else "xla"

    @property
    def note(self) -> str | None:
        """Why ``"auto"`` fell back to XLA (one line), None when native; waits for the build."""
        notes = [f.note for f in self.result().values() if f.note]
        return notes[0] if notes else None


def _controller_work(model: Model, config: ControllerConfig, gains, backend: str, options: dict) -> dict:
    # the init first: its state, computed by it, is the step's example (no tracing to find its
    # shapes, so that a cached start only loads two libraries)
    gains = example_gains(model, config) if gains is None else gains
    fb = example_feedback(model)
    init = functools.partial(init_state, model, config)
    built = native.build({"init": (init, (gains, fb))}, backend=backend, **options)
    state = jax.tree_util.tree_map(np.asarray, built["init"](gains, fb))
    step = functools.partial(controller_step, model, config)
    built.update(native.build({"step": (step, (gains, state, fb))}, backend=backend, **options))
    return built


class ControllerBuild(NativeBuild):
    """The native build of one admittance controller's step and init (``{"step", "init"}``), in a background
    thread (:class:`NativeBuild`)."""

    def __init__(self, model: Model, config: ControllerConfig, backend: str, gains=None, **options):
        super().__init__(backend, functools.partial(_controller_work, model, config, gains),
                         "gen3jax-controller-build", **options)


class Deferred:
    """``fn(*args)`` of one callable of a :class:`NativeBuild`: the first call waits for the build."""

    def __init__(self, build: NativeBuild, name: str):
        self.build, self.name = build, name
        self._fn = None

    def resolved(self):
        """The built callable itself (waits for the build): what a loop calls, without this wrapper."""
        if self._fn is None:
            self._fn = self.build.result()[self.name]
        return self._fn

    def __call__(self, *args):
        return (self._fn or self.resolved())(*args)


def resolved(fn):
    """The callable under a :class:`Deferred` (waiting for its build), else ``fn`` itself."""
    return fn.resolved() if isinstance(fn, Deferred) else fn
