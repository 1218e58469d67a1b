"""The Kortex backend against a stand-in kortex_api (tests/kortex_standin) backed by the simulated arm.

The stand-in has the module paths, signatures and message fields of Kinova's kortex_api and logs
every call in order (``device.events``); its arm is gen3jax's SimArm with Kortex units at the wire
(degrees 0-360, deg/s, reversed measured-torque sign).
"""

from __future__ import annotations

import math
import pathlib
import subprocess
import sys

import mujoco
import numpy as np
import pytest

from gen3jax.model import gen3
from gen3jax.robot.kortex import KortexArm, TorqueOffsetError
from gen3jax.robot.kortex_session import KortexNotInstalledError
from gen3jax.robot.sim_arm import SimArm
from gen3jax.sim.sensors import SensorParams
from gen3jax.types import FAULT_ARM, FAULT_NAN, FAULT_STALE, SafetyError
from gen3jax.units import (
    joint_torque_to_kortex,
    kortex_deg_to_rad,
    kortex_speed_to_rad,
    kortex_torque_to_joint,
    rad_to_kortex_deg,
    rad_to_kortex_speed,
)

STANDIN = pathlib.Path(__file__).resolve().parent / "kortex_standin"
F32_DEG = 360.0 * 2.0**-23  # float32 resolution of a Kortex position near 360 deg
POSITION_MODES = [("SetControlMode", d, "POSITION") for d in range(1, 8)]
CLOSE_TAIL = [
    ("SetServoingMode", "SINGLE_LEVEL_SERVOING"),
    ("CloseSession", "tcp", 1000),
    ("CloseSession", "udp", 1000),
    ("TCPTransport.disconnect",),
    ("UDPTransport.disconnect",),
]


def _drop_standin_modules():
    for name in [m for m in sys.modules if m == "kortex_api" or m.startswith("kortex_api.")]:
        del sys.modules[name]


@pytest.fixture
def standin(monkeypatch):
    """``import kortex_api`` resolves to the stand-in for this test; yields its ``_device`` module."""
    _drop_standin_modules()
    monkeypatch.syspath_prepend(str(STANDIN))
    import kortex_api._device as device_module

    yield device_module
    device_module.DEVICES.clear()
    _drop_standin_modules()


@pytest.fixture(scope="module")
def model():
    return gen3()


NO_NOISE = SensorParams(noise_std=0.0, offset_std=0.0)


def sim_arm(model, q0="home", **kw):
    """A SimArm nobody touches (the default simulated hand would push the arm)."""
    return SimArm(model, q0=q0, hand="none", seed=0, **kw)


@pytest.fixture
def device(standin, model):
    """A stand-in Gen3 at 192.168.1.10 (admin/admin) whose arm is a SimArm at home.

    High-level reads advance it 5 ms (not the 25 ms of a 40 Hz loop) to keep the tests fast.
    """
    return standin.Gen3Device(sim_arm(model), feedback_period_ms=5)


def make_arm(device, model, mode="high_level", **kw) -> KortexArm:
    return KortexArm(model, mode=mode, clock=device.clock, **kw)


def events_after(device, start: int):
    return device.events[start:]


def assert_exit_sequence(device, start: int, low_level: bool):
    """From event ``start`` on: zero speed, POSITION x7 (low level), SINGLE_LEVEL, close, disconnect."""
    tail = events_after(device, start)
    if low_level:
        assert tail[0][0] == "Refresh", tail
        zero = device.commands[-1]
        assert [a.velocity for a in zero.actuators] == [0.0] * 7
        assert tail[1:] == POSITION_MODES + CLOSE_TAIL, tail
    else:
        assert tail[0] == ("SendJointSpeedsCommand", tuple((i, 0.0, 0) for i in range(7))), tail
        assert tail[1:] == [("Stop",)] + CLOSE_TAIL, tail


