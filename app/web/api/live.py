"""The live channel (WebSocket) and the plain video feed (MJPEG).

/api/live sends two kinds of message: text, the state as JSON (each new snapshot: about 10
a second, and at once after each decision); binary, frame packets (app.supervision.frames). A client
acknowledges each frame packet with the text "ack"; the next one goes out only then, and
it is the newest there is, so a slow client skips frames instead of queueing them. A
dashboard also sends "alive" four times a second: the dead-man (app.web.deadman) holds a
real arm's execution when no surgeon's dashboard has answered for a second.

Every stream here is opened under its credential's grant and closes itself (code 1008, or
the MJPEG response's end) within a quarter second of the credential no longer holding
(app.web.streams); a credential that already holds its share of streams is refused.
"""

from __future__ import annotations

import asyncio

from fastapi import APIRouter, HTTPException, Request, WebSocket, status
from fastapi.responses import StreamingResponse

from app.web.api.deps import ReaderGrant, SupervisorDep, websocket_grant
from app.web.api.routes import READ, answers
from app.web.streams import CHECK_S, StreamLimit

__all__ = ["router"]

router = APIRouter(prefix="/api")

# The state (and the credential) is checked at least every CHECK_S, changed or not.
BOUNDARY = "clearfield-frame"


@router.websocket("/live")
async def live(websocket: WebSocket) -> None:
    app = websocket.app
    grant = websocket_grant(websocket)
    if grant is None:
        await websocket.close(code=status.WS_1008_POLICY_VIOLATION)  # the handshake: 403
        return
    try:
        ticket = app.state.streams.open(grant, "live")
    except StreamLimit:
        await websocket.close(code=status.WS_1008_POLICY_VIOLATION)
        return
    try:
        await websocket.accept()
        if grant.may_decide and app.state.pending_trial is not None:
            await _start_pending(app)
        await _live(websocket, grant)
    finally:
        app.state.streams.close(ticket)


async def _start_pending(app) -> None:
    """The trial the server waits to start (`serve --wait-for-dashboard`), started once,
    by the first dashboard that may decide (building the world takes about a second)."""
    from starlette.concurrency import run_in_threadpool

    async with app.state.pending_lock:
        request, app.state.pending_trial = app.state.pending_trial, None
        if request is not None:
            await run_in_threadpool(app.state.supervisor.start_trial, request)


async def _live(websocket: WebSocket, grant) -> None:
    app = websocket.app
    supervisor, hub = app.state.supervisor, app.state.hub
    credentials = app.state.credentials
    loop = asyncio.get_running_loop()
    acked, changed, sending = asyncio.Event(), asyncio.Event(), asyncio.Lock()
    acked.set()

    def on_state(_version: int) -> None:  # called from the simulation thread
        loop.call_soon_threadsafe(changed.set)

    beat = app.state.heartbeats.connect(grant)

    async def receive() -> None:
        while True:
            text = await websocket.receive_text()
            if text == "ack":
                beat.acked()
                acked.set()
            elif text == "alive":
                beat.alive()

    async def frames() -> None:
        seq = 0
        while True:
            await acked.wait()
            packet = await hub.newer(seq)
            seq = packet.seq
            acked.clear()
            async with sending:
                beat.sent()
                await websocket.send_bytes(packet.wire)

    async def states() -> None:  # and the credential still holds, or the channel closes
        sent = -1
        while credentials.valid(grant):
            changed.clear()
            version, text = supervisor.state_json()
            if version != sent:
                sent = version
                async with sending:
                    await websocket.send_text(text)
            try:
                await asyncio.wait_for(changed.wait(), CHECK_S)
            except TimeoutError:
                pass
        await websocket.close(code=status.WS_1008_POLICY_VIOLATION,
                              reason="the credential is no longer valid")

    supervisor.listeners.append(on_state)
    tasks = [asyncio.create_task(t()) for t in (receive, frames, states)]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        app.state.heartbeats.disconnect(beat)
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        if on_state in supervisor.listeners:
            supervisor.listeners.remove(on_state)


@router.get("/video.mjpg", tags=["live"],
            response_class=StreamingResponse, responses={
                200: {"description": "a stream that does not end: one JPEG part per new "
                      "frame, the newest each time (a slow reader skips frames)",
                      "content": {f"multipart/x-mixed-replace; boundary={BOUNDARY}": {
                          "schema": {"type": "string", "format": "binary"}}}},
                **answers(*READ)})
async def video(request: Request, supervisor: SupervisorDep,
                grant: ReaderGrant) -> StreamingResponse:
    """The endoscope feed as MJPEG (multipart/x-mixed-replace), newest frame each time.
    A stream: it ends when the client goes away, or within a quarter second of its
    credential being revoked. 429 when the credential holds as many streams as allowed.
    (The live channel, /api/live, is a WebSocket and so not in this spec: see the API's
    description.)"""
    app = request.app
    hub, credentials = app.state.hub, app.state.credentials
    try:
        ticket = app.state.streams.open(grant, "video")
    except StreamLimit as error:
        raise HTTPException(status.HTTP_429_TOO_MANY_REQUESTS, str(error)) from None

    async def frames():
        seq = 0
        try:
            while credentials.valid(grant) and not await request.is_disconnected():
                packet = await hub.newer(seq, timeout_s=CHECK_S)
                if packet is None:
                    continue
                seq = packet.seq
                yield (f"--{BOUNDARY}\r\nContent-Type: image/jpeg\r\n"
                       f"Content-Length: {len(packet.jpeg)}\r\n\r\n").encode() \
                    + packet.jpeg + b"\r\n"
        finally:
            app.state.streams.close(ticket)

    return StreamingResponse(frames(), media_type=f"multipart/x-mixed-replace; boundary={BOUNDARY}")
