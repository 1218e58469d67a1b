"""Stand-in for kortex_api.autogen.client_stubs.BaseClientRpc (the calls the backend makes)."""

from kortex_api.autogen.client_stubs._stub import _Client


class BaseClient(_Client):
    def SetServoingMode(self, servoingmodeinformation, deviceId=0, options=None):
        self.call("SetServoingMode", options, lambda d: d.set_servoing_mode(servoingmodeinformation))

    def GetServoingMode(self, deviceId=0, options=None):
        return self.call("GetServoingMode", options, lambda d: d.get_servoing_mode())

    def SendJointSpeedsCommand(self, jointspeeds, deviceId=0, options=None):
        self.call("SendJointSpeedsCommand", options, lambda d: d.send_joint_speeds(jointspeeds))

    def Stop(self, deviceId=0, options=None):
        self.call("Stop", options, lambda d: d.stop())

    def ApplyEmergencyStop(self, deviceId=0, options=None):
        self.call("ApplyEmergencyStop", options, lambda d: d.apply_emergency_stop())

    def ClearFaults(self, deviceId=0, options=None):
        self.call("ClearFaults", options, lambda d: d.clear_faults())
