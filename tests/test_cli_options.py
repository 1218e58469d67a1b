"""The options every command that moves the arm shares (gen3jax.cli.common): the tool or payload, the
compute backend, and the default drag mode; and that a declared tool reaches the controller and the arm.

The runs are stopped where the arm, the controller or the check would be built (spies that record what
they were given and raise :class:`Reached`), so no simulation runs here.
"""

import argparse
import json

import numpy as np
import pytest

from gen3jax.cli import build_parser, main
from gen3jax.cli.common import CommandError, Parser, add_payload_options, payload, payload_model, robot_from_args
from gen3jax.robot.base import SimulatedRobot
from gen3jax.sessions.identify import TOOL_FORMAT, TOOL_VERSION

MOVING = ("demo", "drag", "track", "teach", "replay")
"""Commands that run the loop or a simulation of the arm: tool, payload and backend options."""


class Reached(Exception):  # noqa: N818 (not an error: where the spy stops the run)
    """Raised by a spy: the run got as far as the spied constructor."""


def argv_of(command: str, tmp_path) -> list:
    return {"teach": ["teach", "--out", str(tmp_path / "t.npz")], "replay": ["replay", str(tmp_path / "r.npz")]}.get(
        command, [command])


@pytest.mark.parametrize("command", MOVING)
def test_defaults_of_the_commands_that_move_the_arm(command, tmp_path):
    args = build_parser().parse_args(argv_of(command, tmp_path))
    assert args.backend == "auto" and args.tool is None and args.payload_kg is None and args.payload_com is None
    if command in ("demo", "drag", "teach"):
        assert args.mode == "cartesian"
    assert payload(args) is None


def test_check_takes_the_tool_too():
    args = build_parser().parse_args(["check", "--robot", "192.0.2.1", "--payload-kg", "0.7"])
    assert payload(args).mass == 0.7 and tuple(payload(args).T_c) == (0.0, 0.0, 0.0)


def parse(*argv):
    p = Parser(prog="gen3jax x")
    add_payload_options(p)
    return p.parse_args(list(argv))


def test_payload_flags_make_the_model(model):
    m = payload_model(parse("--payload-kg", "1.25", "--payload-com", "0.01", "-0.02", "0.05"))
    assert float(m.payload_mass) == 1.25 and m.dtype == model.dtype
    np.testing.assert_array_equal(np.asarray(m.T_c_payload), [0.01, -0.02, 0.05])
    bare = payload_model(parse())
    assert float(bare.payload_mass) == 0.0


@pytest.mark.parametrize("argv, phrase", [
    (("--payload-com", "0", "0", "0.1"), "--payload-com needs --payload-kg"),
    (("--payload-kg", "1", "--payload-com", "0.8", "0.8", "0"), "within 1 m of the flange, got 1.13 m"),
    (("--tool", "/nonexistent/tool.json"), "--tool: tool file /nonexistent/tool.json"),
    (("--tool", "/nonexistent/tool.json", "--payload-com", "0", "0", "0"), "a tool file holds its own centre"),
])
def test_bad_payload_combinations_are_one_line(argv, phrase):
    with pytest.raises(CommandError) as err:
        payload(parse(*argv))
    assert phrase in str(err.value) and "\n" not in str(err.value) and err.value.status == 2


def tool_file(tmp_path, mass=0.8, com=(0.01, 0.0, 0.04)):
    path = tmp_path / "tool.json"
    path.write_text(json.dumps({"format": TOOL_FORMAT, "version": TOOL_VERSION, "mass_kg": mass, "com_m": list(com)}))
    return str(path)


