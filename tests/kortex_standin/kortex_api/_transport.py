"""Shared part of the stand-in transports: connect to a registered device by IP and port."""

from kortex_api._device import DEVICES


class _Transport:
    LINK = ""
    PORT = 0

    def __init__(self):
        self.device = None
        self.connected = False

    def connect(self, ip: str, port: int) -> None:
        device = DEVICES.get(ip)
        if device is None or port != self.PORT:
            raise ConnectionRefusedError(f"{type(self).__name__}: nothing answers at {ip}:{port}")
        self.device, self.connected = device, True
        device.links[self.LINK] = {"port": port, "session": False}
        device.log(f"{type(self).__name__}.connect", ip, port)

    def disconnect(self) -> None:
        if self.device is not None:
            self.device.log(f"{type(self).__name__}.disconnect")
            self.device.links.pop(self.LINK, None)
        self.connected = False
