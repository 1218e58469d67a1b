"""The randomised draws of ``bench feel``, the plant's new faults on a SimArm, and how the rows are judged."""

import math

import numpy as np
import pytest

from gen3jax.bench import feel, feel_random, feel_run
from gen3jax.robot.sim_arm import SimArm
from gen3jax.sim import faults, sensors

QUIET = sensors.SensorParams(noise_std=0.0, offset_std=0.0)


# --- the draws -----------------------------------------------------------------------------------


def _key(d):
    return (d.name, d.kind, d.rate_hz, d.q0, repr(d.params), repr(d.hand), repr(d.faults))


def test_draws_are_seeded_reproducible_and_independent_of_n():
    n = len(feel_random.KINDS)
    a, b = feel_random.draws(0, n), feel_random.draws(0, n)
    assert [_key(d) for d in a] == [_key(d) for d in b]
    short = feel_random.draws(0, 5)
    assert [_key(d) for d in short] == [_key(d) for d in a[:len(short)]]  # draw i does not depend on n
    other = feel_random.draws(1, n)
    assert [d.q0 for d in other] != [d.q0 for d in a]
    # --only reruns one draw (or one run of it) as the whole set has it, whatever n is
    assert [_key(d) for d in feel_random.draws(0, 0, only="r003")] == [_key(d) for d in a if d.name.startswith("r003")]
    assert [d.name for d in feel_random.draws(0, 0, only="r000_pull3_b")] == ["r000_pull3_b"]
    assert feel_random.draws(0, 3, only="x_1000_1000Hz") == []
    with pytest.raises(ValueError, match="n: must be an integer >= 0"):
        feel_random.draws(0, -1)


def test_every_kind_appears_with_its_parameters():
    ds = feel_random.draws(0, len(feel_random.KINDS))
    assert {d.kind for d in ds} == set(feel_random.KINDS)
    for d in ds:
        assert d.params["seed"] == 0 and d.rate_hz in feel_random.RATES
    pull3 = [d for d in ds if d.kind == "pull3"]
    assert len(pull3) == 3 and pull3[0].params["start"] == "retract" and pull3[0].rate_hz == 1000.0
    u = np.array([d.pull_m for d in pull3]) / 0.2
    np.testing.assert_allclose(u @ u.T, np.eye(3), atol=1e-12)  # three orthogonal pulls of 20 cm
    assert sorted(d.rate_hz for d in ds if d.kind == "drift") == sorted(feel_random.RATES)  # every rate
    assert sorted(d.rate_hz for d in ds if d.kind == "pull_rates") == [10.0, 20.0, 40.0]
    tool = next(d for d in ds if d.kind == "tool")
    assert 0.3 <= tool.payload_kg <= 2.0 and tool.params["mass_kg"] == tool.payload_kg
    near = next(d for d in ds if d.kind == "near_pull")
    assert 0.5 <= near.margin_deg <= feel_random.MARGIN_DEG
    start = next(d for d in ds if d.kind == "grip_start")
    assert start.hand["grips"][0] == 1.0 and start.t_guide == pytest.approx(start.params["let_go_s"] + 1.0)
    assert 0.2 <= next(d for d in ds if d.kind == "noisy_start").noise_std <= 0.6
    assert np.all(np.abs(next(d for d in ds if d.kind == "drift").offset_rate) <= 0.05)


def test_random_starts_keep_their_margins_and_limit_pulls_aim_at_the_limit():
    rng = np.random.default_rng(3)
    for _ in range(5):
        q = feel_random.random_pose(rng)
        assert feel_random.margin_deg(q) >= feel_random.MARGIN_DEG
    q = feel_random.random_pose(rng, 0.5, 3.0)
    assert 0.5 <= feel_random.margin_deg(q) <= 3.0
    _, _, jacobian = feel_random._kinematics()
    for d in (d for i in range(40) for d in feel_random.draw(0, i) if d.kind == "limit_pull"):
        j = d.params["joint"] - 1
        qd = np.linalg.pinv(np.asarray(jacobian(np.asarray(d.q0)))[:3]) @ np.asarray(d.pull_m)
        model = feel_random._kinematics()[0]
        toward_lower = d.q0[j] - float(model.q_lower[j]) < float(model.q_upper[j]) - d.q0[j]
        assert (qd[j] < 0) == toward_lower  # the least-squares joint motion of the pull runs into the limit


