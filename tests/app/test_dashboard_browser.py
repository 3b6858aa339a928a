"""The dashboard in a real browser: Debian's chromium, headless, driven by Playwright.

A surgeon's session in miniature: open the address `clearfield serve` prints, see the
endoscope feed update, approve a real proposal, see the arm execute it, abort, see it hold.
The screenshot goes to test-out/dashboard.png for a person to look at.
"""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.app.conftest import AUTH, TOKEN, wait_for

CHROMIUM = "/usr/bin/chromium"
OUT = Path(__file__).resolve().parents[2] / "test-out"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]

if not shutil.which(CHROMIUM) and not os.environ.get("CLEARFIELD_REQUIRE_BROWSER"):
    pytest.skip("Debian's chromium is not installed (.ci/run installs it)",
                allow_module_level=True)


@pytest.fixture
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield browser
        browser.close()


def probe_page(browser, **options):
    """A page for the tests' own probes: Playwright's wait_for_function evaluates strings,
    which the dashboard's Content-Security-Policy forbids, so these pages bypass it;
    `test_the_dashboard_runs_under_its_own_security_policy` runs without the bypass."""
    return browser.new_page(bypass_csp=True, **options)


def tip(api: httpx.Client) -> np.ndarray:
    return np.array(api.get("/api/state").json()["arm"]["tip_world_mm"])


@pytest.mark.slow
def test_surgeon_approves_then_aborts(live_server, browser):
    api = httpx.Client(base_url=live_server.url, headers=AUTH, timeout=10)
    # The paper's mode: probing at every waypoint makes an execution last seconds.
    created = api.post("/api/trials", json={"scene": "cavity", "injection": "top-left",
                                            "seed": 1, "mode": "paper", "realtime": True})
    assert created.status_code == 201
    page = probe_page(browser, viewport={"width": 1400, "height": 1000})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(f"{live_server.url}/#token={TOKEN}")

    # The token leaves the address bar at once; the session cookie carries the reads.
    page.wait_for_function("document.body.dataset.frames > 0", timeout=30_000)
    assert "token" not in page.url
    frames = lambda: int(page.evaluate("Number(document.body.dataset.frames)"))  # noqa: E731
    first = frames()
    page.wait_for_function(f"document.body.dataset.frames > {first + 5}", timeout=20_000)

    # A real proposal: Approve lights up; click it; the arm executes.
    page.wait_for_selector("#approve:not([disabled])", timeout=60_000)
    proposal_id = page.text_content("#proposal-id")
    assert api.get("/api/proposals/current").json()["id"] == proposal_id
    page.click("#approve")
    page.wait_for_function("document.body.dataset.phase === 'EXECUTING'", timeout=10_000)
    assert page.text_content("#phase") == "EXECUTING"
    wait_for(lambda: api.get("/api/state").json()["figures"]["time_s"] > 0, 5, "the clock")
    moving_from = tip(api)
    wait_for(lambda: np.linalg.norm(tip(api) - moving_from) > 0.5, 10, "the arm to move")

    # Abort from the keyboard's twin, the button: the arm holds where it is.
    page.click("#abort")
    page.wait_for_function("document.getElementById('message').textContent"
                           ".startsWith('Aborted')", timeout=5_000)
    page.wait_for_function("document.body.dataset.arm === 'holding'", timeout=5_000)
    held = tip(api)
    time.sleep(0.5)  # real time passes in a real-time trial; the tip must not
    assert np.allclose(tip(api), held, atol=0.05)
    events = [e["kind"] for e in api.get("/api/events").json()]
    assert events.count("approve") == 1 and "abort" in events
    aborted = api.get(f"/api/proposals/{proposal_id}").json()
    assert aborted["status"] == "aborted" and aborted["decided_by"] == "operator"
    page.wait_for_function("document.querySelectorAll('#events li').length >= 3")
    log = page.text_content("#events")
    assert "approve" in log and "abort" in log

    OUT.mkdir(exist_ok=True)
    page.screenshot(path=str(OUT / "dashboard.png"), full_page=True)
    assert (OUT / "dashboard.png").stat().st_size > 10_000
    assert errors == []


