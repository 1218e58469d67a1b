"""The controller as the loop calls it: :func:`make_controller` (native C or XLA), the sample it takes.

:func:`make_controller` wraps :func:`gen3jax.control.step.controller_step` for one arm and
config in a :class:`Controller`: ``step(gains, state, feedback) -> (state, command)`` and
``init(gains, feedback) -> state``, compiled to C by :mod:`gen3jax.native` (built in the background,
:mod:`gen3jax.runtime.backend`) or jitted by XLA. :func:`normalize_feedback` gives every sample the
types the compiled step was traced with (no retrace), and :func:`warm_up` compiles the step (or waits
for its build) on a synthetic sample, before a robot is opened.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import numpy as np

from gen3jax import native
from gen3jax.control.step import ControllerConfig, init_state, make_step
from gen3jax.model.types import N_JOINTS, Model
from gen3jax.runtime import backend as controller_backend
from gen3jax.types import Feedback


class Controller(NamedTuple):
    """A controller as the runner calls it."""

    config: ControllerConfig
    step: Callable
    """``step(gains, state, feedback) -> (state, command)`` (:func:`make_step`, or its native build)."""
    init: Callable
    """``init(gains, feedback) -> state``."""
    build: Any = None
    """The native build (:class:`gen3jax.runtime.backend.ControllerBuild`); None: XLA asked for."""

    @property
    def backend(self) -> str:
        """``"native"`` or ``"xla"`` (what runs; waits for a build in progress)."""
        return "xla" if self.build is None else self.build.backend

    @property
    def note(self) -> str | None:
        """Why ``backend="auto"`` runs XLA (one line); None otherwise."""
        return None if self.build is None else self.build.note


def make_controller(model: Model, config: ControllerConfig, backend: str = "auto", **options) -> Controller:
    """The :class:`Controller` of :func:`gen3jax.control.step.controller_step` for this arm and config.

    Args:
      model: the arm (closed over: its numbers are constants of the compiled step).
      config: :class:`ControllerConfig` (every mode and output).
      backend: ``"auto"`` (native where a C compiler builds it, else XLA with a one-line note),
        ``"native"`` (raise when it cannot be built) or ``"xla"`` (``jax.jit``).
      options: for :func:`gen3jax.native.build` (``opt_level``, ``cache_path``, ``gains``: example gains
        of another structure than the mode's defaults).

    The native build starts here in a background thread (:mod:`gen3jax.runtime.backend`); the first
    call of ``step`` or ``init`` (the runner's warm-up) waits for it.

    Raises:
      gen3jax.native.UnknownBackend: another backend name.
      gen3jax.native.CompilerNotFound: ``backend="native"`` and no C compiler (a failed build raises
        its :class:`gen3jax.native.NativeError` at the first call).
    """
    native.check_backend(backend)
    if not isinstance(config, ControllerConfig):
        raise TypeError(f"config must be a ControllerConfig, got {type(config).__name__}")
    if backend == "xla":
        step = make_step(model, config)
        # jitted: one compilation (and one persistent-cache entry) instead of an op-by-op first call
        init = jax.jit(functools.partial(init_state, model, config))
        return Controller(config=config, step=step, init=init)
    gains = options.pop("gains", None)
    build = controller_backend.ControllerBuild(model, config, backend, gains, **options)
    return Controller(config=config, step=controller_backend.Deferred(build, "step"),
                      init=controller_backend.Deferred(build, "init"), build=build)


def _float64_array(x) -> bool:
    return type(x) is np.ndarray and x.dtype == np.float64


def normalize_feedback(fb: Feedback) -> Feedback:
    """The sample as the jitted step always sees it: float t, float64 arrays, int flags (no retrace)."""
    if (type(fb) is Feedback and type(fb.t) is float and type(fb.fault) is int and _float64_array(fb.q)
            and _float64_array(fb.qd) and _float64_array(fb.tau)):
        return fb  # already so (the simulated arm's samples): no new object
    return Feedback(
        t=float(fb.t),
        q=np.asarray(fb.q, dtype=np.float64),
        qd=np.asarray(fb.qd, dtype=np.float64),
        tau=np.asarray(fb.tau, dtype=np.float64),
        fault=int(fb.fault),
    )


def warm_up(controller: Controller, gains, model: Model) -> None:
    """Compile the step (or wait for its native build) and run it on a synthetic sample at rest (shapes and
    dtypes of a real one)."""
    q = np.clip(np.zeros(N_JOINTS), np.asarray(model.q_lower, float), np.asarray(model.q_upper, float))
    fb = normalize_feedback(Feedback(0.0, q, np.zeros(N_JOINTS), np.zeros(N_JOINTS), 0))
    state = controller.init(gains, fb)
    jax.block_until_ready(controller.step(gains, state, fb))
