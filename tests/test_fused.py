"""The fused rollout: native.lanes (a scalar graph as a batch of scalars) and sim.fused_rollout.

Tolerances. lanes against ``vmap`` of the same JAX function: both are XLA evaluating the same IEEE
operations, the graph only folded and shared, so float64 agrees to 1e-12 relative (max entry error
over max |entry|; measured ~1e-15) and float32 to 1e-5 (measured 5e-7). The fused plant against the
MJX rollout (``mjx.step`` with Euler, no constraints, the same arm): the same equations of motion
computed by different algorithms (MuJoCo's composite-rigid-body and recursive Newton-Euler against
gen3jax's Lagrangian), so each period differs by rounding amplified by cond(M) and the closed loop
carries it on: float64 over 40 periods to 1e-9 relative (measured ~1e-13 over 50).
"""

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest

from gen3jax.native import lanes

RTOL64, RTOL32 = 1e-12, 1e-5


def rel(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    scale = np.abs(b).max()
    return float(np.abs(a - b).max() / scale) if scale > 0 else float(np.abs(a - b).max())


def small(x, k):
    """Most node ops of the graph on x (4,) and an int32 k: float functions, comparisons, selects, integer
    arithmetic and conversions, rounding, a Cholesky solve, a total-order max."""
    a = jnp.sin(x) * jnp.cos(x) + jnp.arctan2(x, 1.5 - x) + jnp.exp(-x * x) + jnp.tanh(x) + jax.lax.rsqrt(x * x + 2)
    b = jnp.where((x > 0) & ~(x > 1), x, -x) + jnp.maximum(x, 0.1) + jnp.abs(x) ** 1.5 + jnp.sign(x)
    ints = (x * 10.0).astype(jnp.int32) // 3 + k % 3
    spd = jnp.outer(x[:3], x[:3]) + 3.0 * jnp.eye(3)
    sol = jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(spd, lower=True), x[1:])
    return {"a": a, "b": b, "ints": ints, "round": jnp.round(3.3 * x), "sol": sol, "argmax": jnp.argmax(x),
            "cum": jnp.cumsum(a), "bool": x > 0.2, "mod": jnp.fmod(x, 0.3)}


@pytest.mark.parametrize("dtype, rtol", [(np.float64, RTOL64), (np.float32, RTOL32)])
def test_lanes_agrees_with_vmap(dtype, rtol):
    if dtype == np.float64 and not jax.config.jax_enable_x64:
        pytest.skip("float64 is off")
    rng = np.random.default_rng(4)
    x, k = rng.uniform(-1.5, 1.5, (9, 4)).astype(dtype), rng.integers(-5, 5, 9).astype(np.int32)
    x[0, 1], x[1, 2] = np.nan, np.inf  # NaN and infinity propagate as under XLA
    prog = lanes.program(small, x[0], k[0])
    assert lanes.unsupported_ops(prog.traced) == set()
    out, ref = jax.jit(prog)(x, k), jax.vmap(small)(x, k)
    for name in ref:
        got, want = np.asarray(out[name]), np.asarray(ref[name])
        assert got.shape == want.shape and got.dtype == want.dtype, name
        np.testing.assert_array_equal(np.isnan(got), np.isnan(want), err_msg=f"{name}: NaN pattern")
        ok = np.isfinite(want)
        assert rel(got[ok], want[ok]) < rtol, name


def test_lanes_tangents_match_the_jax_function():
    """Forward mode through the lanes program (every node a JAX op) gives the function's own JVP."""
    rng = np.random.default_rng(7)
    x, v = rng.uniform(-1, 1, (5, 4)), rng.normal(size=(5, 4))
    k = np.zeros(5, np.int32)

    def f(fn):
        return lambda x: fn(x, k)["sol"]

    prog = lanes.program(small, x[0], k[0])
    _, t_lanes = jax.jvp(f(prog), (x,), (v,))
    _, t_ref = jax.jvp(f(jax.vmap(small)), (x,), (v,))
    assert rel(t_lanes, t_ref) < 1e-10


def test_lanes_refuses_arguments_of_the_wrong_shape():
    prog = lanes.program(small, np.zeros(4), np.int32(0))
    with pytest.raises(ValueError, match=r"expected \(B, \*\(4,\)\)"):
        prog(np.zeros((3, 5)), np.zeros(3, np.int32))
    with pytest.raises(ValueError, match="input vectors"):
        prog.flat([jnp.zeros(3)])


