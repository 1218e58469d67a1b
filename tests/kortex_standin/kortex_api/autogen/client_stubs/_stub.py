"""Shared part of the stand-in service clients: which link a service must use."""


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
