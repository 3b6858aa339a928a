"""What `clearfield sim ros --ros 2` puts on the wire, read by an independent decoder: each
message of each of its topics, taken live here, serialised again (XCDR1, as it came) and
decoded by rosbags' own CDR codec with its own ROS 2 Jazzy definitions, gives values a
ROS 2 node can use: finite poses and unit quaternions, stamps that increase, images whose
size and encoding agree with their camera_info, intrinsics and baseline that agree with the
calibration the simulator wrote. The DDS names and type hashes are those a Jazzy node
announces (tests/ros2/test_wire.py checks the types alone, tests/ros2/test_names.py the
rules)."""

from __future__ import annotations

import collections
import json
import math
import threading

import numpy as np
import pytest

from app.ros.dds_types import dds_type_name, message_type, type_hash
from tests.ros2.conftest import wait_until
from tests.ros2.simros import SimRos2

pytestmark = pytest.mark.slow

# Every topic the simulator publishes, and its type (app/ros/sim_node.py).
TOPICS = {
    "/PSM1/operating_state": "crtk_msgs/msg/OperatingState",
    "/PSM1/measured_cp": "geometry_msgs/msg/PoseStamped",
    "/PSM1/setpoint_cp": "geometry_msgs/msg/PoseStamped",
    "/PSM1/measured_js": "sensor_msgs/msg/JointState",
    "/ECM/measured_cp": "geometry_msgs/msg/PoseStamped",
    "/endoscope/left/image_raw": "sensor_msgs/msg/Image",
    "/endoscope/right/image_raw": "sensor_msgs/msg/Image",
    "/endoscope/left/camera_info": "sensor_msgs/msg/CameraInfo",
    "/endoscope/right/camera_info": "sensor_msgs/msg/CameraInfo",
    "/clearfield_sim/ground_truth": "std_msgs/msg/String",
}
KEPT = 12  # messages kept a topic (two eyes of 320x240 bgr8: 2.8 MB)


def stamp_s(message) -> float:
    """A rosbags message's header stamp (builtin_interfaces/msg/Time) in seconds."""
    return message.header.stamp.sec + message.header.stamp.nanosec * 1e-9


def test_every_message_the_simulator_publishes_decodes_in_rosbags(make_ral2, ros2_env,
                                                                  tmp_path, store):
    ral = make_ral2("wire")
    sim = SimRos2(ros2_env, tmp_path, "--bleed-after", "0")
    try:
        sim.wait_ready(ral)
        taken: dict[str, collections.deque] = {t: collections.deque(maxlen=KEPT)
                                                for t in TOPICS}
        lock = threading.Lock()
        subscribers = {}
        for topic, ros_type in TOPICS.items():
            def keep(message, topic=topic):
                data = message.serialize()  # as it came: XCDR1, little-endian
                with lock:
                    taken[topic].append(data)
            subscribers[topic] = ral.subscriber(topic, message_type(ros_type), keep)
        wait_until(lambda: all(len(d) == KEPT for d in taken.values()), 30,
                   f"{KEPT} messages on each of the simulator's topics")
        with lock:
            wire = {topic: list(d) for topic, d in taken.items()}
        for topic, subscriber in subscribers.items():
            # Named on DDS as a Jazzy node names it, with the type hash it announces.
            (writer,) = [subscriber.reader.get_matched_publication_data(handle)
                         for handle in subscriber.reader.get_matched_publications()]
            assert writer.topic_name == "rt" + topic
            assert writer.type_name == dds_type_name(TOPICS[topic])
            userdata = next(p for p in writer.qos if type(p).__name__ == "Userdata")
            assert userdata.data == f"typehash={type_hash(TOPICS[topic])};".encode()
    finally:
        sim.stop()
    assert all(data[:4] == b"\x00\x01\x00\x00" for topic in wire for data in wire[topic])
    decoded = {topic: [store.deserialize_cdr(data, TOPICS[topic]) for data in wire[topic]]
               for topic in TOPICS}
    registration = json.loads(sim.registration.read_text())

    for topic in TOPICS:  # every stamped message: newer than the one before
        if TOPICS[topic] != "std_msgs/msg/String":
            stamps = [stamp_s(m) for m in decoded[topic]]
            assert all(np.diff(stamps) > 0), (topic, stamps)
            assert all(m.header.stamp.nanosec < 1_000_000_000 for m in decoded[topic])

    for topic, frame in (("/PSM1/measured_cp", "PSM1_base"),
                         ("/PSM1/setpoint_cp", "PSM1_base"), ("/ECM/measured_cp", "ECM_base")):
        for message in decoded[topic]:
            p, q = message.pose.position, message.pose.orientation
            assert message.header.frame_id == frame
            assert all(math.isfinite(v) for v in (p.x, p.y, p.z, q.x, q.y, q.z, q.w))
            assert math.hypot(q.x, q.y, q.z, q.w) == pytest.approx(1.0, abs=1e-9), topic
    assert abs(decoded["/PSM1/measured_cp"][-1].pose.position.z) < 0.3  # m: at the RCM's

    for message in decoded["/PSM1/measured_js"]:
        assert list(message.name) == ["outer_yaw", "outer_pitch", "outer_insertion"]
        assert message.position.shape == (3,) and np.all(np.isfinite(message.position))

    states = decoded["/PSM1/operating_state"]
    assert {(m.state, m.is_homed, m.is_busy) for m in states} == {("DISABLED", False, False)}

    for side in ("left", "right"):
        infos = decoded[f"/endoscope/{side}/camera_info"]
        for image in decoded[f"/endoscope/{side}/image_raw"]:
            assert (image.encoding, image.is_bigendian) == ("bgr8", 0)
            assert image.step == 3 * image.width and image.data.size == image.height * image.step
            assert (image.width, image.height) == (infos[-1].width, infos[-1].height) == (
                registration["width_px"], registration["height_px"])
            assert image.header.frame_id == f"endoscope_{side}"
        image_stamps = {stamp_s(m) for m in decoded[f"/endoscope/{side}/image_raw"]}
        assert {stamp_s(m) for m in infos} & image_stamps  # each frame with its own info
        for info in infos:
            assert info.distortion_model == "plumb_bob" and info.d.tolist() == [0.0] * 5
            assert np.allclose(info.k.reshape(3, 3), registration["K"])
            assert info.r.tolist() == np.eye(3).reshape(-1).tolist()
            assert info.p[0] == info.k[0] and info.p[10] == 1.0
    right = decoded["/endoscope/right/camera_info"][-1]
    assert decoded["/endoscope/left/camera_info"][-1].p[3] == 0.0
    assert -1000.0 * right.p[3] / right.p[0] == pytest.approx(registration["baseline_mm"])
    left = decoded["/endoscope/left/image_raw"][-1].data.reshape(240, 320, 3)
    assert left.std() > 1.0  # a picture, not a blank

    truths = [json.loads(m.data) for m in decoded["/clearfield_sim/ground_truth"]]
    assert all(np.diff([t["time_s"] for t in truths]) > 0)
    assert truths[-1]["injected_ml"] >= 0.0 and truths[-1]["valve_open"] is False
