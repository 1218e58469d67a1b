"""Stand-in for kortex_api.autogen.messages.Common_pb2 (Kinova.Api.Common): the enums the backend reads."""

from kortex_api._messages import UINT32, EnumType, Message

ArmState = EnumType("ArmState", {
    "ARMSTATE_UNSPECIFIED": 0,
    "ARMSTATE_BASE_INITIALIZATION": 1,
    "ARMSTATE_IDLE": 2,
    "ARMSTATE_INITIALIZATION": 3,
    "ARMSTATE_IN_FAULT": 4,
    "ARMSTATE_MAINTENANCE": 5,
    "ARMSTATE_SERVOING_LOW_LEVEL": 6,
    "ARMSTATE_SERVOING_READY": 7,
    "ARMSTATE_SERVOING_PLAYING_SEQUENCE": 8,
    "ARMSTATE_SERVOING_MANUALLY_CONTROLLED": 9,
    "ARMSTATE_RESERVED": 255,
})
DeviceTypes = EnumType("DeviceTypes", {
    "UNSPECIFIED_DEVICE_TYPE": 0,
    "BASE": 1,
    "VISION": 2,
    "BIG_ACTUATOR": 3,
    "SMALL_ACTUATOR": 4,
    "INTERCONNECT": 5,
    "GRIPPER": 6,
})
globals().update(ArmState.items())
globals().update(DeviceTypes.items())


class DeviceHandle(Message):
    FIELDS = {"device_type": DeviceTypes, "device_identifier": UINT32, "order": UINT32, "permission": UINT32}
