"""A trial recorded as a ROS 2 bag (MCAP) and an overlay video (app.supervision.recording):
read back with rosbags, value for value; replayed as a source; and never in the loop's way."""

from __future__ import annotations

import bisect
import json
import threading
import time

import numpy as np
import pytest

from app.io.video import VideoSource
from app.supervision.frames import FrameHub
from app.supervision.recording import BACKLOG, TrialRecording
from app.supervision.store import Store
from app.supervision.supervisor import Supervisor, TrialRequest
from tests.app.conftest import wait_for

START_WALL_S = 1_700_000_000.0


def read_bag(folder):
    """{topic: [(stamp s, message)]} and {topic: type} of a recording's bag."""
    from rosbags.highlevel import AnyReader

    topics: dict[str, list] = {}
    with AnyReader([folder / "bag"]) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        for connection, stamp_ns, raw in reader.messages():
            message = reader.deserialize(raw, connection.msgtype)
            topics.setdefault(connection.topic, []).append((stamp_ns * 1e-9, message))
    return topics, types


def test_what_is_recorded_reads_back_with_rosbags(tmp_path):
    recording = TrialRecording(tmp_path / "t1", start_wall_s=START_WALL_S, overlay=None)
    left = np.zeros((24, 32, 3), np.uint8)
    left[..., 2] = 200
    right = np.full((24, 32, 3), 7, np.uint8)
    recording.frame(0.5, left, right)
    recording.frame(0.6, left, None)  # a frame whose right eye was never rendered
    recording.arm(0.51, np.array([0.01, -0.02, -0.1]), np.array([0.011, -0.02, -0.1]))
    recording.valve(0.52, True)
    recording.event(0.53, "approve", "t1.1", "sam", {"score": np.float32(0.5)})
    summary = recording.close()
    assert summary.error is None and summary.dropped == 0
    topics, types = read_bag(tmp_path / "t1")
    assert types == {"/endoscope/left/image_raw": "sensor_msgs/msg/Image",
                     "/endoscope/right/image_raw": "sensor_msgs/msg/Image",
                     "/PSM1/measured_cp": "geometry_msgs/msg/PoseStamped",
                     "/PSM1/setpoint_cp": "geometry_msgs/msg/PoseStamped",
                     "/clearfield/valve": "std_msgs/msg/Bool",
                     "/clearfield/events": "std_msgs/msg/String"}
    (stamp_s, image), _ = topics["/endoscope/left/image_raw"]
    assert stamp_s == pytest.approx(START_WALL_S + 0.5)
    assert image.header.stamp.sec == int(START_WALL_S) and image.encoding == "bgr8"
    np.testing.assert_array_equal(np.asarray(image.data).reshape(24, 32, 3), left)
    assert len(topics["/endoscope/right/image_raw"]) == 1
    (_, pose), = topics["/PSM1/measured_cp"]
    p, q = pose.pose.position, pose.pose.orientation
    assert (p.x, p.y, p.z) == (0.01, -0.02, -0.1) and (q.x, q.y, q.z, q.w) == (0, 0, 0, 1)
    assert topics["/PSM1/setpoint_cp"][0][1].pose.position.x == 0.011
    assert topics["/clearfield/valve"][0][1].data is True
    event = json.loads(topics["/clearfield/events"][0][1].data)
    assert event == {"kind": "approve", "time_s": 0.53, "proposal_id": "t1.1",
                     "actor": "sam", "detail": {"score": 0.5}}
    assert summary.messages["/PSM1/measured_cp"] == 1
    with pytest.raises(FileExistsError):
        TrialRecording(tmp_path / "t1")  # never over an earlier recording


def test_a_stuck_disk_never_holds_the_caller_and_what_it_drops_is_counted(tmp_path):
    recording = TrialRecording(tmp_path / "t2", overlay=None)
    stuck = threading.Event()
    recording._write = lambda *args: stuck.wait()  # the writer never finishes a message
    started = time.perf_counter()
    for i in range(BACKLOG + 50):
        recording.arm(0.01 * i, np.zeros(3), np.zeros(3))
    # Each call only queues: far below one control period (10 ms) for all of them.
    per_call_ms = 1000 * (time.perf_counter() - started) / (BACKLOG + 50)
    assert per_call_ms < 1.0, per_call_ms
    assert recording.summary.dropped >= 49  # the queue holds BACKLOG, one is being written
    recording.finish()  # returns at once, the writer still stuck
    stuck.set()
    assert recording.close(timeout_s=30).dropped >= 49


