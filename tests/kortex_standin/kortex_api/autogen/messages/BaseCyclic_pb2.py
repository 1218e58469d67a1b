"""Stand-in for kortex_api.autogen.messages.BaseCyclic_pb2 (Kinova.Api.BaseCyclic)."""

from kortex_api._messages import FLOAT, UINT32, Message
from kortex_api.autogen.messages.Common_pb2 import ArmState


class ActuatorCommand(Message):
    FIELDS = {
        "command_id": UINT32,
        "flags": UINT32,
        "position": FLOAT,  # deg
        "velocity": FLOAT,  # deg/s
        "torque_joint": FLOAT,  # N m
        "current_motor": FLOAT,  # A
    }


class Command(Message):
    FIELDS = {"frame_id": UINT32, "actuators": [ActuatorCommand]}


class ActuatorFeedback(Message):
    FIELDS = {
        "command_id": UINT32,
        "status_flags": UINT32,
        "jitter_comm": UINT32,
        "position": FLOAT,  # deg, [0, 360)
        "velocity": FLOAT,  # deg/s
        "torque": FLOAT,  # N m, opposite to the actuator direction
        "current_motor": FLOAT,
        "voltage": FLOAT,
        "temperature_motor": FLOAT,
        "temperature_core": FLOAT,
        "fault_bank_a": UINT32,
        "fault_bank_b": UINT32,
        "warning_bank_a": UINT32,
        "warning_bank_b": UINT32,
    }


class BaseFeedback(Message):
    FIELDS = {
        "active_state_connection_identifier": UINT32,
        "active_state": ArmState,
        "arm_voltage": FLOAT,
        "arm_current": FLOAT,
        "fault_bank_a": UINT32,
        "fault_bank_b": UINT32,
        "warning_bank_a": UINT32,
        "warning_bank_b": UINT32,
    }


class Feedback(Message):
    FIELDS = {"frame_id": UINT32, "base": BaseFeedback, "actuators": [ActuatorFeedback]}