# ------------------------------------------------------------------------------------ units and signs
def test_unit_conversions_round_trip():
    rng = np.random.default_rng(0)
    q = rng.uniform(-np.pi, np.pi, 1000)
    deg = rad_to_kortex_deg(q)
    assert np.all((deg >= 0.0) & (deg < 360.0))
    np.testing.assert_allclose(kortex_deg_to_rad(deg), q, rtol=0, atol=1e-12)
    # Kortex's wrap: 359 deg is -1 deg, 180 deg is +pi (the half-open interval (-pi, pi]).
    np.testing.assert_allclose(kortex_deg_to_rad([359.0, 180.0, 0.0]), [-np.pi / 180, np.pi, 0.0], atol=1e-12)
    np.testing.assert_allclose(rad_to_kortex_deg([-np.pi / 2, -np.pi]), [270.0, 180.0], atol=1e-12)
    qd = rng.normal(size=7)
    np.testing.assert_allclose(kortex_speed_to_rad(rad_to_kortex_speed(qd)), qd, rtol=1e-15)
    np.testing.assert_allclose(rad_to_kortex_speed([1.0]), [180.0 / np.pi])
    tau = rng.normal(size=7)
    np.testing.assert_array_equal(joint_torque_to_kortex(tau), -tau)
    np.testing.assert_array_equal(kortex_torque_to_joint(joint_torque_to_kortex(tau)), tau)


def test_feedback_matches_the_simulated_arm_through_kortex_units(standin, model):
    device = standin.Gen3Device(sim_arm(model, sensor=NO_NOISE), feedback_period_ms=5)
    with make_arm(device, model) as arm:
        fb = arm.read()
        raw = device.answers[-1]
        pos = np.array([a.position for a in raw.actuators])
        assert np.all((pos >= 0.0) & (pos < 360.0))  # the wire carries Kortex degrees
        np.testing.assert_allclose(pos, device.sim.read_kortex().q_deg, atol=F32_DEG)
        # Against MuJoCo's own state (not through gen3jax.units): positions modulo 2 pi, speeds.
        q_true, qd_true = device.sim.true_state()
        np.testing.assert_allclose(np.angle(np.exp(1j * (fb.q - q_true))), 0.0, atol=np.deg2rad(F32_DEG))
        assert np.all((fb.q > -np.pi) & (fb.q <= np.pi))
        np.testing.assert_allclose(fb.qd, qd_true, atol=1e-6)
        # The wire torque has Kortex's reversed sign; the backend's is along the joint axes: the arm,
        # held still by its servo, measures its gravity torque G(q).
        np.testing.assert_allclose([a.torque for a in raw.actuators], -fb.tau, atol=1e-5, rtol=1e-6)
        data = mujoco.MjData(device.sim.mj_model)  # G(q) from MuJoCo: the bias force at rest
        data.qpos[:] = q_true
        mujoco.mj_forward(device.sim.mj_model, data)
        G = data.qfrc_bias.copy()
        np.testing.assert_allclose(fb.tau, G, atol=0.5)
        assert np.abs(G).max() > 5.0  # a sign error would be caught
        assert fb.fault == 0


# --------------------------------------------------------------------------------------- installation
def test_missing_kortex_api_names_the_install_steps(monkeypatch, model):
    monkeypatch.setitem(sys.modules, "kortex_api", None)  # import kortex_api -> ImportError
    arm = KortexArm(model)
    with pytest.raises(ImportError) as info:
        with arm:
            pass
    assert isinstance(info.value, KortexNotInstalledError)
    text = str(info.value)
    for needle in ("pip install protobuf==3.20.3", "pip install --no-deps", "kortex_api-", ".whl",
                   "not on PyPI", "`kortex`", "`proto-kortex`", "unrelated"):
        assert needle in text, needle
    with pytest.raises(RuntimeError, match="not open"):
        arm.read()


