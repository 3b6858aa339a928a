"""What every route needs: the session, and who is asking (their credential's name, or its
whole grant for a stream that must close when the credential goes)."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, HTTPException, Request, WebSocket, status

from app.supervision.ports import SupervisorPort
from app.web.guard import COOKIE
from app.web.settings import Settings
from app.web.users import Credentials, Grant

__all__ = ["COOKIE", "Decider", "Reader", "ReaderGrant", "ReaderName", "SettingsDep",
           "SupervisorDep", "WriterGrant", "websocket_grant"]


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_supervisor(request: Request) -> SupervisorPort:
    return request.app.state.supervisor


def get_credentials(request: Request) -> Credentials:
    return request.app.state.credentials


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


def writer_grant(request: Request) -> Grant:
    """Requests that change anything: a token, as a bearer header only."""
    token = _bearer(request.headers.get("authorization"))
    if token is None:
        raise _refuse(missing=True)
    grant = get_credentials(request).grant(token)
    if grant is None:
        raise _refuse(missing=False)
    return grant


def require_decider(request: Request) -> str:
    """Decisions and aborts: a token whose credential may decide (a surgeon's); its name."""
    grant = writer_grant(request)
    if not grant.may_decide:
        raise HTTPException(status.HTTP_403_FORBIDDEN, f"{grant.name!r} is an {grant.role}: "
                            "they may watch, not decide or abort")
    return grant.name


def reader_grant(credentials: Credentials, authorization: str | None,
                 cookie: str | None) -> Grant | bool | None:
    """Whoever reads: a bearer token, else the dashboard's session cookie.
    False: wrong credentials; None: none given."""
    token = _bearer(authorization)
    if token is not None:
        return credentials.grant(token) or False
    if cookie:
        return credentials.grant_for_cookie(cookie) or False
    return None


def require_reader_grant(request: Request) -> Grant:
    """Read-only requests: the bearer header, or the dashboard's session cookie."""
    grant = reader_grant(get_credentials(request), request.headers.get("authorization"),
                         request.cookies.get(COOKIE))
    if not grant:
        raise _refuse(missing=grant is None)
    return grant


def require_reader(request: Request) -> str:
    return require_reader_grant(request).name


def websocket_grant(websocket: WebSocket) -> Grant | None:
    """Whom a WebSocket handshake is for, or None to refuse it: a foreign Origin
    (cross-site WebSocket hijacking), then the credentials as for readers."""
    origin = websocket.headers.get("origin")
    host = websocket.headers.get("host", "")
    if origin is not None and origin not in (f"http://{host}", f"https://{host}"):
        return None
    grant = reader_grant(websocket.app.state.credentials,
                         websocket.headers.get("authorization"), websocket.cookies.get(COOKIE))
    return grant or None


SupervisorDep = Annotated[SupervisorPort, Depends(get_supervisor)]
SettingsDep = Annotated[Settings, Depends(get_settings)]
Reader = Depends(require_reader)
Decider = Annotated[str, Depends(require_decider)]  # who decided: a surgeon's name
ReaderName = Annotated[str, Depends(require_reader)]
ReaderGrant = Annotated[Grant, Depends(require_reader_grant)]
WriterGrant = Annotated[Grant, Depends(writer_grant)]
