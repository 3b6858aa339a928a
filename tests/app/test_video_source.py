"""`clearfield serve --source VIDEO --arm none`: advice on a user's own video, nothing moves.

The video is drawn here with plain OpenCV (tests/fixtures/bleed_video.py), not by
ClearField's simulator: a pink tissue texture that breathes, and a red stream that grows
from one second on.
"""

from __future__ import annotations

import subprocess
import sys

import httpx
import numpy as np
import pytest

from app.supervision.session import SourceSpec
from app.web.settings import Settings
from tests.app.conftest import AUTH, TOKEN, LiveServer, wait_for
from tests.fixtures.bleed_video import write_bleed_video


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    path = tmp_path_factory.mktemp("video") / "bleed.mp4"
    info = write_bleed_video(path)
    return path, info


@pytest.fixture
def video_server(tmp_path, video):
    settings = Settings(token=TOKEN, db_path=str(tmp_path / "records.db"), viser_port=0,
                        allowed_hosts=("127.0.0.1", "localhost"),
                        spec=SourceSpec(str(video[0]), arm="none"), start_trial=True,
                        expiry_s=60.0, cooldown_s=0.5)
    with LiveServer(settings) as server:
        yield server


def _distance_to_course(path_px: np.ndarray, course_xy: np.ndarray) -> np.ndarray:
    rc = np.asarray(path_px, float)
    xy = np.stack([rc[:, 1], rc[:, 0]], axis=1)
    return np.min(np.linalg.norm(xy[:, None] - course_xy[None], axis=2), axis=1)


@pytest.mark.slow
def test_advice_on_a_video_proposals_soon_after_blood_and_approve_is_refused(video_server,
                                                                             video):
    _, info = video
    api = httpx.Client(base_url=video_server.url, headers=AUTH, timeout=10)
    state = wait_for(lambda: api.get("/api/state").json()["session"], 30, "the session")
    assert state["kind"] == "video" and state["advisory"] and "bleed.mp4" in state["source"]

    def current():
        r = api.get("/api/proposals/current")
        return r.json() if r.status_code == 200 and r.json() else None

    proposal = wait_for(current, 20, "a proposal")
    # Within seconds of the blood's first frame (video time), and along the stream.
    assert info["bleed_at_s"] < proposal["created_s"] < info["bleed_at_s"] + 3.0
    assert proposal["waypoints"] == 0  # no arm, no depth: a 2D path only
    full = api.get(f"/api/proposals/{proposal['id']}").json()
    assert len(full["path_px"]) >= 2
    assert np.median(_distance_to_course(full["path_px"], info["course_xy_px"])) < 15.0

    refused = api.post(f"/api/proposals/{proposal['id']}/approve")
    assert refused.status_code == 409 and "no arm is connected" in refused.json()["detail"]
    assert api.post("/api/abort").json()["aborted"] is False  # nothing moves to abort

    # The end of the file is a state of its own, said in words; the server stays up.
    done = wait_for(lambda: (s := api.get("/api/state").json())["phase"] == "DONE" and s,
                    30, "the end of the video")
    assert "the video ended" in done["phase_text"]
    assert done["arm"] is None and api.get("/api/health").status_code == 200
    kinds = [e["kind"] for e in api.get("/api/events").json()]
    assert "proposal" in kinds and "approve" not in kinds and "loop_execute" not in kinds
    trials = api.get("/api/trials").json()
    assert trials[0]["status"] == "done" and trials[0]["kind"] == "video"


def test_auto_approve_is_refused_on_a_video(tmp_path, video):
    from fastapi.testclient import TestClient

    from app.web.application import create_app

    settings = Settings(token=TOKEN, db_path=str(tmp_path / "r.db"), viser_port=0,
                        allowed_hosts=("testserver",), spec=SourceSpec(str(video[0]), arm="none"),
                        start_trial=False, allow_auto_approve=True)
    with TestClient(create_app(settings)) as client:
        answer = client.post("/api/trials", headers=AUTH, json={"auto_approve": True})
        assert answer.status_code == 422 and "simulated arm only" in answer.json()["detail"]
        config = client.get("/api/config", headers=AUTH).json()
        assert config["simulated"] is False and config["arm"] == "none"


@pytest.mark.parametrize("args, message", [
    (["--source", "no-such-video.mp4"], "no such video file or folder"),
    (["--source", "sim", "--arm", "none"], "--arm sim with --source sim"),
    (["--source", "VIDEO", "--arm", "sim"], "use --arm none"),
    (["--source", "VIDEO", "--calibration", "missing.json"], "no such calibration file"),
])
def test_serve_refuses_what_it_cannot_use_in_one_line(tmp_path, video, args, message):
    args = [str(video[0]) if a == "VIDEO" else a for a in args]
    result = subprocess.run([sys.executable, "-m", "app.cli", "serve", *args, "--db",
                             str(tmp_path / "r.db")], capture_output=True, text=True,
                            cwd=tmp_path, timeout=60)
    assert result.returncode == 2, result.stderr
    assert message in result.stderr and "Traceback" not in result.stderr
