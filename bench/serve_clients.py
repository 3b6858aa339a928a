"""Dashboard clients for the serve benchmark, in their own process (so they do not share
the server's interpreter): N WebSocket clients on /api/live, some of which read slowly.

Each client acknowledges a frame packet after `delay` seconds (0 for a normal client, 0.2
for one that reads at 5 frames/s) and records, per frame, the wall time it arrived and the
server's encode time from the header. Prints one JSON object on stdout.

    python -m bench.serve_clients URL COOKIE --seconds 20 --clients 10 --slow 1
"""

from __future__ import annotations

import argparse
import asyncio
import json
import time

from websockets.asyncio.client import connect

from app.supervision.frames import split_packet


async def client(url: str, cookie: str, origin: str, delay_s: float, seconds: float) -> dict:
    arrivals, latencies_ms, seqs, states = [], [], [], 0
    async with connect(url, additional_headers={"Cookie": cookie, "Origin": origin},
                       max_size=None) as ws:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                message = await asyncio.wait_for(ws.recv(), timeout=end - time.monotonic())
            except TimeoutError:
                break
            if isinstance(message, str):
                states += 1
                continue
            now = time.time()
            header, _, _ = split_packet(message)
            arrivals.append(time.monotonic())
            latencies_ms.append(1000.0 * (now - header["sent_at"]))
            seqs.append(header["seq"])
            if delay_s:
                await asyncio.sleep(delay_s)
            await ws.send("ack")
    span = arrivals[-1] - arrivals[0] if len(arrivals) > 1 else 0.0
    return {"delay_s": delay_s, "frames": len(arrivals),
            "fps": (len(arrivals) - 1) / span if span else 0.0,
            "latency_ms": latencies_ms, "skipped": _skipped(seqs), "states": states}


def _skipped(seqs: list[int]) -> int:
    return sum(b - a - 1 for a, b in zip(seqs, seqs[1:], strict=False))


async def main_async(args) -> dict:
    origin = args.url.replace("ws://", "http://").rsplit("/api/", 1)[0]
    delays = [0.2] * args.slow + [0.0] * (args.clients - args.slow)
    results = await asyncio.gather(*(client(args.url, args.cookie, origin, d, args.seconds)
                                     for d in delays))
    return {"clients": list(results)}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("url")
    parser.add_argument("cookie")
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--clients", type=int, default=10)
    parser.add_argument("--slow", type=int, default=1)
    args = parser.parse_args()
    print(json.dumps(asyncio.run(main_async(args))))


if __name__ == "__main__":
    main()