@pytest.fixture
def spies(monkeypatch):
    """Record what the simulated arm, the real arm, the controllers, the runners and the check receive; the
    runners and the check stop the run (:class:`Reached`), after the controller and the arm were made."""
    import gen3jax.robot.kortex
    import gen3jax.robot.sim_arm
    import gen3jax.runtime.controller
    import gen3jax.runtime.loop
    import gen3jax.sessions.check
    import gen3jax.sessions.teach
    import gen3jax.sessions.track

    seen = {}

    class Arm:
        dt = 1e-3

        def __init__(self, model, **kwargs):
            seen["arm"] = (model, kwargs)

        def step(self):
            raise AssertionError("the spy arm never steps")

    SimulatedRobot.register(Arm)  # a simulated arm to the sessions (whole physics periods per control period)

    class RealArm:
        def __init__(self, model, **kwargs):
            seen["real_arm"] = (model, kwargs)

    def make_controller(model, config, backend="auto", **options):
        seen["controller"] = (model, config, backend)
        return "drag controller"

    def interrupt_controller(model, config, approach=True, *, params=None, backend="xla", **options):
        seen["controller"] = (model, config.controller, backend)
        return "interrupt controller", []

    def run_loop(robot, controller, gains, config, **kwargs):
        assert controller == "drag controller"
        raise Reached

    def run_interrupt(robot, model, config, params, duration_s, **kwargs):
        if kwargs.get("controller") is None:  # the real arm: made by the runner
            seen["controller"] = (model, config.controller, kwargs.get("backend"))
        raise Reached

    def run_check(ip, model=None, **kwargs):
        seen["check"] = model
        raise Reached

    monkeypatch.setattr(gen3jax.robot.sim_arm, "SimArm", Arm)
    monkeypatch.setattr(gen3jax.robot.kortex, "KortexArm", RealArm)
    monkeypatch.setattr(gen3jax.runtime.controller, "make_controller", make_controller)
    monkeypatch.setattr(gen3jax.runtime.loop, "run_loop", run_loop)
    for module in (gen3jax.sessions.track, gen3jax.sessions.teach):
        monkeypatch.setattr(module, "interrupt_controller", interrupt_controller)
        monkeypatch.setattr(module, "run_interrupt", run_interrupt)
    monkeypatch.setattr(gen3jax.sessions.check, "run_check", run_check)
    return seen


@pytest.fixture(scope="module")
def teach_file(tmp_path_factory):
    """A small valid teach file (a synthetic 1 kHz recording, processed)."""
    from gen3jax.control import teach, trajectory
    from gen3jax.model import gen3, pose

    model = gen3()
    t = np.arange(3000) * 1e-3
    u = np.clip(t - 1.0, 0.0, 1.0)
    q = pose("home") + (0.5 - 0.5 * np.cos(np.pi * u))[:, None] * 0.3
    qd = (0.5 * np.pi * np.sin(np.pi * u))[:, None] * 0.3 * np.ones(7)
    _, arrays, info = teach.process(model, teach.Recording(t, q, qd, np.zeros_like(q)), trajectory.limits(model))
    path = tmp_path_factory.mktemp("teach") / "r.npz"
    teach.save_teach(path, model, arrays, info, teach.ProcessConfig(), {"source": {"robot": "synthetic"}})
    return path


@pytest.mark.parametrize("command", MOVING)
@pytest.mark.parametrize("backend", ["xla", "native"])
def test_a_declared_payload_reaches_the_arm_and_the_controller(command, backend, spies, teach_file, tmp_path,
                                                               monkeypatch, jax_cache_kept):
    monkeypatch.chdir(tmp_path)
    argv = argv_of(command, tmp_path)
    if command == "replay":
        argv = ["replay", str(teach_file)]
    with pytest.raises(Reached):
        main([*argv, "--payload-kg", "1.5", "--payload-com", "0", "0.01", "0.06", "--backend", backend])
    arm_model, arm_kwargs = spies["arm"]
    controller_model, config, controller_backend = spies["controller"]
    for m in (arm_model, controller_model):
        assert float(m.payload_mass) == 1.5
        np.testing.assert_array_equal(np.asarray(m.T_c_payload), [0.0, 0.01, 0.06])
    assert arm_kwargs["backend"] == backend and controller_backend == backend
    if command in ("demo", "drag", "teach"):  # the drag controller (track, replay: the interrupt machine)
        assert config.mode == "cartesian"


