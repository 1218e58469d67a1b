"""Stand-in for kortex_api.autogen.messages.Base_pb2 (Kinova.Api.Base): the messages the backend uses."""

from kortex_api._messages import FLOAT, UINT32, EnumType, Message

ServoingMode = EnumType("ServoingMode", {
    "UNSPECIFIED_SERVOING_MODE": 0,
    "MULTI_LEVEL_SERVOING": 1,
    "SINGLE_LEVEL_SERVOING": 2,
    "LOW_LEVEL_SERVOING": 3,
    "BYPASS_SERVOING": 4,
})
globals().update(ServoingMode.items())


class ServoingModeInformation(Message):
    FIELDS = {"servoing_mode": ServoingMode}


class JointSpeed(Message):
    FIELDS = {"joint_identifier": UINT32, "value": FLOAT, "duration": UINT32}  # value [deg/s]


class JointSpeeds(Message):
    FIELDS = {"joint_speeds": [JointSpeed], "duration": UINT32}


class ActuatorInformation(Message):
    FIELDS = {"count": UINT32}
