"""Stand-in for kortex_api.autogen.messages.DeviceManager_pb2 (Kinova.Api.DeviceManager)."""

from kortex_api._messages import Message
from kortex_api.autogen.messages.Common_pb2 import DeviceHandle


class DeviceHandles(Message):
    FIELDS = {"device_handle": [DeviceHandle]}
