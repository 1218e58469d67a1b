"""Gradient tuning: gradients through the closed loop against finite differences, a few Adam steps lower
the loss, checkpoints resume (and refuse another config's), the random search stays within its budget,
bad inputs and bad tuning configs give clear errors.

One problem (2 scenarios of :data:`gen3jax.sim.scenarios.QUICK`, 0.6 s, chunks of 300 periods,
remat) is compiled once and serves every test: the full gradient (``truncate=False``) for the
finite-difference check, the truncated one for tuning. Notebook 04's small mode uses the same
problem (its kernel loads the compiled program from the suite's persistent cache).
"""

import dataclasses
import json
import pathlib
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gen3jax.control.cartesian import default_cartesian_gains
from gen3jax.control.gains import save_gains
from gen3jax.control.joint import default_gains
from gen3jax.control.step import ControllerConfig
from gen3jax.model import gen3
from gen3jax.sim import mjx_rollout, scenarios
from gen3jax.tuning import baselines, checkpoint, gradient, optimize, params
from gen3jax.tuning import config as tune_config
from gen3jax.tuning import loss as tuning_loss

DIST = scenarios.QUICK
SPEC = params.TuneSpec(fields=(("inertia", "group"), ("damping", "joint"), ("stiffness", "all"), ("deadband", "group"),
                           ("cutoff_hz", "all")))
PROBLEM = optimize.Problem(cfg=mjx_rollout.RolloutConfig(n_steps=600, max_delay=3, chunk=300, remat=True), spec=SPEC)


@pytest.fixture(scope="module")
def setup():
    model = gen3()
    return model, mjx_rollout.make_plant(model), default_gains(model), scenarios.sample(DIST, 2, 11, model)


@pytest.mark.slow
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


@pytest.mark.slow
def test_adam_lowers_the_loss_and_resumes(setup, tmp_path):
    model, plant, base, scn = setup
    ck = tmp_path / "checkpoint.json"
    hist = gradient.adam(PROBLEM, plant, base, scn, iterations=4, lr=0.1, checkpoint=ck, checkpoint_every=2,
                    progress=False)
    assert len(hist.loss) == 4 and hist.env_steps == 4 * 2 * 600
    assert hist.best_loss < hist.loss[0]
    doc = json.loads(ck.read_text())
    assert doc["iteration"] == 4 and doc["losses"] == hist.loss
    assert [f.name for f in tmp_path.iterdir()] == ["checkpoint.json"]  # written atomically: no temporary left
    # resuming a finished run replays nothing and returns the same best theta
    again = gradient.adam(PROBLEM, plant, base, scn, iterations=4, lr=0.1, checkpoint=ck, resume=True, progress=False)
    assert again.loss == hist.loss
    # every iterate (theta = 0 first, the final theta last) is kept, and a resume restores them
    assert len(hist.iterates) == 5 and all(np.all(np.asarray(v) == 0) for v in hist.iterates[0].values())
    assert again.iterates == hist.iterates
    for k in hist.theta:
        np.testing.assert_array_equal(np.asarray(again.theta[k]), np.asarray(hist.theta[k]))
    tuned = params.checked_gains(SPEC, base, hist.theta)
    save_gains(tmp_path / "g.json", tuned)  # a valid gains file


@pytest.mark.slow
def test_random_search_budget(setup, monkeypatch):
    model, plant, base, scn = setup
    hist = baselines.random_search(PROBLEM, plant, base, scn, env_steps=3 * 2 * 600 + 10, sigma=0.3, seed=1,
                                  progress=False)
    assert hist.env_steps == 3 * 2 * 600 and len(hist.loss) == 3
    assert hist.best_loss == min(hist.loss)
    with pytest.raises(ValueError, match="budget"):
        baselines.random_search(PROBLEM, plant, base, scn, env_steps=10, progress=False)
    # theta's dict order (spec order on one device, key order after device_put on several) does not
    # change the draws
    monkeypatch.setattr(optimize, "placed", lambda tree, like: dict(reversed(list(tree.items()))))
    again = baselines.random_search(PROBLEM, plant, base, scn, env_steps=3 * 2 * 600 + 10, sigma=0.3, seed=1,
                                   progress=False)
    assert again.loss == hist.loss


def test_log_space_gains(setup):
    model, _, base, _ = setup
    spec = params.TuneSpec(fields=(("damping", "group"), ("stiffness", "all")), theta_max=1.0)
    theta = {"damping": jnp.array([np.log(2.0), 0.0]), "stiffness": jnp.array([0.0])}
    g = spec.gains(base, theta)
    np.testing.assert_allclose(np.asarray(g.damping)[:4], 2 * np.asarray(base.damping)[:4])
    np.testing.assert_allclose(np.asarray(g.damping)[4:], np.asarray(base.damping)[4:])
    # a zero default starts at its floor
    np.testing.assert_allclose(np.asarray(g.stiffness), params.JOINT_LAW.tuning.floors["stiffness"])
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
        gradient.adam(PROBLEM, plant, base, scn, iterations=1, lr=0.0, progress=False)
    with pytest.raises(ValueError, match="empty"):
        optimize.value_and_grad(PROBLEM, plant, base, SPEC.init(), scenarios.take(scn, slice(0, 0)))


def test_tune_config_from_file(tmp_path):
    path = tmp_path / "c.json"
    doc = {"problem": {"n_train": 4, "scenarios": {"horizon_s": 2.0}, "spec": {"fields": [["damping", "all"]]}},
           "optimizer": {"iterations": 3}}
    path.write_text(json.dumps(doc))
    c = tune_config.TuneConfig.from_file(path)
    assert c.problem.n_train == 4 and c.problem.scenarios.horizon_s == 2.0
    assert c.problem.spec.fields == (("damping", "all"),) and c.optimizer.iterations == 3
    assert tune_config.TuneConfig.from_dict(c.to_dict()) == c
    path.write_text(json.dumps({"problem": {"n_trian": 4}}))
    with pytest.raises(ValueError, match="unknown"):
        tune_config.TuneConfig.from_file(path)
    with pytest.raises(ValueError, match="one rate divisor"):
        tune_config.ProblemConfig(scenarios=scenarios.ScenarioDist(divisors=(1, 2)))
    with pytest.raises(ValueError, match=r"optimizer.batch must be at most problem.n_train \(4\)"):
        c.replace(optimizer={"batch": 5})


