"""The live channel (WebSocket) and the plain video feed (MJPEG).

/api/live sends two kinds of message: text, the state as JSON (about 10 per second, and at
once after each audit event); binary, frame packets (app.frames). A client acknowledges
each frame packet with the text "ack"; the next one goes out only then, and it is the
newest there is, so a slow client skips frames instead of queueing them.
"""

from __future__ import annotations

import asyncio
import json
import time

from fastapi import APIRouter, Request, WebSocket, WebSocketDisconnect
from fastapi.responses import StreamingResponse

from app.api.deps import Reader, SupervisorDep, check_websocket

__all__ = ["router"]

router = APIRouter(prefix="/api")

STATE_PERIOD_S = 0.1
BOUNDARY = "clearfield-frame"


@router.websocket("/live")
async def live(websocket: WebSocket) -> None:
    app = websocket.app
    refused = check_websocket(websocket, app.state.settings)
    if refused is not None:
        await websocket.close(code=refused)  # before accept: the handshake gets a 403
        return
    await websocket.accept()
    supervisor, hub = app.state.supervisor, app.state.hub
    acked = asyncio.Event()
    acked.set()
    changed = asyncio.Event()
    loop = asyncio.get_running_loop()

    def on_event(_event: dict) -> None:
        loop.call_soon_threadsafe(changed.set)

    supervisor.listeners.append(on_event)

    async def receive() -> None:
        while True:
            message = await websocket.receive_text()
            if message == "ack":
                acked.set()

    reader = asyncio.create_task(receive())
    seq, last_state = 0, 0.0
    try:
        while not reader.done():
            now = time.monotonic()
            if changed.is_set() or now - last_state >= STATE_PERIOD_S:
                changed.clear()
                last_state = now
                state = await asyncio.to_thread(supervisor.state)
                await websocket.send_text(json.dumps({"type": "state", "state": state}))
            if not acked.is_set():
                await _first(acked.wait(), changed.wait(), timeout_s=STATE_PERIOD_S)
                continue
            packet = await hub.newer(seq, timeout_s=STATE_PERIOD_S)
            if packet is not None:
                seq = packet.seq
                acked.clear()
                await websocket.send_bytes(packet.wire)
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        reader.cancel()
        if on_event in supervisor.listeners:
            supervisor.listeners.remove(on_event)


async def _first(*aws, timeout_s: float) -> None:
    tasks = [asyncio.ensure_future(a) for a in aws]
    try:
        await asyncio.wait(tasks, timeout=timeout_s, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for task in tasks:
            task.cancel()


@router.get("/video.mjpg", dependencies=[Reader], tags=["live"],
            response_class=StreamingResponse)
async def video(request: Request, supervisor: SupervisorDep) -> StreamingResponse:
    """The endoscope feed as MJPEG (multipart/x-mixed-replace), newest frame each time."""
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