@pytest.mark.slow  # a simulated trial to its first execution, about 5 s
def test_serve_record_writes_each_trial_as_a_bag_that_replays(tmp_path):
    supervisor = Supervisor(Store(tmp_path / "r.db"), FrameHub(), allow_auto_approve=True,
                            record_dir=tmp_path / "rec")
    supervisor.start()
    try:
        trial_id = supervisor.start_trial(TrialRequest(auto_approve=True, realtime=False))
        wait_for(lambda: any(e["kind"] == "executed" for e in supervisor.events(limit=5000)),
                 120, "an execution")
    finally:
        supervisor.stop()
    folder = tmp_path / "rec" / trial_id
    topics, types = read_bag(folder)
    images = topics["/endoscope/left/image_raw"]
    measured = topics["/PSM1/measured_cp"]
    assert len(images) > 10 and len(measured) > 10 * len(images) / 4  # 100 Hz against 30
    stamps = [s for s, _ in measured]
    assert all(b > a for a, b in zip(stamps, stamps[1:], strict=False))
    assert [m.data for _, m in topics["/clearfield/valve"]][:2] == [False, True]
    kinds = [json.loads(m.data)["kind"] for _, m in topics["/clearfield/events"]]
    assert kinds[0] == "trial_started" and {"proposal", "approve", "executed"} <= set(kinds)
    assert kinds[-1] == "done"
    # The tip moved where the arm was told: each setpoint and the measured pose after it
    # agree to a tenth of a mm (the simulated arm has no lag by default). The trial is
    # stopped at any tick, so the last setpoint may have none after it.
    def xyz(message):
        return np.array([message.pose.position.x, message.pose.position.y,
                         message.pose.position.z])

    setpoints = topics["/PSM1/setpoint_cp"]
    after = [bisect.bisect_right(stamps, s) for s, _ in setpoints]
    gaps = [np.linalg.norm(xyz(m) - xyz(measured[k][1]))
            for (_, m), k in zip(setpoints, after, strict=True) if k < len(measured)]
    assert len(gaps) > 10 and max(gaps) < 1e-4, (len(gaps), max(gaps, default=None))
    overlay = list(VideoSource(folder / "overlay.mp4"))
    first = images[0][1]
    assert len(overlay) == len(images) and overlay[0].shape == (first.height, first.width, 3)
    replayed = VideoSource(folder / "bag")
    assert len(replayed) == len(images) and replayed.fps == pytest.approx(30.0, rel=0.2)


@pytest.mark.slow  # a simulated trial through the engine process, about 10 s
def test_serve_with_record_records_through_the_engine_process(settings, tmp_path):
    """`clearfield serve --record DIR` as it runs (the loop in its engine process, a real
    HTTP server on loopback): a scripted, self-approving trial lands in DIR/<id>/bag."""
    import dataclasses

    import httpx

    from tests.app.conftest import AUTH, LiveServer

    settings = dataclasses.replace(settings, allow_auto_approve=True,
                                   record_dir=str(tmp_path / "rec"))
    with LiveServer(settings) as server:
        api = httpx.Client(base_url=server.url, headers=AUTH, timeout=30)
        response = api.post("/api/trials", json={"auto_approve": True, "realtime": False})
        assert response.status_code == 201, response.text
        trial_id = response.json()["id"]
        wait_for(lambda: any(e["kind"] == "executed"
                             for e in api.get("/api/events?limit=5000").json()), 120,
                 "an execution")
    topics, _ = read_bag(tmp_path / "rec" / trial_id)
    kinds = [json.loads(m.data)["kind"] for _, m in topics["/clearfield/events"]]
    assert {"trial_started", "approve", "executed"} <= set(kinds)
    assert len(topics["/endoscope/left/image_raw"]) > 10


def test_serve_refuses_a_record_folder_it_cannot_make(tmp_path):
    import subprocess
    import sys

    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    result = subprocess.run([sys.executable, "-m", "app.cli", "serve", "--record",
                             str(blocker / "rec"), "--port", "0", "--viser-port", "0",
                             "--db", str(tmp_path / "r.db")], capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 2
    assert result.stderr.strip().splitlines()[-1].startswith("clearfield: error: --record")