def test_a_flat_config_converts_in_one_place():
    """The older flat form (what the committed runs' results.json hold): nest_flat places every field in its
    record, to_flat is its inverse, and a committed run's checkpoint accepts the converted config (the same
    hash of the flat fields that shape the gradient run): ``--resume`` of it still works."""
    flat = {"comment": "c", "n_train": 4, "lr": 0.2, "optimizer": "lbfgs", "validation": "mjx", "validate": False,
            "curve_points": 3, "cmaes": True, "mode": "cartesian"}
    nested = tune_config.nest_flat(flat)
    assert nested == {"comment": "c", "problem": {"n_train": 4, "mode": "cartesian"},
                      "optimizer": {"lr": 0.2, "method": "lbfgs"}, "validation": {"backend": "mjx", "enabled": False},
                      "curves": {"points": 3}, "baselines": {"cmaes": True}}
    assert tune_config.is_flat(flat) and not tune_config.is_flat(nested) and not tune_config.is_flat({})
    c = tune_config.TuneConfig.from_dict(flat)
    assert c == tune_config.TuneConfig.from_dict(nested) and c.problem.spec.kind == "cartesian"
    assert c.to_flat()["optimizer"] == "lbfgs" and tune_config.TuneConfig.from_dict(c.to_flat()) == c
    assert set(c.to_flat()) == set(tune_config.FLAT_FIELDS)
    run_dir = pathlib.Path(__file__).resolve().parents[1] / "results" / "tuning" / "cartesian_cpu"
    results = json.loads((run_dir / "results.json").read_text())
    assert "n_train" in results["config"]  # committed in the flat form
    recorded = json.loads((run_dir / "checkpoint.json").read_text())["config"]
    mine = tune_config.TuneConfig.from_dict(results["config"]).checkpoint_config(recorded["pool_size"],
                                                                                 recorded["batch_size"])
    checkpoint.check_checkpoint_config(run_dir / "checkpoint.json", mine)  # raises if the hash differs


BAD_CONFIGS = [  # (config object, a phrase of the message: the record and field, and what it allows)
    ({"problme": {}}, r"unknown field\(s\) \['problme'\]; allowed: \['problem', 'optimizer'"),
    ({"problem": {"n_trian": 4}}, r"problem: unknown field\(s\) \['n_trian'\]; allowed: \[.*'n_train'"),
    ({"problem": [4]}, "problem must be a JSON object with keys among"),
    ({"optimizer": {"lr": float("nan")}}, "optimizer.lr must be a finite number > 0"),
    ({"optimizer": {"lr": -0.1}}, "optimizer.lr must be a finite number > 0"),
    ({"optimizer": {"lr": True}}, "optimizer.lr must be a finite number > 0, got True"),
    ({"optimizer": {"clip": 0}}, "optimizer.clip must be"),
    ({"baselines": {"rs_sigma": "0.3"}}, "baselines.rs_sigma must be"),
    ({"optimizer": {"batch": 0}}, "optimizer.batch must be an integer >= 1"),
    ({"optimizer": {"batch": 9}}, r"optimizer.batch must be at most problem.n_train \(8\)"),
    ({"optimizer": {"iterations": 0}}, "optimizer.iterations must be an integer >= 1"),
    ({"optimizer": {"iterations": -1}}, "optimizer.iterations must be an integer >= 1"),
    ({"optimizer": {"iterations": 2.5}}, "optimizer.iterations must be an integer"),
    ({"problem": {"n_train": 0}}, "problem.n_train must be an integer >= 1"),
    ({"problem": {"n_train": True}}, "problem.n_train must be an integer >= 1, got True"),
    ({"validation": {"n_val": 0}}, "validation.n_val must be an integer >= 1"),
    ({"problem": {"seed": -1}}, "problem.seed must be an integer >= 0"),
    ({"curves": {"checkpoint_every": 0}}, "curves.checkpoint_every must be"),
    ({"curves": {"n_val": 0}}, "curves.n_val must be an integer >= 1"),
    ({"problem": {"chunk": 7}}, r"chunk \(7\) must be a multiple of divisor \(1\) that divides n_steps \(1500\)"),
    ({"problem": {"inertia": "full"}}, r"problem.inertia must be one of \('diagonal', 'scaled_m'\)"),
    ({"validation": {"enabled": 1}}, "validation.enabled must be true or false"),
    ({"validation": {"backend": "gpu"}}, r"validation.backend must be one of \('cpu', 'mjx'\)"),
    ({"baselines": {"random_search": "yes"}}, "baselines.random_search must be true or false"),
    ({"baselines": {"cmaes_popsize": 3}}, "baselines.cmaes_popsize must be an integer >= 4"),
    ({"problem": {"scenarios": [1.5]}}, "problem.scenarios must be a JSON object"),
    ({"problem": {"scenarios": {"horizon_s": True}}}, "problem.scenarios: horizon_s must be a number, got True"),
    ({"problem": {"scenarios": {"horizon_s": -1.0}}}, "problem.scenarios: horizon_s must be positive"),
    ({"problem": {"scenarios": {"push_force": "big"}}}, "problem.scenarios: push_force must be a list of numbers"),
    ({"problem": {"scenarios": {"push_force": [10.0, 5.0]}}}, r"scenarios: push_force must be a \(low, high\) pair"),
    ({"problem": {"scenarios": {"push_force": [1.0, 2.0, 3.0]}}}, r"push_force must be a \(low, high\) pair"),
    ({"problem": {"scenarios": {"delay": [0, 1.5]}}}, "problem.scenarios: delay must be whole numbers"),
    ({"problem": {"scenarios": {"q0": 3}}}, "problem.scenarios: q0 must be a string"),
    ({"problem": {"scenarios": {"push_strength": [1, 2]}}}, r"scenarios: unknown field\(s\) \['push_strength'\]"),
    ({"problem": {"scenarios": {"divisors": [1, 2]}}}, r"one rate divisor, got problem.scenarios.divisors \[1, 2\]"),
    ({"problem": {"spec": {"fields": [["mass", "joint"]]}}}, r"problem.spec: each entry must be \(field in \("),
    ({"problem": {"spec": {"fields": [["inertia_scale", "all"]]}}}, "no effect"),
    ({"problem": {"spec": {"fields": "damping"}}}, "problem.spec.fields must be a list of"),
    ({"problem": {"spec": {"theta_max": True}}}, "problem.spec.theta_max must be a number"),
    ({"problem": {"spec": {"field": []}}}, "problem.spec must be a JSON object with 'fields'"),
    ({"problem": {"weights": {"tracking": True}}}, "problem.weights.tracking must be a number, got True"),
    ({"problem": {"weights": {"tracking": -1.0}}}, "problem.weights: tracking must be a finite number >= 0"),
    ({"problem": {"weights": {"trackin": 1.0}}}, r"weights: unknown field\(s\) \['trackin'\]; allowed: \['tracking'"),
    ({"problem": {"scales": {"tracking_m": 0.0}}}, "problem.scales.tracking_m must be a finite number > 0"),
    ({"problem": {"scales": {"effort_n": True}}}, "problem.scales.effort_n must be a number"),
    ({"optimizer": {"select_points": -1}}, "optimizer.select_points must be an integer >= 0"),
    ({"problem": {"weights": {"peak": -1.0}}}, "problem.weights: peak must be a finite number >= 0"),
    ({"problem": {"mode": "cartesian", "spec": {"kind": "cartesian", "caps": {"dampin": [1.0, None]}}}},
     r"problem.spec: caps: 'dampin' is not a tuned field"),
    ({"problem": {"mode": "cartesian", "spec": {"kind": "cartesian", "caps": {"damping": 30}}}},
     "problem.spec.caps must be a JSON object"),
    ({"optimizer": {"method": "sgd"}}, r"optimizer.method must be one of \('adam', 'lbfgs'\), got 'sgd'"),
    ({"problem": {"n_train": 4}, "optimizer": {"method": "lbfgs", "batch": 2}},
     "optimizer.method 'lbfgs' evaluates the whole pool"),
    ([{"optimizer": {"lr": 0.05}}], "a config is a JSON object"),
    # the flat form: converted (nest_flat), then checked the same way; a record beside flat fields is refused
    ({"lr": -0.1}, "optimizer.lr must be a finite number > 0"),
    ({"optimizer": "sgd"}, r"optimizer.method must be one of \('adam', 'lbfgs'\)"),
    ({"n_train": 4, "problem": {"seed": 1}}, r"unknown field\(s\) \['problem'\] in a flat config"),
    ({"n_trian": 4, "lr": 0.1}, r"unknown field\(s\) \['n_trian'\] in a flat config; .*'n_train'"),
]


