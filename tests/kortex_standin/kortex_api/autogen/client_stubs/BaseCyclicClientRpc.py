"""Stand-in for kortex_api.autogen.client_stubs.BaseCyclicClientRpc."""

from kortex_api.autogen.client_stubs._stub import _Client


class BaseCyclicClient(_Client):
    LINK = "udp"

    def Refresh(self, command, deviceId=0, options=None):
        return self.call("Refresh", options, lambda d: d.refresh(command, options))

    def RefreshFeedback(self, deviceId=0, options=None):
        return self.call("RefreshFeedback", options, lambda d: d.refresh_feedback(options))
