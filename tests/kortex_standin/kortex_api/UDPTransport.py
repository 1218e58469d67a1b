"""Stand-in for kortex_api.UDPTransport."""

from kortex_api._transport import _Transport


class UDPTransport(_Transport):
    LINK, PORT = "udp", 10001