@pytest.mark.parametrize("doc, message", BAD_CONFIGS, ids=[str(d) for d, _ in BAD_CONFIGS])
def test_tune_config_refuses_a_bad_field(doc, message):
    """Checked when loaded (no rollout, nothing written): ValueError naming the field and what it allows."""
    with pytest.raises(ValueError, match=r"^TuneConfig: .*" + message):
        tune_config.TuneConfig.from_dict(doc)


def test_committed_configs_load_and_bad_json_is_refused(tmp_path):
    TuneConfig = tune_config.TuneConfig
    configs = pathlib.Path(__file__).resolve().parents[1] / "configs"
    default = TuneConfig.from_file(configs / "tune_default.json")
    assert TuneConfig.from_file(tune_config.DEFAULT_CONFIG) == default  # the checkout's, or the installed copy
    p = default.problem
    assert p.mode == "cartesian" and p.spec.kind == "cartesian" and p.scenarios.release
    assert default.baselines.cmaes and default.validation.backend == "mjx"
    assert TuneConfig.from_dict(default.to_dict()) == default  # round trip
    gpu = TuneConfig.from_file(configs / "tune_gpu.json")
    assert gpu.problem.n_train > p.n_train and gpu.validation.n_val >= 1024 and gpu.problem.scenarios.release
    feel = TuneConfig.from_file(configs / "tune_cpu_feel.json")  # a cap and L-BFGS, round trip too
    assert feel.problem.spec.caps == (("damping", (30.0, None)),) and feel.optimizer.method == "lbfgs"
    assert TuneConfig.from_dict(feel.to_dict()) == feel
    noguard = TuneConfig.from_file(configs / "tune_gpu_noguard.json")  # the guard's threshold left alone
    assert "guard_threshold" not in dict(noguard.problem.spec.fields) and noguard.problem.spec.size() == 10
    for path in sorted(configs.glob("*.json")):  # every committed config loads, nested
        assert not tune_config.is_flat(json.loads(path.read_text())), path
        TuneConfig.from_file(path)
    path = tmp_path / "c.json"
    path.write_text('{"optimizer": {"lr": 0.05},')
    with pytest.raises(ValueError, match="c.json: not JSON, truncated or malformed"):
        TuneConfig.from_file(path)


def test_resume_refuses_a_checkpoint_of_another_config(setup, tmp_path):
    """A checkpoint records the config that shapes the Adam run (a hash and the fields); resuming with
    another one is refused before any iteration (gradient.adam) and before run() computes or writes."""
    from gen3jax.tuning import run as tune

    model, plant, base, scn = setup
    config = tune_config.TuneConfig(problem=tune_config.ProblemConfig(scenarios=DIST, n_train=2, spec=SPEC),
                                    optimizer=tune_config.OptimizerConfig(iterations=2),
                                    validation=tune_config.ValidationConfig(n_val=1))
    other = config.replace(optimizer={"lr": 0.1}, problem={"seed": 3})
    ck = tmp_path / "checkpoint.json"
    ours = config.checkpoint_config(2, 2)
    checkpoint.save_checkpoint(ck, SPEC.init(), {}, 1, SPEC.init(), 2.0, [2.0], 1200, config=ours)
    checkpoint.check_checkpoint_config(ck, ours)  # the same config: accepted
    # what does not shape the Adam run may change on a resume (more iterations, another validation)
    checkpoint.check_checkpoint_config(ck, config.replace(optimizer={"iterations": 60},
                                                          validation={"n_val": 4}).checkpoint_config(2, 2))
    with pytest.raises(ValueError, match=r"another tuning config \(different lr, seed\)"):
        checkpoint.check_checkpoint_config(ck, other.checkpoint_config(2, 2))
    with pytest.raises(ValueError, match=r"different batch_size, pool_size"):
        checkpoint.check_checkpoint_config(ck, config.checkpoint_config(4, 4))  # another device count
    with pytest.raises(ValueError, match="another tuning config"):
        gradient.adam(PROBLEM, plant, base, scn, iterations=2, checkpoint=ck, resume=True, progress=False,
                      checkpoint_config=other.checkpoint_config(2, 2))
    before = {f.name: f.read_bytes() for f in tmp_path.iterdir()}
    with pytest.raises(ValueError, match="another tuning config"):
        tune.run(other, tmp_path, resume=True, progress=False, log=lambda *a: None)
    assert {f.name: f.read_bytes() for f in tmp_path.iterdir()} == before  # nothing written
    checkpoint.save_checkpoint(ck, SPEC.init(), {}, 1, SPEC.init(), 2.0, [2.0], 1200)  # an older gen3jax's
    with pytest.raises(ValueError, match="records no tuning config"):
        tune.run(config, tmp_path, resume=True, progress=False, log=lambda *a: None)


