"""Stand-in for kortex_api.autogen.client_stubs.ControlConfigClientRpc (the kinematic limits)."""

from kortex_api.autogen.client_stubs._stub import _Client


class ControlConfigClient(_Client):
    def GetKinematicHardLimits(self, deviceId=0, options=None):
        return self.call("GetKinematicHardLimits", options, lambda d: d.kinematic_limits(None))

    def GetKinematicSoftLimits(self, controlmodeinformation, deviceId=0, options=None):
        mode = controlmodeinformation.control_mode
        return self.call("GetKinematicSoftLimits", options, lambda d: d.kinematic_limits(mode))
