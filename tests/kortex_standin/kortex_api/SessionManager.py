"""Stand-in for kortex_api.SessionManager."""

from kortex_api.Exceptions.KServerException import KServerException
from kortex_api.RouterClient import RouterClientSendOptions


class SessionManager:
    def __init__(self, router):
        self.router = router

    def CreateSession(self, createSessionInfo, options=None):
        options = options if options is not None else RouterClientSendOptions()
        device, link = self.router.device, self.router.link
        device.before_call("CreateSession", options)
        info = createSessionInfo.copy()
        device.log("CreateSession", link, info.username, info.session_inactivity_timeout,
                   info.connection_inactivity_timeout)
        if (info.username, info.password) != device.credentials:
            raise KServerException("CreateSession: bad credentials")
        device.links[link]["session"] = True
        device.links[link]["session_info"] = info

    def CloseSession(self, options=None):
        options = options if options is not None else RouterClientSendOptions()
        device, link = self.router.device, self.router.link
        device.before_call("CloseSession", options)
        device.log("CloseSession", link, options.timeout_ms)
        device.links[link]["session"] = False