@pytest.mark.slow
def test_validate_only_a_stopped_run(setup, tmp_path):
    """A run stopped during its validation leaves gains files and a checkpoint; validate_run finishes it.

    One 0.6 s held-out scenario of QUICK on the CPU SimArm, three controllers (no random search).
    """
    from gen3jax.tuning import results as tune_results
    from gen3jax.tuning import validate

    model, plant, base, scn = setup
    config = tune_config.TuneConfig(problem=tune_config.ProblemConfig(scenarios=DIST, n_train=2),
                                    optimizer=tune_config.OptimizerConfig(iterations=1),
                                    validation=tune_config.ValidationConfig(n_val=1))
    with pytest.raises(FileNotFoundError, match="gains_tuned.json"):
        validate.validate_run(config, tmp_path, log=lambda *a: None)
    save_gains(tmp_path / "gains_tuned.json", base._replace(damping=1.5 * base.damping))
    checkpoint.save_checkpoint(tmp_path / "checkpoint.json", SPEC.init(), {}, 1, SPEC.init(), 2.0, [2.0], 1200)
    results = validate.validate_run(config, tmp_path, log=lambda *a: None)
    assert sorted(results["validation"]) == ["defaults", "paper", "tuned"]
    assert results["adam"]["losses"] == [2.0]
    change = results["comparison"]["tuned"]["change"]["trajectory_loss"]
    assert np.isfinite(change) and change != 0.0  # 1.5x the damping changes the validation loss
    tuned = results["validation"]["tuned"]  # one scenario: its loss is the mean, the median and the largest
    assert tuned["trajectory_loss_median"] == tuned["trajectory_loss"] == tuned["trajectory_loss_max"]
    split = [tuned[f"loss_{k}"] for k in tuning_loss.TRAJECTORY_TERMS]  # the mean split by term
    assert sum(split) == pytest.approx(tuned["trajectory_loss"], rel=1e-12) and max(split) > 0
    assert json.loads((tmp_path / "results.json").read_text())["validation"] == json.loads(
        json.dumps(results["validation"], default=float))
    assert "validation on the CPU SimArm" in tune_results.report(results)


# --- mode "cartesian" (the Cartesian admittance) on the whole use: grip, pull, hold, let go, untouched -------

CART_DIST = scenarios.ScenarioDist(
    horizon_s=0.55, q0_spread=0.1, hand_stiffness=(200.0, 5000.0), hand_amplitude=(0.03, 0.05), hand_start_s=0.06,
    hand_move_s=0.1, hand_move_max_s=0.12, hand_hold_s=(0.02, 0.04), release=True, push_force=(10.0, 20.0),
    push_duration=(0.02, 0.05), push_onset=(0.1, 0.15), delay=(0, 3), noise_std=(0.0, 0.0), offset_std=(0.0, 0.0),
    tool_mass=(0.1, 0.3), sensor_offset=(0.1, 0.3), servo_lag=(0.015, 0.035))
"""0.55 s of the whole use (zeroing shortened to 50 ms so that the hand moves within it), noise-free."""
CART_SPEC = params.cartesian_spec()
CART_PROBLEM = optimize.Problem(
    cfg=mjx_rollout.RolloutConfig(n_steps=550, max_delay=3, chunk=275, remat=True,
                                  controller=ControllerConfig(mode="cartesian", zero_s=0.05,
                                                              zeroing=mjx_rollout.ROLLOUT_ZEROING)),
    spec=CART_SPEC)


@pytest.fixture(scope="module")
def cart_setup():
    model = gen3()
    return (model, mjx_rollout.make_plant(model), default_cartesian_gains(model),
            scenarios.sample(CART_DIST, 2, 5, model))


@pytest.mark.slow
def test_cartesian_gradient_matches_central_differences(cart_setup):
    """The Cartesian law (eigvalsh of J J^T, Cholesky least squares, dead zones, guard, hold) through 550
    periods of the closed loop with a release, an unknown tool, sensor offsets and the servo lag: the full
    gradient is finite and matches central differences along a random direction.

    float64, h = 1e-4 in log-gain space. The hold's switch carries no gradient and the guard's only a smooth
    surrogate's (straight-through: the value is the hard switch's), so the loss is piecewise smooth (the gradient
    is the branch's, plus the surrogate's share near a switch); no switch falls within +-h here: measured agreement
    5e-9 relative (3e-7 at h = 1e-3, 3e-8 at 1e-5). rtol 1e-4, as for the joint-space law: far above
    rounding, far below a missing path through the state (tens of percent).
    """
    model, plant, base, scn = cart_setup
    theta = CART_SPEC.init(jnp.float64)
    (loss, aux), grad = optimize.value_and_grad(CART_PROBLEM, plant, base, theta, scn, truncate=False)
    flat = optimize.flatten(CART_SPEC, grad)
    assert np.all(np.isfinite(flat)) and np.abs(flat).max() > 0 and np.isfinite(float(aux.min_margin_rad))
    assert float(aux.terms.release) > 0  # the hand let go inside the horizon, and the arm moved after it
    rng = np.random.default_rng(0)
    v = {k: jnp.asarray(rng.normal(size=x.shape)) for k, x in theta.items()}
    h = 1e-4

    def at(s):
        th = {k: theta[k] + s * h * v[k] for k in theta}
        return float(optimize.value_and_grad(CART_PROBLEM, plant, base, th, scn, truncate=False)[0][0])

    fd = (at(1.0) - at(-1.0)) / (2 * h)
    ad = float(sum(jnp.vdot(grad[k], v[k]) for k in theta))
    assert ad == pytest.approx(fd, rel=1e-4)


