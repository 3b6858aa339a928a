"""The supervision app on ROS, end to end: a real roscore, `clearfield sim ros`,
`clearfield robot check`, and `clearfield serve --source ros --arm ros`; a script approves
each proposal through the REST API, and the simulator's ground truth says how much of the
liquid was removed. The arm moves over ROS only after approvals."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time

import httpx
import pytest

from tests.ros.conftest import SimRos, free_port, wait_until

pytestmark = pytest.mark.slow
TOKEN = "ros-end-to-end-0123456789abcdefXYZ"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


class Serve:
    def __init__(self, uri: str, tmp, *args: str) -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log = tmp / "serve.log"
        self.process = subprocess.Popen(
            [sys.executable, "-m", "app.cli", "serve", "--source", "ros", "--port",
             str(self.port), "--db", str(tmp / "records.db"), *args],
            stdout=open(self.log, "w"), stderr=subprocess.STDOUT,
            env={**os.environ, "ROS_MASTER_URI": uri, "CLEARFIELD_TOKEN": TOKEN})

        def healthy():
            try:
                return httpx.get(f"{self.url}/api/health").status_code == 200
            except httpx.TransportError:
                return False
        wait_until(healthy, 60, "the server")

    def stop(self) -> None:
        self.process.terminate()
        try:
            self.process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.process.kill()


def test_a_closed_loop_trial_over_ros(roscore, ral, tmp_path):
    from std_msgs.msg import String

    truths = []
    ral.subscriber("/clearfield_sim/ground_truth", String,
                   lambda m: truths.append(json.loads(m.data)))
    sim = SimRos(roscore, tmp_path, "--bleed-after", "4")
    serve = None
    try:
        wait_until(lambda: truths, 30, "the simulator")
        check = subprocess.run([sys.executable, "-m", "app.cli", "robot", "check", "--json",
                                "--master-uri", roscore], capture_output=True, text=True,
                               timeout=60, env={**os.environ, "ROS_MASTER_URI": roscore})
        assert check.returncode == 0, check.stdout + check.stderr
        serve = Serve(roscore, tmp_path, "--arm", "ros", "--calibration",
                      str(sim.registration), "--mode", "closed-loop")
        api = httpx.Client(base_url=serve.url, headers=AUTH, timeout=10)
        state = wait_until(lambda: (s := api.get("/api/state").json())["trial"] and s, 30,
                           "the trial")
        assert state["session"]["kind"] == "ros" and not state["session"]["advisory"]
        tip_before = None
        approved, started = [], time.monotonic()
        while time.monotonic() - started < 150:
            truth = truths[-1]
            if truth["injected_ml"] > 45 and truth["remaining_ml"] < 0.05 * truth[
                    "injected_ml"]:
                break
            current = api.get("/api/proposals/current")
            if current.status_code == 200 and current.json()["id"] not in approved:
                if tip_before is None:
                    tip_before = api.get("/api/state").json()["arm"]["tip_world_mm"]
                    # Nothing has moved before the first approval.
                    assert truths[-1]["valve_open"] is False
                pid = current.json()["id"]
                assert api.post(f"/api/proposals/{pid}/approve").status_code == 200
                approved.append(pid)
            time.sleep(0.1)
        truth = truths[-1]
        removed_pct = 100.0 * truth["removed_ml"] / truth["injected_ml"]
        trial = api.get("/api/trials").json()[-1]
        events = api.get("/api/events?limit=5000").json()
        print(f"ROS end to end: {len(approved)} approvals, removed {removed_pct:.1f} % of "
              f"{truth['injected_ml']:.1f} mL in {truth['time_s']:.0f} s, metrics "
              f"{trial['metrics']}")
        assert approved, "no proposal came"
        assert all(e["actor"] == "operator" for e in events if e["kind"] == "approve")
        assert removed_pct >= 95.0, (removed_pct, serve.log.read_text()[-3000:])
    finally:
        if serve is not None:
            serve.stop()
        sim.stop()


def test_ros_needs_its_registration_and_ros(tmp_path):
    result = subprocess.run([sys.executable, "-m", "app.cli", "serve", "--source", "ros",
                             "--arm", "ros", "--db", str(tmp_path / "r.db")],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and "--calibration" in result.stderr
    result = subprocess.run([sys.executable, "-m", "app.cli", "serve", "--source", "video.mp4",
                             "--arm", "ros", "--db", str(tmp_path / "r.db")],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and "--source ros" in result.stderr
    assert re.search(r"error", result.stderr)
