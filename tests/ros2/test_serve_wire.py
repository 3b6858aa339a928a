"""What `clearfield serve --source ros --arm ros --ros 2` sends the arm, read by an independent
decoder: a third participant here, on the domain of `sim ros --ros 2` and serve, takes
every sample of the arm's command topics off the live traffic, as Cyclone received it (the
serialised bytes, before any decoding in Python), and rosbags' own CDR codec decodes them
with its own ROS 2 Jazzy definitions to what the code sends: servo_cp poses in the arm's
base frame, finite, with unit quaternions, inside the calibration's workspace, each at most
the step law's 0.75 mm from a pose the arm had published before it and from the setpoint
before it (core/control.py), stamped in increasing order, and none after an abort (the
REST API's, mid-execution); the hold (std_msgs/Empty) that abort sends; the
suction valve's std_msgs/Bool, open through the execution and closed by the abort. Serve
commands no state and no move_cp (the app never powers, homes or moves an arm by itself
outside an approved execution): its writers of those are on DDS, named as a Jazzy node
names them, and `robot check --ros 2`'s state_command (enable, home) and servo_cp, sent
before serve starts, are decoded too. Each writer's DDS topic, type name and type hash are
those a Jazzy node announces (tests/ros2/test_sim_wire.py does the same for the
simulator's topics, tests/ros2/test_wire.py checks the types alone)."""

from __future__ import annotations

import collections
import math
import threading
import time

import numpy as np
import pytest
from cyclonedds.qos import Policy

from app.ros.dds_types import dds_type_name, message_type, type_hash
from app.ros.ral2 import _QOS_LOCK, _delete, _qos, profile_for
from core.control import ControlParams
from core.ports import Calibration
from tests.ros2.conftest import wait_until
from tests.ros2.test_serve_ros2 import Setup

pytestmark = pytest.mark.slow

POSE = "geometry_msgs/msg/PoseStamped"
# Every topic ClearField's arm client and valve write (app/ros/crtk.py CrtkArm,
# app/ros/devices.py RosValve, as app/ros/session.py makes them for /PSM1), and its type.
COMMANDS = {
    "/PSM1/servo_cp": POSE,
    "/PSM1/move_cp": POSE,
    "/PSM1/hold": "std_msgs/msg/Empty",
    "/PSM1/state_command": "crtk_msgs/msg/StringStamped",
    "/PSM1/suction": "std_msgs/msg/Bool",
}
MEASURED = "/PSM1/measured_cp"  # the simulator's: where the tip was, for the step law
CRTK_STATE_COMMANDS = {"enable", "disable", "home", "unhome", "pause", "resume"}
STEP_M = ControlParams().step_m  # the step law's gamma_s: 0.75 mm a tick
CHECK_STEP_M = 0.0005  # robot check's own servo_cp step (app/ros/check.py STEP_M)
# Serve's setpoints seen in the execution that is aborted (0.6 s of it: under load the loop
# may hold by itself first, on a stalled frame, and that execution is retried).
SERVO_TAKEN = 60
ATTEMPTS = 4


