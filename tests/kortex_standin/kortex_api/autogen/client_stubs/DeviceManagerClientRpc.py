"""Stand-in for kortex_api.autogen.client_stubs.DeviceManagerClientRpc."""

from kortex_api.autogen.client_stubs._stub import _Client


class DeviceManagerClient(_Client):
    def ReadAllDevices(self, deviceId=0, options=None):
        return self.call("ReadAllDevices", options, lambda d: d.device_handles())