@pytest.mark.slow
def test_keyboard_shortcuts(live_server, browser):
    """V vetoes, A approves, Esc aborts: the surgeon's hands need not leave the keys."""
    api = httpx.Client(base_url=live_server.url, headers=AUTH, timeout=10)
    api.post("/api/trials", json={"scene": "cavity", "injection": "bottom-right", "seed": 2,
                                  "mode": "paper", "realtime": True})
    page = probe_page(browser, viewport={"width": 1200, "height": 900})
    page.goto(f"{live_server.url}/#token={TOKEN}")
    page.wait_for_selector("#approve:not([disabled])", timeout=60_000)
    first = page.text_content("#proposal-id")
    page.keyboard.press("v")
    wait_for(lambda: api.get(f"/api/proposals/{first}").json()["status"] == "vetoed", 10,
             "the veto")
    page.wait_for_function(f"document.getElementById('proposal-id') && "
                           f"document.getElementById('proposal-id').textContent !== '{first}'"
                           " && !document.getElementById('approve').disabled",
                           timeout=60_000)
    second = page.text_content("#proposal-id")
    page.keyboard.press("a")
    page.wait_for_function("document.body.dataset.phase === 'EXECUTING'", timeout=10_000)
    page.keyboard.press("Escape")
    wait_for(lambda: api.get(f"/api/proposals/{second}").json()["status"] == "aborted", 5,
             "the abort")
    kinds = [(e["kind"], e["proposal_id"]) for e in api.get("/api/events").json()]
    assert ("veto", first) in kinds and ("approve", second) in kinds
    assert ("abort", second) in kinds


@pytest.fixture
def video_server(tmp_path):
    from app.supervision.session import SourceSpec
    from app.web.settings import Settings
    from tests.app.conftest import LiveServer
    from tests.fixtures.bleed_video import write_bleed_video

    path = tmp_path / "bleed.mp4"
    write_bleed_video(path, seconds=20.0)
    settings = Settings(token=TOKEN, db_path=str(tmp_path / "records.db"), viser_port=0,
                        allowed_hosts=("127.0.0.1", "localhost"),
                        spec=SourceSpec(str(path), arm="none"), start_trial=True, expiry_s=60.0)
    with LiveServer(settings) as server:
        yield server


ORANGE_PIXELS = """() => {
  const c = document.getElementById('feed'), g = c.getContext('2d');
  const d = g.getImageData(0, 0, c.width, c.height).data;
  let n = 0;
  for (let i = 0; i < d.length; i += 4)
    if (d[i] > 220 && d[i + 1] > 110 && d[i + 1] < 170 && d[i + 2] < 70) n++;
  return n;
}"""


@pytest.mark.slow
def test_the_dashboard_advises_on_a_users_video(video_server, browser):
    """The overlay on the user's own video, the proposal drawn as the one path, and Approve
    refused in words: no arm is connected."""
    page = probe_page(browser, viewport={"width": 1400, "height": 1000})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(f"{video_server.url}/#token={TOKEN}")
    page.wait_for_function("document.body.dataset.frames > 10", timeout=30_000)
    session = page.text_content("#session")
    assert "bleed.mp4" in session and "advisory" in session
    page.wait_for_selector("#proposal-id", timeout=30_000)
    # The proposal's path, orange, is drawn over the video frame.
    wait_for(lambda: page.evaluate(ORANGE_PIXELS) > 50, 10, "the proposal drawn on the feed")
    # Nothing to approve: the button stays off, and the panel says why (the API: 409).
    assert page.is_disabled("#approve") and not page.is_disabled("#veto")
    assert "no arm is connected" in page.text_content("#proposal")
    page.keyboard.press("a")  # the shortcut cannot get round it
    page.wait_for_timeout(300)
    assert "Approved" not in page.text_content("#message")
    assert page.text_content("#fig-arm") == "none connected (advisory)"
    OUT.mkdir(exist_ok=True)
    page.screenshot(path=str(OUT / "dashboard-video.png"), full_page=True)
    assert errors == []


@pytest.mark.slow
def test_the_dashboard_says_when_the_records_cannot_be_written(live_server, browser):
    from tests.app.test_faults import Locked

    api = httpx.Client(base_url=live_server.url, headers=AUTH, timeout=10)
    page = probe_page(browser, viewport={"width": 1200, "height": 900})
    page.goto(f"{live_server.url}/#token={TOKEN}")
    page.wait_for_function("document.getElementById('link').textContent === 'live'",
                           timeout=30_000)
    with Locked(live_server.settings.db_path):
        api.post("/api/trials", json={"mode": "paper", "realtime": True})
        page.wait_for_selector("#records:not([hidden])", timeout=15_000)
        assert "locked" in page.text_content("#records")
    page.wait_for_selector("#records[hidden]", state="attached", timeout=15_000)


