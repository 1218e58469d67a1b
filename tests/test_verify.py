"""The finite-difference reference, the verify command, gradients, references and retrace guards.

Float64 is on for the suite (conftest). Compilation dominates the run time, so the jitted
functions are module-level and shared, and every batched call uses the same N states.
"""

import json
import logging

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from gen3jax import dynamics
from gen3jax.model import Payload, gen3
from gen3jax.verify import compare, reference

N = 4  # states per batched check; the same everywhere so compiled functions are reused
FD = jax.jit(dynamics.forward_dynamics)
MCG32 = jax.jit(
    jax.vmap(lambda m, q, qd: (dynamics.mass_matrix(m, q), dynamics.coriolis(m, q, qd), dynamics.gravity(m, q)),
             in_axes=(None, 0, 0))
)


@pytest.fixture(scope="module")
def states(model):
    return compare.random_states(model, N, seed=7)


@pytest.fixture(scope="module")
def ad(model, states):
    return compare.autodiff(model, states)


def _rel(a, b):
    return compare.errors(a, b)[1]


def test_random_states_are_seeded_and_within_limits(model):
    a, b = compare.random_states(model, 50, seed=3), compare.random_states(model, 50, seed=3)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    lo, hi = np.asarray(model.q_lower), np.asarray(model.q_upper)
    assert np.all(a.q >= np.where(np.isfinite(lo), lo, -np.pi)) and np.all(a.q <= np.where(np.isfinite(hi), hi, np.pi))
    assert np.all(np.abs(a.qd) <= np.asarray(model.qd_max)) and np.all(np.abs(a.tau) <= np.asarray(model.tau_max))


def test_fd_reference_agrees_with_autodiff(model, states, ad):
    # M comes from Jacobians (no step): equal to round-off, 1e-12 leaves ~1e4 ulps.
    assert _rel(reference.mass_matrix(model, states.q), ad["M"]) < 1e-12
    assert _rel(reference.gravity_jacobian(model, states.q), ad["G"]) < 1e-12
    # Central differences at delta = 1e-5: truncation ~ delta^2 |f'''| ~ 1e-10 relative plus
    # round-off ~ eps / delta ~ 1e-11 (seen ~1e-10); 1e-8 is a factor 100 above that, while a
    # wrong term (e.g. a missing 1/2 in C qd) gives errors of order 1.
    cyc = reference.fd_control_cycle(model, states.q, states.qd, states.tau, delta=1e-5)
    assert _rel(cyc.Cqd, ad["Cqd"]) < 1e-8
    assert _rel(cyc.G, ad["G"]) < 1e-8
    # qdd = M^-1(...) amplifies by cond(M) <= ~1e4 at worst.
    assert _rel(cyc.qdd, ad["qdd"]) < 1e-6
    # The error is V-shaped in delta: both a large and a tiny step are worse than 1e-5.
    for bad in (1e-2, 1e-10):
        assert _rel(reference.coriolis_fd(model, states.q, states.qd, bad), ad["Cqd"]) > 10 * _rel(cyc.Cqd, ad["Cqd"])


def test_payload_against_reference_mujoco_and_pinocchio(states):
    # The reference keeps the payload as its own body; dynamics merges it into the bracelet.
    heavy = gen3("v12", payload=Payload(1.2, (0.01, -0.02, 0.06), np.diag([2e-3, 3e-3, 1e-3])))
    out = compare.autodiff(heavy, states)  # same shapes and metadata: no recompile
    assert _rel(reference.mass_matrix(heavy, states.q), out["M"]) < 1e-12
    assert _rel(reference.gravity_fd(heavy, states.q), out["G"]) < 1e-8
    # MuJoCo (payload as a welded body) and Pinocchio (payload appended to the last joint) too.
    pytest.importorskip("pinocchio")
    rows = compare.compare_mujoco(heavy, states, out) + compare.compare_pinocchio(heavy, states, out)
    assert all(r.passed for r in rows), rows


def test_structure_holds(model, states, ad):
    rows = compare.structure(model, states, ad)
    by_name = {r.name: r for r in rows}
    assert by_name["M positive definite"].abs_err > 0  # smallest eigenvalue
    assert by_name["qd^T (Mdot - 2C) qd"].rel_err < 1e-12
    assert all(r.passed for r in rows), [r for r in rows if not r.passed]


def test_pinocchio(model, states, ad):
    pytest.importorskip("pinocchio")
    rows = compare.compare_pinocchio(model, states, ad)
    assert len(rows) == 5 and all(r.passed for r in rows), rows


def test_pykinovagen3(states):
    pytest.importorskip("kinova_gen3")
    rows = compare.compare_pykinova(states, "v12")
    assert len(rows) == 3 and all(r.passed for r in rows), rows


