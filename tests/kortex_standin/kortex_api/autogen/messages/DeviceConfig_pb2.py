"""Stand-in for kortex_api.autogen.messages.DeviceConfig_pb2 (Kinova.Api.DeviceConfig): versions, serial."""

from kortex_api._messages import STRING, UINT32, Message


class FirmwareVersion(Message):
    FIELDS = {"firmware_version": UINT32}  # major << 16 | minor << 8 | patch


class SerialNumber(Message):
    FIELDS = {"serial_number": STRING}
