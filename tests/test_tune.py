"""Gradient tuning: gradients through the closed loop against finite differences, a few Adam steps lower
the loss, checkpoints resume, the random search stays within its budget, bad inputs give clear errors.

One problem (2 scenarios of :data:`gen3jax.sim.scenarios.QUICK`, 0.6 s, chunks of 300 periods,
remat) is compiled once and serves every test: the full gradient (``truncate=False``) for the
finite-difference check, the truncated one for tuning. Notebook 04's small mode uses the same
problem (its kernel loads the compiled program from the suite's persistent cache).
"""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gen3jax.control.gains import default_gains, save_gains
from gen3jax.model import gen3
from gen3jax.sim import mjx_rollout, scenarios
from gen3jax.tuning import loss as tuning_loss
from gen3jax.tuning import optimize, params

DIST = scenarios.QUICK
SPEC = params.TuneSpec(fields=(("inertia", "group"), ("damping", "joint"), ("stiffness", "all"), ("deadband", "group"),
                           ("cutoff_hz", "all")))
PROBLEM = optimize.Problem(cfg=mjx_rollout.RolloutConfig(n_steps=600, max_delay=3, chunk=300, remat=True), spec=SPEC)


@pytest.fixture(scope="module")
def setup():
    model = gen3()
    return model, mjx_rollout.make_plant(model), default_gains(model), scenarios.sample(DIST, 2, 11, model)


def test_gradient_matches_central_differences(setup):
    """d loss / d theta along a random direction, reverse mode through 600 periods of mjx.step, the servo,
    sensors (with noise), delay buffer, hand, push and controller, against central differences.

    float64; h = 1e-4 in log-gain space. The loss is C1 (smooth deadband, soft clips, sigmoids) but
    the servo's torque clip and the hand's grip switch make it only piecewise smooth; measured
    agreement 4e-7 relative (h = 1e-3 and 1e-5 agree with h = 1e-4 to 1e-6). rtol 1e-4 is far below
    any real error (a missing path through the state gives tens of percent) and far above rounding.
    """
    model, plant, base, scn = setup
    theta = SPEC.init(jnp.float64)
    (loss, aux), grad = optimize.value_and_grad(PROBLEM, plant, base, theta, scn, truncate=False)
    flat = np.concatenate([np.asarray(g) for g in jax.tree.leaves(grad)])
    assert np.all(np.isfinite(flat)) and np.abs(flat).max() > 0
    rng = np.random.default_rng(0)
    v = {k: jnp.asarray(rng.normal(size=x.shape)) for k, x in theta.items()}
    h = 1e-4

    def at(s):  # the value half of the same compiled function (no second compilation)
        th = {k: theta[k] + s * h * v[k] for k in theta}
        return float(optimize.value_and_grad(PROBLEM, plant, base, th, scn, truncate=False)[0][0])

    fd = (at(1.0) - at(-1.0)) / (2 * h)
    ad = float(sum(jnp.vdot(grad[k], v[k]) for k in theta))
    assert ad == pytest.approx(fd, rel=1e-4)
    # truncation changes the gradient, not the value
    (loss_t, _), grad_t = optimize.value_and_grad(PROBLEM, plant, base, theta, scn, truncate=True)
    assert float(loss_t) == float(loss)
    flat_t = np.concatenate([np.asarray(g) for g in jax.tree.leaves(grad_t)])
    assert np.all(np.isfinite(flat_t)) and not np.allclose(flat_t, flat)


def test_adam_lowers_the_loss_and_resumes(setup, tmp_path):
    model, plant, base, scn = setup
    ck = tmp_path / "checkpoint.json"
    hist = optimize.adam(PROBLEM, plant, base, scn, iterations=4, lr=0.1, checkpoint=ck, checkpoint_every=2,
                    progress=False)
    assert len(hist.loss) == 4 and hist.env_steps == 4 * 2 * 600
    assert hist.best_loss < hist.loss[0]
    doc = json.loads(ck.read_text())
    assert doc["iteration"] == 4 and doc["losses"] == hist.loss
    # resuming a finished run replays nothing and returns the same best theta
    again = optimize.adam(PROBLEM, plant, base, scn, iterations=4, lr=0.1, checkpoint=ck, resume=True, progress=False)
    assert again.loss == hist.loss
    for k in hist.theta:
        np.testing.assert_array_equal(np.asarray(again.theta[k]), np.asarray(hist.theta[k]))
    tuned = params.checked_gains(SPEC, base, hist.theta)
    save_gains(tmp_path / "g.json", tuned)  # a valid gains file


def test_random_search_budget(setup, monkeypatch):
    model, plant, base, scn = setup
    hist = optimize.random_search(PROBLEM, plant, base, scn, env_steps=3 * 2 * 600 + 10, sigma=0.3, seed=1, progress=False)
    assert hist.env_steps == 3 * 2 * 600 and len(hist.loss) == 3
    assert hist.best_loss == min(hist.loss)
    with pytest.raises(ValueError, match="budget"):
        optimize.random_search(PROBLEM, plant, base, scn, env_steps=10, progress=False)
    # theta's dict order (spec order on one device, key order after device_put on several) does not
    # change the draws
    monkeypatch.setattr(optimize, "_placed", lambda tree, like: dict(reversed(list(tree.items()))))
    again = optimize.random_search(PROBLEM, plant, base, scn, env_steps=3 * 2 * 600 + 10, sigma=0.3, seed=1, progress=False)
    assert again.loss == hist.loss


