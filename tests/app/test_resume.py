"""Resuming a hold the loop made by itself, through the REST API on a real loopback server
(issue 20): refused while the cause persists, recorded with who did it, and nothing moves
until a new proposal is approved."""

from __future__ import annotations

import httpx
import numpy as np
import pytest

from app.supervision.frames import FrameHub
from app.supervision.store import Store
from app.supervision.supervisor import Supervisor
from app.web.application import create_app
from app.web.serve import ServerThread
from tests.app.conftest import AUTH, wait_for

pytestmark = pytest.mark.slow


class InProcessServer(ServerThread):
    """The app under uvicorn on loopback with its supervisor in this process, so that a
    test can make the arm's reports go stale (a fault the loop must catch by itself)."""

    def __init__(self, settings) -> None:
        self.supervisor = Supervisor(Store(settings.db_path), FrameHub(), settings.expiry_s,
                                     settings.cooldown_s,
                                     allow_auto_approve=settings.allow_auto_approve)
        super().__init__(create_app(settings, self.supervisor))


def test_a_stale_pose_hold_is_resumed_through_the_api_once_the_pose_is_fresh(settings):
    with InProcessServer(settings) as server:
        api = httpx.Client(base_url=server.url, headers=AUTH, timeout=10)
        assert api.post("/api/trials", json={"injection": "top-left", "seed": 1,
                                             "mode": "closed-loop",
                                             "realtime": True}).status_code == 201
        nothing = api.post("/api/resume")
        assert nothing.status_code == 409 and "not holding" in nothing.json()["detail"]

        def current():
            r = api.get("/api/proposals/current")
            return r.json() if r.status_code == 200 and r.json() else None

        pid = wait_for(current, 60, "a proposal")["id"]
        assert api.post(f"/api/proposals/{pid}/approve").status_code == 200
        wait_for(lambda: api.get("/api/state").json()["phase"] == "EXECUTING", 10, "EXECUTING")
        # The arm's reports stop coming: measured_cp keeps the stamp it had.
        arm = server.supervisor._live.session.loop.arm
        real = arm.measured_cp
        pose, stamp_s = real()
        arm.measured_cp = lambda: (pose, stamp_s)
        state = wait_for(lambda: (s := api.get("/api/state").json())["fault"] and s, 10,
                         "the loop's hold")
        assert "measured_cp is" in state["fault"]
        assert state["resume"] == {"possible": False, "why": state["resume"]["why"]}
        assert "still" in state["resume"]["why"]
        refused = api.post("/api/resume")
        assert refused.status_code == 409 and "still" in refused.json()["detail"]
        arm.measured_cp = real  # the reports come again
        wait_for(lambda: api.get("/api/state").json()["resume"]["possible"], 10, "resumable")
        tip_before = np.array(api.get("/api/state").json()["arm"]["tip_world_mm"])
        resumed = api.post("/api/resume")
        assert resumed.status_code == 200, resumed.text
        assert "measured_cp" in resumed.json()["fault"]
        state = api.get("/api/state").json()
        assert state["fault"] is None and state["resume"] is None
        assert state["phase"] in ("DETECTING", "PROPOSED")
        assert np.linalg.norm(np.array(state["arm"]["tip_world_mm"]) - tip_before) < 0.5
        events = api.get("/api/events", params={"limit": 5000}).json()
        asked = [e for e in events if e["kind"] == "resume_asked"]
        assert asked and asked[-1]["actor"] and "measured_cp" in asked[-1]["detail"]["fault"]
        kinds = [e["kind"] for e in events]
        assert kinds.index("resume_asked") < kinds.index("loop_resume")  # recorded first
        assert kinds.index("loop_fault") < kinds.index("resume_asked")
        proposal = api.get(f"/api/proposals/{pid}").json()
        assert proposal["status"] == "interrupted"
