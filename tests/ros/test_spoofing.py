"""A second node that publishes as the arm or the camera, over a real roscore: the arm's
client, the camera, `robot check` and `serve --source ros --arm ros` fault on it, name the
nodes, and never believe its pose (app.ros.guard; security finding 6 of issue 24)."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from tests.ros.conftest import SimRos, wait_until
from tests.ros.test_robot_check import check

pytestmark = pytest.mark.slow
SIM = "/clearfield_sim"  # the simulator's node (not anonymous: as a dVRK console's)


class Spoofer:
    """`python -m tests.ros.spoofer` in its own process: its node's name, and when it sent
    its first message (time.monotonic, as the guard's clock)."""

    def __init__(self, uri: str, *args: str) -> None:
        self.process = subprocess.Popen(
            [sys.executable, "-m", "tests.ros.spoofer", "--master-uri", uri, *args],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.lines: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()
        self.node = wait_until(lambda: self._value("node") or self.process.poll() is not None,
                               30, "the spoofer's node")
        if self.process.poll() is not None:
            pytest.fail("the spoofer did not start:\n" + "\n".join(self.lines[-20:]))
        # How a fault names it: by its name, or by its address while its name has not come.
        self.names = (self.node, f"the node at {self._value('uri')}")

    def named_in(self, text) -> bool:
        return any(name in text for name in self.names)

    def _read(self) -> None:
        for line in self.process.stdout:
            self.lines.append(line.strip())

    def _value(self, key: str) -> str | None:
        return next((line.split(" ", 1)[1] for line in self.lines
                     if line.startswith(key + " ")), None)

    def go(self) -> None:
        """Advertise and publish (a spoofer started with --wait)."""
        self.process.stdin.write("go\n")
        self.process.stdin.flush()

    def first_s(self, timeout_s: float = 10.0) -> float:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if (first := self._value("first")) is not None:
                return float(first)
            time.sleep(0.02)
        pytest.fail(f"the spoofer sent nothing to a subscriber in {timeout_s:g} s:\n"
                    + "\n".join(self.lines[-20:]))

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.kill()
            self.process.wait(timeout=10)


@pytest.fixture
def spoofers(roscore):
    started: list[Spoofer] = []

    def start(*args: str) -> Spoofer:
        started.append(Spoofer(roscore, *args))
        return started[-1]
    yield start
    for spoofer in started:
        spoofer.stop()


@pytest.fixture
def arm(ral, sim_ros):
    from app.ros.crtk import CrtkArm

    arm = CrtkArm(ral, "PSM1")
    arm.wait_connected(30.0)
    return arm


def _reads_until_untrusted(arm, timeout_s: float = 10.0):
    """Read the pose every few ms until the client refuses; (the error, the poses read)."""
    from app.ros.crtk import CrtkUntrusted

    poses = []

    def refused():
        try:
            poses.append(arm.measured_cp()[0][:3, 3].copy())
        except CrtkUntrusted as error:
            return error
        return None
    return wait_until(refused, timeout_s, "the arm's client to refuse the pose"), poses


@pytest.mark.parametrize("how", [("--offset-mm", "30"),  # 30 mm off, at 100 Hz
                                 ("--offset-mm", "0", "--ramp-mm-s", "500")],  # ramping
                         ids=["offset-30mm", "ramp"])
def test_a_second_node_on_measured_cp_faults_the_arm_and_its_pose_is_never_kept(
        arm, spoofers, how):
    from app.ros.crtk import CrtkUntrusted
    from app.ros.guard import Cause

    tip = arm.measured_cp()[0][:3, 3].copy()
    assert arm.fault is None
    spoofer = spoofers(*how)
    error, poses = _reads_until_untrusted(arm)
    latency_ms = 1000 * (arm.guard.fault_at_s - spoofer.first_s())
    print(f"spoofer {' '.join(how)}: the arm's client faulted {latency_ms:.1f} ms after the "
          f"spoofer's first message ({error.fault.cause.name}: {error})")
    fault = error.fault
    assert arm.guard.callers["/PSM1/measured_cp"] == SIM  # trusted: the arm's own node
    assert fault is arm.fault and fault.topic == "/PSM1/measured_cp"
    assert fault.cause in (Cause.CALLER_CHANGED, Cause.SECOND_PUBLISHER)
    assert SIM in fault.callers and any(name in fault.callers for name in spoofer.names)
    assert SIM in str(error) and spoofer.named_in(str(error))
    assert latency_ms < 200  # its first message, or its connection before it
    # The arm is disabled and still: every pose read was the arm's own (there may be none:
    # the spoofer's connection alone can fault the client before the first read).
    assert max((np.linalg.norm(p - tip) for p in poses), default=0.0) < 1e-4
    for read in (arm.measured_cp, arm.measured_js, arm.setpoint_cp, arm.operating_state):
        with pytest.raises(CrtkUntrusted):
            read()
    with pytest.raises(CrtkUntrusted):
        arm.wait_connected(1.0)


def test_another_node_taking_the_dead_arm_s_place_faults_the_arm(arm, sim_ros, spoofers):
    """The arm's node killed, then a spoofer carrying on from its last pose (offset 0: no
    jump to see)."""
    from app.ros.guard import Cause

    spoofer = spoofers("--offset-mm", "0", "--wait")
    arm.measured_cp()
    sim_ros.kill()
    spoofer.go()
    went = time.monotonic()
    fault = wait_until(arm.check_publishers, 10, "the arm to fault")
    print(f"arm killed, another node in its place: the arm's client faulted "
          f"{1000 * (arm.guard.fault_at_s - went):.0f} ms after it advertised ({fault})")
    assert fault.cause is Cause.CALLER_CHANGED and fault.callers[0] == SIM
    assert fault.callers[1] == spoofer.node


def test_a_second_camera_publisher_faults_the_camera(ral, sim_ros, spoofers):
    from app.ros.devices import RosStereoCamera
    from app.ros.guard import Cause

    camera = RosStereoCamera(ral, "endoscope", clock_now_s=time.monotonic)
    wait_until(camera.read, 30, "a stereo frame")
    assert camera.check_publishers() is None
    spoofer = spoofers("--camera")
    fault = wait_until(camera.check_publishers, 10, "the camera to fault")
    print(f"camera spoofer: faulted {1000 * (camera.guard.fault_at_s - spoofer.first_s()):.1f}"
          f" ms after its first frame ({fault})")
    assert fault.topic == "/endoscope/left/image_raw"
    assert fault.cause in (Cause.CALLER_CHANGED, Cause.SECOND_PUBLISHER)
    assert SIM in fault.callers and any(name in fault.callers for name in spoofer.names)
    time.sleep(0.1)
    assert camera.read() is None  # no frame once faulted, the spoofer's least of all


def test_robot_check_fails_on_a_second_publisher(roscore, tmp_path, spoofers):
    sim = SimRos(roscore, tmp_path, "--bleed-after", "100")
    try:
        sim.wait_ready()
        spoofer = spoofers("--offset-mm", "30")
        result = check(roscore)
        report = json.loads(result.stdout.strip().splitlines()[-1])
        assert result.returncode == 1, result.stdout
        assert report["ok"] is False and "FAILED" in result.stdout
        assert report["untrusted"]["topic"] == "/PSM1/measured_cp", report
        assert report["untrusted"]["cause"] in ("CALLER_CHANGED", "SECOND_PUBLISHER")
        assert any(name in report["untrusted"]["callers"] for name in spoofer.names)
        assert spoofer.named_in(report["problem"])
    finally:
        sim.stop()


# -- the supervision app ------------------------------------------------------------------

def _trial_end(setup, tips: list, timeout_s: float) -> dict | None:
    """Poll the app until its trial ends, keeping each tip it shows; the trial, or None."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        state = setup.api.get("/api/state").json()  # one request: the loop's ticks go on
        if state["arm"] and state["arm"].get("tip_world_mm"):
            tips.append(np.array(state["arm"]["tip_world_mm"]))
        if state["trial"]["status"] != "running":
            return setup.api.get("/api/trials").json()[-1]
        time.sleep(0.05)
    return None


def _loop_faults(setup) -> list[tuple[str, float]]:
    """(reason, when it was recorded: Unix s) of each loop_fault event."""
    events = setup.api.get("/api/events?limit=5000").json()
    return [(e["detail"]["reason"], e["at"]) for e in events if e["kind"] == "loop_fault"]


def test_serve_holds_and_fails_the_trial_on_a_spoofed_pose(roscore, ral, tmp_path, spoofers):
    from tests.ros.test_serve_ros import Setup

    setup = Setup(roscore, ral, tmp_path)
    try:
        spoofer = spoofers("--offset-mm", "30", "--wait")
        pid = setup.executing()
        tips: list = []
        _trial_end(setup, tips, 0.3)  # the arm's own tip, moving
        faults_before = _loop_faults(setup)
        went, went_unix = time.monotonic(), time.time()
        spoofer.go()
        trial = _trial_end(setup, tips, 5.0)
        ended_s = time.monotonic() - went
        assert trial is not None, "the trial is still running with a spoofer on measured_cp"
        faults = _loop_faults(setup)
        new = faults[len(faults_before):]
        print(f"spoofed measured_cp while executing: trial {trial['status']} {ended_s:.2f} s "
              f"after the spoofer advertised (as polled); loop_fault recorded "
              + (f"{1000 * (new[0][1] - went_unix):.0f} ms after it: {new[0][0]}" if new
                 else "none since") + f"; earlier loop_faults: {faults_before}")
        assert trial["status"] == "failed", trial
        # The trial's error names the spoofer; so does the loop's fault event, where the
        # guard's error reached the loop's own arm read (a hold with its cause). Where it
        # reached another read of the tick first, the tick failed: the arm held, then the
        # trial ended with the error (app.supervision.pacing `_fail`) and no loop_fault.
        texts = [trial["error"]]
        if not faults_before:  # executing still (a busy machine can fault on a late tick)
            texts += [reason for reason, _ in new[:1]]
        for text in texts:
            assert "/PSM1/measured_cp" in text and spoofer.named_in(text) and SIM in text, text
        assert setup.api.get(f"/api/proposals/{pid}").json()["status"] == "interrupted"
        assert ended_s < 1.5, ended_s
        # The tip the app showed never jumped: at most the loop's own motion between polls
        # (0.75 mm a tick, 50 ms apart and the request's own time).
        steps_mm = [float(np.linalg.norm(b - a)) for a, b in zip(tips, tips[1:], strict=False)]
        assert len(tips) > 3 and max(steps_mm) < 10.0, steps_mm
        wait_until(lambda: setup.truths[-1]["valve_open"] is False, 1.0, "the valve to close")
        assert setup.api.get("/api/health").status_code == 200  # the app stays up
    finally:
        setup.close()


def test_serve_fails_the_trial_when_a_spoofer_outlives_the_arm(roscore, ral, tmp_path, spoofers):
    """A spoofer that copies the arm's pose (no jump to see), then the arm's node killed:
    before the guard, the trial stayed `running` on the spoofer's fresh measured_cp."""
    from tests.ros.test_serve_ros import Setup

    setup = Setup(roscore, ral, tmp_path)
    try:
        spoofer = spoofers("--offset-mm", "0", "--wait")
        wait_until(lambda: setup.api.get("/api/state").json()["trial"], 30, "the trial")
        went = time.monotonic()
        spoofer.go()
        spoofer.first_s()
        setup.sim.kill()
        trial = _trial_end(setup, [], 5.0)
        assert trial is not None, "the trial is still running on a spoofer's measured_cp"
        print(f"spoofer on, arm killed: trial {trial['status']} {time.monotonic() - went:.2f} "
              f"s after the spoofer advertised (as polled): {trial['error']}")
        assert trial["status"] == "failed", trial
        assert spoofer.named_in(trial["error"]) and "went silent" not in trial["error"], trial
        state = setup.api.get("/api/state").json()
        assert state["phase"] == "DONE" and spoofer.named_in(state["phase_text"])
    finally:
        setup.close()
