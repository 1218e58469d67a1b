"""Stand-in for kortex_api.autogen.client_stubs.BaseClientRpc (the calls the backend makes)."""

from kortex_api.autogen.client_stubs._stub import _Client


class BaseClient(_Client):
    def SetServoingMode(self, servoingmodeinformation, deviceId=0, options=None):
        self.device.set_servoing_mode(servoingmodeinformation)

    def SendJointSpeedsCommand(self, jointspeeds, deviceId=0, options=None):
        self.device.send_joint_speeds(jointspeeds)

    def Stop(self, deviceId=0, options=None):
        self.device.stop()

    def ApplyEmergencyStop(self, deviceId=0, options=None):
        self.device.apply_emergency_stop()

    def ClearFaults(self, deviceId=0, options=None):
        self.device.clear_faults()