def test_unknown_engine_and_records_from_lanes_are_refused():
    from gen3jax.control.joint import default_gains
    from gen3jax.model import gen3
    from gen3jax.sim import fused_rollout, mjx_rollout, scenarios

    m = gen3()
    plant = mjx_rollout.make_plant(m)
    scn = scenarios.sample(scenarios.ScenarioDist(), 2, 0, m)._replace(divisor=jnp.ones(2, jnp.int32))
    cfg = mjx_rollout.RolloutConfig(n_steps=4, max_delay=5)
    with pytest.raises(fused_rollout.FusedRolloutError, match="engine must be one of xla, lanes"):
        fused_rollout.simulate(plant, cfg, default_gains(m), scn, engine="cuda")
    with pytest.raises(fused_rollout.FusedRolloutError, match="final state only"):
        fused_rollout.simulate(plant, cfg, default_gains(m), scn, engine="lanes")
    with pytest.raises(fused_rollout.FusedRolloutError, match="kernel engine returns the final state only"):
        fused_rollout.simulate(plant, cfg, default_gains(m), scn, engine="kernel")


def test_kernel_engine_without_a_compiler_falls_back_with_one_line(monkeypatch, loop64):
    """No compiler for the kernel (here: no C++ compiler; on a GPU: no nvcc): a KernelFallback warning of one line
    naming the reason, and the xla form is what runs (no kernel is returned)."""
    from gen3jax.native import cuda
    from gen3jax.sim import fused_rollout

    plant, cfg, gains, scn = loop64
    monkeypatch.setenv("CXX", "/nonexistent/c++")
    monkeypatch.setenv("NVCC", "/nonexistent/nvcc")
    with pytest.warns(fused_rollout.KernelFallback) as caught:
        assert fused_rollout._kernel_or_none(plant, cfg, gains, scn, tangents=False) is None
    text = str(caught[0].message)
    assert "\n" not in text and text.startswith("native.cuda: /nonexistent/") and "xla form runs instead" in text
    assert isinstance(cuda.KernelUnavailable("x"), Exception)


@pytest.fixture(scope="module")
def loop64():
    from gen3jax.control.joint import default_gains
    from gen3jax.model import gen3
    from gen3jax.sim import mjx_rollout, scenarios

    m = gen3()
    plant = mjx_rollout.make_plant(m)
    dist = scenarios.ScenarioDist()
    scn = scenarios.sample(dist, 3, 1, m)._replace(divisor=jnp.ones(3, jnp.int32))
    cfg = mjx_rollout.RolloutConfig(n_steps=40, max_delay=int(dist.delay[1]), record=False)
    return plant, cfg, default_gains(m), scn


@pytest.mark.slow
def test_fused_plant_matches_the_mjx_rollout_float64(loop64):
    """Scenario for scenario, q, qd and the command after 40 closed-loop periods (servo, sensors, delay, hand, push,
    law): to 1e-9 of the scenario's largest entry, or of 1e-6 (rad/s, rad, rad/s) where an arm held still has
    entries of 1e-17 (rounding of a servo holding at rest: a relative error of such a scenario means nothing)."""
    if not jax.config.jax_enable_x64:
        pytest.skip("float64 is off")
    from gen3jax.sim import fused_rollout, mjx_rollout

    plant, cfg, gains, scn = loop64
    ref = mjx_rollout.simulate(plant, cfg, gains, scn)[0]
    got = fused_rollout.simulate(plant, cfg, gains, scn, engine="xla")[0]
    assert float(jnp.abs(ref.qvel).max()) > 1e-4, "the arm moves in these scenarios"
    for name in ("qpos", "qvel", "cmd"):
        for b in range(scn.n):
            a, r = np.asarray(getattr(got, name)[b]), np.asarray(getattr(ref, name)[b])
            assert np.abs(a - r).max() <= 1e-9 * max(np.abs(r).max(), 1e-6), (name, b, np.abs(a - r).max())


