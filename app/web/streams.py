"""The open streams (the live channel, the MJPEG feed, the 3D view's relayed socket), each
under the credential that opened it.

Credentials are checked when a stream opens, and an open stream must not outlive them:
each stream looks at `Credentials.valid(grant)` four times a second and closes itself
when its credential was revoked, issued anew or its cookie expired (within the users
table's refresh, 1 s, plus 0.25 s). And streams are capped, per credential and in all,
well below the server's connection cap: however many sockets one person opens, an abort
still finds a connection (app.web.connections).
"""

from __future__ import annotations

import itertools
import threading
from collections import Counter

from app.web.users import Grant

__all__ = ["CHECK_S", "PER_CREDENTIAL", "TOTAL", "StreamLimit", "Streams"]

CHECK_S = 0.25  # how often an open stream checks its credential
PER_CREDENTIAL = 16  # a dashboard uses 2 (live, 3D view): eight tabs, or a benchmark's 10 clients
TOTAL = 64  # in all; app.web.application keeps it under half the connection cap


class StreamLimit(Exception):
    """A stream refused: its credential, or the server, has as many open as allowed."""


class Streams:
    """The open streams, counted per credential.

    Args:
        per_credential: the most one credential may hold open.
        total: the most open in all.
    """

    def __init__(self, per_credential: int = PER_CREDENTIAL, total: int = TOTAL) -> None:
        self.per_credential, self.total = per_credential, total
        self._open: dict[int, tuple[Grant, str]] = {}
        self._ids = itertools.count(1)
        self._lock = threading.Lock()

    def open(self, grant: Grant, kind: str) -> int:
        """A ticket for a new stream of `kind` under `grant`; raises StreamLimit when full."""
        with self._lock:
            mine = sum(1 for g, _ in self._open.values() if g.credential == grant.credential)
            if mine >= self.per_credential:
                raise StreamLimit(f"{grant.name!r} has {mine} streams open, the most one "
                                  "credential may")
            if len(self._open) >= self.total:
                raise StreamLimit(f"{len(self._open)} streams are open, the most this server "
                                  "allows")
            ticket = next(self._ids)
            self._open[ticket] = (grant, kind)
            return ticket

    def close(self, ticket: int) -> None:
        with self._lock:
            self._open.pop(ticket, None)

    def counts(self) -> dict[str, int]:
        """Open streams by credential name (for the state and the tests)."""
        with self._lock:
            return dict(Counter(g.name for g, _ in self._open.values()))
