"""The law registry and the law record: every law is complete and consistent, and a new law is one record plus one
registry line — a trivial law registered here runs in ``run_loop`` on the SimArm and in an MJX rollout, alike."""

from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np
import pytest

from gen3jax.control import law as control_law
from gen3jax.control import laws
from gen3jax.control.gains import load_gains, save_gains, validate_gains
from gen3jax.control.step import ControllerConfig, make_step
from gen3jax.model import gen3
from gen3jax.sim import mjx_rollout, scenarios
from gen3jax.tuning.evaluate import cpu_rollout


@pytest.mark.parametrize("name", list(laws.LAWS))
def test_every_law_is_complete(model, name):
    """Defaults at both rates are valid gains of the law's type in the model dtype; every field has a bound and a
    shape that the defaults have; tunable fields exist; the config the law runs under is accepted."""
    law = laws.get_law(name)
    assert law.name == name and law.summary
    for dt in (1e-3, 0.025):
        g = law.default_gains(model, dt)
        assert isinstance(g, law.gains_type) and laws.law_of_gains(g) is law
        law.validate(g)
        validate_gains(g)
        assert all(jnp.asarray(v).dtype == model.dtype for v in g)
        for field in law.gains_type._fields:
            assert np.shape(getattr(g, field)) == law.shapes.get(field, ()), field
    assert set(law.bounds) == set(law.gains_type._fields)
    if law.tuning is not None:
        assert set(law.tuning.fields) <= set(law.gains_type._fields)
        assert {f for f, _ in law.tuning.spec} <= set(law.tuning.fields)
    for output in law.outputs:
        assert ControllerConfig(mode=name, output=output).law is law


def test_unknown_names_are_refused_in_one_line():
    with pytest.raises(ValueError, match=r"unknown control law 'pid': expected one of \('cartesian', "):
        laws.get_law("pid")
    with pytest.raises(ValueError, match="mode must be one of"):
        ControllerConfig(mode="pid")
    with pytest.raises(TypeError, match="expected one of CartesianGains, AdmittanceGains, PaperGains, got tuple"):
        laws.law_of_gains((1.0,))
    assert laws.DEFAULT_LAW == "cartesian" and laws.torque_laws() == ("admittance",)
    assert set(laws.tunable_laws()) == {"cartesian", "admittance"}


class ViscousGains(NamedTuple):
    damping: Any
    """Joint damping [N m s/rad], shape (7,): v = tau_ext / damping."""


def _viscous_defaults(model, dt):
    return ViscousGains(damping=jnp.full(7, 20.0, model.dtype))


def _viscous_command(model, config, gains, state, sample):
    tau_ext = sample.terms.bias - sample.tau  # the direct estimate of the hand's torque
    v = jnp.clip(tau_ext / gains.damping, -0.3, 0.3)
    return state._replace(tau_ext=tau_ext, qd_cmd=v), v


VISCOUS = control_law.ControlLaw(
    name="viscous", summary="a test law: joint speeds proportional to the hand's torque", gains_type=ViscousGains,
    default_gains=_viscous_defaults,
    validate=lambda g: control_law.check_fields(g, {"damping": (7,)}, VISCOUS.bounds),
    command=_viscous_command,
    bounds={"damping": control_law.Bound(1.0, 100.0, "N m s/rad", "a test")}, shapes={"damping": (7,)},
    zero_s=None, needs_bias=lambda config: True,
)


def test_a_registered_law_drags_the_simulated_arm(monkeypatch):
    """The registered law through ``run_loop`` on the SimArm (XLA): the scripted hand pulls the tool and the law's
    joint speeds move it after the hand (more than 1 cm), with no stop."""
    from gen3jax.robot.sim_arm import SimArm
    from gen3jax.runtime.controller import make_controller
    from gen3jax.runtime.loop import LoopConfig, run_loop

    monkeypatch.setitem(laws.LAWS, "viscous", VISCOUS)
    model = gen3()
    config = ControllerConfig(mode="viscous")
    arm = SimArm(model, hand="pull", backend="xla")
    result = run_loop(arm, make_controller(model, config, backend="xla"), VISCOUS.default_gains(model, config.dt),
                      LoopConfig(rate_hz=1000.0, duration_s=1.0))
    assert result.stop_reason is None
    W_p_T = np.asarray(result.log["tool_position"])
    assert np.linalg.norm(W_p_T[-1] - W_p_T[0]) > 0.01


@pytest.mark.slow
def test_a_registered_law_runs_in_the_loop_and_in_mjx_alike(monkeypatch, tmp_path):
    """One record and one registry entry: the same law, through ``controller_step``, on ``run_loop`` with the CPU
    SimArm and in the batched MJX rollout, agrees to 1e-9 (the tolerance of the MJX parity test: float64 rounding
    of two dynamics implementations over 600 closed-loop steps), and the hand moved the arm (so the comparison is
    not of an arm at rest). Its gains round-trip through a gains file of kind ``"viscous"``."""
    monkeypatch.setitem(laws.LAWS, "viscous", VISCOUS)
    model = gen3()
    config = ControllerConfig(mode="viscous")
    gains = VISCOUS.default_gains(model, config.dt)
    save_gains(tmp_path / "viscous.json", gains)
    loaded, _ = load_gains(tmp_path / "viscous.json", dtype=model.dtype)
    assert isinstance(loaded, ViscousGains)
    cfg = mjx_rollout.RolloutConfig(n_steps=600, max_delay=3, controller=config)
    scn = scenarios.sample(scenarios.QUICK, 1, 3, model)
    _, rec = mjx_rollout.simulate(mjx_rollout.make_plant(model), cfg, gains, scn)
    ref = cpu_rollout(model, cfg, gains, scn, 0, step=make_step(model, config))
    for field in ("q", "cmd"):
        np.testing.assert_allclose(np.asarray(getattr(rec, field)[0]), getattr(ref, field), rtol=0, atol=1e-9,
                                   err_msg=field)
    assert np.abs(ref.cmd).max() > 0.01 and np.abs(ref.W_p_T - ref.W_p_T[0]).max() > 1e-3