@pytest.mark.slow
def test_lanes_rollout_matches_the_xla_form_float64(loop64):
    """The fused period (one scalar graph a control period, in the fori_loop of rollout_lanes) gives the xla
    form's final state, 3 periods. Both run op by op (``jax.disable_jit``): XLA's compile of the 31k-operation
    period takes over 17 min and 9 GB on the 2-core CI machine (measured), eager runs take ~2 min. Tolerance
    1e-9: the graph's folded constants reassociate products, and the servo's feed-forward divides a speed
    difference by dt (1 ms), so rounding is amplified ~1e3 (measured 8e-11 on qd)."""
    if not jax.config.jax_enable_x64:
        pytest.skip("float64 is off")
    from gen3jax.sim import fused_rollout, mjx_rollout

    plant, cfg, gains, scn = loop64
    cfg = mjx_rollout.RolloutConfig(n_steps=3, max_delay=cfg.max_delay, record=False)
    prog = fused_rollout.lanes_program(plant, cfg, gains, scn)
    assert prog.nodes > 10_000, "the whole closed-loop period is one graph"
    with jax.disable_jit():
        got = fused_rollout.rollout_lanes(plant, cfg, gains, scn, prog)
        ref = fused_rollout.rollout_batch(plant, cfg, gains, scn)[0]
    assert float(jnp.abs(ref.qvel).max()) > 1e-6, "the arm moves"
    for name in ("qpos", "qvel", "cmd"):
        assert rel(getattr(got, name), getattr(ref, name)) < 1e-9, name


@pytest.mark.slow
def test_forward_sensitivities_match_the_xla_gradient_and_central_differences(loop64):
    """dq/dtheta of the joint-space law's tuned parameters: jacfwd through the fused loop against reverse mode
    (jacrev) to 1e-8 relative (both exact derivatives of one program: rounding), and against central differences
    (step 1e-5, truncation ~1e-10 relative: 1e-5 relative)."""
    if not jax.config.jax_enable_x64:
        pytest.skip("float64 is off")
    from gen3jax.sim import fused_rollout
    from gen3jax.tuning import params

    plant, cfg, gains, scn = loop64
    spec = params.TuneSpec()
    theta = jax.tree.map(lambda t: t + 0.1, spec.init(jnp.float64))
    flat, unravel = jax.flatten_util.ravel_pytree(theta)

    def gains_of(th):
        return spec.gains(gains, th)

    q, dq = fused_rollout.final_sensitivities(plant, cfg, gains_of, theta, scn, engine="xla")
    assert dq.shape == q.shape + flat.shape
    assert float(jnp.abs(dq).max()) > 1e-8, "the gains move the arm"

    def final_q(th):
        return fused_rollout.rollout_batch(plant, cfg, gains_of(unravel(th)), scn)[0].qpos

    rev = jax.jit(jax.jacrev(final_q))(flat)
    assert rel(dq, rev) < 1e-8
    h = 1e-5
    f = jax.jit(final_q)
    for p in range(flat.size):
        e = jnp.zeros_like(flat).at[p].set(h)
        fd = (f(flat + e) - f(flat - e)) / (2 * h)
        assert rel(dq[..., p], fd) < 1e-5 * max(1.0, float(jnp.abs(dq).max() / jnp.abs(dq[..., p]).max())), p


@pytest.mark.slow
def test_kernel_rollout_matches_the_xla_form_float64(loop64, tmp_path, monkeypatch):
    """The kernel engine (the period's scalar graph and the time loop in one kernel; here its host C++ build behind
    a CPU FFI handler, the CUDA build's very source) gives the xla form's final state after 40 periods, scenario
    for scenario: both evaluate the same IEEE operations (folded and shared in the graph), so to 1e-10 of the
    largest entry (or of 1e-6 for an arm held still; measured 3e-13)."""
    if not jax.config.jax_enable_x64:
        pytest.skip("float64 is off")
    from gen3jax.sim import fused_rollout

    monkeypatch.setenv("GEN3JAX_NATIVE_CACHE_DIR", str(tmp_path))
    plant, cfg, gains, scn = loop64
    got = fused_rollout.simulate(plant, cfg, gains, scn, engine="kernel")[0]
    ref = fused_rollout.simulate(plant, cfg, gains, scn, engine="xla")[0]
    assert float(jnp.abs(ref.qvel).max()) > 1e-4, "the arm moves in these scenarios"
    for name in ("qpos", "qvel", "cmd"):
        for b in range(scn.n):
            a, r = np.asarray(getattr(got, name)[b]), np.asarray(getattr(ref, name)[b])
            assert np.abs(a - r).max() <= 1e-10 * max(np.abs(r).max(), 1e-6), (name, b, np.abs(a - r).max())
    # the plant's whole state: servo, sensors, delay line, packed output (not the controller's sensor-check
    # statistics: C counts the first sample as fresh where XLA sees it repeated; native.jit's C does the same)
    for k, (a, r) in enumerate(zip(jax.tree.leaves((got.sim, got.out)), jax.tree.leaves((ref.sim, ref.out)),
                                   strict=True)):
        a, r = np.asarray(a), np.asarray(r)
        if np.issubdtype(r.dtype, np.floating):
            assert np.abs(a - r).max() <= 1e-9 * max(np.abs(r).max(), 1.0), (k, np.abs(a - r).max())
        else:
            np.testing.assert_array_equal(a, r, err_msg=f"leaf {k}")


