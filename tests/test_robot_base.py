"""The robot protocols (gen3jax.robot.base): what the loop uses of a robot, declared, and the two backends
implementing it: SimArm a SimulatedRobot, KortexArm (through the stand-in kortex_api) a Robot of hardware."""

import numpy as np
import pytest

from gen3jax.robot.base import Robot, SimulatedRobot
from gen3jax.robot.kortex import MODES, KortexArm
from gen3jax.robot.kortex_limits import RATE_RANGE_HZ
from gen3jax.robot.sim_arm import SimArm

CALLS = ("read", "command_velocity", "command_torque", "stop", "fast_stop", "set_control_period", "open", "close")


def assert_robot(robot, model):
    """The attributes and calls of :class:`Robot`, with the types the loop relies on."""
    assert isinstance(robot, Robot)
    assert robot.model is model and isinstance(robot.dt, float) and robot.dt > 0
    bounds = robot.rate_range_hz
    assert bounds is None or (len(bounds) == 2 and 0 < bounds[0] <= bounds[1])
    assert robot.mode is None or isinstance(robot.mode, str)
    assert robot.backend in (None, "native", "xla")
    assert all(callable(getattr(robot, name)) for name in CALLS)


def test_the_simulated_arm_is_a_simulated_robot(model):
    arm = SimArm(model, hand="push", seed=0, backend="xla")
    assert_robot(arm, model)
    assert isinstance(arm, SimulatedRobot) and arm.backend == "xla" and arm.mode is None
    for _ in range(5):
        arm.step()
    for value in (arm.hand_force, arm.hand_target(), arm.tool_position()):
        assert value.shape == (3,) and np.all(np.isfinite(value))
    assert isinstance(arm.hand_attached, bool)
    fb = arm.read()
    assert fb.q.shape == fb.qd.shape == fb.tau.shape == (7,) and fb.t == pytest.approx(5 * arm.dt)


def test_the_kortex_arm_is_a_robot_of_hardware(standin, model):
    device = standin.Gen3Device(SimArm(model, hand="none", seed=0, backend="xla"), feedback_period_ms=5)
    for mode in MODES:
        arm = KortexArm(model, mode=mode, clock=device.clock)
        assert_robot(arm, model)
        assert not isinstance(arm, SimulatedRobot)
        assert arm.mode == mode and arm.rate_range_hz == RATE_RANGE_HZ[mode] and arm.backend is None
    arm = KortexArm(model, clock=device.clock)
    arm.set_control_period(0.025)
    with arm:
        fb = arm.read()
        assert fb.q.shape == fb.qd.shape == fb.tau.shape == (7,) and fb.fault == 0
        np.testing.assert_allclose(fb.q, device.sim.true_state()[0], atol=1e-4)  # float32 degrees on the wire


def test_a_simulated_robot_must_declare_its_ground_truth():
    class ClockOnly(SimulatedRobot):  # a clock, but no hand or tool readings
        def read(self):
            raise AssertionError

        def command_velocity(self, qd):
            raise AssertionError

        def command_torque(self, tau):
            raise AssertionError

        def stop(self):
            pass

        def step(self):
            pass

    with pytest.raises(TypeError, match="hand_attached, hand_force, hand_target, tool_position"):
        ClockOnly()
