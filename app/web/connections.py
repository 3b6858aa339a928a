"""How uvicorn holds connections for the supervision app: none may sit idle for ever.

uvicorn closes a keep-alive connection some seconds after a response, but not one that
never sends a request, nor one that sends half a request and stops (descriptors run out,
and then abort and health time out). `GuardedH11Protocol` gives every connection
`header_timeout_s` to deliver a request's headers, from its opening and again after each
response; a WebSocket, once upgraded, is no longer its business. `server_config` also caps
the open connections (`limit_concurrency`: uvicorn answers 503 beyond it).
"""

from __future__ import annotations

import asyncio

from uvicorn import Config
from uvicorn.protocols.http.h11_impl import H11Protocol

__all__ = ["GuardedH11Protocol", "server_config"]

HEADER_TIMEOUT_S = 10.0
MAX_CONNECTIONS = 200


class GuardedH11Protocol(H11Protocol):
    """uvicorn's h11 protocol with a deadline for each request's headers."""

    header_timeout_s = HEADER_TIMEOUT_S

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._header_timer: asyncio.TimerHandle | None = None
        self._arm()

    def _arm(self) -> None:
        self._disarm()
        self._header_timer = self.loop.call_later(self.header_timeout_s, self._expire)

    def _disarm(self) -> None:
        if getattr(self, "_header_timer", None) is not None:
            self._header_timer.cancel()
            self._header_timer = None

    def _expire(self) -> None:
        self._header_timer = None
        if self.transport.is_closing() or self.transport.get_protocol() is not self:
            return  # closed already, or handed to a WebSocket
        if self.cycle is not None and not self.cycle.response_complete:
            return  # a request is being served
        self.transport.close()

    def data_received(self, data: bytes) -> None:
        super().data_received(data)
        if self.transport.get_protocol() is not self or (
                self.cycle is not None and not self.cycle.response_complete):
            self._disarm()  # the headers are in (or the connection became a WebSocket)

    def on_response_complete(self) -> None:
        super().on_response_complete()
        if not self.transport.is_closing():
            self._arm()

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm()
        super().connection_lost(exc)


def server_config(app, **options) -> Config:
    """uvicorn's Config for the app: guarded connections, a connection cap, no access log,
    no per-message deflate (frames are JPEG already, encoded once for every client)."""
    return Config(app, http=GuardedH11Protocol, limit_concurrency=MAX_CONNECTIONS,
                  timeout_keep_alive=5, access_log=False, ws_per_message_deflate=False,
                  **options)