@pytest.mark.slow
def test_kernel_tangents_match_the_xla_forward_mode_float64(loop64, tmp_path, monkeypatch):
    """dq/dtheta of the joint-space law's tuned parameters from the tangent kernel (thread p B + b: scenario b,
    the tangent of parameter p, the jvp of the period in the same graph) against jacfwd through the xla form: both
    exact derivatives of one program, so to 1e-9 of the largest entry (rounding, amplified by the loop)."""
    if not jax.config.jax_enable_x64:
        pytest.skip("float64 is off")
    from gen3jax.sim import fused_rollout, mjx_rollout
    from gen3jax.tuning import params

    monkeypatch.setenv("GEN3JAX_NATIVE_CACHE_DIR", str(tmp_path))
    plant, cfg, gains, scn = loop64
    cfg = mjx_rollout.RolloutConfig(n_steps=12, max_delay=cfg.max_delay, record=False)
    spec = params.TuneSpec()
    theta = jax.tree.map(lambda t: t + 0.1, spec.init(jnp.float64))

    def gains_of(th):
        return spec.gains(gains, th)

    q, dq = fused_rollout.final_sensitivities(plant, cfg, gains_of, theta, scn, engine="kernel")
    q_x, dq_x = fused_rollout.final_sensitivities(plant, cfg, gains_of, theta, scn, engine="xla")
    assert dq.shape == dq_x.shape and float(jnp.abs(dq_x).max()) > 1e-8, "the gains move the arm"
    assert rel(q, q_x) < 1e-10
    assert rel(dq, dq_x) < 1e-9


def test_bench_scale_refuses_an_unknown_plant(capsys):
    from gen3jax.cli import main

    assert main(["bench", "scale", "--plant", "warp"]) == 2
    assert "invalid choice: 'warp'" in capsys.readouterr().err
    from gen3jax.bench import scale

    with pytest.raises(ValueError, match="plants must be some of mjx, fused"):
        scale.collect(batches=(2,), steps=2, plants=("warp",))


@pytest.mark.slow
def test_fused_plant_follows_a_calibrated_twin_float64():
    """A calibrated plant (viscous damping 0.3 N m s/rad, a 2 ms feedback latency): the fused rollout gives the MJX
    rollout's final state to 1e-9 of its largest entry (measured 1e-16), while the nominal plant's differs by far
    more (measured 1e-3 rad/s on qd after 40 periods): the damping and latency are modelled, not ignored."""
    if not jax.config.jax_enable_x64:
        pytest.skip("float64 is off")
    from gen3jax.control.joint import default_gains
    from gen3jax.model import gen3
    from gen3jax.sim import fused_rollout, mjx_rollout, scenarios

    m = gen3()
    plant = mjx_rollout.make_plant(m, damping=0.3, latency=2)
    dist = scenarios.ScenarioDist()
    scn = scenarios.sample(dist, 3, 1, m)._replace(divisor=jnp.ones(3, jnp.int32))
    cfg = mjx_rollout.RolloutConfig(n_steps=40, max_delay=int(dist.delay[1]), record=False)
    gains = default_gains(m)
    ref = mjx_rollout.simulate(plant, cfg, gains, scn)[0]
    got = fused_rollout.simulate(plant, cfg, gains, scn, engine="xla")[0]
    nominal = fused_rollout.simulate(mjx_rollout.make_plant(m), cfg, gains, scn, engine="xla")[0]
    for name in ("qpos", "qvel", "cmd"):
        a, r, n = (np.asarray(getattr(x, name)) for x in (got, ref, nominal))
        assert np.abs(a - r).max() <= 1e-9 * np.abs(r).max(), name
        assert np.abs(n - r).max() > 1e3 * np.abs(a - r).max() + 1e-9, f"{name}: the calibration changes nothing"


