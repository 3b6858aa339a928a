"""The live channel (WebSocket) and the plain video feed (MJPEG).

/api/live sends two kinds of message: text, the state as JSON (each new snapshot: about 10
a second, and at once after each decision); binary, frame packets (app.web.frames). A client
acknowledges each frame packet with the text "ack"; the next one goes out only then, and
it is the newest there is, so a slow client skips frames instead of queueing them. A
dashboard also sends "alive" four times a second: the dead-man (app.web.deadman) holds a
real arm's execution when no dashboard has answered for a second.
"""

from __future__ import annotations

import asyncio

from fastapi import APIRouter, Request, WebSocket
from fastapi.responses import StreamingResponse

from app.web.api.deps import Reader, SupervisorDep, check_websocket
from app.web.api.routes import READ, answers

__all__ = ["router"]

router = APIRouter(prefix="/api")

KEEPALIVE_S = 1.0  # a state check at least this often, changed or not
BOUNDARY = "clearfield-frame"


@router.websocket("/live")
async def live(websocket: WebSocket) -> None:
    app = websocket.app
    refused = check_websocket(websocket)
    if refused is not None:
        await websocket.close(code=refused)  # before accept: the handshake gets a 403
        return
    await websocket.accept()
    supervisor, hub = app.state.supervisor, app.state.hub
    loop = asyncio.get_running_loop()
    acked, changed, sending = asyncio.Event(), asyncio.Event(), asyncio.Lock()
    acked.set()

    def on_state(_version: int) -> None:  # called from the simulation thread
        loop.call_soon_threadsafe(changed.set)

    heartbeats = app.state.heartbeats

    async def receive() -> None:
        while True:
            text = await websocket.receive_text()
            if text == "ack":
                acked.set()
            elif text == "alive":
                heartbeats.beat()

    async def frames() -> None:
        seq = 0
        while True:
            await acked.wait()
            packet = await hub.newer(seq)
            seq = packet.seq
            acked.clear()
            async with sending:
                await websocket.send_bytes(packet.wire)

    async def states() -> None:
        sent = -1
        while True:
            changed.clear()
            version, text = supervisor.state_json()
            if version != sent:
                sent = version
                async with sending:
                    await websocket.send_text(text)
            try:
                await asyncio.wait_for(changed.wait(), KEEPALIVE_S)
            except TimeoutError:
                pass

    supervisor.listeners.append(on_state)
    tasks = [asyncio.create_task(t()) for t in (receive, frames, states)]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        if on_state in supervisor.listeners:
            supervisor.listeners.remove(on_state)


@router.get("/video.mjpg", dependencies=[Reader], tags=["live"],
            response_class=StreamingResponse, responses={
                200: {"description": "a stream that does not end: one JPEG part per new "
                      "frame, the newest each time (a slow reader skips frames)",
                      "content": {f"multipart/x-mixed-replace; boundary={BOUNDARY}": {
                          "schema": {"type": "string", "format": "binary"}}}},
                **answers(*READ)})
async def video(request: Request, supervisor: SupervisorDep) -> StreamingResponse:
    """The endoscope feed as MJPEG (multipart/x-mixed-replace), newest frame each time.
    A stream: it ends only when the client goes away. (The live channel, /api/live, is a
    WebSocket and so not in this spec: see the API's description.)"""
    hub = request.app.state.hub

    async def frames():
        seq = 0
        while not await request.is_disconnected():
            packet = await hub.newer(seq, timeout_s=1.0)
            if packet is None:
                continue
            seq = packet.seq
            yield (f"--{BOUNDARY}\r\nContent-Type: image/jpeg\r\n"
                   f"Content-Length: {len(packet.jpeg)}\r\n\r\n").encode() + packet.jpeg + b"\r\n"

    return StreamingResponse(frames(), media_type=f"multipart/x-mixed-replace; boundary={BOUNDARY}")
