"""The frame hub (encode once, newest only) and the SQLite records, without a server."""

from __future__ import annotations

import asyncio
import sqlite3
import threading

import numpy as np

from app.supervision.frames import FrameHub, encode_packet, split_packet
from app.supervision.store import Store


def packet(seq: int):
    image = np.full((24, 32, 3), seq % 255, np.uint8)
    age = np.zeros((6, 8))
    age[2:4, 3:6] = [[1, 2, 3], [4, 5, 6]]
    layers = {"probability": np.full((6, 8), 0.5), "region": age > 0, "age": age,
              "start": (10, 20), "end": None, "trajectory": np.array([[10, 20], [11, 21]])}
    return encode_packet(seq, image, layers, seq / 30.0, {"phase": "DETECTING"})


def test_packet_round_trip():
    p = packet(7)
    header, jpeg, png = split_packet(p.wire)
    assert header["seq"] == 7 and header["phase"] == "DETECTING"
    assert header["width"] == 32 and header["height"] == 24
    assert header["start"] == [10, 20] and header["end"] is None
    assert header["trajectory"] == [[10, 20], [11, 21]] and header["age_max"] == 6.0
    import cv2
    layers = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
    assert layers.shape == (6, 8, 3)
    assert (layers[..., 1] > 0).sum() == 6  # the region
    assert layers[3, 5, 2] == 255 and layers[0, 0, 2] == 0  # the oldest pixel is brightest
    assert abs(int(layers[0, 0, 0]) - 127) <= 1  # P = 0.5
    assert jpeg[:2] == b"\xff\xd8"


def test_hub_gives_the_newest_and_never_a_backlog():
    hub = FrameHub()

    async def scenario():
        assert await hub.newer(0, timeout_s=0.01) is None
        waiter = asyncio.ensure_future(hub.newer(0))
        await asyncio.sleep(0)
        thread = threading.Thread(target=lambda: hub.publish(packet(1)))
        thread.start()
        thread.join()
        first = await asyncio.wait_for(waiter, 2)
        for seq in range(2, 10):  # a slow reader misses these
            hub.publish(packet(seq))
        newest = await hub.newer(first.seq)
        return first.seq, newest.seq

    assert asyncio.run(scenario()) == (1, 9)
    assert hub.published == 9


def test_store_round_trip_and_restart(tmp_path):
    path = tmp_path / "records.db"
    store = Store(path)
    store.add_trial("a", {"scene": "cavity"})
    store.put_proposal("a", {"id": "a.1", "created_s": 1.0, "expires_s": 31.0,
                             "status": "open", "reason": None}, [[1, 2], [3, 4]],
                       [[0.0, 1.0, 2.0]])
    first = store.add_event("a", "proposal", 1.0, "a.1", None, {"k": 1})
    store.add_event("a", "approve", 2.0, "a.1", "surgeon@127.0.0.1")
    store.set_proposal_status("a.1", "executing", None)
    store.add_trial("b", {"scene": "cavity"})
    store.end_trial("b", "done", {"liquid_suctioned_pct": 99.0})
    store.close()
    # A crash while trial "a" ran: on reopening it reads as failed, and its execution as
    # interrupted (not executing forever); nothing else changes.
    store = Store(path)
    trials = {t["id"]: t for t in store.trials()}
    assert trials["a"]["status"] == "failed" and "stopped" in trials["a"]["error"]
    assert trials["b"]["status"] == "done" and trials["b"]["metrics"]["liquid_suctioned_pct"] == 99
    assert store.proposal("a.1")["path_px"] == [[1, 2], [3, 4]]
    assert store.proposal("a.1")["status"] == "interrupted"
    assert "stopped during the execution" in store.proposal("a.1")["reason"]
    events = store.events()
    assert [e["kind"] for e in events] == ["proposal", "approve"]
    assert events[1]["actor"] == "surgeon@127.0.0.1" and events[0]["detail"] == {"k": 1}
    assert [e["kind"] for e in store.events(after=first)] == ["approve"]
    assert [e["kind"] for e in store.events(limit=1)] == ["approve"]  # the newest, last
    store.close()
    with sqlite3.connect(path) as db:  # a real file any SQLite tool can read
        assert db.execute("SELECT COUNT(*) FROM events").fetchone() == (2,)