def test_the_fused_plant_advances_the_arm_as_mjx_step_does():
    """The plant choice of ``--plant`` (``make_plant(physics=)``, :func:`mjx_rollout.advance`): one period of the
    fused plant (gen3jax's Lagrangian, Cholesky solves) against ``mjx.step`` (MuJoCo's CRB and RNE) from 4 random
    states with torques, float64: q', qd', qdd to 1e-9 of their largest entry (different algorithms for the same
    equations: rounding amplified by cond(M); measured 7.5e-16 on qdd, 2026-12-25); the same with viscous damping
    (a calibrated twin's), the passive torque the sensor reads included (before the fix: qdd 4.3e-2 off, passive
    0). A float32 model with float64 on (this suite's setting) returns float32 from both (``mjx.step`` promotes to
    float64 there; the carry must not)."""
    if not jax.config.jax_enable_x64:
        pytest.skip("float64 is off")
    from gen3jax.model import gen3
    from gen3jax.sim import mjx_rollout

    rng = np.random.default_rng(3)
    m = gen3()
    mjx_p, fused_p = mjx_rollout.make_plant(m), mjx_rollout.make_plant(m, physics="fused")
    assert (mjx_p.physics, fused_p.physics) == ("mjx", "fused")
    step = jax.jit(jax.vmap(mjx_rollout.advance, in_axes=(None, 0, 0, 0)))
    q = rng.uniform(-1.5, 1.5, (4, 7))
    qd, tau = rng.uniform(-1, 1, (4, 7)), rng.uniform(-5, 5, (4, 7))
    ref, got = step(mjx_p, q, qd, tau), step(fused_p, q, qd, tau)
    for name, a, r in zip(("q", "qd", "qdd"), got[:3], ref[:3], strict=True):
        print(f"fused vs mjx.step, one period, {name}: {rel(a, r):.2e} relative")
        assert rel(a, r) < 1e-9, (name, rel(a, r))
    assert float(jnp.abs(ref[2]).max()) > 1.0, "the torques accelerate the arm"
    # a calibrated twin's viscous friction: implicit in both updates, and in the passive torque the sensor reads
    damping = rng.uniform(0.2, 2.0, 7)
    ref, got = (step(mjx_rollout.make_plant(m, physics=p, damping=damping), q, qd, tau) for p in mjx_rollout.PHYSICS)
    for name, a, r in zip(("q", "qd", "qdd", "passive"), got, ref, strict=True):
        print(f"fused vs mjx.step, one period with damping, {name}: {rel(a, r):.2e} relative")
        assert rel(a, r) < 1e-9, (name, rel(a, r))
    m32 = gen3(dtype=jnp.float32)
    for physics in mjx_rollout.PHYSICS:
        out = step(mjx_rollout.make_plant(m32, physics=physics), q.astype(np.float32), qd.astype(np.float32),
                   tau.astype(np.float32))
        assert [x.dtype for x in out] == [jnp.float32] * 4, (physics, [x.dtype for x in out])


def test_a_bad_plant_gets_one_line(capsys):
    """An unknown plant (library and both commands), the fused plant with constraints, and ``recover --plant fused
    --rollouts cpu`` (the SimArm has its own MuJoCo step) are refused in one line before anything is computed."""
    from gen3jax.cli import main
    from gen3jax.model import gen3
    from gen3jax.sim import mjx_rollout
    from gen3jax.tuning import recovery

    m = gen3()
    for kwargs, match in (({"physics": "warp"}, "plant: must be one of mjx, fused, got 'warp'"),
                          ({"physics": "fused", "limits": True}, "fused plant has no constraint solver")):
        with pytest.raises(mjx_rollout.PlantChoiceError, match=match) as err:
            mjx_rollout.make_plant(m, **kwargs)
        assert "\n" not in str(err.value)
    with pytest.raises(mjx_rollout.PlantChoiceError, match="got 'warp'"):
        mjx_rollout.plant_line("warp")
    assert mjx_rollout.plant_line("fused").startswith("plant: fused (")
    with pytest.raises(mjx_rollout.PlantChoiceError, match="cpu backend runs the SimArm's own MuJoCo step"):
        recovery.rollout_records(m, recovery.RECOVERY_DIST, None, None, None, backend="cpu", physics="fused")
    for argv in (["tune", "--plant", "warp"], ["recover", "--plant", "warp"]):
        assert main(argv) == 2
        assert "invalid choice: 'warp'" in capsys.readouterr().err
    status = main(["recover", "--plant", "fused", "--rollouts", "cpu"])
    err = capsys.readouterr().err.strip()
    assert status != 0 and "--plant fused: --rollouts cpu runs the SimArm's own MuJoCo step" in err
    assert len(err.splitlines()) == 1, err


