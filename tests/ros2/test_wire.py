"""ClearField's generated types against an independent CDR codec: rosbags' own, with its own
copy of the ROS 2 Jazzy definitions and crtk_msgs registered here from the .msg files.

For each type ClearField publishes, a message with non-trivial values (written out below,
the reference) serialised by Cyclone decodes in rosbags to those values, one serialised by
rosbags decodes in Cyclone to them, and both give the same bytes.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from rosbags.interfaces import Nodetype

from app.ros.dds_types import CLEARFIELD_TYPES, message_type

HEADER = {"stamp": {"sec": 1_797_000_123, "nanosec": 999_999_999}, "frame_id": "PSM1_base"}
MESSAGES = {
    "geometry_msgs/msg/PoseStamped": {
        "header": HEADER,
        "pose": {"position": {"x": 0.1, "y": -0.25, "z": 3.5e-3},
                 "orientation": {"x": 0.5, "y": -0.5, "z": 0.5, "w": 0.5}}},
    "crtk_msgs/msg/OperatingState": {
        "header": HEADER, "state": "ENABLED", "is_homed": True, "is_busy": False},
    "crtk_msgs/msg/StringStamped": {
        "header": {"stamp": {"sec": -5, "nanosec": 7}, "frame_id": ""},
        "string": "home — Schließer ✓"},  # UTF-8 of more than one byte a character
    "sensor_msgs/msg/Image": {
        "header": HEADER, "height": 2, "width": 3, "encoding": "rgb8", "is_bigendian": 0,
        "step": 9, "data": bytes(range(250, 256)) + bytes(range(12))},
    "sensor_msgs/msg/CameraInfo": {
        "header": HEADER, "height": 480, "width": 640, "distortion_model": "plumb_bob",
        "d": [-0.25, 0.125, 0.0, 1e-3, -2e-4],
        "k": [500.0, 0.0, 320.5, 0.0, 501.0, 240.25, 0.0, 0.0, 1.0],
        "r": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        "p": [500.0, 0.0, 320.5, -2.5, 0.0, 501.0, 240.25, 0.0, 0.0, 0.0, 1.0, 0.0],
        "binning_x": 1, "binning_y": 4_294_967_295,
        "roi": {"x_offset": 10, "y_offset": 20, "height": 240, "width": 320,
                "do_rectify": True}},
    "sensor_msgs/msg/JointState": {
        "header": HEADER, "name": ["outer_yaw", "outer_pitch", "insertion"],
        "position": [0.5, -1.25, 0.125], "velocity": [], "effort": [1.5e3, -2.0, 0.0]},
    "std_msgs/msg/Bool": {"data": True},
    "std_msgs/msg/String": {"data": "clearfield"},
    "std_msgs/msg/Empty": {"structure_needs_at_least_one_member": 0},
}


def test_every_type_clearfield_publishes_is_checked_here():
    assert set(MESSAGES) == set(CLEARFIELD_TYPES)


# -- building and reading messages of either library ---------------------------------------
def cyclone_message(ros_type: str, values: dict):
    cls = message_type(ros_type)
    fields = {}
    for name, value in values.items():
        annotation = cls.__annotations__[name]
        nested = isinstance(annotation, type) and hasattr(annotation, "__idl_typename__")
        fields[name] = cyclone_message(annotation.__ros_type__, value) if nested else value
    return cls(**fields)


def rosbags_message(store, ros_type: str, values: dict):
    """rosbags' convention: sequences and arrays of numbers are numpy arrays."""
    _constants, definitions = store.fielddefs[ros_type]
    fields = {}
    for name, (kind, detail) in definitions:
        value = values[name]
        if kind is Nodetype.NAME:
            value = rosbags_message(store, detail, value)
        elif kind in (Nodetype.ARRAY, Nodetype.SEQUENCE) and detail[0][0] is Nodetype.BASE:
            base = detail[0][1][0]
            if base != "string":
                value = np.frombuffer(value, np.uint8) if base == "uint8" else \
                    np.array(value, dtype=np.dtype(base))
        fields[name] = value
    return store.types[ros_type](**fields)


