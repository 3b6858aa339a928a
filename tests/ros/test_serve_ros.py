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
        try:
            wait_until(healthy, 60, "the server")
        except BaseException as error:
            self.stop()  # a server that did not come up is not left running
            raise AssertionError(f"the server did not come up: "
                                 f"{self.log.read_text()[-2000:]}") from error

    def stop(self) -> None:
        self.process.terminate()
        try:
            self.process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.process.kill()


def test_a_closed_loop_trial_over_ros(roscore, ral, tmp_path):
    setup = Setup(roscore, ral, tmp_path)
    truths, api = setup.truths, setup.api
    try:
        state = wait_until(lambda: (s := api.get("/api/state").json())["trial"] and s, 30,
                           "the trial")
        assert state["session"]["kind"] == "ros" and not state["session"]["advisory"]
        approved, started, first = [], time.monotonic(), True
        while time.monotonic() - started < 150:
            truth = truths[-1]
            if truth["injected_ml"] > 45 and truth["removed_ml"] >= 0.95 * truth[
                    "injected_ml"]:
                break
            if api.get("/api/state").json()["fault"]:
                break  # the loop held the arm by itself: nothing more will come
            current = api.get("/api/proposals/current")
            if current.status_code == 200 and current.json()["id"] not in approved:
                if first:  # nothing has moved, nor sucked, before the first approval
                    assert truths[-1]["valve_open"] is False
                    first = False
                pid = current.json()["id"]
                assert api.post(f"/api/proposals/{pid}/approve").status_code == 200
                approved.append(pid)
            time.sleep(0.1)
        truth = truths[-1]
        removed_pct = 100.0 * truth["removed_ml"] / truth["injected_ml"]
        trial = api.get("/api/trials").json()[-1]
        events = api.get("/api/events?limit=5000").json()
        figures = api.get("/api/state").json()["figures"]
        at = {(e["kind"], e["proposal_id"]): e["at"] for e in events}
        first_proposal = min(e["at"] for e in events if e["kind"] == "proposal")
        bled_at = next(t["received_at"] for t in truths if t["injected_ml"] > 0)
        executions = [at[("executed", p)] - at[("approve", p)] for p in approved
                      if ("executed", p) in at]
        print(f"ROS end to end: {len(approved)} approvals, removed {removed_pct:.1f} % of "
              f"{truth['injected_ml']:.1f} mL by {truth['time_s']:.0f} s of the simulator "
              f"(bleed from 15 s); first blood to first proposal "
              f"{first_proposal - bled_at:.2f} s; execution (approve to executed) median "
              f"{sorted(executions)[len(executions) // 2] if executions else float('nan'):.2f}"
              f" s; servo_cp gap p99 {truth['servo_cp_gap_ms_p99']:.1f} ms (max "
              f"{truth['servo_cp_gap_ms_max']:.1f}, {truth['servo_cp_count']} setpoints); "
              f"measured_cp age while executing p99 {figures['measured_cp_age_ms_p99']:.1f} ms "
              f"(max {figures['measured_cp_age_ms_max']:.1f})")
        assert truth["servo_cp_count"] > 100  # the arm was driven by a stream of setpoints
        assert approved, "no proposal came"
        assert trial["status"] in ("running", "done"), trial
        assert all(e["actor"] == "operator" for e in events if e["kind"] == "approve")
        held = [e for e in events if e["actor"] == "dead-man"]
        assert not held, _unwatched(held, setup)  # watched throughout
        if removed_pct < 95.0:
            pytest.fail(f"removed {removed_pct:.1f} %, not 95 %\n{_story(events)}\nstate: "
                        f"{json.dumps(api.get('/api/state').json())[:3000]}\nserver: "
                        f"{setup.serve.log.read_text()[-3000:]}", pytrace=False)
    finally:
        setup.close()


def _story(events: list[dict]) -> str:
    """The trial's events, a line each: what a failed run's reader needs first."""
    return "\n".join(f"{e['time_s'] or 0.0:7.2f} s {e['kind']} {e['proposal_id'] or ''} "
                     f"{json.dumps(e['detail'])[:160]}" for e in events[-40:])


def _unwatched(held: list[dict], setup) -> str:
    """Why the dead-man held in a run that was watched: its events, how the test's own
    dashboard ended (if it did), and what the server logged when it held."""
    said = [line for line in setup.serve.log.read_text().splitlines()
            if "dead-man" in line or "surgeon's dashboard" in line]
    return (f"the dead-man held: {json.dumps(held)[:1000]}\nthe test's dashboard: "
            f"{setup.dashboard.ended or 'still connected'}\nthe server said: "
            + "\n".join(said[-10:]))


