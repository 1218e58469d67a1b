"""A stand-in for Kinova's ``kortex_api``, for tests only (never installed).

It has exactly the module paths, classes, call signatures and message fields that
``gen3jax.robot.kortex`` uses, and the arm behind it is gen3jax's simulated arm
(:mod:`kortex_api._device`). Tests put ``tests/kortex_standin`` on ``sys.path``.

What it models of the real client (checked against kortex_api 2.6.0 through
``tests/kortex_standin/wire.py``, which serves the same device on sockets to the real client):
every call's ``RouterClientSendOptions`` (10 s when none is given) and a call that hangs until its
timeout, then raises ``TimeoutError``; a refused call raises ``KServerException``; ``disconnect()``
takes time (the real transports join a thread waiting in a 0.5 s ``select``); a call on a closed
link prints the socket error to stdout (as the real ``TCPTransport.send`` does) and raises it.
"""