class Wire:
    """A reader of one topic on `ral`'s participant, with the QoS a Ral2 subscriber of it has
    (reliable, volatile, XCDR1; its history deep enough that no sample is overwritten
    before it is taken), that keeps each sample's serialised bytes as Cyclone received them
    (`ddspy_take`: the binding's own take, minus its decoding) with the GUID of the
    participant whose writer sent it."""

    def __init__(self, ral, topic: str, ros_type: str, depth: int = 4096) -> None:
        from cyclonedds.core import GuardCondition, ReadCondition, SampleState, WaitSet
        from cyclonedds.sub import DataReader

        self.topic, self.ros_type = topic, ros_type
        self.reader = DataReader(ral.participant, ral._topic(topic, message_type(ros_type)),
                                 qos=_qos(profile_for(ros_type, depth), ros_type))
        self.samples: list[tuple[bytes, str | None]] = []
        self._lock = threading.Lock()
        self._senders: dict[int, str | None] = {}
        self._closed = False
        self._data = ReadCondition(self.reader, SampleState.NotRead)
        self._wake = GuardCondition(ral.participant)
        self._waitset = WaitSet(ral.participant)
        self._waitset.attach(self._data)
        self._waitset.attach(self._wake)
        self._thread = threading.Thread(target=self._run, name=f"wire {topic}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        from cyclonedds._clayer import ddspy_take
        from cyclonedds.core import InstanceState, SampleState, ViewState
        from cyclonedds.util import duration

        mask = SampleState.Any | ViewState.Any | InstanceState.Any
        while not self._closed:
            self._waitset.wait(duration(infinite=True))
            while not self._closed:
                taken = ddspy_take(self.reader._ref, mask, 256)
                assert not isinstance(taken, int), f"take on {self.topic}: {taken}"
                kept = [(bytes(data), self._sender(info.publication_handle))
                        for data, info in taken if info.valid_data]
                with self._lock:
                    self.samples.extend(kept)
                if len(taken) < 256:
                    break

    def _sender(self, handle: int) -> str | None:
        if handle not in self._senders:
            with _QOS_LOCK:
                data = self.reader.get_matched_publication_data(handle)
            self._senders[handle] = None if data is None else str(data.participant_key)
        return self._senders[handle]

    def taken(self, sender: str | None = None) -> list[bytes]:
        """The bytes of each sample so far (of one participant's writer, given its GUID)."""
        with self._lock:
            return [data for data, s in self.samples if sender is None or s == sender]

    def writers(self) -> list:
        """The writers matched now (Cyclone's DcpsPublication samples)."""
        with _QOS_LOCK:
            return [self.reader.get_matched_publication_data(handle)
                    for handle in self.reader.get_matched_publications()]

    def close(self) -> None:
        self._closed = True
        self._wake.set(True)
        self._thread.join(timeout=5.0)
        for entity in (self._waitset, self._wake, self._data, self.reader):
            _delete(entity)


def stamp_s(message) -> float:
    """A rosbags message's header stamp (builtin_interfaces/msg/Time) in seconds."""
    return message.header.stamp.sec + message.header.stamp.nanosec * 1e-9


def position(message) -> np.ndarray:
    p = message.pose.position
    return np.array([p.x, p.y, p.z])


def check_pose(message, frame: str) -> None:
    p, q = message.pose.position, message.pose.orientation
    assert message.header.frame_id == frame
    assert all(math.isfinite(v) for v in (p.x, p.y, p.z, q.x, q.y, q.z, q.w)), message
    assert math.hypot(q.x, q.y, q.z, q.w) == pytest.approx(1.0, abs=1e-9), message
    assert 0 <= message.header.stamp.nanosec < 1_000_000_000


def same_as_cyclone(decoded, data: bytes, ros_type: str) -> None:
    """rosbags' values are those Cyclone's own decoding (ClearField's generated type) gives."""
    cyclone = message_type(ros_type).deserialize(data)
    if ros_type == POSE:
        assert (position(decoded) == position(cyclone)).all()
        q, c = decoded.pose.orientation, cyclone.pose.orientation
        assert (q.x, q.y, q.z, q.w) == (c.x, c.y, c.z, c.w)
    if hasattr(cyclone, "header"):
        assert (decoded.header.stamp.sec, decoded.header.stamp.nanosec,
                decoded.header.frame_id) == (cyclone.header.stamp.sec,
                                             cyclone.header.stamp.nanosec,
                                             cyclone.header.frame_id)
    for field in ("data", "string"):
        if hasattr(cyclone, field):
            assert getattr(decoded, field) == getattr(cyclone, field)


def moving(setup) -> bool:
    """Approve the next proposal; whether the arm then moved (the loop's own phase, as
    Setup.executing waits for it), False if the execution ended first: under load the
    loop may hold the arm by itself (a stalled frame) before the state is polled."""
    def proposal():
        r = setup.api.get("/api/proposals/current")
        return r.json() if r.status_code == 200 else None
    pid = wait_until(proposal, 60, "a proposal")["id"]
    if setup.api.post(f"/api/proposals/{pid}/approve").status_code != 200:
        return False  # expired or closed while it was being approved

    def moved_or_over():
        state = setup.api.get("/api/state").json()
        if state["phase"] == "EXECUTING" and state["arm"] and not state["arm"]["holding"]:
            return "moved"
        return setup.api.get(f"/api/proposals/{pid}").json()["status"] != "executing" \
            and "over"
    return wait_until(moved_or_over, 10, "the arm to move") == "moved"


def test_what_serve_sends_the_arm_decodes_in_rosbags(make_ral2, ros2_env, tmp_path, store):
    started = time.monotonic()
    ral = make_ral2("clearfield_wire")
    # Readers first: robot check's commands, then serve's, are all taken.
    wires = {topic: Wire(ral, topic, ros_type)
             for topic, ros_type in {**COMMANDS, MEASURED: POSE}.items()}
    setup = None
    try:
        setup = Setup(ros2_env, ral, tmp_path)
        servo, valve = wires["/PSM1/servo_cp"], wires["/PSM1/suction"]
        # Serve's participant: the one writer of the valve's topic (the simulator reads it,
        # robot check has none), made with the trial's session; it names itself
        # clearfield_serve.
        (valve_writer,) = wait_until(valve.writers, 60, "serve's valve writer")
        serve = str(valve_writer.participant_key)
        assert "clearfield_serve" in ral.describe(serve), ral.describe(serve)
        streams = []  # where each attempt's setpoints begin among serve's
        for attempt in range(ATTEMPTS):
            streams.append(len(servo.taken(serve)))
            valves = len(valve.taken(serve))
            if moving(setup):
                # Opened at the approval, before the first setpoint.
                wait_until(lambda v=valves: len(valve.taken(serve)) > v, 5,
                           "the valve's opening")
                wait_until(lambda: len(servo.taken(serve)) - streams[-1] >= SERVO_TAKEN or (
                    setup.api.get("/api/state").json()["arm"] or {"holding": True})["holding"],
                    10, f"{SERVO_TAKEN} of serve's servo_cp setpoints, or the arm held")
                held = len(wires["/PSM1/hold"].taken(serve))
                asked = time.time()
                abort = setup.api.post("/api/abort")
                aborted_s = time.time()
                assert abort.status_code == 200, abort.text
                if abort.json()["aborted"] and \
                        len(servo.taken(serve)) - streams[-1] >= SERVO_TAKEN:
                    break
            assert attempt < ATTEMPTS - 1, "the loop held by itself before each abort"
            # The loop held the arm by itself first (a late tick, a stalled frame on a
            # loaded machine), or the execution ended: resumed once the hold's cause
            # cleared, and tried again on the next proposal.
            state = setup.api.get("/api/state").json()
            print(f"attempt {attempt}: the arm held before the abort: "
                  f"{state['fault'] or state['phase_text']}")
            if state["fault"]:
                wait_until(lambda: (setup.api.get("/api/state").json().get("resume") or {})
                           .get("possible") and setup.api.post("/api/resume").status_code
                           == 200, 10, "the hold's cause to clear, and the resume")
        wait_until(lambda: len(wires["/PSM1/hold"].taken(serve)) > held, 5,
                   "serve's hold after the abort")
        wait_until(lambda: len(wires["/PSM1/suction"].taken(serve)) % 2 == 0, 5,
                   "the valve's closing")
        holds_before_close = len(wires["/PSM1/hold"].taken(serve))
        # Each of serve's writers on DDS: named as a Jazzy node names it, with its type hash,
        # the only writer of its topic now (robot check's participant has gone).
        qos = {}
        for topic, ros_type in COMMANDS.items():
            (writer,) = wires[topic].writers()
            assert str(writer.participant_key) == serve, topic
            assert writer.topic_name == "rt" + topic
            assert writer.type_name == dds_type_name(ros_type)
            userdata = next(p for p in writer.qos if type(p).__name__ == "Userdata")
            assert userdata.data == f"typehash={type_hash(ros_type)};".encode()
            qos[topic] = list(writer.qos)
        # The valve's command is latched (transient local); the arm's are volatile.
        assert Policy.Durability.TransientLocal in qos["/PSM1/suction"]
        assert all(Policy.Durability.Volatile in qos[t] for t in COMMANDS if t != "/PSM1/suction")
    finally:
        if setup is not None:
            setup.close()
        for wire in wires.values():
            wire.close()
    registration = Calibration.load(setup.sim.registration)
    taken = {topic: list(wire.samples) for topic, wire in wires.items()}
    assert all(data[:4] == b"\x00\x01\x00\x00" for topic in taken for data, _ in taken[topic])
    decoded = {topic: [(store.deserialize_cdr(data, (COMMANDS | {MEASURED: POSE})[topic]),
                        sender) for data, sender in samples]
               for topic, samples in taken.items()}
    for topic, samples in taken.items():
        for (data, _), (message, _) in zip(samples, decoded[topic], strict=True):
            same_as_cyclone(message, data, (COMMANDS | {MEASURED: POSE})[topic])

    def of(topic: str, who: str | None = None, not_who: str | None = None) -> list:
        return [m for m, s in decoded[topic] if (who is None or s == who)
                and (not_who is None or s != not_who)]

    # servo_cp from serve: the step law's setpoints, in the base frame and the workspace,
    # each within 0.75 mm of a pose the arm published before it, none after the abort.
    setpoints = of("/PSM1/servo_cp", serve)
    assert len(setpoints) >= SERVO_TAKEN
    low = np.asarray(registration.workspace_min_m) - 1e-6
    high = np.asarray(registration.workspace_max_m) + 1e-6
    for message in setpoints:
        check_pose(message, "PSM1_base")
        assert np.all(low <= position(message)) and np.all(position(message) <= high), (
            position(message), low, high)
    stamps = np.array([stamp_s(m) for m in setpoints])
    assert np.all(np.diff(stamps) > 0), stamps
    assert stamps[-1] <= aborted_s, (stamps[-1], asked, aborted_s)  # the stream stopped
    points = np.array([position(m) for m in setpoints])
    # Consecutive setpoints of one execution (and the rest after it), not across a retry.
    steps = np.concatenate([np.linalg.norm(np.diff(points[a:b], axis=0), axis=1)
                            for a, b in zip(streams, [*streams[1:], len(points)], strict=True)])
    measured = sorted((stamp_s(m), tuple(position(m))) for m in of(MEASURED))
    measured_s = np.array([s for s, _ in measured])
    measured_p = np.array([p for _, p in measured])
    anchors = []  # each setpoint's distance to the nearest pose published in the 1 s before
    for stamp, point in zip(stamps, points, strict=True):
        window = (measured_s <= stamp) & (measured_s > stamp - 1.0)
        assert window.any(), stamp
        anchors.append(float(np.linalg.norm(measured_p[window] - point, axis=1).min()))
    anchors = np.array(anchors)
    echoes = []  # how long after each new setpoint the arm's measured_cp showed it
    moved = np.linalg.norm(np.diff(points, axis=0), axis=1) > 0
    for k in np.flatnonzero(np.r_[True, moved]):
        shown = (measured_s >= stamps[k]) & (
            np.linalg.norm(measured_p - points[k], axis=1) < 1e-6)
        if shown.any():
            echoes.append(measured_s[shown].min() - stamps[k])
    print(f"\nserve's servo_cp: {len(setpoints)} setpoints in {len(streams)} execution(s), "
          f"{1e3 * np.median(np.diff(stamps)):.1f}"
          f" ms apart (p50); a new setpoint in measured_cp after p50 "
          f"{1e3 * np.median(echoes):.1f} ms, max {1e3 * max(echoes):.1f} ms "
          f"({len(echoes)} of them); consecutive steps p50 "
          f"{1e3 * np.median(steps):.3f} mm, max {1e3 * steps.max():.3f} mm, "
          f"{int((steps > STEP_M + 1e-6).sum())} over {1e3 * STEP_M:g} mm, "
          f"{int((steps == 0).sum())} the same as the one before; distance to the nearest "
          f"earlier measured_cp max {1e3 * anchors.max():.3f} mm ({len(measured)} measured_cp "
          f"taken, largest gap {1e3 * np.diff(measured_s).max():.1f} ms)")
    assert np.all(anchors <= STEP_M + 1e-6), anchors.max()
    # The simulated arm reaches each setpoint at its next step, so consecutive setpoints
    # are one step apart, or the same where a tick read the pose the one before it read.
    assert np.all(steps <= STEP_M + 1e-6), steps.max()

    # The hold the abort sent, and the valve: opened once at the approval, closed by it.
    holds = of("/PSM1/hold", serve)
    assert holds and all(m.structure_needs_at_least_one_member == 0 for m in holds)
    said = [m.data for m in of("/PSM1/suction", serve)]
    assert said[0] is True and said[-1] is False, said
    assert all(isinstance(v, bool) for v in said), said
    assert all(a != b for a, b in zip(said, said[1:], strict=False)), said  # changes only

    # Serve commands no state and no move_cp; robot check enabled and homed the arm (the
    # simulator starts disabled, not homed) and moved it out 5 mm and back by servo_cp.
    assert not of("/PSM1/state_command", serve) and not of("/PSM1/move_cp")
    commands = of("/PSM1/state_command", not_who=serve)
    assert [m.string for m in commands] == ["enable", "home"], commands
    assert {m.string for m in commands} <= CRTK_STATE_COMMANDS
    assert all(m.header.frame_id == "" for m in commands)
    assert np.all(np.diff([stamp_s(m) for m in commands]) > 0)
    checks = of("/PSM1/servo_cp", not_who=serve)
    assert len({s for _, s in decoded["/PSM1/servo_cp"] if s != serve}) == 1  # robot check
    for message in checks:
        check_pose(message, "PSM1_base")
    check_points = np.array([position(m) for m in checks])
    assert len(checks) >= 20  # 5 mm out and back at 0.5 mm a tick
    assert np.all(np.linalg.norm(np.diff(check_points, axis=0), axis=1)
                  <= CHECK_STEP_M + 1e-9)
    assert np.all(np.diff([stamp_s(m) for m in checks]) > 0)
    assert stamps[0] > max(stamp_s(m) for m in checks)  # check ran before serve

    counts = collections.Counter()
    for topic in COMMANDS:
        for _, sender in decoded[topic]:
            counts[(topic, "serve" if sender == serve else "robot check")] += 1
    serve_types = {COMMANDS[t] for (t, who) in counts if who == "serve"}
    all_types = {COMMANDS[t] for (t, _) in counts}
    print(f"serve on the wire, decoded by rosbags: {len(serve_types)} types, "
          f"{sum(n for (_, who), n in counts.items() if who == 'serve')} samples ("
          + ", ".join(f"{t} {n}" for (t, who), n in sorted(counts.items()) if who == "serve")
          + f"); with robot check's: {len(all_types)} types, {sum(counts.values())} samples ("
          + ", ".join(f"{t} {n}" for (t, who), n in sorted(counts.items())
                      if who == "robot check")
          + f" from robot check); {len(measured)} of the simulator's measured_cp; serve's "
          f"writers named and hashed: {len(COMMANDS)} topics; holds: {holds_before_close} "
          f"after the abort, {len(holds) - holds_before_close} as serve stopped; "
          f"{time.monotonic() - started:.1f} s")