def test_log_space_gains(setup):
    model, _, base, _ = setup
    spec = params.TuneSpec(fields=(("damping", "group"), ("stiffness", "all")), theta_max=1.0)
    theta = {"damping": jnp.array([np.log(2.0), 0.0]), "stiffness": jnp.array([0.0])}
    g = spec.gains(base, theta)
    np.testing.assert_allclose(np.asarray(g.damping)[:4], 2 * np.asarray(base.damping)[:4])
    np.testing.assert_allclose(np.asarray(g.damping)[4:], np.asarray(base.damping)[4:])
    np.testing.assert_allclose(np.asarray(g.stiffness), params.FLOORS["stiffness"])  # a zero default starts at its floor
    clipped = spec.clip({"damping": jnp.array([5.0, -5.0]), "stiffness": jnp.array([0.5])})
    np.testing.assert_allclose(np.asarray(clipped["damping"]), [1.0, -1.0])


def test_bad_configurations(setup):
    model, plant, base, scn = setup
    with pytest.raises(ValueError, match="field"):
        params.TuneSpec(fields=(("mass", "joint"),))
    with pytest.raises(ValueError, match="twice"):
        params.TuneSpec(fields=(("damping", "joint"), ("damping", "all")))
    with pytest.raises(ValueError, match="no effect"):
        dataclasses.replace(PROBLEM, spec=params.TuneSpec(fields=(("inertia_scale", "all"),)))
    with pytest.raises(ValueError, match="must be > 0"):
        params.checked_gains(SPEC, base._replace(damping=-base.damping), SPEC.init())
    with pytest.raises(ValueError, match="finite"):
        params.theta_from_json(SPEC, {**params.theta_to_json(SPEC.init()), "cutoff_hz": [float("nan")]})
    with pytest.raises(ValueError, match="Weights"):
        tuning_loss.Weights(tracking=-1.0)
    with pytest.raises(ValueError, match="record"):
        optimize.Problem(cfg=mjx_rollout.RolloutConfig(n_steps=500, record=False))
    with pytest.raises(ValueError, match="lr"):
        optimize.adam(PROBLEM, plant, base, scn, iterations=1, lr=0.0, progress=False)
    with pytest.raises(ValueError, match="empty"):
        optimize.value_and_grad(PROBLEM, plant, base, SPEC.init(), scenarios.take(scn, slice(0, 0)))


def test_tune_config_from_file(tmp_path):
    from gen3jax.tuning import run as tune

    path = tmp_path / "c.json"
    doc = {"n_train": 4, "scenarios": {"horizon_s": 2.0}, "spec": {"fields": [["damping", "all"]]}}
    path.write_text(json.dumps(doc))
    c = tune.TuneConfig.from_file(path)
    assert c.n_train == 4 and c.scenarios.horizon_s == 2.0 and c.spec.fields == (("damping", "all"),)
    assert tune.TuneConfig.from_dict(c.to_dict()) == c
    path.write_text(json.dumps({"n_trian": 4}))
    with pytest.raises(ValueError, match="unknown"):
        tune.TuneConfig.from_file(path)
    with pytest.raises(ValueError, match="one rate divisor"):
        tune.TuneConfig(scenarios=scenarios.ScenarioDist(divisors=(1, 2)))


def test_validate_only_a_stopped_run(setup, tmp_path):
    """A run stopped during its validation leaves gains files and a checkpoint; validate_run finishes it.

    One 0.6 s held-out scenario of QUICK on the CPU SimArm, three controllers (no random search).
    """
    from gen3jax.tuning import run as tune

    model, plant, base, scn = setup
    config = tune.TuneConfig(scenarios=DIST, n_train=2, n_val=1, iterations=1)
    with pytest.raises(FileNotFoundError, match="gains_tuned.json"):
        tune.validate_run(config, tmp_path, log=lambda *a: None)
    save_gains(tmp_path / "gains_tuned.json", base._replace(damping=1.5 * base.damping))
    optimize.save_checkpoint(tmp_path / "checkpoint.json", SPEC.init(), {}, 1, SPEC.init(), 2.0, [2.0], 1200)
    results = tune.validate_run(config, tmp_path, log=lambda *a: None)
    assert sorted(results["validation"]) == ["defaults", "paper", "tuned"]
    assert results["adam"]["losses"] == [2.0]
    change = results["comparison"]["tuned"]["change"]["trajectory_loss"]
    assert np.isfinite(change) and change != 0.0  # 1.5x the damping changes the validation loss
    assert json.loads((tmp_path / "results.json").read_text())["validation"] == json.loads(
        json.dumps(results["validation"], default=float))
    assert "validation on the CPU SimArm" in tune.report(results)