@pytest.mark.slow
def test_the_dashboard_runs_under_its_own_security_policy(live_server, browser):
    """No bypass here: the page, its script, its live channel and its feed work within the
    policy the server sends, and the browser reports no violation."""
    api = httpx.Client(base_url=live_server.url, headers=AUTH, timeout=10)
    api.post("/api/trials", json={"mode": "paper", "realtime": True})
    page = browser.new_page(viewport={"width": 1200, "height": 900})
    problems: list[str] = []
    page.on("console", lambda m: problems.append(m.text)
            if "Content Security Policy" in m.text else None)
    page.on("pageerror", lambda e: problems.append(str(e)))
    page.goto(f"{live_server.url}/#token={TOKEN}")
    wait_for(lambda: page.evaluate("Number(document.body.dataset.frames || 0)") > 5, 30,
             "frames drawn under the policy")
    assert page.evaluate("document.getElementById('link').textContent") == "live"
    assert problems == []


@pytest.mark.slow
def test_the_3d_view_runs_behind_the_token_under_its_policy(tmp_path, browser):
    """Viser's client, served through /viser/ under its own policy, connects and shows the
    scene inside the dashboard (no CSP bypass here)."""
    import socket

    from app.web.settings import Settings
    from tests.app.conftest import LiveServer

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    settings = Settings(token=TOKEN, db_path=str(tmp_path / "r.db"), viser_port=port,
                        allowed_hosts=("127.0.0.1", "localhost"))
    with LiveServer(settings) as server:
        page = browser.new_page(viewport={"width": 1200, "height": 900})
        problems: list[str] = []
        page.on("console", lambda m: problems.append(m.text)
                if "Content Security Policy" in m.text else None)
        page.goto(f"{server.url}/#token={TOKEN}")
        # Headless chromium draws WebGL in software: the dashboard says so and keeps the
        # 3D view out of the feed's way until it is asked for.
        page.locator("#viser-show").wait_for(timeout=30_000)
        assert page.evaluate("document.getElementById('viser').getAttribute('src')") is None
        assert page.locator("#viser-renderer").inner_text()
        page.locator("#viser-show").click()
        view = page.frame_locator("#viser")
        view.get_by_text("Connected").first.wait_for(timeout=60_000)
        assert page.evaluate("document.getElementById('viser').getAttribute('src')") == \
            "/viser/"
        assert problems == []


@pytest.mark.slow
def test_an_observer_watching_a_quiet_field_is_told_why_nothing_is_proposed(tmp_path, browser):
    """Nothing bleeds: the panel says so ("no flowing blood detected") rather than leaving
    the surgeon to guess; and an observer's dashboard offers no decision and no abort."""
    from app.supervision.session import SourceSpec
    from app.web.settings import Settings
    from app.web.users import OBSERVER, UserBook
    from tests.app.conftest import LiveServer
    from tests.fixtures.bleed_video import write_bleed_video

    path = tmp_path / "quiet.mp4"
    write_bleed_video(path, seconds=6.0, bleed_at_s=1e9)  # tissue breathing, no blood
    settings = Settings(token=TOKEN, db_path=str(tmp_path / "records.db"), viser_port=0,
                        allowed_hosts=("127.0.0.1", "localhost"),
                        spec=SourceSpec(str(path), arm="none", loop=True), start_trial=True)
    with UserBook(settings.db_path) as book:
        olga = book.add("olga", OBSERVER)
    with LiveServer(settings) as server:
        page = probe_page(browser, viewport={"width": 1400, "height": 1000})
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(f"{server.url}/#token={olga}")
        page.wait_for_function("document.body.dataset.frames > 20", timeout=30_000)
        assert "no flowing blood detected" in page.text_content("#proposal")
        assert "observer" in page.text_content("#who")
        assert page.is_disabled("#abort") and page.is_disabled("#approve")
        OUT.mkdir(exist_ok=True)
        page.screenshot(path=str(OUT / "dashboard-quiet-observer.png"), full_page=True)
        assert errors == []