@pytest.mark.slow
def test_cartesian_optimisers_at_equal_env_steps(cart_setup, tmp_path):
    """Adam (cosine schedule), CMA-ES and the (1+1)-ES on the same budget; every theta stays a valid gains
    file; the trace records the env-steps."""
    model, plant, base, scn = cart_setup
    hist = gradient.adam(CART_PROBLEM, plant, base, scn, iterations=4, lr=0.2, schedule="cosine", progress=False)
    budget = hist.env_steps
    assert budget == 4 * 2 * 550 and [k for k, _ in hist.trace] == [1100, 2200, 3300, 4400]
    cm = baselines.cmaes_search(CART_PROBLEM, plant, base, scn, env_steps=budget, popsize=4, progress=False)
    rs = baselines.random_search(CART_PROBLEM, plant, base, scn, env_steps=budget, progress=False)
    assert cm.env_steps == rs.env_steps == budget and len(cm.loss) == 4 and len(rs.loss) == 4
    assert cm.best_loss == min(cm.loss) and rs.best_loss == min(rs.loss)
    for h in (hist, cm, rs):
        save_gains(tmp_path / "g.json", params.checked_gains(CART_SPEC, base, h.theta))  # valid gains files
    with pytest.raises(ValueError, match="generation"):
        baselines.cmaes_search(CART_PROBLEM, plant, base, scn, env_steps=3300, popsize=4, progress=False)
    # Adam's returned theta picked on a held-out selection pool (same shapes: the compiled forward loss of
    # the baselines), theta = 0 among the candidates: never above the defaults' selection loss
    pool = scenarios.sample(CART_DIST, 2, 6, model)
    sel = gradient.select_iterate(CART_PROBLEM, plant, base, pool, hist.iterates, 3)
    assert sel["iterations"] == [0, 2, 4] and sel["env_steps"] == 3 * 2 * 550
    loss0 = float(optimize.value(CART_PROBLEM, plant, base, CART_SPEC.init(jnp.float64), pool)[0])
    assert sel["losses"][0] == pytest.approx(loss0, rel=1e-12)
    assert sel["losses"][sel["iterations"].index(sel["chosen"])] == min(sel["losses"]) <= loss0
    assert sel["theta"] == hist.iterates[sel["chosen"]]


@pytest.mark.slow
def test_lbfgs_descends_within_its_evaluations_and_resumes(cart_setup, tmp_path):
    """L-BFGS with its line search: every trial is one loss-and-gradient evaluation (an Adam iteration's
    env-steps), every theta stays inside the bounds, the accepted steps lower the loss, and a resume
    continues from the accepted theta (evaluated again) with the history kept."""
    model, plant, base, scn = cart_setup
    ck = tmp_path / "checkpoint.json"
    hist = gradient.lbfgs(CART_PROBLEM, plant, base, scn, evaluations=4, checkpoint=ck, progress=False)
    assert len(hist.loss) == 4 and hist.env_steps == 4 * 2 * 550
    assert [k for k, _ in hist.trace] == [1100, 2200, 3300, 4400]
    assert hist.best_loss == min(hist.loss) < hist.loss[0]
    lo, hi = (optimize.flatten(CART_SPEC, b) for b in CART_SPEC.bounds(base))
    for theta in hist.iterates:
        x = optimize.flatten(CART_SPEC, params.theta_from_json(CART_SPEC, theta, jnp.float64))
        assert np.all(x >= lo - 1e-12) and np.all(x <= hi + 1e-12)
    assert len(hist.iterates) == 5 and all(np.all(np.asarray(v) == 0) for v in hist.iterates[0].values())
    doc = json.loads(ck.read_text())
    assert doc["iteration"] == 4 and doc["losses"] == hist.loss and doc["opt_state"] == []
    again = gradient.lbfgs(CART_PROBLEM, plant, base, scn, evaluations=5, checkpoint=ck, resume=True, progress=False)
    assert again.loss[:4] == hist.loss and len(again.loss) == 5 and again.env_steps == 5 * 2 * 550
    assert again.trace[:4] == hist.trace  # the best thetas before the resume, from the checkpoint's history
    assert any(again.loss[4] == pytest.approx(v, rel=1e-9) for v in hist.loss)  # the accepted theta, again
    # no accepted step (an Armijo constant near 1 asks for the linear prediction's whole decrease, and no
    # fallback to a mere decrease) and the next one below min_step: the run stops before its budget, and a
    # resume of it evaluates nothing more
    ck2 = tmp_path / "stopped.json"
    strict = dict(evaluations=4, armijo=1 - 1e-9, trials=1, min_step=10.0, simple_decrease=False, checkpoint=ck2,
                  progress=False)
    stop = gradient.lbfgs(CART_PROBLEM, plant, base, scn, **strict)
    assert len(stop.loss) == 2 and stop.env_steps == 2 * 2 * 550 and json.loads(ck2.read_text())["finished"]
    assert gradient.lbfgs(CART_PROBLEM, plant, base, scn, resume=True, **strict).loss == stop.loss
    with pytest.raises(ValueError, match="lbfgs: evaluations"):
        gradient.lbfgs(CART_PROBLEM, plant, base, scn, evaluations=0, progress=False)


