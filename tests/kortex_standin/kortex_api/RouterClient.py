"""Stand-in for kortex_api.RouterClient: RouterClient and RouterClientSendOptions."""


class RouterClientSendOptions:
    def __init__(self):
        self.andForget = False
        self.delay_ms = 0
        self.timeout_ms = 10000

    def getTimeoutInSecond(self):
        return self.timeout_ms / 1000


class RouterClient:
    def __init__(self, transport, errorCallback=None):
        self.transport = transport
        self.errorCallback = errorCallback

    @property
    def device(self):
        if not self.transport.connected:
            self.transport.send_on_closed_link()
        return self.transport.device

    @property
    def link(self) -> str:
        return self.transport.LINK