def test_the_tool_file_reaches_the_real_arm_and_its_controller(spies, tmp_path, monkeypatch, jax_cache_kept):
    monkeypatch.setenv("GEN3JAX_CHECK_FILE", str(tmp_path / "checks.json"))
    with pytest.raises(Reached):
        main(["drag", "--robot", "192.0.2.1", "--skip-check", "--tool", tool_file(tmp_path), "--mode", "admittance",
              "--kortex-mode", "low_level_torque", "--backend", "xla"])
    (arm_model, arm_kwargs), (controller_model, config, backend) = spies["real_arm"], spies["controller"]
    assert float(arm_model.payload_mass) == 0.8 and controller_model is arm_model
    assert arm_kwargs["mode"] == "low_level_torque" and config.output == "torque" and backend == "xla"


def test_robot_from_args_builds_the_arm_of_the_flags(spies):
    model = object()
    robot_from_args(argparse.Namespace(robot=None, kortex_mode="high_level"), model, hand="none", seed=3)
    assert spies["arm"] == (model, {"hand": "none", "seed": 3}) and "real_arm" not in spies
    robot_from_args(argparse.Namespace(robot="192.0.2.1", kortex_mode="low_level_velocity"), model)
    assert spies["real_arm"] == (model, {"ip": "192.0.2.1", "mode": "low_level_velocity"})


def test_track_builds_its_real_arm_from_the_flags(spies, tmp_path, monkeypatch, jax_cache_kept):
    monkeypatch.setenv("GEN3JAX_CHECK_FILE", str(tmp_path / "checks.json"))
    with pytest.raises(Reached):
        main(["track", "--robot", "192.0.2.1", "--skip-check", "--kortex-mode", "low_level_velocity",
              "--backend", "xla"])
    arm_model, arm_kwargs = spies["real_arm"]
    assert arm_kwargs == {"ip": "192.0.2.1", "mode": "low_level_velocity"} and float(arm_model.payload_mass) == 0.0


def test_check_compares_with_the_declared_tool(spies, tmp_path, jax_cache_kept):
    with pytest.raises(Reached):
        main(["check", "--robot", "192.0.2.1", "--tool", tool_file(tmp_path, mass=1.1)])
    assert float(spies["check"].payload_mass) == 1.1


TODAY_KEYS = ("effort_Ns", "peak_force_N", "tracking_rms_m", "drift_m", "stop_time_s", "oscillation_index",
              "oscillation_signal", "oscillation_index_qd", "limit_violations", "cycle_median_us", "cycle_p99_us",
              "overruns", "n_cycles", "stop_reason", "mode", "robot", "rate_hz", "realtime", "plot")
"""The keys of ``gen3jax demo --json`` before the Cartesian default (they stay)."""


@pytest.mark.slow
def test_demo_json_keeps_its_keys_and_adds_the_feel_figures(tmp_path, monkeypatch, capsys, jax_cache_kept):
    """1.5 s of the demo's hand path (XLA): gripped at 0.5 s, not yet let go, so the release figures are null."""
    from gen3jax.sessions.drag import FEEL_KEYS

    monkeypatch.chdir(tmp_path)
    assert main(["demo", "--json", "--duration", "1.5", "--backend", "xla", "--out", str(tmp_path / "d.png")]) == 0
    report = json.loads(capsys.readouterr().out)
    assert set(TODAY_KEYS) | set(FEEL_KEYS) <= set(report)
    assert report["mode"] == "cartesian" and report["robot"] == "SimArm" and report["backend"] == "xla"
    assert report["release_motion_m"] is None and report["mean_force_N"] > 0.0
    assert (tmp_path / "d.png").stat().st_size > 20_000