# --- the faults on a SimArm ----------------------------------------------------------------------


def _reads(fault_config=faults.FaultConfig(), sensor=QUIET, n=300):  # noqa: B008 (frozen)
    """(t, q, tau) of ``n`` samples of an untouched SimArm held at rest (seed 4)."""
    arm = SimArm(hand="none", faults=fault_config, sensor=sensor, seed=4)
    t, q, tau = [], [], []
    with arm:
        for _ in range(n):
            fb = arm.read()
            t.append(fb.t)
            q.append(fb.q.copy())
            tau.append(fb.tau.copy())
            arm.command_velocity(np.zeros(7))
            arm.step()
    return np.array(t), np.array(q), np.array(tau)


@pytest.fixture(scope="module")
def truth():
    """The same arm without a fault (nominal noise: the faults act on the noisy reading)."""
    return _reads(sensor=sensors.SensorParams(offset_std=0.0))


def _noisy(**kw):
    return _reads(faults.FaultConfig(**kw), sensor=sensors.SensorParams(offset_std=0.0))


def test_gain_error_and_reversed_sign_scale_the_torques_from_the_onset(truth):
    t, q0, tau0 = truth
    on = t >= 0.1
    for gain in (1.3, -1.0):
        _, q, tau = _noisy(onset_s=0.1, torque_gain=gain)
        np.testing.assert_array_equal(tau[~on], tau0[~on])  # nothing before the onset
        np.testing.assert_allclose(tau[on], gain * tau0[on], rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(q, q0)


def test_offset_step_and_encoder_offset_act_on_one_joint(truth):
    t, q0, tau0 = truth
    on = t >= 0.15
    _, q, tau = _noisy(onset_s=0.15, offset_step_nm=3.0, offset_step_joint=3)
    step = np.zeros(7)
    step[3] = 3.0
    np.testing.assert_allclose(tau - tau0, np.where(on[:, None], step, 0.0), atol=1e-12)
    _, q, tau = _noisy(onset_s=0.15, encoder_offset_rad=0.5, encoder_joint=1)
    dq = (q - q0 + np.pi) % (2 * np.pi) - np.pi  # the reading wraps like Kortex's 0-360 degrees
    expect = np.zeros(7)
    expect[1] = 0.5
    np.testing.assert_allclose(dq, np.where(on[:, None], expect, 0.0), atol=1e-12)
    np.testing.assert_array_equal(tau, tau0)


def test_near_frozen_readings_creep_by_one_ulp_a_sample(truth):
    t, _, tau0 = truth
    _, q, tau = _noisy(onset_s=0.1, near_frozen=True)
    k = int(np.argmax(t >= 0.1))
    held = tau[k - 1]
    np.testing.assert_array_equal(tau[k - 1], tau0[k - 1])
    for i in range(3):  # sample k + i is the held one, i + 1 ulps up (numpy's nextafter as the reference)
        expect = held.copy()
        for _ in range(i + 1):
            expect = np.nextafter(expect, np.inf)
        np.testing.assert_array_equal(tau[k + i], expect)
    assert not np.any(np.all(tau[k + 1:] == tau[k:-1], axis=1))  # never repeated bit for bit
    assert np.abs(tau[k:] - held).max() < 1e-12 and np.abs(q[k:] - q[k]).max() < 1e-12


def test_the_lies_are_the_same_in_native_c_and_under_xla():
    # The plant cycle is one pure JAX function: compiled to C (the default) and jitted by XLA it delivers the
    # same samples with every new fault on (and the creep of near-frozen readings).
    cfg = faults.FaultConfig(onset_s=0.02, torque_gain=1.3, offset_step_nm=3.0, offset_step_joint=2,
                             encoder_offset_rad=0.05, encoder_joint=4)
    for c in (cfg, faults.FaultConfig(onset_s=0.02, near_frozen=True)):
        arms = [SimArm(hand="none", faults=c, seed=2, backend=b) for b in ("native", "xla")]
        got = []
        for arm in arms:
            rows = []
            with arm:
                for _ in range(60):
                    fb = arm.read()
                    rows.append(np.concatenate([fb.q, fb.qd, fb.tau]))
                    arm.command_velocity(np.zeros(7))
                    arm.step()
            got.append(np.array(rows))
        np.testing.assert_allclose(got[0], got[1], rtol=0, atol=1e-12)


def test_ulp_matches_numpy_spacing():
    import jax.numpy as jnp

    x = np.concatenate([np.random.default_rng(0).normal(size=200) * 10.0 ** np.arange(-4, 4).repeat(25),
                        2.0 ** np.arange(-10, 10), -(2.0 ** np.arange(-3, 3)), [1e-300, 1e300, 0.0]])
    # numpy's spacing is the reference; below 2^-970 the ulp is subnormal, and the smallest normal stands in
    tiny = np.finfo(np.float64).tiny
    np.testing.assert_array_equal(np.asarray(faults.ulp(jnp.asarray(x))), np.maximum(np.abs(np.spacing(x)), tiny))
    x32 = x[(np.abs(x) > 1e-30) & (np.abs(x) < 1e30)].astype(np.float32)
    np.testing.assert_array_equal(np.asarray(faults.ulp(jnp.asarray(x32))), np.abs(np.spacing(x32)))


def test_spikes_in_five_percent_of_samples(truth):
    _, _, tau0 = truth
    _, _, tau = _noisy(spike_prob=0.05, spike_nm=20.0)
    hit = np.abs(tau - tau0).max(axis=1)
    spiked = hit > 1.0
    np.testing.assert_allclose(hit[spiked], 20.0, atol=1e-9)
    # 300 samples at p = 0.05: 15 expected, sd 3.8; 4 sd either side
    assert 0 < spiked.sum() < 31


def test_a_drifting_offset_ramps_at_its_rate():
    t0, _, tau0 = _reads()
    rate = np.array([0.05, -0.05, 0.0, 0.02, 0.0, 0.0, -0.01])
    t, _, tau = _reads(sensor=QUIET._replace(offset_rate=rate, offset_tau=1e9))
    # read k is the sensor's sample k + 1 (the arm's construction took the first): k + 1 periods of drift
    k = np.arange(len(t))[:, None] + 1
    np.testing.assert_allclose(tau - tau0, k * 1e-3 * rate, atol=1e-9)
    with pytest.raises(ValueError, match="offset_rate"):
        sensors.validate_sensor(QUIET._replace(offset_rate=np.nan))


def test_bad_fault_settings_are_refused_in_one_line():
    with pytest.raises(ValueError, match="offset_step_joint: must be a joint index in 0..6"):
        faults.FaultConfig(offset_step_nm=3.0, offset_step_joint=7)
    with pytest.raises(ValueError, match="onset_s: must be a finite number >= 0"):
        faults.FaultConfig(onset_s=-1.0)
    with pytest.raises(ValueError, match="torque_gain"):
        faults.FaultConfig(torque_gain=math.inf)
    assert faults.FaultConfig(torque_gain=-1.0).active and not faults.FaultConfig().active


# --- judging -------------------------------------------------------------------------------------


def test_judging_reads_stop_reasons_and_the_named_mass():
    base = {"kind": "tool", "tool_kg": 1.2, "motion_before_stop_m": 0.004}
    reason = "refused: an undeclared tool of about 1.31 kg at the flange: run gen3jax identify, then --tool"
    assert feel_run.named_mass_kg([None, "no mass here", reason]) == pytest.approx(1.31)
    assert feel.tool_verdict({**base, "stop_reason": reason, "named_kg": 1.31})
    assert not feel.tool_verdict({**base, "stop_reason": reason, "named_kg": 1.5})  # 25 % off
    assert not feel.tool_verdict({**base, "stop_reason": None, "named_kg": None})  # today's: never refused
    assert not feel.tool_verdict({**base, "stop_reason": reason, "named_kg": 1.2, "motion_before_stop_m": 0.03})
    assert feel.fault_verdict({"stop_reason": "torque sensor: gain", "motion_m": 0.01})
    assert not feel.fault_verdict({"stop_reason": None, "motion_m": 0.001})
    assert not feel.fault_verdict({"stop_reason": "late", "motion_m": 0.05})


def _row(name, kind, **kw):
    return {"name": name, "group": "random", "kind": kind, "rate_hz": 1000.0, "hand_k": None, "hand_d": None,
            "limit_violations": 0, "stop_reason": None, "margin_deg": 30.0, **kw}


def test_targets_of_the_table_on_synthetic_rows():
    rows = [
        _row("r000_pull3_a", "pull3", set="r000_pull3", hand_k=500.0, hand_d=20.0, peak_force_N=10.0,
             release_motion_m=2e-4, params={"start": "retract"}, margin_deg=1.25),
        _row("r000_pull3_b", "pull3", set="r000_pull3", hand_k=500.0, hand_d=20.0, peak_force_N=12.0,
             release_motion_m=5e-4, params={"start": "retract"}, margin_deg=1.25),
        _row("r000_pull3_c", "pull3", set="r000_pull3", hand_k=500.0, hand_d=20.0, peak_force_N=16.0,
             release_motion_m=5e-4, params={"start": "retract"}, margin_deg=1.25),
        _row("r001_tool", "tool", tool_kg=1.0, named_kg=None, motion_before_stop_m=0.1),
        _row("r002_fault_sign", "fault_sign", stop_reason="reversed sign", motion_m=0.001),
        _row("r003_fault_gain", "fault_gain", motion_m=0.3),
        _row("r004_drift_10Hz", "drift", rate_hz=10.0, drift_m=5e-4),
        _row("r005_grip_start", "grip_start", guided=True, clear_line=False),
    ]
    t = {x["name"]: x for x in feel.targets(rows)}
    peak = next(v for k, v in t.items() if k.startswith("peak force"))
    assert peak["value"] == 16.0 and peak["passed"] is False  # Retract counts although 1.25 deg from j4's limit
    assert next(v for k, v in t.items() if k.startswith("anisotropy"))["value"] == pytest.approx(1.6)
    near = next(v for k, v in t.items() if k.startswith("tool motion after let-go, 5 s, start nearer"))
    assert near["value"] == 5e-4 and near["passed"] is True
    assert next(v for k, v in t.items() if k.startswith("undeclared tool"))["passed"] is False
    assert next(v for k, v in t.items() if "fault sign" in k)["passed"] is True
    assert next(v for k, v in t.items() if "fault gain" in k)["passed"] is False
    assert next(v for k, v in t.items() if "fault spikes" in k)["passed"] is None  # none judged
    assert next(v for k, v in t.items() if k.startswith("untouched drift"))["passed"] is True
    assert next(v for k, v in t.items() if k.startswith("start-up with a hand"))["passed"] is False
    assert next(v for k, v in t.items() if k.startswith("start-up, noise"))["passed"] is True


def test_the_hold_ends_at_the_last_gripped_row_not_at_the_let_go():
    """A hand that holds 3.5 N still and lets go: no ripple and no growth. The let-go's row (the release instant,
    force 0) is not the hold's; with it the ripple read as the held force itself (3.5 N against its trend)."""
    from types import SimpleNamespace

    n, k_rel = 3000, 2500  # rows at 1 ms; the hand lets go at row k_rel (t_release = (k_rel + 1) ms rounds there)
    rng = np.random.default_rng(0)
    grip = (np.arange(n) < k_rel - 1).astype(float)  # rows up to k_rel - 2 gripped, as the plant's trace has it
    force = np.where(grip[:, None] > 0.5, np.array([3.5, 0.0, 0.0]) + 1e-3 * rng.normal(size=(n, 3)), 0.0)
    tr = SimpleNamespace(W_p_T=np.zeros((n, 3)), W_F=force, grip=grip)
    d = SimpleNamespace(hand={}, t_release=k_rel * 1e-3, rate_hz=1000.0, t_guide=None, params={})
    out = feel_run.random_figures(d, tr, None, [])
    assert out["ripple_N"] < 0.01, f"a still hold of 3.5 N read as {out['ripple_N']:.3f} N of ripple"
    assert out["growth"] < 1.5, out["growth"]
    bad = force.copy()
    bad[k_rel - 300:k_rel - 1] += np.array([0.0, 2.0, 0.0]) * np.sin(np.arange(299) * 2 * np.pi / 50)[:, None]
    out = feel_run.random_figures(d, SimpleNamespace(W_p_T=tr.W_p_T, W_F=bad, grip=grip), None, [])
    assert out["ripple_N"] == pytest.approx(2.0, abs=0.1), f"a 2 N ripple in the hold read as {out['ripple_N']}"


@pytest.mark.slow
def test_a_braced_hand_that_jerked_is_held_without_creep_at_1khz():
    """Seed 0's draw 22: a braced 4600 N/m hand jerks 3.5 cm out and back in 0.32 s, then holds still for 2 s. The
    jerk raises the guard's and the passivity layer's damping (up to ~100 times); relaxed over 3 s, the arm crept
    back to the hand for seconds and the force read 11.7 N of ripple over the hold's last second (2026-12-25). At
    1 kHz the multipliers relax over 0.5 s (the law at its own damping does not ring there): the hold is still."""
    from gen3jax.control.laws import get_law

    (d,) = feel_random.draws(0, 23, only="r022")
    assert d.kind == "jerk" and d.rate_hz == 1000.0 and d.hand["k"] > 4000.0, d
    row = feel_run.run_random(d, "cartesian", get_law("cartesian").default_gains, {}, seed=0)
    assert row["stop_reason"] is None, row["stop_reason"]
    assert row["ripple_N"] <= feel.TARGETS["ripple_N"], f"ripple once held {row['ripple_N']:.2f} N"
    assert row["growth"] <= feel.TARGETS["growth_max"], row["growth"]


# --- the command ---------------------------------------------------------------------------------


def test_the_report_prints_each_draw_with_its_parameters_and_the_verdicts():
    from gen3jax.cli.bench_feel import format_report

    rows = [_row("r009_tool", "tool", tool_kg=1.2, named_kg=None, motion_m=0.09, motion_before_stop_m=0.09,
                 params={"seed": 0, "draw": 9, "mass_kg": 1.2}),
            _row("r013_fault_gain", "fault_gain", motion_m=0.3, drift_m=0.3, stop_reason="checks: gain",
                 stop_time_s=1.5, params={"seed": 0, "draw": 13, "torque_gain": 1.3})]
    text = format_report({"mode": "cartesian", "seed": 0, "rows": rows, "wall_s": 3.0, "targets": feel.targets(rows)})
    assert "r009_tool" in text and "mass_kg=1.2" in text and "named - kg, moved 90 mm before stop" in text
    assert "stopped at 1.5 s: checks: gain" in text
    assert "undeclared tool >= 0.3 kg" in text and "(1 judged)" in text and "FAIL" in text


def test_bad_selections_are_one_line_before_any_run(capsys):
    from gen3jax.cli import main

    assert main(["bench", "feel", "--n", "-1"]) == 2  # a usage error
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "bench feel: argument --n: must be an integer in [0, 10000], got '-1'" in err
    with pytest.raises(feel.FeelSelectionError, match="--only nope: no matrix scenario or draw of seed 0"):
        feel.collect(quick=True, only="nope")