def plain(message) -> dict:
    """Either library's message as the dicts, lists and scalars of MESSAGES."""
    out = {}
    for field in dataclasses.fields(message):
        if field.name == "__msgtype__":
            continue
        value = getattr(message, field.name)
        if dataclasses.is_dataclass(value):
            value = plain(value)
        elif isinstance(value, np.ndarray):
            value = value.tobytes() if value.dtype == np.uint8 else value.tolist()
        elif isinstance(value, np.generic):
            value = value.item()
        out[field.name] = value
    return out


# -- the checks -------------------------------------------------------------------------------
@pytest.mark.parametrize("ros_type", sorted(MESSAGES))
def test_cyclone_writes_what_rosbags_reads(store, ros_type):
    data = cyclone_message(ros_type, MESSAGES[ros_type]).serialize()
    assert plain(store.deserialize_cdr(data, ros_type)) == MESSAGES[ros_type]


@pytest.mark.parametrize("ros_type", sorted(MESSAGES))
def test_rosbags_writes_what_cyclone_reads(store, ros_type):
    data = bytes(store.serialize_cdr(rosbags_message(store, ros_type, MESSAGES[ros_type]),
                                     ros_type))
    assert plain(message_type(ros_type).deserialize(data)) == MESSAGES[ros_type]


@pytest.mark.parametrize("ros_type", sorted(MESSAGES))
def test_both_write_the_same_bytes(store, ros_type):
    cyclone = cyclone_message(ros_type, MESSAGES[ros_type]).serialize()
    rosbags = bytes(store.serialize_cdr(rosbags_message(store, ros_type, MESSAGES[ros_type]),
                                        ros_type))
    assert cyclone[:4] == b"\x00\x01\x00\x00"  # CDR, little-endian: what rmw_cyclonedds sends
    assert cyclone == rosbags


def test_a_full_frame_goes_as_bytes_both_ways(store):
    rng = np.random.default_rng(21)
    frame = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    image = message_type("sensor_msgs/msg/Image")(height=480, width=640, encoding="rgb8",
                                                  step=1920, data=frame)  # numpy, no copy
    data = image.serialize()
    # encapsulation 4, stamp 8, frame_id '' 4+1+3 (length, NUL, padding), height and
    # width 8, encoding 'rgb8' 4+5 and is_bigendian 1 (+2 padding), step 4, length 4
    assert len(data) == 4 + 8 + 8 + 8 + 12 + 4 + 4 + frame.size
    decoded = store.deserialize_cdr(data, "sensor_msgs/msg/Image")
    assert np.array_equal(decoded.data.reshape(480, 640, 3), frame)
    back = message_type("sensor_msgs/msg/Image").deserialize(
        bytes(store.serialize_cdr(decoded, "sensor_msgs/msg/Image")))
    assert isinstance(back.data, bytes)  # one block, not 921,600 ints
    assert np.array_equal(np.frombuffer(back.data, np.uint8).reshape(480, 640, 3), frame)


def test_octets_come_from_any_bytes_like_value_and_only_from_octets(store):
    image_type = message_type("sensor_msgs/msg/Image")
    for value in ([1, 2, 255], bytearray(b"\x01\x02\xff"), np.array([1, 2, 255], np.uint8),
                  np.array([[1, 0], [2, 0], [255, 0]], np.uint8)[:, 0]):  # not contiguous
        decoded = store.deserialize_cdr(image_type(data=value).serialize(),
                                        "sensor_msgs/msg/Image")
        assert decoded.data.tolist() == [1, 2, 255], value
    with pytest.raises(Exception, match="data"):
        image_type(data=np.array([1, 2], np.uint16)).serialize()
    with pytest.raises(Exception, match="data"):
        image_type(data=[256]).serialize()