@pytest.mark.slow
def test_lbfgs_leaves_a_pressed_bound_out_of_its_model(monkeypatch):
    """A cap the loss presses on (the damping's feel bound) takes no part in the quasi-Newton model: on
    quadratics of condition 1e3 whose unconstrained minimum lies beyond the cap, 60 evaluations close the
    gap to the constrained minimum (solved exactly: the capped coordinate fixed, the others a linear
    solve). Measured over seeds 0-2 (a random rotation each): gaps 2.4e-7, 8.3e-6 and 4.6e-5 of the
    start's; with the capped coordinate left in the direction and the curvature pairs, 1.2e-3, 7.9e-4 and
    1.2e-2. The median's bound 1e-4 sits 12x from both medians."""
    spec = dataclasses.replace(CART_SPEC, caps=(("damping", (30.0, None)),))
    base = default_cartesian_gains(gen3())
    bounds = spec.bounds(base)
    lo, hi = (optimize.flatten(spec, b) for b in bounds)
    n = spec.size()
    names = [f for f, _ in spec.fields]
    capped = sum(bounds[0][f].size for f in names[:names.index("damping")])  # damping's translational group
    like = spec.init(jnp.float64)
    problem = optimize.Problem(cfg=CART_PROBLEM.cfg, spec=spec)
    plant = SimpleNamespace(model=SimpleNamespace(dtype=jnp.float64))
    monkeypatch.setattr(optimize, "groups", lambda p, s: ((p,), (SimpleNamespace(n=1),)))
    gaps = []
    for seed in range(3):
        q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(n, n)))
        a = q @ np.diag(np.logspace(0, 3, n)) @ q.T
        centre = np.clip(0.5 * (lo + hi), -1.0, 1.0)
        centre[capped] = hi[capped] + 1.0  # the unconstrained minimum beyond the cap

        def quadratic(problems, plant, base, theta, pools, grad, truncate=True, a=a, centre=centre):
            r = optimize.flatten(spec, theta) - centre
            return float(0.5 * r @ a @ r), None, optimize.unflatten(spec, jnp.asarray(a @ r), like)

        monkeypatch.setattr(optimize, "group_loss", quadratic)
        x = centre.copy()
        x[capped] = hi[capped]
        free = np.arange(n) != capped
        x[free] -= np.linalg.solve(a[np.ix_(free, free)], a[free, capped] * (x[capped] - centre[capped]))
        assert np.all((x >= lo) & (x <= hi)) and (a @ (x - centre))[capped] < 0  # KKT: the cap holds it
        f_star, f_0 = 0.5 * (x - centre) @ a @ (x - centre), 0.5 * centre @ a @ centre
        hist = gradient.lbfgs(problem, plant, base, None, evaluations=60, progress=False)
        best = optimize.flatten(spec, hist.theta)
        assert best[capped] == hi[capped] and np.all((best >= lo) & (best <= hi))
        gaps.append((hist.best_loss - f_star) / (f_0 - f_star))
    assert np.median(gaps) < 1e-4, gaps


def test_selection_points():
    assert gradient.selection_points(21, 11) == list(range(0, 21, 2))
    assert gradient.selection_points(5, 1) == [4] and gradient.selection_points(1, 3) == [0]
    assert gradient.selection_points(3, 8) == [0, 1, 2]


def test_curve_points_are_where_the_best_theta_changed():
    from gen3jax.tuning.curves import curve_points

    trace = [(1, "a"), (2, "a"), (3, "b"), (4, "b"), (5, "c"), (6, "d"), (7, "d")]
    assert curve_points(trace, 8) == [0, 2, 4, 5]  # every change: the curve is exact between them
    assert curve_points(trace, 2) == [0, 5] and curve_points(trace, 1) == [5]  # the last change kept
    assert curve_points(trace, 3) == [0, 4, 5] and curve_points([], 4) == []


def test_cartesian_bounds_keep_every_theta_valid():
    """At every corner of the bounds the gains validate: the dead zones stay true (edge follows radius), the
    guard's mass growth stays passive (rate capped), each field within cartesian.BOUNDS."""
    model = gen3()
    base = default_cartesian_gains(model)
    spec = params.cartesian_spec(fields=(("mass", "each"), ("damping", "group"), ("deadband", "each"),
                                         ("intent", "all"), ("guard_rate", "all")))
    lo, hi = spec.bounds(base)
    assert hi["intent"][0] == pytest.approx(np.log(0.9 / 0.3))  # BOUNDS["intent"].hi = 0.9 over the default 0.3
    rng = np.random.default_rng(1)
    for _ in range(20):
        theta = {k: jnp.asarray(np.where(rng.uniform(size=lo[k].shape) < 0.5, lo[k], hi[k])) for k in lo}
        g = params.checked_gains(spec, base, theta)  # raises if not valid
        assert np.all(np.asarray(g.deadband_width) <= np.asarray(g.deadband))
    far = spec.clip({k: jnp.full(v.shape, 50.0) for k, v in lo.items()}, (lo, hi))
    np.testing.assert_allclose(np.asarray(far["intent"]), hi["intent"])
    with pytest.raises(ValueError, match="grouping"):
        params.cartesian_spec(fields=(("cutoff_hz", "group"),))
    with pytest.raises(ValueError, match="field in"):
        params.cartesian_spec(fields=(("stiffness", "each"),))  # no spring toward an anchor by default
    with pytest.raises(ValueError, match="do not fit"):
        dataclasses.replace(PROBLEM, spec=CART_SPEC)


def test_caps_bound_a_field_in_its_own_units():
    """A cap (a feel target made a bound) tightens the upper bound of its group only, in the gains' units;
    one below the default is refused (theta = 0 must stay inside), one of the wrong length too."""
    base = default_cartesian_gains(gen3())  # translational damping 25 N s/m
    spec = dataclasses.replace(CART_SPEC, caps=(("damping", (30.0, None)),))
    lo, hi = spec.bounds(base)
    _, free = CART_SPEC.bounds(base)
    assert hi["damping"][0] == pytest.approx(np.log(30.0 / 25.0)) and hi["damping"][1] == free["damping"][1]
    far = spec.clip({k: jnp.full(v.shape, 50.0) for k, v in lo.items()}, (lo, hi))
    assert np.asarray(params.checked_gains(spec, base, far).damping)[:3] == pytest.approx(30.0)
    with pytest.raises(ValueError, match=r"caps: damping 20 is below its default 25 \(group 0\)"):
        dataclasses.replace(CART_SPEC, caps=(("damping", (20.0, None)),)).bounds(base)
    with pytest.raises(ValueError, match=r"caps: 'damping' takes 2 value\(s\) > 0 or null"):
        dataclasses.replace(CART_SPEC, caps=(("damping", (30.0,)),))