@pytest.mark.slow
def test_verify_command_json(capsys):
    from gen3jax.cli import main

    # The whole command, with a 0.25 s energy simulation instead of 2 s to keep the suite fast.
    status = main(["verify", "--n", str(N), "--seed", "1", "--json", "--energy-seconds", "0.25"])
    report = json.loads(capsys.readouterr().out)
    assert status == 0 and report["passed"] is True
    assert {"n", "seed", "variant", "dtype", "checks", "fd_sweep", "skipped", "passed"} <= set(report)
    assert report["dtype"] == "float64" and report["n"] == N
    assert [r["delta"] for r in report["fd_sweep"]] == list(compare.FD_DELTAS)
    sections = {r["section"] for r in report["checks"]}
    assert {"finite differences", "structure"} <= sections
    for name in ("MuJoCo", "Pinocchio", "pyKinovaGen3"):
        assert name in sections or name in report["skipped"]
    assert all({"name", "abs_err", "rel_err", "tol", "passed"} <= set(r) for r in report["checks"])


def _qdd_of(model, states):
    """qdd as a function of (q, link masses) at the first state: one function for both gradients."""
    qd, tau = (jnp.asarray(x[0]) for x in states[1:])
    return lambda x, mass: FD(model.replace(mass=mass), x, qd, tau)


def test_check_grads_kinetic_energy_and_forward_dynamics(model, states):
    q, qd = jnp.asarray(states.q[0]), jnp.asarray(states.qd[0])
    # K is smooth (products of sines and cosines): orders 1 and 2 in forward mode, order 1 in
    # reverse mode, at check_grads' float64 defaults (numerical step 1e-4 [rad], tolerances set
    # for it). Jitted, since eager evaluation of the scanned kinematics dominates otherwise.
    kinetic = jax.jit(lambda x: dynamics.kinetic_energy(model, x, qd))
    check_grads(kinetic, (q,), order=2, modes=("fwd",))
    check_grads(kinetic, (q,), order=1, modes=("rev",))
    # forward_dynamics w.r.t. q and the link masses together, order 1 in both modes (order 2
    # of the Cholesky solve in reverse mode costs minutes of compilation on 2 cores).
    check_grads(_qdd_of(model, states), (q, model.mass), order=1, modes=("fwd", "rev"))


def test_gradient_wrt_link_masses_matches_fd(model, states):
    q = jnp.asarray(states.q[0])
    qdd = _qdd_of(model, states)
    direction = jnp.asarray(np.random.default_rng(11).normal(size=7))
    _, tangent = jax.jvp(qdd, (q, model.mass), (jnp.zeros(7), direction))
    h = 1e-5  # [kg]: central-difference error ~ h^2 |d3 qdd| + eps |qdd| / h, ~1e-9 relative
    fd = (qdd(q, model.mass + h * direction) - qdd(q, model.mass - h * direction)) / (2 * h)
    assert _rel(tangent, fd) < 1e-6
    # and the gradient is not trivially zero: the masses matter for qdd
    assert np.abs(np.asarray(tangent)).max() > 1e-3


def test_float32_against_float64(states, ad):
    # float32 has eps = 1.2e-7; the FK chain composes 7 rotations and M, C qd are first and
    # second derivatives through it, so a few hundred ulps (~3e-5) of the largest entry is the
    # budget; seen ~1e-6. G is a first derivative of a sum of products: same budget.
    m32 = gen3("v12", dtype=jnp.float32)
    out = MCG32(m32, states.q.astype(np.float32), states.qd.astype(np.float32))
    assert all(x.dtype == jnp.float32 for x in out)
    M, Cqd, G = (np.asarray(x, np.float64) for x in out)
    assert _rel(M, ad["M"]) < 3e-5
    assert _rel(Cqd, ad["Cqd"]) < 3e-5
    assert _rel(G, ad["G"]) < 3e-5


def test_no_retrace_for_new_inputs_of_the_same_shape(model, states, caplog):
    traces = []

    def counted(m, q):
        traces.append(1)  # runs once per trace, not per call
        return dynamics.mass_matrix(m, q)

    mass_matrix = jax.jit(counted)
    other = gen3("v12", payload=Payload(0.5))  # new array values, same metadata and shapes
    for m, q in ((model, states.q[0]), (model, states.q[1]), (other, states.q[2]), (other, states.q[3])):
        mass_matrix(m, q)
    assert mass_matrix._cache_size() == 1 and len(traces) == 1
    mass_matrix(model, jnp.asarray(states.q[0]))  # a jax array instead of numpy: a new fast-path
    assert len(traces) == 1  # entry, but no new trace (nor compile)

    # forward_dynamics: the shared jitted FD, warmed up, then new values and a new model must
    # neither trace nor compile (jax logs both under log_compiles).
    FD(model, states.q[0], states.qd[0], states.tau[0])
    with caplog.at_level(logging.WARNING), jax.log_compiles():
        caplog.clear()
        for i in range(N):
            FD(model, states.q[i], states.qd[i], states.tau[i])
            FD(other, states.q[i], states.qd[i], 2.0 * states.tau[i])
    logged = [r.getMessage() for r in caplog.records]
    assert not [m for m in logged if "Compiling" in m or "tracing" in m], logged