def test_kortex_api_is_imported_lazily():
    # With an importable kortex_api on the path, importing the backend still does not import it.
    code = ("import sys; sys.path.insert(0, sys.argv[1]); import gen3jax.robot.kortex; "
            "import kortex_api; print('kortex_api.TCPTransport' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code, str(STANDIN)], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_bad_arguments_raise_at_once(model):
    with pytest.raises(ValueError, match="mode"):
        KortexArm(model, mode="cartesian")
    with pytest.raises(ValueError, match="stale_timeout_s"):
        KortexArm(model, stale_timeout_s=0.0)


def test_bad_credentials_leave_nothing_connected(standin, model):
    device = standin.Gen3Device(sim_arm(model), password="secret")
    with pytest.raises(Exception, match="credentials"):
        make_arm(device, model).open()
    assert device.events[-1] == ("TCPTransport.disconnect",)
    assert device.links == {}


@pytest.mark.parametrize("mode", ["high_level", "low_level_torque"])
def test_open_refuses_an_arm_in_fault_and_cleans_up(device, model, mode):
    device.inject_fault(base_bank_a=0x2)
    with pytest.raises(SafetyError, match="cannot start servoing: the arm reports a fault"):
        make_arm(device, model, mode=mode).open()
    assert ("SetServoingMode", "LOW_LEVEL_SERVOING") not in device.events
    assert device.events[-5:] == CLOSE_TAIL
    assert device.links == {}


def test_open_retries_feedback_then_gives_up(device, model):
    device.timeouts = 2  # two lost answers: the third RefreshFeedback starts the arm
    with make_arm(device, model) as arm:
        assert arm.missed_frames == 2
        assert arm.read().fault == 0
    device.timeouts = 3
    with pytest.raises(SafetyError, match="3 RefreshFeedback calls failed"):
        make_arm(device, model).open()
    assert device.links == {}


# ----------------------------------------------------------------------------------------- high level
def test_high_level_sends_joint_speeds_in_deg_s(device, model):
    qd = np.array([0.1, -0.2, 0.3, -0.4, 0.5, -0.6, 0.7])
    with make_arm(device, model) as arm:
        assert device.events[4:7] == [("ReadAllDevices",), ("RefreshFeedback", 20),
                                      ("SetServoingMode", "SINGLE_LEVEL_SERVOING")]
        arm.read()
        arm.command_velocity(qd)
        name, entries = device.events[-1]
        assert name == "SendJointSpeedsCommand"
        assert [e[0] for e in entries] == list(range(7))  # joint_identifier 0..6
        np.testing.assert_allclose([e[1] for e in entries], np.rad2deg(qd), rtol=1e-6)  # deg/s
        assert [e[2] for e in entries] == [0] * 7  # duration 0: until the next command
        q0 = arm.read().q
        q1 = arm.read().q
        assert np.all(np.sign(q1 - q0)[np.abs(qd) > 0.2] == np.sign(qd)[np.abs(qd) > 0.2])
        arm.command_velocity(np.full(7, 10.0))  # clipped to the model's speed limits
        np.testing.assert_allclose([e[1] for e in device.events[-1][1]], np.rad2deg(model.qd_max), rtol=1e-6)
        start = len(device.events)
    assert_exit_sequence(device, start, low_level=False)


def test_high_level_nan_command_never_reaches_the_arm(device, model):
    with make_arm(device, model) as arm:
        arm.read()
        arm.command_velocity(np.full(7, 0.1))
        for bad in (np.full(7, np.nan), np.zeros(6), [0.1, 0.0, 0.0, np.inf, 0.0, 0.0, 0.0]):
            arm.resume()
            with pytest.raises(SafetyError):
                arm.command_velocity(bad)
            assert device.events[-3:] == [("SendJointSpeedsCommand", tuple((i, 0.0, 0) for i in range(7))),
                                          ("Stop",), ("SetServoingMode", "SINGLE_LEVEL_SERVOING")]
            with pytest.raises(SafetyError, match="resume"):
                arm.command_velocity(np.zeros(7))  # refused until resume()
    sent = [v for e in device.events if e[0] == "SendJointSpeedsCommand" for (_, v, _) in e[1]]
    assert all(math.isfinite(v) for v in sent)


def test_high_level_stale_feedback_stops_the_arm(device, model):
    with make_arm(device, model, stale_timeout_s=0.09) as arm:  # not a multiple of the 20 ms timeouts
        arm.command_velocity(np.full(7, 0.1))
        t_fresh = arm.read().t
        device.timeouts = 100  # every RefreshFeedback now times out after 20 ms
        faults = []
        while not faults or not faults[-1] & FAULT_STALE:
            fb = arm.read()
            faults.append(fb.fault)
            assert fb.t == t_fresh  # the last fresh sample, never a made-up one
        age = device.clock() - t_fresh
        assert arm.stale_timeout_s < age <= arm.stale_timeout_s + 0.020  # stopped within one read
        assert faults[:-1] == [0] * (len(faults) - 1)
        assert device.events[-3:] == [("SendJointSpeedsCommand", tuple((i, 0.0, 0) for i in range(7))),
                                      ("Stop",), ("SetServoingMode", "SINGLE_LEVEL_SERVOING")]
        with pytest.raises(SafetyError, match="stale"):
            arm.command_velocity(np.full(7, 0.1))
        assert arm.missed_frames == len(faults)


def test_high_level_arm_fault_stops_the_arm(device, model):
    with make_arm(device, model) as arm:
        arm.command_velocity(np.full(7, 0.1))
        device.inject_fault(base_bank_a=0x4)
        fb = arm.read()
        assert fb.fault & FAULT_ARM
        assert "base fault banks a=0x4" in arm.stop_reason
        assert device.events[-3][0] == "SendJointSpeedsCommand"
        assert all(v == 0.0 for _, v, _ in device.events[-3][1])
        with pytest.raises(SafetyError, match="fault"):
            arm.command_velocity(np.zeros(7))
        with pytest.raises(SafetyError, match="fault"):
            arm.resume()  # still in fault
        arm.clear_faults()
        arm.resume()
        arm.command_velocity(np.full(7, 0.05))
        assert device.events[-1][0] == "SendJointSpeedsCommand"


def test_emergency_stop_and_clear_faults(device, model):
    with make_arm(device, model) as arm:
        arm.command_velocity(np.full(7, 0.1))
        start = len(device.events)
        arm.emergency_stop()
        assert device.events[start] == ("ApplyEmergencyStop",)
        assert device.events[start + 1][0] == "SendJointSpeedsCommand"
        with pytest.raises(SafetyError, match="emergency"):
            arm.command_velocity(np.zeros(7))
        assert arm.read().fault & FAULT_ARM
        arm.clear_faults()
        assert device.events[-1] == ("ClearFaults",)
        arm.resume()
        assert arm.read().fault == 0


def test_exit_sequence_on_exception_in_the_with_block(device, model):
    with pytest.raises(ZeroDivisionError):
        with make_arm(device, model) as arm:
            arm.command_velocity(np.full(7, 0.1))
            start = len(device.events)
            _ = 1 / 0
    assert_exit_sequence(device, start, low_level=False)


# ------------------------------------------------------------------------------------------ low level
@pytest.mark.parametrize("mode", ["low_level_velocity", "low_level_torque"])
def test_low_level_start_mirrors_the_measurement(device, model, mode):
    with make_arm(device, model, mode=mode):
        names = [e[0] for e in device.events]
        i = names.index("SetServoingMode")
        assert device.events[i] == ("SetServoingMode", "LOW_LEVEL_SERVOING")
        assert device.events[i + 1] == ("Refresh", 0, 3)  # the first frame, 3 ms timeout
        control = "TORQUE" if mode == "low_level_torque" else "VELOCITY"
        assert device.events[i + 2:i + 9] == [("SetControlMode", d, control) for d in range(1, 8)]
        assert device.events[i + 9] == ("Refresh", 1, 3)  # fresh feedback once the actuators switched
        first, measured = device.commands[0], device.answers[0]
        assert [a.position for a in first.actuators] == [a.position for a in measured.actuators]
        assert [a.velocity for a in first.actuators] == [0.0] * 7
        expected = [-a.torque for a in measured.actuators] if mode == "low_level_torque" else [0.0] * 7
        np.testing.assert_allclose([a.torque_joint for a in first.actuators], expected, atol=1e-6)
        assert [a.flags for a in first.actuators] == [1] * 7


def test_low_level_frames_count_wrap_and_mirror(device, model):
    with make_arm(device, model, mode="low_level_velocity") as arm:
        # Start near the wrap (65535 -> 0) instead of running 65k cycles: the backend's counter and
        # the stand-in's record of the last frame both jump to 65532.
        arm._frame.command.frame_id = device.frame_id = 65532
        n0 = len(device.commands)
        qd = np.array([0.2, -0.1, 0.1, 0.0, 0.3, 0.0, -0.2])
        for _ in range(6):
            fb = arm.read()
            arm.command_velocity(qd)
        sent = device.commands[n0:]
        assert [c.frame_id for c in sent] == [65533, 65534, 65535, 0, 1, 2]
        for cmd in sent:
            assert [a.command_id for a in cmd.actuators] == [cmd.frame_id] * 7
            np.testing.assert_allclose([a.velocity for a in cmd.actuators], np.rad2deg(qd), rtol=1e-6)
        # Each frame's positions are the positions measured in the previous answer, exactly.
        answers = device.answers[-7:-1]
        for cmd, meas in zip(sent, answers, strict=True):
            assert [a.position for a in cmd.actuators] == [a.position for a in meas.actuators]
        assert fb.fault == 0
        assert device.protocol_errors == []
        start = len(device.events)
    assert_exit_sequence(device, start, low_level=True)
    assert device.protocol_errors == []


def test_low_level_torque_is_sent_along_the_joint_axes(device, model):
    with make_arm(device, model, mode="low_level_torque") as arm:
        tau = arm.read().tau + np.array([0.5, -0.5, 0.2, -0.2, 0.1, -0.1, 0.05])
        arm.command_torque(tau)
        np.testing.assert_allclose([a.torque_joint for a in device.commands[-1].actuators], tau, atol=1e-5)
        arm.command_torque(np.full(7, 1e3))  # clipped to the model's torque limits
        np.testing.assert_allclose([a.torque_joint for a in device.commands[-1].actuators], model.tau_max)
        with pytest.raises(SafetyError, match="not available"):
            arm.command_velocity(np.zeros(7))
        assert device.events[-8:] == POSITION_MODES + [("SetServoingMode", "SINGLE_LEVEL_SERVOING")]
        hold = [-a.torque for a in device.answers[-2].actuators]  # the zero-speed frame holds the load
        np.testing.assert_allclose([a.torque_joint for a in device.commands[-1].actuators], hold, atol=1e-5)


def _raise_keyboard_interrupt(event):
    raise KeyboardInterrupt


@pytest.mark.parametrize("how", ["normal", "exception", "keyboard_interrupt"])
def test_low_level_exit_sequence(device, model, how):
    from kortex_api.autogen.messages import ActuatorConfig_pb2, Base_pb2

    arm = make_arm(device, model, mode="low_level_velocity")
    mark = {}

    def run():
        with arm:
            arm.command_velocity(np.full(7, 0.1))
            mark["start"] = len(device.events)
            if how == "exception":
                raise RuntimeError("controller bug")
            if how == "keyboard_interrupt":
                device.before["Refresh"] = _raise_keyboard_interrupt  # Ctrl-C while waiting for the answer
                arm.command_velocity(np.full(7, 0.1))

    if how == "normal":
        run()
    else:
        with pytest.raises(KeyboardInterrupt if how == "keyboard_interrupt" else RuntimeError):
            run()
    start = mark["start"]
    if how == "keyboard_interrupt":
        assert device.events[start][0] == "Refresh"  # the interrupted frame
        # The zero-speed frame was interrupted too; the rest of the sequence still ran.
        assert device.events[start + 1][0] == "Refresh"
        assert device.events[start + 2:] == POSITION_MODES + CLOSE_TAIL
    else:
        assert_exit_sequence(device, start, low_level=True)
    assert device.links == {}
    assert device.servoing_mode == Base_pb2.SINGLE_LEVEL_SERVOING
    assert set(device.control_modes.values()) == {ActuatorConfig_pb2.POSITION}


def test_keyboard_interrupt_inside_the_stop_sequence_finishes_it(device, model):
    arm = make_arm(device, model, mode="low_level_torque")

    def interrupt(event):
        if event[1:] == (3, "POSITION"):
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        with arm:
            arm.command_torque(arm.read().tau)
            device.before["SetControlMode"] = interrupt
    names = [e for e in device.events if e[0] == "SetControlMode" and e[2] == "POSITION"]
    assert [e[1] for e in names] == list(range(1, 8))  # device 3 interrupted, 4..7 still switched
    assert device.events[-5:] == CLOSE_TAIL


def test_low_level_stale_feedback_stops_within_one_cycle(device, model):
    with make_arm(device, model, mode="low_level_velocity") as arm:
        for _ in range(3):
            arm.command_velocity(np.full(7, 0.1))
        t_fresh = arm.read().t
        device.timeouts = 1000  # every Refresh now times out after its 3 ms
        ages = []
        with pytest.raises(SafetyError, match="stale"):
            while True:
                arm.command_velocity(np.full(7, 0.1))
                ages.append(device.clock() - t_fresh)
        assert ages and max(ages) <= arm.stale_timeout_s
        assert device.clock() - t_fresh - 0.003 > arm.stale_timeout_s  # the cycle that crossed the limit
        refreshes = [e for e in device.events if e[:2] == ("Refresh", "timeout")]
        assert len(refreshes) == len(ages) + 2  # + the cycle that crossed + the zero-speed frame
        assert device.events[-8:] == POSITION_MODES + [("SetServoingMode", "SINGLE_LEVEL_SERVOING")]
        assert arm.missed_frames == len(refreshes)
        assert arm.read().fault & FAULT_STALE
        n = len(device.events)
        with pytest.raises(SafetyError, match="resume"):
            arm.command_velocity(np.zeros(7))
        assert len(device.events) == n  # refused without a call to the arm


def test_low_level_fault_flag_stops_the_arm(device, model):
    with make_arm(device, model, mode="low_level_velocity") as arm:
        arm.command_velocity(np.full(7, 0.1))
        device.inject_fault(actuator=3, bank_a=0x10)
        with pytest.raises(SafetyError, match="actuator 3 fault banks a=0x10"):
            arm.command_velocity(np.full(7, 0.1))
        assert device.events[-8:] == POSITION_MODES + [("SetServoingMode", "SINGLE_LEVEL_SERVOING")]
        assert arm.read().fault & FAULT_ARM


def test_low_level_arm_state_in_fault_stops_the_arm(device, model, standin):
    from kortex_api.autogen.messages import Common_pb2

    with make_arm(device, model, mode="low_level_torque") as arm:
        arm.command_torque(arm.read().tau)
        device.arm_state = Common_pb2.ARMSTATE_IN_FAULT
        with pytest.raises(SafetyError, match="ARMSTATE_IN_FAULT"):
            arm.command_torque(arm.read().tau)


def test_low_level_nan_command_never_reaches_the_arm(device, model):
    with make_arm(device, model, mode="low_level_velocity") as arm:
        arm.command_velocity(np.full(7, 0.1))
        n = len(device.commands)
        with pytest.raises(SafetyError, match="not finite"):
            arm.command_velocity(np.array([0.1, np.nan, 0.0, 0.0, 0.0, 0.0, 0.0]))
        assert len(device.commands) == n + 1  # only the zero-speed frame went out
        assert [a.velocity for a in device.commands[-1].actuators] == [0.0] * 7
        assert device.events[-8:] == POSITION_MODES + [("SetServoingMode", "SINGLE_LEVEL_SERVOING")]
    for cmd in device.commands:
        assert all(math.isfinite(a.velocity) and math.isfinite(a.position) for a in cmd.actuators)


def test_low_level_nan_feedback_stops_with_the_last_good_positions(device, model):
    with make_arm(device, model, mode="low_level_velocity") as arm:
        arm.command_velocity(np.full(7, 0.1))
        good = [a.position for a in device.answers[-1].actuators]

        def corrupt(msg):
            msg.actuators[2].position = float("nan")

        device.corrupt = corrupt
        with pytest.raises(SafetyError, match="not finite"):
            arm.command_velocity(np.full(7, 0.1))
        zero = device.commands[-1]
        assert [a.position for a in zero.actuators] == good
        assert [a.velocity for a in zero.actuators] == [0.0] * 7
        device.corrupt = None
        assert arm.read().fault & FAULT_NAN == 0


# ---------------------------------------------------------------------------------------- torque offset
def test_torque_offset_zeroing_refuses_away_from_the_candle_pose(device, model):
    with make_arm(device, model) as arm:
        with pytest.raises(TorqueOffsetError, match="candle"):
            arm.zero_torque_offsets()
    assert not [e for e in device.events if e[0] == "SetTorqueOffset"]


def test_torque_offset_zeroing_in_the_candle_pose(standin, model):
    device = standin.Gen3Device(sim_arm(model, q0="candle", sensor=NO_NOISE), feedback_period_ms=5)
    bias = np.array([0.8, -0.5, 0.3, 1.2, -0.2, 0.1, 0.05])
    device.sensor_bias[:] = bias
    with make_arm(device, model) as arm:
        tau_before = arm.read().tau
        arm.zero_torque_offsets()
        assert [e for e in device.events if e[0] == "SetTorqueOffset"] == [
            ("SetTorqueOffset", d, 0.0) for d in range(1, 8)]
        truth = -device.sim.read_kortex().tau_kortex  # the sensor without the stand-in's bias
        np.testing.assert_allclose(tau_before, truth - bias, atol=1e-3)  # the bias, in joint-axis sign
        np.testing.assert_allclose(arm.read().tau, 0.0, atol=0.05)  # zero torque in the candle pose
    with make_arm(device, model, mode="low_level_torque") as arm:
        with pytest.raises(TorqueOffsetError, match="low-level"):
            arm.zero_torque_offsets()
