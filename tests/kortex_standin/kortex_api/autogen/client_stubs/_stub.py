"""Shared part of the stand-in service clients: which link a service must use, and every call's options.

Like the real stubs, a call without ``options`` waits the default 10 s of ``RouterClientSendOptions``;
the device records every call's timeout (``Gen3Device.call_timeouts``) and can hang a call, which then
honours its timeout (``Gen3Device.hang``).
"""

from kortex_api.RouterClient import RouterClientSendOptions


class _Client:
    LINK = "tcp"

    def __init__(self, router):
        if router.link != self.LINK:
            raise AssertionError(f"stand-in: {type(self).__name__} must be built on the {self.LINK} router, "
                                 f"got the {router.link} one")
        self.router = router

    @property
    def device(self):
        return self.router.device

    def call(self, name, options, answer):
        """Send call ``name``: the link must be up, the device sees the options, then ``answer(device)``."""
        options = options if options is not None else RouterClientSendOptions()
        device = self.router.device
        device.before_call(name, options)
        return answer(device)
