"""How uvicorn holds connections for the supervision app: none may sit idle for ever, and
the descriptors never run out.

uvicorn closes a keep-alive connection some seconds after a response, but not one that
never sends a request, nor one that sends half a request and stops (descriptors run out,
and then abort and health time out). `GuardedH11Protocol` gives every connection
`header_timeout_s` to deliver a request's headers, from its opening and again after each
response; a WebSocket, once upgraded, is no longer its business.

The open connections, and the listen backlog that asyncio accepts in one go, are kept
within the process's descriptor limit (`connection_cap`):
a connection past the cap makes room by closing the oldest idle one (no request in
flight), so a flood of idle connections cannot keep an abort out. And the server's log
says a repeated message a few times, then how many more it held back (`LogLimit`):
a fault that repeats thousands of times a second does not fill the disk.
"""

from __future__ import annotations

import asyncio
import logging
import resource
import time

from uvicorn import Config
from uvicorn.protocols.http.h11_impl import H11Protocol

__all__ = ["GuardedH11Protocol", "LogLimit", "connection_cap", "descriptor_budget",
           "limit_logs", "server_config"]

HEADER_TIMEOUT_S = 10.0
MAX_CONNECTIONS = 200
MAX_BACKLOG = 2048  # uvicorn's default
RESERVED_FDS = 64  # the records, the engine's pipes, the 3D view, files being served


def descriptor_budget(reserved: int = RESERVED_FDS) -> int | None:
    """The descriptors connections may use: the limit (raised to its hard limit first) less
    `reserved`; None when there is no limit."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft != resource.RLIM_INFINITY and (hard == resource.RLIM_INFINITY or soft < hard):
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))
            soft = hard
        except (ValueError, OSError):
            pass
    return None if soft == resource.RLIM_INFINITY else max(16, soft - reserved)


def connection_cap(most: int = MAX_CONNECTIONS, most_backlog: int = MAX_BACKLOG
                   ) -> tuple[int, int]:
    """(open connections, listen backlog) within the descriptor budget. asyncio accepts up
    to a backlog's worth of connections at once before any of them can make room, so the
    cap and the backlog share the budget: the cap at most three quarters of it."""
    budget = descriptor_budget()
    if budget is None:
        return most, most_backlog
    cap = max(8, min(most, budget * 3 // 4))
    return cap, max(8, min(most_backlog, budget - cap))


class GuardedH11Protocol(H11Protocol):
    """uvicorn's h11 protocol with a deadline for each request's headers."""

    header_timeout_s = HEADER_TIMEOUT_S

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._header_timer: asyncio.TimerHandle | None = None
        self._opened_s = time.monotonic()
        self._arm()
        # uvicorn answers 503 at limit_concurrency open connections: keep one below it.
        cap = (self.config.limit_concurrency or 0) - 1
        if cap > 0 and len(self.connections) > cap:
            self._make_room(len(self.connections) - cap)

    def _idle(self) -> bool:
        return (not self.transport.is_closing() and self.transport.get_protocol() is self
                and (self.cycle is None or self.cycle.response_complete))

    def _make_room(self, count: int) -> None:
        """Close the `count` oldest idle connections (never this one, never a request in
        flight): under a flood of idle connections, the newest gets its turn."""
        idle = sorted((c for c in self.connections if c is not self
                       and isinstance(c, GuardedH11Protocol) and c._idle()),
                      key=lambda c: c._opened_s)
        for connection in idle[:count]:
            connection.transport.close()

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


class LogLimit(logging.Filter):
    """Lets each message (by logger and text before formatting) through `burst` times in
    `window_s`; then counts, and says how many it held back when the window turns."""

    def __init__(self, burst: int = 5, window_s: float = 10.0) -> None:
        super().__init__()
        self.burst, self.window_s = burst, window_s
        self._seen: dict[tuple, list] = {}  # key: [window start, passed, held back]

    def filter(self, record: logging.LogRecord) -> bool:
        key = (record.name, record.levelno, str(record.msg))
        now = time.monotonic()
        entry = self._seen.get(key)
        if entry is None or now - entry[0] >= self.window_s:
            held = entry[2] if entry else 0
            if len(self._seen) > 1000:
                self._seen.clear()
            self._seen[key] = [now, 1, 0]
            if held:
                record.msg = f"{record.msg} (and {held} more like it held back)"
            return True
        if entry[1] < self.burst:
            entry[1] += 1
            return True
        entry[2] += 1
        return False


def limit_logs(limit: LogLimit | None = None) -> LogLimit:
    """Put one `LogLimit` on every handler the server's loggers write through."""
    limit = limit or LogLimit()
    names = ("", "uvicorn", "uvicorn.error", "uvicorn.access", "asyncio", "clearfield")
    for name in names:
        for handler in logging.getLogger(name).handlers:
            if not any(isinstance(f, LogLimit) for f in handler.filters):
                handler.addFilter(limit)
    return limit


def server_config(app, **options) -> Config:
    """uvicorn's Config for the app: guarded connections, capped below the descriptor
    limit, a log that does not flood, no access log, no per-message deflate (frames are
    JPEG already, encoded once for every client)."""
    cap, backlog = connection_cap()
    config = Config(app, http=GuardedH11Protocol, limit_concurrency=cap + 1, backlog=backlog,
                    timeout_keep_alive=5, access_log=False, ws_per_message_deflate=False,
                    **options)
    limit_logs()  # Config has just set up uvicorn's handlers
    return config
