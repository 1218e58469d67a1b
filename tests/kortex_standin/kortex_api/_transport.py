"""Shared part of the stand-in transports: connect to a registered device by IP and port.

Like Kinova's transports: ``disconnect()`` takes ``Gen3Device.disconnect_s`` (the real one joins a
receive thread that waits in a 0.5 s ``select``), and a call on a closed link prints the socket error
to stdout (the real TCPTransport's ``print(ex)``) before raising it.
"""

import errno
import time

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
            if self.device.disconnect_s:
                time.sleep(self.device.disconnect_s)
            self.device.log(f"{type(self).__name__}.disconnect")
            self.device.links.pop(self.LINK, None)
        self.connected = False

    def send_on_closed_link(self):
        """What a send on a closed socket does: print the error to stdout, then raise it."""
        error = OSError(errno.EBADF, "Bad file descriptor")
        print(error)
        if self.device is not None:
            self.device.log(f"{type(self).__name__}.send after disconnect")
        raise error
