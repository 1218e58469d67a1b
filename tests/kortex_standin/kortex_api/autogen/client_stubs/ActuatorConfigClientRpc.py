"""Stand-in for kortex_api.autogen.client_stubs.ActuatorConfigClientRpc."""

from kortex_api.autogen.client_stubs._stub import _Client


class ActuatorConfigClient(_Client):
    def SetControlMode(self, controlmodeinformation, deviceId=0, options=None):
        self.call("SetControlMode", options, lambda d: d.set_control_mode(controlmodeinformation, deviceId))

    def SetTorqueOffset(self, torqueoffset, deviceId=0, options=None):
        self.call("SetTorqueOffset", options, lambda d: d.set_torque_offset(torqueoffset, deviceId))
