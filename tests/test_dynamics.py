"""The two formulations of gen3jax.dynamics (form "ops" and form "flops") give the same M, G, C qd + G,
forward and inverse dynamics, and the same gradients with respect to the inertial parameters.

Form "ops" is checked against MuJoCo, Pinocchio and pyKinovaGen3 in test_verify.py; equality to it
at float64 rounding carries those checks over. Tolerance 1e-12 relative (max entry error over max
|entry|): both are exact derivatives of the same K and U, measured to differ by < 2e-15.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gen3jax import dynamics, model
from gen3jax.model.build import Payload

RTOL = 1e-12


@pytest.fixture(scope="module")
def states():
    m = model.gen3()
    rng = np.random.default_rng(42)
    lo = np.where(np.isfinite(m.q_lower), np.asarray(m.q_lower), -np.pi)
    hi = np.where(np.isfinite(m.q_upper), np.asarray(m.q_upper), np.pi)
    n = 16
    return m, rng.uniform(lo, hi, (n, 7)), rng.uniform(-1.2, 1.2, (n, 7)), rng.uniform(-20, 20, (n, 7))


def _rel(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return np.abs(a - b).max() / np.abs(b).max()


@pytest.mark.parametrize("name", ["mass_matrix", "gravity", "bias", "forward_dynamics", "inverse_dynamics"])
def test_flops_form_equals_ops_form(states, name):
    m, q, qd, x = states
    fn = getattr(dynamics, name)
    args = {"mass_matrix": (q,), "gravity": (q,), "bias": (q, qd), "forward_dynamics": (q, qd, x),
            "inverse_dynamics": (q, qd, x)}[name]
    ops = jax.jit(jax.vmap(lambda *a: fn(m, *a)))(*args)
    flops = jax.jit(jax.vmap(lambda *a: fn(m, *a, form="flops")))(*args)
    assert _rel(flops, ops) < RTOL


def test_flops_form_with_payload_and_wall_mount(states):
    _, q, qd, x = states
    m = model.gen3(payload=Payload(mass=0.9, T_c=(0.0, 0.01, 0.06), T_I=np.diag([4e-3, 4e-3, 2e-3])), gravity="wall")
    for i in range(4):  # one compilation per form (jit), not one per primitive (eager)
        assert _rel(jax.jit(lambda *a: dynamics.forward_dynamics(m, *a, form="flops"))(q[i], qd[i], x[i]),
                    jax.jit(lambda *a: dynamics.forward_dynamics(m, *a))(q[i], qd[i], x[i])) < RTOL


def test_gradients_wrt_link_masses_agree(states):
    """d qdd / d mass through either form (reverse over the flops form's reverse pass, too)."""
    m, q, qd, x = states

    def loss(mass, form):
        mm = dataclasses.replace(m, mass=mass)  # no validation: mass is a tracer here
        return jnp.sum(dynamics.forward_dynamics(mm, q[0], qd[0], x[0], form=form) ** 2)

    grad = jax.jit(jax.grad(loss), static_argnums=1)
    g_ops = grad(m.mass, "ops")
    g_flops = grad(m.mass, "flops")
    assert np.all(np.isfinite(np.asarray(g_flops)))
    assert _rel(g_flops, g_ops) < 1e-10


def test_float32_flops_form():
    """float32 against float64: ~1e-6 relative (single-precision rounding through 7 links)."""
    m64, m32 = model.gen3(), model.gen3(dtype=jnp.float32)
    q = np.linspace(-1.0, 1.0, 7)
    qd = np.linspace(0.5, -0.5, 7)
    tau = np.linspace(-3.0, 3.0, 7)
    a32 = jax.jit(lambda *a: dynamics.forward_dynamics(m32, *a, form="flops"))(q, qd, tau)
    assert a32.dtype == jnp.float32
    assert _rel(a32, jax.jit(lambda *a: dynamics.forward_dynamics(m64, *a))(q, qd, tau)) < 1e-4


def test_unknown_form_is_refused(states):
    m, q, qd, x = states
    with pytest.raises(ValueError, match="form must be one of"):
        dynamics.forward_dynamics(m, q[0], qd[0], x[0], form="fast")
    with pytest.raises(ValueError, match="form must be one of"):
        dynamics.gravity(m, q[0], form="reverse")
