"""MJX closed-loop rollouts: the same trajectories as the CPU SimArm, config and batch errors, no retrace.

The scenario set here (``gen3jax.sim.scenarios.QUICK``, 3 scenarios, 0.6 s, noise-free) is shared
with test_recover.py, test_tune.py and notebook 04, so that compiled rollouts serve them all.
"""

import jax
import numpy as np
import pytest

from gen3jax.control.admittance import ControllerConfig, make_step
from gen3jax.control.gains import default_gains
from gen3jax.model import gen3
from gen3jax.sim import mjx_rollout, scenarios
from gen3jax.tuning.evaluate import cpu_rollout

SMALL = scenarios.QUICK
CFG = mjx_rollout.RolloutConfig(n_steps=600, max_delay=3)


@pytest.fixture(scope="module")
def setup():
    model = gen3()
    return model, mjx_rollout.make_plant(model), default_gains(model)


def test_mjx_matches_cpu_simarm(setup):
    """Same scenarios (hand, push, delays 0-3 ms), MJX vs the CPU SimArm (MuJoCo C, joint limits as
    constraints, implicitfast, push as xfrc_applied): equal to 1e-9 over 0.6 s.

    With no joint damping Euler and implicitfast are the same update and the arm stays clear of its
    limits, so both integrate the same equations; the differences are float64 rounding in two
    implementations of the dynamics (J^T F here vs xfrc_applied there), amplified by the closed
    loop over 600 steps: measured 3e-15 rad, 1e-12 N. 1e-9 leaves room for other BLAS builds.
    """
    model, plant, gains = setup
    scn = scenarios.sample(SMALL, 3, 7, model)
    assert np.asarray(scn.delay).max() > 0 and np.asarray(scn.push.force_n).min() > 0
    _, rec = mjx_rollout.simulate(plant, CFG, gains, scn)
    step = make_step(model, CFG.controller)
    moved = False
    for i in range(scn.n):
        ref = cpu_rollout(model, CFG, gains, scn, i, step=step)
        for field in ("q", "qd", "W_p_T", "W_F", "cmd"):
            np.testing.assert_allclose(np.asarray(getattr(rec, field)[i]), getattr(ref, field), rtol=0, atol=1e-9,
                                       err_msg=f"scenario {i}: {field}")
        moved |= np.abs(ref.W_p_T - ref.W_p_T[0]).max() > 0.01  # the comparison is not of an arm at rest
    assert moved


def test_no_retrace_on_new_values(setup):
    """New scenario values and gains of the same shapes reuse the compiled rollout."""
    model, plant, gains = setup
    scn = scenarios.sample(SMALL, 3, 8, model)
    mjx_rollout.simulate(plant, CFG, gains, scn)
    before = mjx_rollout._rollout_batch_jit._cache_size()
    mjx_rollout.simulate(plant, CFG, gains._replace(damping=gains.damping * 2), scenarios.sample(SMALL, 3, 9, model))
    assert mjx_rollout._rollout_batch_jit._cache_size() == before


def test_rollout_config_errors():
    with pytest.raises(ValueError, match="n_steps"):
        mjx_rollout.RolloutConfig(n_steps=0)
    with pytest.raises(ValueError, match="chunk"):
        mjx_rollout.RolloutConfig(n_steps=100, chunk=30)
    with pytest.raises(ValueError, match="chunk"):
        mjx_rollout.RolloutConfig(n_steps=100, divisor=4, chunk=50)
    with pytest.raises(ValueError, match="controller dt"):
        mjx_rollout.RolloutConfig(n_steps=100, divisor=2, controller=ControllerConfig(dt=1e-3))
    with pytest.raises(ValueError, match="max_delay"):
        mjx_rollout.RolloutConfig(n_steps=100, max_delay=-1)
    assert mjx_rollout.RolloutConfig(n_steps=100, divisor=25).controller.dt == pytest.approx(0.025)


def test_batch_checks(setup):
    model, plant, gains = setup
    scn = scenarios.sample(SMALL, 2, 0, model)
    with pytest.raises(ValueError, match="max_delay"):
        mjx_rollout.check_batch(mjx_rollout.RolloutConfig(n_steps=600, max_delay=0), scn._replace(delay=scn.delay + 1))
    with pytest.raises(ValueError, match="divisor"):
        mjx_rollout.check_batch(mjx_rollout.RolloutConfig(n_steps=600, divisor=2, max_delay=3), scn)
    with pytest.raises(ValueError, match="empty"):
        mjx_rollout.check_batch(CFG, scenarios.take(scn, slice(0, 0)))


def test_push_torque_is_jacobian_transpose(setup):
    """J^T F at the pushed link's CoM equals the numerical Jacobian (central differences) times F."""
    model, _, _ = setup
    scn = scenarios.sample(SMALL, 1, 3, model)
    push = jax.tree.map(lambda x: x[0], scn.push)
    q = np.asarray(scn.q0[0])
    t = float(push.onset_s) + 1e-3
    torque = jax.jit(mjx_rollout.push_torque)
    tau = np.asarray(torque(model, push, t, q))
    from gen3jax.kinematics import com_positions

    h = 1e-6
    coms = jax.jit(jax.vmap(com_positions, in_axes=(None, 0)))(model, q + h * np.concatenate([np.eye(7), -np.eye(7)]))
    J = (np.asarray(coms[:7]) - np.asarray(coms[7:]))[:, int(push.link)].T / (2 * h)  # (3, 7)
    F = float(push.force_n) * np.asarray(push.W_u)
    np.testing.assert_allclose(tau, J.T @ F, atol=1e-7)  # central differences: O(h^2) ~ 1e-12, rounding ~1e-10/h
    assert not np.any(np.asarray(torque(model, push, float(push.onset_s) - 1e-3, q)))