def operator_dashboard(url: str):
    """A dashboard's live channel under the operator's cookie, answering the dead-man."""
    from tests.fixtures.dashboard import LiveDashboard

    cookie = httpx.post(f"{url}/api/session", headers=AUTH).cookies["clearfield_session"]
    return LiveDashboard(url, cookie)


class Setup:
    """roscore's simulator, checked by `robot check`, under `serve --source ros --arm ros`
    (its dead-man on, as by default), watched by one dashboard."""

    def __init__(self, roscore, ral, tmp_path, *serve_args: str,
                 sim_args: tuple[str, ...] = ()) -> None:
        from std_msgs.msg import String

        self.truths: list[dict] = []
        ral.subscriber("/clearfield_sim/ground_truth", String,
                       lambda m: self.truths.append({**json.loads(m.data),
                                                     "received_at": time.time()}))
        self.inject = ral.publisher("/clearfield_sim/inject", String, queue_size=5)
        # The bleed starts once the app is watching: its closed loop takes the tissue from
        # the first frame, before any blood (as a surgeon starts supervising before the cut).
        self.sim = SimRos(roscore, tmp_path, "--bleed-after", "15", *sim_args)
        self.serve = self.dashboard = None
        try:
            try:
                wait_until(lambda: self.truths, 30, "the simulator")
            except BaseException:
                # CI once saw the node go quiet here: its own log says why.
                print(f"sim ros log ({self.sim.log}):\n{self.sim.log.read_text()[-3000:]}")
                raise
            check = subprocess.run([sys.executable, "-m", "app.cli", "robot", "check",
                                    "--master-uri", roscore], capture_output=True, text=True,
                                   timeout=60, env={**os.environ, "ROS_MASTER_URI": roscore})
            assert check.returncode == 0, check.stdout + check.stderr
            self.serve = Serve(roscore, tmp_path, "--arm", "ros", "--calibration",
                               str(self.sim.registration), "--mode", "closed-loop", *serve_args)
            self.api = httpx.Client(base_url=self.serve.url, headers=AUTH, timeout=10)
            self.dashboard = operator_dashboard(self.serve.url)
        except BaseException:
            self.close()  # a set-up that fails leaves no simulator running behind it
            raise

    def executing(self) -> str:
        """Approve the first proposal and wait for the arm to move: the arm not holding,
        not only the workflow's EXECUTING, which it says from the approval on (a fault
        injected before the loop's next tick took the approval up would decline it, not
        interrupt it)."""
        def proposal():
            r = self.api.get("/api/proposals/current")
            return r.json() if r.status_code == 200 else None
        pid = wait_until(proposal, 60, "a proposal")["id"]
        assert self.api.post(f"/api/proposals/{pid}/approve").status_code == 200

        def moving():
            state = self.api.get("/api/state").json()
            return state["phase"] == "EXECUTING" and state["arm"] \
                and not state["arm"]["holding"]
        wait_until(moving, 10, "the arm to move")
        return pid

    def close(self) -> None:
        if self.dashboard is not None:
            self.dashboard.close()
        if self.serve is not None:
            self.serve.stop()
        self.sim.stop()


@pytest.fixture
def setup(roscore, ral, tmp_path):
    s = Setup(roscore, ral, tmp_path)
    yield s
    s.close()


def test_the_arm_node_dying_fails_the_trial_within_half_a_second(setup):
    pid = setup.executing()
    setup.sim.kill()
    killed = time.monotonic()
    trial = wait_until(lambda: (t := setup.api.get("/api/trials").json()[-1])["status"]
                       != "running" and t, 5, "the trial to end")
    noticed_s = time.monotonic() - killed
    print(f"arm node killed: trial failed {noticed_s:.2f} s later (as polled)")
    assert trial["status"] == "failed" and "went silent" in trial["error"], trial
    assert noticed_s < 1.5, noticed_s  # 0.5 s of silence, and the polling's own time
    assert setup.api.get("/api/health").status_code == 200  # the app stays up
    assert setup.api.get(f"/api/proposals/{pid}").json()["status"] == "interrupted"
    state = setup.api.get("/api/state").json()
    assert state["phase"] == "DONE" and "went silent" in state["phase_text"]