def test_tune_and_recover_pass_the_plant_through(monkeypatch, capsys, tmp_path):
    """``--plant fused`` reaches the library call of each command (``tuning.run.run(plant=)``,
    ``recovery.run_study(physics=)``), and recover says which plant runs in one line; the default is mjx."""
    from gen3jax.cli import main
    from gen3jax.sim import mjx_rollout
    from gen3jax.tuning import recovery
    from gen3jax.tuning import run as tuning_run
    from gen3jax.types import Gen3jaxError

    class Seen(Gen3jaxError):
        pass

    def fake_study(*args, **kwargs):
        raise Seen(f"physics={kwargs['physics']}")

    def fake_run(*args, **kwargs):
        raise Seen(f"plant={kwargs['plant']}")

    monkeypatch.setattr(recovery, "run_study", fake_study)
    monkeypatch.setattr(tuning_run, "run", fake_run)
    for argv, said in ((["recover", "--n", "2", "--plant", "fused"], "physics=fused"),
                       (["recover", "--n", "2"], "physics=mjx"),
                       (["tune", "--quick", "--no-judge", "--out", str(tmp_path / "t"), "--plant", "fused"],
                        "plant=fused")):
        assert main(argv) != 0
        err = capsys.readouterr().err
        assert said in err, (argv, err)
        if argv[0] == "recover":
            assert mjx_rollout.plant_line(said.split("=")[1]) in err


@pytest.mark.slow
def test_recovery_rollouts_on_the_fused_plant_match_mjx_float64():
    """``recover --plant fused``'s rollouts (:func:`gen3jax.tuning.recovery.rollout_records`, records of every
    period) against ``--plant mjx`` on 2 scenarios of the QUICK distribution (0.6 s, hand held still, a push):
    q, qd and the command of every period to 1e-8 of their largest entry (the per-period rounding difference of
    the two algorithms (test above) carried through 600 closed-loop periods; measured 7.4e-15 on qd, 2026-12-25)."""
    if not jax.config.jax_enable_x64:
        pytest.skip("float64 is off")
    import dataclasses

    from gen3jax.model import gen3
    from gen3jax.sim import scenarios
    from gen3jax.tuning import recovery

    m = gen3()
    dist = dataclasses.replace(scenarios.QUICK, hand_amplitude=(0.0, 0.0))
    scn = scenarios.sample(dist, 2, 5, m)
    gains, config_for = recovery.controller_for(m, "admittance", None)
    ref = recovery.rollout_records(m, dist, scn, gains, config_for, physics="mjx")
    got = recovery.rollout_records(m, dist, scn, gains, config_for, physics="fused")
    assert np.abs(ref.qd).max() > 1e-3, "the arm moves"
    for name in ("q", "qd", "cmd"):
        a, r = np.asarray(getattr(got, name)), np.asarray(getattr(ref, name))
        assert a.shape == r.shape == (2, 600, 7)
        print(f"fused vs mjx records, {name}: {rel(a, r):.2e} relative")
        assert rel(a, r) < 1e-8, (name, rel(a, r))


def test_the_kernel_row_of_bench_throughput_says_why_it_is_skipped_on_a_cpu(capsys, monkeypatch):
    """On a CPU the CUDA kernel row of ``bench throughput`` is one row that says why it did not run (no GPU),
    and the table prints it as one line; nothing is traced or built for it."""
    from gen3jax.bench import throughput
    from gen3jax.cli.bench_throughput import run as print_rows

    if jax.default_backend() != "cpu":
        pytest.skip("the CPU's answer")
    row = throughput.measure_kernel("forward_dynamics", 4, "float32", 1)
    assert row == {"function": "forward_dynamics", "form": "flops", "batch": 4, "dtype": "float32",
                   "backend": "kernel", "skipped": "no GPU (the CUDA kernel row runs on a GPU only)"}

    class Args:
        functions, form, dtype, batch, repeats = ["forward_dynamics"], ["flops"], ["float32"], [4], 1
        no_native, no_fused, json = True, False, False

    monkeypatch.setattr(throughput, "collect", lambda *a, **k: {"device": "cpu:cpu", "jax": "-", "rows": [row]})
    assert print_rows(Args()) == 0
    last = capsys.readouterr().out.splitlines()[-1]
    assert last.startswith("forward_dynamics") and last.endswith(
        " 4 kernel skipped: no GPU (the CUDA kernel row runs on a GPU only)"), last
