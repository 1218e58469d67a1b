"""Stand-in for kortex_api.autogen.messages.Session_pb2 (Kinova.Api.Session)."""

from kortex_api._messages import STRING, UINT32, Message


class CreateSessionInfo(Message):
    FIELDS = {
        "username": STRING,
        "password": STRING,
        "session_inactivity_timeout": UINT32,  # ms
        "connection_inactivity_timeout": UINT32,  # ms
    }
