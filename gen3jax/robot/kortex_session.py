"""The connection to a Kinova Gen3 through Kinova's ``kortex_api``: lazy import, transports, sessions.

``kortex_api`` is imported only when a connection opens (:func:`import_kortex_api`), so the rest of
gen3jax never needs it. One :class:`KortexConnection` holds two links to the arm's base:

* TCP, port 10000: ``BaseClient`` (servoing mode, joint speeds, e-stop, faults),
  ``ActuatorConfigClient`` (per-actuator control mode, torque offset) and ``DeviceManagerClient``
  (which device id is which actuator);
* UDP, port 10001: ``BaseCyclicClient`` (1 kHz ``Refresh`` and ``RefreshFeedback``).

Each link has its own ``RouterClient`` and its own session (``SessionManager.CreateSession``).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

log = logging.getLogger(__name__)

TCP_PORT = 10000
UDP_PORT = 10001
CLOSE_TIMEOUT_MS = 1000  # RouterClientSendOptions for CloseSession, as in Kinova's examples

INSTALL_HELP = """\
The Kortex backend needs Kinova's kortex_api Python package, which is not on PyPI. Install
Kinova's wheel (kortex_api-2.x.y.post?-py3-none-any.whl, from Kinova's artifactory, e.g.
https://artifactory.kinovaapps.com/artifactory/generic-public/kortex/API/2.6.0/) in two steps:

    pip install protobuf==3.20.3 deprecated
    pip install --no-deps kortex_api-2.6.0.post3-py3-none-any.whl

