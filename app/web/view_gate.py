"""The 3D view's gate: viser answers the app's own proxy and nobody else.

viser has no authentication and cannot listen on a Unix socket, and any process on the
machine, or any web page the surgeon opens, can reach a loopback port. So the viser
server is made to refuse every HTTP request and WebSocket handshake that does not carry
`GATE_HEADER` with the view's key: a value derived from the server's token, known to the
web server (app.web.api.viser_proxy adds it upstream) and to the process running viser,
and to no browser (a page cannot learn it, and the proxy never passes it back).

viser builds its server with `websockets.asyncio.server.serve(..., process_request=...)`
inside its own module, on a thread of its own, while the constructor waits for it to
listen; `start_gated(start, key)` gives that module a `websockets` whose `serve` puts the
gate in front of viser's own `process_request`, with the key of the server being built.
Nothing else of websockets, in viser or anywhere, changes.
"""

from __future__ import annotations

import hashlib
import hmac
import http
import threading
import types
from collections.abc import Callable
from typing import TypeVar

__all__ = ["GATE_HEADER", "start_gated", "view_key"]

T = TypeVar("T")

GATE_HEADER = "X-Clearfield-View-Key"


def view_key(operator_token: str) -> str:
    """The key the proxy presents to viser: from the server's token, never the token."""
    key = hashlib.sha256(b"clearfield-view:" + operator_token.encode()).digest()
    return hmac.new(key, b"viser-proxy", hashlib.sha256).hexdigest()


_lock = threading.Lock()
_starting_key: str | None = None  # the key of the server being started (under _lock)
_installed = False


def _gated(serve):
    """`serve` (websockets' asyncio server) with a gate in front of process_request, for
    the key of the viser server being started when it is called (none: no gate)."""
    def serve_gated(handler, *args, process_request=None, **kwargs):
        key = _starting_key
        if key is None:
            return serve(handler, *args, process_request=process_request, **kwargs)

        def gate(connection, request):
            given = request.headers.get(GATE_HEADER, "")
            if not hmac.compare_digest(given.encode(), key.encode()):
                return connection.respond(http.HTTPStatus.FORBIDDEN,
                                          "the 3D view is reached through ClearField only\n")
            return process_request(connection, request) if process_request else None

        return serve(handler, *args, process_request=gate, **kwargs)

    return serve_gated


def _install() -> None:
    """Give viser's module a `websockets` whose asyncio `serve` is gated (once)."""
    global _installed
    if _installed:
        return
    import websockets
    import websockets.asyncio.server
    from viser.infra import _infra

    real = websockets.asyncio.server

    class _Server(types.ModuleType):
        def __getattr__(self, name):
            return getattr(real, name)

    class _Asyncio(types.ModuleType):
        def __getattr__(self, name):
            return getattr(websockets.asyncio, name)

    class _Websockets(types.ModuleType):
        def __getattr__(self, name):
            return getattr(websockets, name)

    server = _Server("websockets.asyncio.server")
    server.serve = _gated(real.serve)
    asyncio_ = _Asyncio("websockets.asyncio")
    asyncio_.server = server
    shim = _Websockets("websockets")
    shim.asyncio = asyncio_
    _infra.websockets = shim
    _installed = True


def start_gated(start: Callable[[], T], key: str | None) -> T:
    """Call `start` (which builds a viser server, and returns once it listens) with that
    server gated by `key`; None: ungated. Other viser servers keep their own gates."""
    global _starting_key
    with _lock:
        _install()
        _starting_key = key
        try:
            return start()
        finally:
            _starting_key = None