def execution_after(setup, injection: str) -> dict:
    """Inject a fault into the simulator mid-execution; the proposal once its execution
    ended, and how long that took (as polled)."""
    from std_msgs.msg import String

    pid = setup.executing()
    setup.inject.publish(String(data=injection))
    injected = time.monotonic()
    proposal = wait_until(lambda: (p := setup.api.get(f"/api/proposals/{pid}").json())[
        "status"] != "executing" and p, 5, "the execution to end")
    print(f"{injection}: execution interrupted {time.monotonic() - injected:.2f} s later "
          f"(as polled)")
    return proposal


def test_a_frozen_camera_holds_the_arm(setup):
    proposal = execution_after(setup, "freeze_camera")
    assert proposal["status"] == "interrupted" and "camera" in proposal["reason"], proposal
    state = setup.api.get("/api/state").json()
    assert state["fault"] and "camera" in state["fault"] and state["arm"]["holding"]
    wait_until(lambda: setup.truths[-1]["valve_open"] is False, 1.0, "the valve to close")
    kinds = [e["kind"] for e in setup.api.get("/api/events?limit=5000").json()]
    assert "interrupted" in kinds


def test_an_arm_in_fault_holds_and_is_recorded(setup):
    proposal = execution_after(setup, "fault_arm")
    assert proposal["status"] == "interrupted" and "FAULT" in proposal["reason"], proposal
    state = setup.api.get("/api/state").json()
    assert "FAULT" in state["fault"] and state["arm"]["state"] == "FAULT"
    assert setup.api.get("/api/health").status_code == 200


def test_with_no_dashboard_answering_the_dead_man_holds_the_arm(setup):
    for attempt in range(3):
        pid = setup.executing()
        setup.dashboard.close()
        left = time.monotonic()
        proposal = wait_until(lambda pid=pid: (p := setup.api.get(
            f"/api/proposals/{pid}").json())["status"] != "executing" and p, 5,
            "the execution to end")
        held_s = time.monotonic() - left
        events = setup.api.get("/api/events?limit=5000").json()
        if proposal["status"] == "interrupted" and attempt < 2:
            # The loop held the arm by itself first (a late tick, a stalled frame, a stale
            # pose on a loaded machine: a hold in its own right, recorded): resumed by the
            # surgeon once its cause cleared, and the dead-man tried again on a new one.
            print(f"attempt {attempt}: the loop held first: {proposal['reason']}")
            setup.dashboard = operator_dashboard(setup.serve.url)
            if setup.api.get("/api/state").json()["fault"]:  # held on a fault: resumed
                wait_until(lambda: (setup.api.get("/api/state").json().get("resume")
                                    or {}).get("possible"), 10, "the hold's cause to clear")
                assert setup.api.post("/api/resume").status_code == 200
            continue
        break
    print(f"dashboard dropped: the dead-man held the arm {held_s:.2f} s later (as polled)")
    assert proposal["status"] == "aborted" and proposal["decided_by"] == "dead-man", (
        proposal, [(e["kind"], e.get("detail")) for e in events][-12:])
    # The 1 s limit counts from the last heartbeat, up to 0.25 s before the drop.
    assert 0.7 < held_s < 2.0, held_s
    aborts = [e for e in events if e["kind"] == "abort"]
    assert aborts and aborts[-1]["actor"] == "dead-man"


def test_the_ecms_measured_cp_moves_the_registration_with_the_scope(roscore, ral, tmp_path):
    """`serve --ecm-namespace ECM`: the simulator's scope moves by (4, -3, 3) mm; the ECM's
    measured_cp says so, and once the scope is at rest the loop lifts with the camera where
    it now is (an event says by how much, and from where it knew)."""
    setup = Setup(roscore, ral, tmp_path, "--ecm-namespace", "ECM",
                  sim_args=("--scope-move", "20:4,-3,3"))
    try:
        def moved():
            events = setup.api.get("/api/events?limit=5000").json()
            return [e for e in events if e["kind"] == "loop_scope_moved"]
        moves = wait_until(moved, 60, "the scope's move")
        truth = setup.truths[-1]
        assert truth["time_s"] >= 20.0
        assert len(moves) == 1 and moves[0]["detail"]["source"] == "/ECM/measured_cp", moves
        assert abs(moves[0]["detail"]["moved_mm"] - 5.83) < 0.05, moves
        assert moves[0]["detail"]["turned_deg"] < 0.05, moves
        assert setup.api.get("/api/state").json()["fault"] is None
    finally:
        setup.close()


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
    result = subprocess.run([sys.executable, "-m", "app.cli", "serve", "--ecm-namespace", "ECM",
                             "--db", str(tmp_path / "r.db")],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and "--ecm-namespace" in result.stderr, result.stderr