The wheel pins protobuf 3.5.1, which does not import on Python >= 3.10; --no-deps keeps the
protobuf 3.20.3 installed first (protobuf >= 4 cannot load its generated modules either), and
`deprecated` is the wheel's other dependency, which --no-deps skips.
The PyPI packages named `kortex` and `proto-kortex` are unrelated projects, not Kinova's API:
uninstall them if you installed them by mistake."""


class KortexNotInstalledError(ImportError):
    """kortex_api is missing or cannot be imported (wrong protobuf, wrong package)."""


@dataclass(frozen=True)
class KortexApi:
    """The kortex_api classes and message modules the backend uses (resolved at import time)."""

    TCPTransport: Any
    UDPTransport: Any
    RouterClient: Any
    RouterClientSendOptions: Any
    SessionManager: Any
    BaseClient: Any
    BaseCyclicClient: Any
    ActuatorConfigClient: Any
    DeviceManagerClient: Any
    Session_pb2: Any
    Base_pb2: Any
    BaseCyclic_pb2: Any
    ActuatorConfig_pb2: Any
    Common_pb2: Any


def import_kortex_api() -> KortexApi:
    """Import kortex_api now; KortexNotInstalledError (an ImportError) with install steps if it fails."""
    try:
        from kortex_api.autogen.client_stubs.ActuatorConfigClientRpc import ActuatorConfigClient
        from kortex_api.autogen.client_stubs.BaseClientRpc import BaseClient
        from kortex_api.autogen.client_stubs.BaseCyclicClientRpc import BaseCyclicClient
        from kortex_api.autogen.client_stubs.DeviceManagerClientRpc import DeviceManagerClient
        from kortex_api.autogen.messages import ActuatorConfig_pb2, Base_pb2, BaseCyclic_pb2, Common_pb2, Session_pb2
        from kortex_api.RouterClient import RouterClient, RouterClientSendOptions
        from kortex_api.SessionManager import SessionManager
        from kortex_api.TCPTransport import TCPTransport
        from kortex_api.UDPTransport import UDPTransport
    except (ImportError, AttributeError, TypeError) as e:
        # ImportError: not installed (or the unrelated PyPI `kortex`); AttributeError: protobuf 3.5.1
        # on Python >= 3.10 (collections.MutableMapping); TypeError: protobuf >= 4 ("Descriptors
        # cannot be created directly").
        raise KortexNotInstalledError(f"{INSTALL_HELP}\n\n(import failed: {e!r})") from e
    return KortexApi(
        TCPTransport=TCPTransport,
        UDPTransport=UDPTransport,
        RouterClient=RouterClient,
        RouterClientSendOptions=RouterClientSendOptions,
        SessionManager=SessionManager,
        BaseClient=BaseClient,
        BaseCyclicClient=BaseCyclicClient,
        ActuatorConfigClient=ActuatorConfigClient,
        DeviceManagerClient=DeviceManagerClient,
        Session_pb2=Session_pb2,
        Base_pb2=Base_pb2,
        BaseCyclic_pb2=BaseCyclic_pb2,
        ActuatorConfig_pb2=ActuatorConfig_pb2,
        Common_pb2=Common_pb2,
    )


def send_options(api: KortexApi, timeout_ms: int):
    """A RouterClientSendOptions waiting at most ``timeout_ms`` for the answer."""
    options = api.RouterClientSendOptions()
    options.andForget = False
    options.delay_ms = 0
    options.timeout_ms = int(timeout_ms)
    return options


def _router_error(exception) -> None:
    """RouterClient error callback: frames the router could not match or decode."""
    log.warning("kortex router error: %s", exception)


class KortexConnection:
    """TCP and UDP links with one session each, and the service clients built on them.

    Args:
      api: the imported kortex_api (:func:`import_kortex_api`).
      ip: the arm's address.
      username, password: the arm's credentials.
      session_inactivity_timeout_ms: the arm closes the session after this long without a call.
      connection_inactivity_timeout_ms: the arm drops a link after this long without traffic.
    """

    def __init__(
        self,
        api: KortexApi,
        ip: str,
        username: str,
        password: str,
        session_inactivity_timeout_ms: int = 10_000,
        connection_inactivity_timeout_ms: int = 2_000,
    ):
        self.api = api
        self.ip = ip
        self._credentials = (username, password)
        self._timeouts = (int(session_inactivity_timeout_ms), int(connection_inactivity_timeout_ms))
        self._links: list[tuple[str, Any, Any]] = []  # (name, transport, session manager or None)
        self.base = self.base_cyclic = self.actuator_config = self.device_manager = None

    def _session_info(self):
        info = self.api.Session_pb2.CreateSessionInfo()
        info.username, info.password = self._credentials
        info.session_inactivity_timeout, info.connection_inactivity_timeout = self._timeouts
        return info

    def _open_link(self, name: str, transport_cls, port: int):
        transport = transport_cls()
        router = self.api.RouterClient(transport, _router_error)
        transport.connect(self.ip, port)
        self._links.append((name, transport, None))
        session = self.api.SessionManager(router)
        session.CreateSession(self._session_info())
        self._links[-1] = (name, transport, session)
        return router

    def open(self) -> KortexConnection:
        """Connect both links and create both sessions; on failure, undo what was opened and raise."""
        try:
            tcp = self._open_link("tcp", self.api.TCPTransport, TCP_PORT)
            udp = self._open_link("udp", self.api.UDPTransport, UDP_PORT)
            self.base = self.api.BaseClient(tcp)
            self.actuator_config = self.api.ActuatorConfigClient(tcp)
            self.device_manager = self.api.DeviceManagerClient(tcp)
            self.base_cyclic = self.api.BaseCyclicClient(udp)
        except BaseException:
            self.close()
            raise
        return self

    def actuator_device_ids(self) -> list[int]:
        """Device ids of the arm's actuators, base to wrist (DeviceManager handles sorted by ``order``)."""
        common = self.api.Common_pb2
        kinds = (common.BIG_ACTUATOR, common.SMALL_ACTUATOR)
        handles = [h for h in self.device_manager.ReadAllDevices().device_handle if h.device_type in kinds]
        return [int(h.device_identifier) for h in sorted(handles, key=lambda h: h.order)]

    def close(self) -> list[str]:
        """Close every session, then disconnect every transport; never raises, returns the errors."""
        errors = []
        for name, _, session in self._links:
            if session is None:
                continue
            try:
                session.CloseSession(send_options(self.api, CLOSE_TIMEOUT_MS))
            except Exception as e:  # a dead link must not stop the others from closing
                errors.append(f"{name} CloseSession: {e!r}")
        for name, transport, _ in self._links:
            try:
                transport.disconnect()
            except Exception as e:
                errors.append(f"{name} disconnect: {e!r}")
        self._links = []
        self.base = self.base_cyclic = self.actuator_config = self.device_manager = None
        for err in errors:
            log.warning("kortex close: %s", err)
        return errors
