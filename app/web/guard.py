"""The app's outer wall, before any route reads a byte of the body (pure ASGI).

- Requests that change anything (POST, PUT, PATCH, DELETE under /api/) must carry a
  valid token (app.web.users.Credentials) as a bearer header: refused with 401/403
  before their body is read.
- Bodies are capped (`max_body_bytes`, 64 kB): a larger Content-Length is refused with 413
  at once, and a chunked body is cut off with 413 once it passes the cap.
- Repeated wrong tokens from one address are refused with 429 for a while, and logged
  (the address, never the token); a valid credential from that address still passes.
- Every response carries the security headers: a Content-Security-Policy with no inline
  scripts and no framing, nosniff, no referrer.
"""

from __future__ import annotations

import collections
import json
import logging
import time

__all__ = ["Guard", "SECURITY_HEADERS"]

COOKIE = "clearfield_session"  # the dashboard's session cookie (app.web.api.deps)

log = logging.getLogger("clearfield.guard")

SECURITY_HEADERS = [
    (b"content-security-policy",
     b"default-src 'self'; script-src 'self'; style-src 'self' 'unsafe-inline'; "
     b"img-src 'self' data: blob:; connect-src 'self'; frame-src 'self'; "
     b"frame-ancestors 'none'; base-uri 'none'; form-action 'self'"),
    (b"x-content-type-options", b"nosniff"),
    (b"referrer-policy", b"no-referrer"),
    (b"x-frame-options", b"DENY"),
]
# The 3D view (viser's client, through app.web.api.viser_proxy) unpacks its code at run
# time: inline scripts, WebAssembly and workers, on its own path only, framed only here.
VISER_CSP = (b"default-src 'self'; script-src 'self' 'unsafe-inline' 'unsafe-eval' "
             b"'wasm-unsafe-eval' blob:; style-src 'self' 'unsafe-inline'; img-src 'self' "
             b"data: blob:; connect-src 'self' data: blob:; worker-src 'self' blob:; "
             b"font-src 'self' data:; frame-ancestors 'self'; base-uri 'none'")
WRITES = {"POST", "PUT", "PATCH", "DELETE"}


class Guard:
    """ASGI middleware; see the module's docstring.

    Args:
        app: the ASGI app inside.
        credentials: who may use the app (app.web.users.Credentials).
        max_body_bytes: the largest body accepted.
        max_failures, window_s, lockout_s: more than max_failures wrong tokens from one
            address within window_s: refused with 429 for lockout_s.
    """

    def __init__(self, app, credentials, max_body_bytes: int = 64 * 1024,
                 max_failures: int = 10, window_s: float = 60.0, lockout_s: float = 60.0):
        self.app, self.credentials = app, credentials
        self.max_body_bytes = max_body_bytes
        self.max_failures, self.window_s, self.lockout_s = max_failures, window_s, lockout_s
        self._failures: dict[str, collections.deque] = {}
        self._locked_until: dict[str, float] = {}

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        scope.setdefault("state", {})["arrived_s"] = time.perf_counter()

        secured = SECURITY_HEADERS
        if scope.get("path", "").startswith("/viser/"):
            secured = [(b"content-security-policy", VISER_CSP)] + [
                (k, v) for k, v in SECURITY_HEADERS
                if k not in (b"content-security-policy", b"x-frame-options")] + [
                (b"x-frame-options", b"SAMEORIGIN")]

        async def send_secured(message):
            if message["type"] == "http.response.start":
                headers = [h for h in message.get("headers", [])
                           if h[0].lower() not in {k for k, _ in secured}]
                message = {**message, "headers": headers + secured}
            await send(message)

        client = (scope.get("client") or ("?", 0))[0]
        now = time.monotonic()
        headers = {k.lower(): v for k, v in scope.get("headers", [])}
        path = scope.get("path", "")
        # A locked-out address is refused unless the request carries a valid credential:
        # on loopback every client shares one address, and someone's wrong guesses must
        # never keep the surgeon's abort out.
        if self._locked_until.get(client, 0.0) > now and not self._valid(headers):
            await _answer(send_secured, 429, "too many wrong tokens from this address: try "
                          "again later", [(b"retry-after", str(int(self.lockout_s)).encode())])
            return
        if scope["method"] in WRITES and path.startswith("/api/"):
            refusal = self._check_token(headers.get(b"authorization"), client, now)
            if refusal is not None:
                await _answer(send_secured, *refusal)
                return
        length = headers.get(b"content-length")
        if length is not None:
            try:
                too_long = int(length) > self.max_body_bytes
            except ValueError:
                await _answer(send_secured, 400, "Content-Length is not a number")
                return
            if too_long:
                await _answer(send_secured, 413, f"the body is larger than "
                              f"{self.max_body_bytes} bytes")
                return
        if scope["method"] in WRITES:
            # Read the (capped) body here, before the app: a body that grows past the cap
            # is refused as it arrives, whatever Content-Length said (or did not say).
            chunks, size, more = [], 0, True
            while more:
                message = await receive()
                if message["type"] != "http.request":
                    return  # the client went away
                chunks.append(message.get("body", b""))
                size += len(chunks[-1])
                more = message.get("more_body", False)
                if size > self.max_body_bytes:
                    await _answer(send_secured, 413, f"the body is larger than "
                                  f"{self.max_body_bytes} bytes")
                    return
            body, replayed = b"".join(chunks), False

            async def receive_body():
                nonlocal replayed
                if not replayed:
                    replayed = True
                    return {"type": "http.request", "body": body, "more_body": False}
                return await receive()

            await self.app(scope, receive_body, send_secured)
            return
        await self.app(scope, receive, send_secured)

    def _valid(self, headers: dict) -> bool:
        scheme, _, value = headers.get(b"authorization", b"").partition(b" ")
        if scheme.lower() == b"bearer" and self.credentials.identify(value.strip()):
            return True
        for part in headers.get(b"cookie", b"").decode("latin-1").split(";"):
            name, _, cookie = part.strip().partition("=")
            if name == COOKIE and self.credentials.identify_cookie(cookie):
                return True
        return False

    def _check_token(self, authorization: bytes | None, client: str, now: float):
        scheme, _, value = (authorization or b"").partition(b" ")
        value = value.strip()
        if scheme.lower() != b"bearer" or not value:
            return (401, "this needs the access token: send 'Authorization: Bearer <token>'",
                    [(b"www-authenticate", b"Bearer")])
        if self.credentials.identify(value) is not None:
            return None
        failures = self._failures.setdefault(client, collections.deque())
        failures.append(now)
        while failures and failures[0] < now - self.window_s:
            failures.popleft()
        log.warning("a wrong access token from %s (%d in %g s)", client, len(failures),
                    self.window_s)
        if len(failures) > self.max_failures:
            self._locked_until[client] = now + self.lockout_s
            failures.clear()
            log.warning("%s is refused for %g s after repeated wrong tokens", client,
                        self.lockout_s)
        return 403, "the access token is not valid", []


async def _answer(send, status: int, detail: str, headers=()) -> None:
    """Refuse before the body is read, and close the connection: the rest of a body sent
    after the refusal is not read."""
    body = json.dumps({"detail": detail}).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"),
                            (b"content-length", str(len(body)).encode()),
                            (b"connection", b"close"), *headers]})
    await send({"type": "http.response.body", "body": body})
