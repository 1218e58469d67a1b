"""Stand-in for kortex_api.autogen.messages.ActuatorConfig_pb2 (Kinova.Api.ActuatorConfig)."""

from kortex_api._messages import FLOAT, EnumType, Message

ControlMode = EnumType("ControlMode", {
    "NONE": 0,
    "POSITION": 1,
    "VELOCITY": 2,
    "TORQUE": 3,
    "CURRENT": 4,
    "CUSTOM": 5,
})
globals().update(ControlMode.items())


class ControlModeInformation(Message):
    FIELDS = {"control_mode": ControlMode}


class TorqueOffset(Message):
    FIELDS = {"torque_offset": FLOAT}