def test_cartesian_margin_falls_with_grip_stiffness():
    """The linearised margin of the Cartesian loop: lower for a stiffer grip and a longer delay, differentiable."""
    from gen3jax.tuning import margin

    model = gen3()
    g = default_cartesian_gains(model)
    config = ControllerConfig(mode="cartesian")
    pm = [float(margin.cartesian_phase_margins(config, g, k, 10.0, 0, 1, 0.025)[0]) for k in (200.0, 1000.0, 5000.0)]
    assert pm[0] > pm[1] > pm[2]
    assert float(margin.cartesian_phase_margins(config, g, 1000.0, 10.0, 5, 1, 0.025)[0]) < pm[1]
    d = jax.grad(lambda m: margin.cartesian_phase_margins(config, g._replace(mass=g.mass * m), 3000.0, 10.0, 2, 1,
                                                          0.025)[0])(1.0)
    assert np.isfinite(float(d)) and float(d) < 0  # a heavier virtual mass lowers the margin


def test_whole_use_scenarios():
    """Release after the hold, an unknown tool's weight, sensor offsets, servo lags, starts near a limit."""
    model = gen3()
    dist = dataclasses.replace(CART_DIST, p_near_limit=1.0, q0_poses=("retract",), p_free=0.5)
    scn = scenarios.sample(dist, 32, 3, model)
    grip = np.asarray(scn.hand.grip_knots)
    t = np.asarray(scn.hand.t_knots)
    gripped = grip[:, 0] > 0
    assert 0 < gripped.sum() < 32 and np.all(grip[gripped, 3:] == 0)  # let go at knot 3
    release = t[:, 3]
    assert np.all(release >= t[:, 2] + 0.02 - 1e-12) and np.all(release <= t[:, 2] + 0.04 + 1e-12)
    np.testing.assert_allclose(np.asarray(scn.load.force_n) / 9.81, np.clip(np.asarray(scn.load.force_n) / 9.81,
                                                                             0.1, 0.3))
    off = np.abs(np.asarray(scn.sensor_offset))
    assert off.min() >= 0.1 - 1e-12 and off.max() <= 0.3 + 1e-12
    lag = np.asarray(scn.servo_lag)
    assert lag.min() >= 0.015 and lag.max() <= 0.035
    q0, lo, hi = np.asarray(scn.q0), np.asarray(model.q_lower), np.asarray(model.q_upper)
    depth = np.minimum(q0 - lo, hi - q0)[:, [1, 3, 5]].min(axis=1)
    assert np.all((depth >= 0.1 - 1e-9) & (depth <= 0.2 + 1e-9))
    with pytest.raises(ValueError, match="hand motion must end"):
        dataclasses.replace(CART_DIST, hand_hold_s=(0.1, 0.2))
    with pytest.raises(ValueError, match="hand_move_max_s"):
        dataclasses.replace(CART_DIST, hand_move_max_s=0.05)
    with pytest.raises(ValueError, match="unknown"):
        dataclasses.replace(CART_DIST, q0_poses=("upside_down",))
    # the distributions without the added fields carry none of them (and draw as they did)
    old = scenarios.sample(DIST, 3, 11, model)
    assert old.load is None and old.sensor_offset is None and old.servo_lag is None


def test_tune_cli_method_options(tmp_path, capsys):
    """No --config: configs/tune_default.json; --mode swaps in that mode's default fields; --quick shrinks the sizes
    (the flags given win); --cmaes and --no-cmaes exclude each other (status 2, one line)."""
    import argparse

    from gen3jax.cli import main
    from gen3jax.cli import tune as tune_cli

    assert main(["tune", "--cmaes", "--no-cmaes", "--out", str(tmp_path / "run")]) == 2
    assert "exclude each other" in capsys.readouterr().err
    flags = dict(config=None, iterations=None, n_train=None, n_val=None, seed=None, no_random_search=False,
                 no_validate=False, mode=None, schedule=None, validation=None, cmaes=False, no_cmaes=False, quick=False)
    # no --config: the committed default config, as it is
    default = tune_config.TuneConfig.from_file(tune_config.DEFAULT_CONFIG)
    assert tune_cli._config(argparse.Namespace(**flags)) == default
    args = argparse.Namespace(**dict(flags, no_random_search=True, mode="admittance", schedule="constant",
                                     validation="cpu", no_cmaes=True))
    config = tune_cli._config(args)
    assert config.problem.mode == "admittance" and config.problem.spec == params.TuneSpec()
    assert config.optimizer.schedule == "constant" and config.validation.backend == "cpu"
    assert not config.baselines.cmaes and not config.baselines.random_search
    # --quick: the smoke sizes, the flags given winning over them
    quick = tune_cli._config(argparse.Namespace(**dict(flags, quick=True, n_val=3)))
    assert (quick.optimizer.iterations, quick.problem.n_train, quick.validation.n_val) == (4, 2, 3)


def test_gradient_over_cmaes_env_steps():
    """The ratio of env-steps to CMA-ES's best validation loss, from the curves; a CMA-ES that found nothing
    better than the common start (theta = 0, the defaults) leaves it undefined (None), not 0 / 0."""
    from gen3jax.tuning import curves as tune

    adam = [[0, 10.0], [100, 9.0], [200, 7.0], [300, 8.0]]
    assert tune.gradient_over_cmaes({"curves": {"adam": adam, "cmaes": [[0, 10.0], [400, 7.5]]}}) == 0.5
    assert tune.gradient_over_cmaes({"curves": {"adam": adam, "cmaes": [[0, 10.0], [400, 6.0]]}}) == float("inf")
    assert tune.gradient_over_cmaes({"curves": {"adam": adam, "cmaes": [[0, 10.0], [400, 12.0]]}}) is None
    assert tune.gradient_over_cmaes({"curves": {"adam": adam, "cmaes": [[400, 9.5]]}}) == 0.25
    assert tune.gradient_over_cmaes({"curves": {"adam": adam}}) is None


