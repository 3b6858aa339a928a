"""The 3D view behind ClearField's own token: viser is reached only through here.

The viser server listens on 127.0.0.1 alone and answers only requests that carry the
proxy's key (app.web.view_gate: a header derived from the server's token, which
no browser and no other local process has); the dashboard loads it from `/viser/` on the
app's own origin, so the same session cookie (or bearer token) guards it as every other
read. HTTP requests are passed through; the WebSocket is relayed both ways, and the
client's share request (viser's public tunnel) is dropped on the way in, so no client can
make the server open one. The relayed socket is a stream like the live channel: it
counts against its credential's share and closes when the credential goes.
"""

from __future__ import annotations

import asyncio
import logging

import httpx
import msgspec
from fastapi import APIRouter, Request, Response, WebSocket, WebSocketDisconnect, status

from app.web.api.deps import Reader, websocket_grant
from app.web.streams import CHECK_S, StreamLimit
from app.web.view_gate import GATE_HEADER, view_key

__all__ = ["BLOCKED_MESSAGES", "router"]

log = logging.getLogger("clearfield.viser_proxy")
router = APIRouter(include_in_schema=False)
BLOCKED_MESSAGES = {"ShareUrlRequest", "ShareUrlDisconnect"}  # viser's public tunnel


def _port(request_or_ws) -> int | None:
    app = request_or_ws.app
    return getattr(app.state.supervisor, "viser_port", None) or app.state.viser_port


def blocked(data: bytes | str) -> str | None:
    """The message's type if it must not reach viser (or "unreadable"), else None."""
    if isinstance(data, str):
        return "text"  # viser's client speaks msgpack only
    try:
        message = msgspec.msgpack.decode(data)
    except msgspec.DecodeError:
        return "unreadable"
    kind = message.get("type") if isinstance(message, dict) else None
    return kind if kind in BLOCKED_MESSAGES else None


@router.get("/viser/", dependencies=[Reader])
@router.get("/viser/{path:path}", dependencies=[Reader])
async def viser_http(request: Request, path: str = "") -> Response:
    port = _port(request)
    if not port:
        return Response("no 3D view on this server", status.HTTP_404_NOT_FOUND)
    key = view_key(request.app.state.settings.token)
    async with httpx.AsyncClient(timeout=10.0) as client:
        upstream = await client.get(f"http://127.0.0.1:{port}/{path}",
                                    params=dict(request.query_params),
                                    headers={GATE_HEADER: key})
    keep = {k: v for k, v in upstream.headers.items()
            if k.lower() in ("content-type", "cache-control", "etag", "last-modified")}
    return Response(upstream.content, upstream.status_code, headers=keep)


@router.websocket("/viser")
async def viser_socket(websocket: WebSocket) -> None:
    grant = websocket_grant(websocket)
    port = _port(websocket)
    if grant is None or not port:
        await websocket.close(code=status.WS_1008_POLICY_VIOLATION if grant is None
                              else status.WS_1011_INTERNAL_ERROR)
        return
    streams = websocket.app.state.streams
    try:
        ticket = streams.open(grant, "3d-view")
    except StreamLimit:
        await websocket.close(code=status.WS_1008_POLICY_VIOLATION)
        return
    try:
        await _relay(websocket, grant, port)
    finally:
        streams.close(ticket)


async def _relay(websocket: WebSocket, grant, port: int) -> None:
    from websockets.asyncio.client import connect

    credentials = websocket.app.state.credentials
    key = view_key(websocket.app.state.settings.token)
    offered = websocket.scope.get("subprotocols") or []
    async with connect(f"ws://127.0.0.1:{port}", subprotocols=offered[:1] or None,
                       additional_headers={GATE_HEADER: key},
                       max_size=None, compression=None) as upstream:
        await websocket.accept(subprotocol=upstream.subprotocol)

        async def inbound() -> None:  # the browser to viser, share requests dropped
            while True:
                message = await websocket.receive()
                if message["type"] == "websocket.disconnect":
                    return
                data = message.get("bytes")
                if data is None:
                    data = message.get("text", "")
                kind = blocked(data)
                if kind is not None:
                    log.warning("dropped a %s message from the 3D view's client", kind)
                    continue
                await upstream.send(data)

        async def outbound() -> None:  # viser to the browser
            async for data in upstream:
                if isinstance(data, bytes):
                    await websocket.send_bytes(data)
                else:
                    await websocket.send_text(data)

        async def watch() -> None:  # the credential still holds, or the relay ends
            while credentials.valid(grant):
                await asyncio.sleep(CHECK_S)

        tasks = [asyncio.create_task(t()) for t in (inbound, outbound, watch)]
        try:
            await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for task in tasks:
                task.cancel()
        try:
            await websocket.close(code=status.WS_1008_POLICY_VIOLATION
                                  if not credentials.valid(grant) else 1000)
        except (RuntimeError, WebSocketDisconnect):
            pass  # already closed by the browser
