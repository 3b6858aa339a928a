"""What every route needs: the session, and who is asking (the token)."""

from __future__ import annotations

import hmac
from typing import Annotated

from fastapi import Depends, HTTPException, Request, WebSocket, status

from app.web.settings import Settings
from app.web.supervisor import Supervisor

__all__ = ["COOKIE", "Actor", "Reader", "SettingsDep", "SupervisorDep", "Writer",
           "check_websocket"]

COOKIE = "clearfield_session"


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_supervisor(request: Request) -> Supervisor:
    return request.app.state.supervisor


def _bearer(authorization: str | None) -> str | None:
    if not authorization:
        return None
    scheme, _, value = authorization.partition(" ")
    return value.strip() if scheme.lower() == "bearer" and value.strip() else None


def _refuse(missing: bool) -> HTTPException:
    if missing:
        return HTTPException(status.HTTP_401_UNAUTHORIZED, "this needs the access token: "
                             "send 'Authorization: Bearer <token>'",
                             headers={"WWW-Authenticate": "Bearer"})
    return HTTPException(status.HTTP_403_FORBIDDEN, "the access token is not valid")


def require_writer(request: Request) -> None:
    """Requests that change anything: the token, as a bearer header only."""
    settings = get_settings(request)
    token = _bearer(request.headers.get("authorization"))
    if token is None:
        raise _refuse(missing=True)
    if not hmac.compare_digest(token.encode(), settings.token.encode()):
        raise _refuse(missing=False)


def reader_ok(settings: Settings, authorization: str | None, cookie: str | None) -> bool | None:
    """True: allowed; False: wrong credentials; None: none given."""
    token = _bearer(authorization)
    if token is not None:
        return hmac.compare_digest(token.encode(), settings.token.encode())
    if cookie:
        return hmac.compare_digest(cookie.encode(), settings.session_value.encode())
    return None


def require_reader(request: Request) -> None:
    """Read-only requests: the bearer header, or the dashboard's session cookie."""
    ok = reader_ok(get_settings(request), request.headers.get("authorization"),
                   request.cookies.get(COOKIE))
    if not ok:
        raise _refuse(missing=ok is None)


def actor(request: Request) -> str:
    """Who decided, for the audit log: the client's own label and its address."""
    label = request.headers.get("x-clearfield-actor", "api")[:40]
    host = request.client.host if request.client else "?"
    return f"{label}@{host}"


def check_websocket(websocket: WebSocket, settings: Settings) -> int | None:
    """The close code for a handshake to refuse, or None to accept: a foreign Origin
    (cross-site WebSocket hijacking), then the credentials as for readers."""
    origin = websocket.headers.get("origin")
    host = websocket.headers.get("host", "")
    if origin is not None and origin not in (f"http://{host}", f"https://{host}"):
        return status.WS_1008_POLICY_VIOLATION
    ok = reader_ok(settings, websocket.headers.get("authorization"),
                   websocket.cookies.get(COOKIE))
    return None if ok else status.WS_1008_POLICY_VIOLATION


SupervisorDep = Annotated[Supervisor, Depends(get_supervisor)]
SettingsDep = Annotated[Settings, Depends(get_settings)]
Reader = Depends(require_reader)
Writer = Depends(require_writer)
Actor = Annotated[str, Depends(actor)]
