"""Stand-in for kortex_api.autogen.client_stubs.DeviceConfigClientRpc (firmware version, serial number)."""

from kortex_api.autogen.client_stubs._stub import _Client


class DeviceConfigClient(_Client):
    def GetFirmwareVersion(self, deviceId=0, options=None):
        return self.call("GetFirmwareVersion", options, lambda d: d.firmware_version(deviceId))

    def GetSerialNumber(self, deviceId=0, options=None):
        return self.call("GetSerialNumber", options, lambda d: d.serial_number(deviceId))
