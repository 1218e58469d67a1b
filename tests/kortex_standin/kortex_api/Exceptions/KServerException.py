"""Stand-in for kortex_api.Exceptions.KServerException: the arm refused a call."""


class KServerException(Exception):
    """The stand-in arm refused a call (wrong servoing mode, no session, bad credentials...)."""
