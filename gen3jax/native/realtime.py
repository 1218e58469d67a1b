"""Native versions of the real-time functions: the dynamics of one model and a controller step.

Each helper returns a callable of NumPy (or JAX) arrays of shape (7,), dtype of the model, built by
:func:`gen3jax.native.api.jit` (same options: ``backend``, ``opt_level``, ``cache``, ...):

- :func:`forward_dynamics`: ``(q, qd, tau) -> qdd`` (7,) [rad/s^2];
- :func:`forward_dynamics_jacobian`: ``(q, qd, tau) -> (dqdd/dq, dqdd/dqd, dqdd/dtau)``, each (7, 7);
- :func:`mass_matrix`: ``q -> M`` (7, 7) [kg m^2];
- :func:`bias`: ``(q, qd) -> C qd + G`` (7,) [N m]; :func:`coriolis`: ``(q, qd) -> C qd``;
  :func:`gravity`: ``q -> G`` (7,) [N m];
- :func:`step`: ``(gains, state, feedback) -> (state, command)``, any pure controller step.

The dynamics are :mod:`gen3jax.dynamics` in its ``form="flops"`` (the default here): evaluated element
by element, the formulation with the fewest floating-point operations is the fastest code
(forward_dynamics: 15.3k scalar operations against 35k for ``"ops"``, the same maths, equal to
rounding). :func:`step` takes the controller as a function (``functools.partial(controller_step,
model, config)``), so this layer never imports the control layer. :func:`realtime_set` builds the
whole set in one go (compilers in parallel) and :func:`start_realtime_set` does it in a background
thread at start-up.
"""

from __future__ import annotations

import functools

import jax
import numpy as np

from gen3jax import dynamics
from gen3jax.model.types import Model
from gen3jax.native import api, background

DEFAULT_FORM = "flops"


def _fd(model: Model, form: str, q, qd, tau):
    return dynamics.forward_dynamics(model, q, qd, tau, form=form)


def _fd_jacobian(model: Model, form: str, q, qd, tau):
    return jax.jacfwd(_fd, argnums=(2, 3, 4))(model, form, q, qd, tau)


def _mass_matrix(model: Model, form: str, q):
    return dynamics.mass_matrix(model, q, form=form)


def _bias(model: Model, form: str, q, qd):
    return dynamics.bias(model, q, qd, form=form)


def _coriolis(model: Model, q, qd):
    return dynamics.coriolis(model, q, qd)


def _gravity(model: Model, form: str, q):
    return dynamics.gravity(model, q, form=form)


def _vector(model: Model):
    return np.zeros(7, np.dtype(model.mass.dtype))


def dynamics_functions(model: Model, form: str = DEFAULT_FORM) -> dict:
    """``{name: (fn, example_args)}`` of the dynamics of :func:`realtime_set` (for :func:`gen3jax.native.api.build`)."""
    if form not in dynamics.FORMS:
        raise ValueError(f"form must be one of {dynamics.FORMS}, got {form!r}")
    v = _vector(model)
    return {
        "forward_dynamics": (functools.partial(_fd, model, form), (v, v, v)),
        "mass_matrix": (functools.partial(_mass_matrix, model, form), (v,)),
        "bias": (functools.partial(_bias, model, form), (v, v)),
        "gravity": (functools.partial(_gravity, model, form), (v,)),
    }


def forward_dynamics(model: Model, *, form: str = DEFAULT_FORM, **options):
    """``(q, qd, tau) -> qdd`` = M^-1 (tau - C qd - G), shape (7,) [rad/s^2]."""
    v = _vector(model)
    return api.jit(functools.partial(_fd, model, form), v, v, v, **options)


def forward_dynamics_jacobian(model: Model, *, form: str = DEFAULT_FORM, **options):
    """``(q, qd, tau) -> (dqdd/dq, dqdd/dqd, dqdd/dtau)``, each (7, 7): ``jax.jacfwd`` of forward dynamics."""
    v = _vector(model)
    return api.jit(functools.partial(_fd_jacobian, model, form), v, v, v, **options)


def mass_matrix(model: Model, *, form: str = DEFAULT_FORM, **options):
    """``q -> M(q)``, shape (7, 7) [kg m^2]."""
    return api.jit(functools.partial(_mass_matrix, model, form), _vector(model), **options)


def bias(model: Model, *, form: str = DEFAULT_FORM, **options):
    """``(q, qd) -> C(q, qd) qd + G(q)``, shape (7,) [N m]."""
    v = _vector(model)
    return api.jit(functools.partial(_bias, model, form), v, v, **options)


def coriolis(model: Model, **options):
    """``(q, qd) -> C(q, qd) qd``, shape (7,) [N m]."""
    v = _vector(model)
    return api.jit(functools.partial(_coriolis, model), v, v, **options)


def gravity(model: Model, *, form: str = DEFAULT_FORM, **options):
    """``q -> G(q)``, shape (7,) [N m]."""
    return api.jit(functools.partial(_gravity, model, form), _vector(model), **options)


def step(step_fn, gains, state, feedback, **options):
    """A native ``(gains, state, feedback) -> (state, command)`` from a pure step function.

    ``step_fn`` is e.g. ``functools.partial(gen3jax.control.step.controller_step, model, config)``
    (model and config closed over: constants of the C code); ``gains``, ``state`` and ``feedback``
    are examples of the pytrees it is called with (``feedback.t`` a Python float and
    ``feedback.fault`` a Python int, as :func:`gen3jax.runtime.controller.normalize_feedback` sends them).
    The returned state's leaves are read-only NumPy arrays; passing it back costs no copy.
    """
    return api.jit(step_fn, gains, state, feedback, **options)


def _with_controller(model: Model, controller, form: str) -> dict:
    functions = dynamics_functions(model, form)
    if controller is not None:
        step_fn, gains, state, feedback = controller
        functions["step"] = (step_fn, (gains, state, feedback))
    return functions


def realtime_set(model: Model, controller=None, *, form: str = DEFAULT_FORM, **options) -> dict:
    """The dynamics of one model and, optionally, a controller step, built together (compilers in parallel).

    ``controller``: None or ``(step_fn, gains, state, feedback)`` as for :func:`step`.
    Returns ``{"forward_dynamics", "mass_matrix", "bias", "gravity"[, "step"]: callable}``.
    """
    return api.build(_with_controller(model, controller, form), **options)


def start_realtime_set(model: Model, controller=None, *, form: str = DEFAULT_FORM, **options):
    """:func:`realtime_set` in the background (:func:`gen3jax.native.background.start_build`: a thread, or
    ``process=True`` a child process): a future whose ``result()`` is its dict."""
    return background.start_build(_with_controller(model, controller, form), **options)
