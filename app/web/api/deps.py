"""What every route needs: the session, and who is asking (their credential's name)."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, HTTPException, Request, WebSocket, status

from app.web.guard import COOKIE
from app.web.settings import Settings
from app.web.supervisor import Supervisor
from app.web.users import Credentials

__all__ = ["COOKIE", "Actor", "Reader", "ReaderName", "SettingsDep", "SupervisorDep",
           "Writer", "check_websocket"]



def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_supervisor(request: Request) -> Supervisor:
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


def require_writer(request: Request) -> str:
    """Requests that change anything: a token, as a bearer header only; its name."""
    token = _bearer(request.headers.get("authorization"))
    if token is None:
        raise _refuse(missing=True)
    name = get_credentials(request).identify(token)
    if name is None:
        raise _refuse(missing=False)
    return name


def reader_name(credentials: Credentials, authorization: str | None,
                cookie: str | None) -> str | bool | None:
    """The name of whoever reads: a bearer token, else the dashboard's session cookie.
    False: wrong credentials; None: none given."""
    token = _bearer(authorization)
    if token is not None:
        return credentials.identify(token) or False
    if cookie:
        return credentials.identify_cookie(cookie) or False
    return None


def require_reader(request: Request) -> str:
    """Read-only requests: the bearer header, or the dashboard's session cookie."""
    name = reader_name(get_credentials(request), request.headers.get("authorization"),
                       request.cookies.get(COOKIE))
    if not name:
        raise _refuse(missing=name is None)
    return name


def check_websocket(websocket: WebSocket) -> int | None:
    """The close code for a handshake to refuse, or None to accept: a foreign Origin
    (cross-site WebSocket hijacking), then the credentials as for readers."""
    origin = websocket.headers.get("origin")
    host = websocket.headers.get("host", "")
    if origin is not None and origin not in (f"http://{host}", f"https://{host}"):
        return status.WS_1008_POLICY_VIOLATION
    name = reader_name(websocket.app.state.credentials, websocket.headers.get("authorization"),
                       websocket.cookies.get(COOKIE))
    return None if name else status.WS_1008_POLICY_VIOLATION


SupervisorDep = Annotated[Supervisor, Depends(get_supervisor)]
SettingsDep = Annotated[Settings, Depends(get_settings)]
Reader = Depends(require_reader)
Writer = Depends(require_writer)
Actor = Annotated[str, Depends(require_writer)]  # who decided: their credential's name
ReaderName = Annotated[str, Depends(require_reader)]
