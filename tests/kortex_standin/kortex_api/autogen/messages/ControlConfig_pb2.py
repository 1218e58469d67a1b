"""Stand-in for kortex_api.autogen.messages.ControlConfig_pb2 (Kinova.Api.ControlConfig): kinematic limits."""

from kortex_api._messages import FLOAT, EnumType, Message

ControlMode = EnumType("ControlMode", {
    "UNSPECIFIED_CONTROL_MODE": 0,
    "ANGULAR_JOYSTICK": 1,
    "CARTESIAN_JOYSTICK": 2,
    "ANGULAR_TRAJECTORY": 4,
    "CARTESIAN_TRAJECTORY": 5,
    "CARTESIAN_ADMITTANCE": 6,
    "JOINT_ADMITTANCE": 7,
    "NULL_SPACE_ADMITTANCE": 8,
    "FORCE_CONTROL": 10,
    "FORCE_CONTROL_MOTION_RESTRICTED": 11,
    "CARTESIAN_WAYPOINT_TRAJECTORY": 12,
    "IDLE": 13,
})
globals().update(ControlMode.items())


class ControlModeInformation(Message):
    FIELDS = {"control_mode": ControlMode}


class KinematicLimits(Message):
    FIELDS = {
        "control_mode": ControlMode,
        "twist_linear": FLOAT,  # m/s
        "twist_angular": FLOAT,  # deg/s
        "joint_speed_limits": [FLOAT],  # deg/s, one per actuator
        "joint_acceleration_limits": [FLOAT],  # deg/s^2
    }


class KinematicLimitsList(Message):
    FIELDS = {"kinematic_limits_list": [KinematicLimits]}