def test_jerk_scenarios():
    """``p_jerk``: a gripped scenario's move becomes a jerk (bench feel's jerk draws): out 3-5 cm and straight
    back to where it gripped, 30-50 ms each way (shortened to the test's horizon), a 3000-5000 N/m hand, the hold
    before the release kept; everything else is drawn as without jerks; the ripple's hold starts when the hand is
    back; a config without jerks records none of their fields (its checkpoint's config is as before)."""
    from gen3jax.tuning.terms import hold_start_s

    model = gen3()
    plain = dataclasses.replace(CART_DIST, p_free=0.25)
    dist = dataclasses.replace(plain, p_jerk=0.5, jerk_move_s=(0.03, 0.05))  # the bench's 0.1-0.2 s: too long here
    a, b = scenarios.sample(plain, 24, 5, model), scenarios.sample(dist, 24, 5, model)
    for x, y in zip(jax.tree.leaves(a._replace(hand=None)), jax.tree.leaves(b._replace(hand=None)), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    t, p, g = (np.asarray(b.hand.t_knots), np.asarray(b.hand.W_p_knots), np.asarray(b.hand.grip_knots))
    jerk = g[:, 3] > 0.5  # still gripped at knot 3: the way back
    assert 3 <= jerk.sum() <= 21 and np.all(g[~jerk, 3:] == 0) and np.all(g[jerk, 4:] == 0)
    out = np.linalg.norm(p[jerk, 2] - p[jerk, 0], axis=1)
    assert out.min() >= 0.03 - 1e-12 and out.max() <= 0.05 + 1e-12
    np.testing.assert_array_equal(p[jerk, 3], p[jerk, 0])
    each = t[jerk, 2] - t[jerk, 1]
    np.testing.assert_allclose(t[jerk, 3] - t[jerk, 2], each, rtol=1e-12)
    assert each.min() >= 0.03 - 1e-12 and each.max() <= 0.05 + 1e-12
    k = np.asarray(b.hand.stiffness)[jerk]
    assert k.min() >= 3000.0 and k.max() <= 5000.0
    t_a = np.asarray(a.hand.t_knots)[jerk]
    np.testing.assert_allclose(t[jerk, 4] - t[jerk, 3], t_a[:, 3] - t_a[:, 2], atol=1e-12)  # the same hold
    np.testing.assert_array_equal(np.asarray(a.hand.W_p_knots)[~jerk], p[~jerk])
    i = int(np.flatnonzero(jerk)[0])
    assert float(hold_start_s(b.hand.t_knots[i], b.hand.W_p_knots[i])) == pytest.approx(t[i, 3])
    assert float(hold_start_s(a.hand.t_knots[i], a.hand.W_p_knots[i])) == pytest.approx(t_a[0, 2])
    assert "p_jerk" not in plain.to_dict() and dist.to_dict()["p_jerk"] == 0.5
    assert scenarios.ScenarioDist.from_dict(dist.to_dict()) == dist
    with pytest.raises(ValueError, match="jerk_stiffness"):
        dataclasses.replace(dist, jerk_stiffness=(3000.0, 9000.0))


def test_peak_and_effort_terms_count_in_pulls_only():
    """The loss judges what bench feel judges: the peak-force (and effort) term of a pull, not the braced spring
    of a jerk out and back, nor a still hold. ``is_pull`` from the knot tables of ``scenarios.hand_knots`` and
    ``jerk_knots``; then the batch's terms (``loss.scenario_terms``, the wiring the tune uses) of a hand-made
    record that grips 1 s of an 83 N force (the r022 jerk's spring) in every scenario: the pulls' peak term is
    (83 / 15)^2 (a constant force: its p-norm mean is the force itself, up to the 1e-12 inside the norm), the
    effort term 83^2 / 10^2, the jerks' and the untouched ones' both exactly 0; the ripple term is the same in
    every gripped kind (a constant force has none, so both are ~0)."""
    from gen3jax.sim.plant import Record
    from gen3jax.tuning.terms import PULL_MIN_M, is_pull

    p0 = np.array([0.4, 0.0, 0.3])
    pull = scenarios.hand_knots(p0, np.array([0.0, 0.15, 0.0]), True, 0.6, 1.0, 2.3)
    short = scenarios.hand_knots(p0, np.array([0.0, 0.0, 0.5 * PULL_MIN_M]), True, 0.6, 1.0, 2.3)
    jerk = scenarios.jerk_knots(p0, np.array([0.04, 0.0, 0.0]), 0.6, 0.15, 1.6)
    free = scenarios.hand_knots(p0, np.array([0.0, 0.15, 0.0]), False, 0.6, 1.0)
    kinds = [float(is_pull(jnp.asarray(k[1]), jnp.asarray(k[2]))) for k in (pull, short, jerk, free)]
    assert kinds == [1.0, 0.0, 0.0, 0.0], kinds

    model = gen3()
    dist = dataclasses.replace(CART_DIST, p_free=0.2, p_jerk=0.5, jerk_move_s=(0.03, 0.05))
    scn = scenarios.sample(dist, 12, 3, model)
    kind = np.asarray(jax.vmap(is_pull)(scn.hand.W_p_knots, scn.hand.grip_knots))
    gripped = np.asarray(scn.hand.grip_knots)[:, 1] > 0.5
    assert kind.sum() >= 2 and (gripped & (kind == 0)).sum() >= 2 and (~gripped).sum() >= 1, (kind, gripped)
    n, b = 550, scn.n
    rows = np.arange(n)
    grip = np.where((rows >= 60) & (rows < 400), 1.0, 0.0)[None].repeat(b, 0)
    W_F = np.zeros((b, n, 3))
    W_F[:, :, 0] = 83.0 * grip
    z = jnp.zeros((b, n, 7))
    W_p_T = jnp.asarray(np.asarray(scn.hand.W_p_knots)[:, :1].repeat(n, 1))  # the tool still at its start
    rec = Record(q=jnp.asarray(np.asarray(scn.q0)[:, None].repeat(n, 1)), qd=z, W_p_T=W_p_T, W_p_H=W_p_T,
                 W_F=jnp.asarray(W_F), grip=jnp.asarray(grip), cmd=z)
    t = tuning_loss.scenario_terms(model, 1e-3, rec, scn, tuning_loss.LossScales())
    peak, effort, ripple = (np.asarray(x) for x in (t.peak, t.effort, t.ripple))
    np.testing.assert_allclose(peak[kind == 1], (83.0 / 15.0) ** 2, rtol=1e-6)
    np.testing.assert_allclose(effort[kind == 1], 83.0**2 / 10.0**2, rtol=1e-6)
    assert np.all(peak[kind == 0] == 0.0) and np.all(effort[kind == 0] == 0.0), (peak, effort, kind)
    assert np.all(ripple < 1e-6), ripple
