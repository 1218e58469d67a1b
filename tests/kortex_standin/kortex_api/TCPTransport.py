"""Stand-in for kortex_api.TCPTransport."""

from kortex_api._transport import _Transport


class TCPTransport(_Transport):
    LINK, PORT = "tcp", 10000
