"""The supervision app under load: 10 dashboard clients, one of them slow.

The app runs as `clearfield serve` would (real-time trial loop in its own process, the 3D
view updating) under uvicorn on loopback. A second process opens 10 WebSocket clients on
/api/live, one of which acknowledges each frame only after 200 ms (5 frames/s). Meanwhile
a headless chromium shows the dashboard (its 3D frame left empty: software WebGL would take
a core), and every proposal is approved through the API as soon as the dashboard has drawn
it. Measured:

- the 100 Hz control loop: how late each tick starts against the simulated clock, and the
  period between ticks (p50 / p99);
- frames per second and frame latency (encode to arrival) per client;
- proposal made (its audit record) to proposal shown in the browser;
- abort request to the arm holding (every other approved proposal is aborted 0.1 s in).
"""

from __future__ import annotations

import json
import secrets
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

from app.web.serve import ServerThread, build
from app.web.settings import Settings

SECONDS = 30.0
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]
# Records when the dashboard first draws each proposal id (wall clock, ms).
SEEN_SCRIPT = """
window.__seen = {};
new MutationObserver(() => {
  const el = document.getElementById('proposal-id');
  if (el && el.textContent && !(el.textContent in window.__seen))
    window.__seen[el.textContent] = Date.now();
}).observe(document, {subtree: true, childList: true, characterData: true});
"""


class _Decisions:
    """Approves each proposal once it is shown, and aborts every other one 0.1 s in."""

    def __init__(self, api: httpx.Client) -> None:
        self.api, self.approved = api, set()
        self.since = 0.0  # proposals made before this (wall clock, s) are not timed
        self.shown_ms: list[float] = []
        self.hold_ms: list[float] = []

    def act(self, seen: dict) -> None:
        """`seen`: proposal id -> when the browser drew it (ms since the epoch) or None."""
        for pid, at_ms in seen.items():
            if pid in self.approved:
                continue
            made = [e for e in self.api.get("/api/events?limit=5000").json()
                    if e["kind"] == "proposal" and e["proposal_id"] == pid]
            if made and at_ms is not None and made[0]["at"] >= self.since:
                self.shown_ms.append(at_ms - 1000.0 * made[0]["at"])
            self.api.post(f"/api/proposals/{pid}/approve")
            self.approved.add(pid)
            if len(self.approved) % 2 == 0:
                time.sleep(0.1)
                stop = self.api.post("/api/abort").json()
                if stop["aborted"]:
                    self.hold_ms.append(stop["hold_latency_ms"])


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _pct(values, q) -> float:
    return float(np.percentile(values, q)) if len(values) else float("nan")


def run(out_dir: Path, clients: int = 10, browser: bool = True, view: bool = True,
        seconds: float = SECONDS, engine: bool = True) -> dict:
    """Measure (see the module docstring). `clients`, `browser` and `view` switch the load's
    parts, to tell what costs what; `engine=False` runs the trial loop in the web server's
    own process instead of its own (app.web.engine)."""
    from playwright.sync_api import sync_playwright

    token = secrets.token_urlsafe(24)
    with tempfile.TemporaryDirectory() as tmp:
        settings = Settings(token=token, db_path=f"{tmp}/bench.db", start_trial=False,
                            viser_port=_free_port() if view else 0, cooldown_s=1.0)
        app, viser_server = build(settings, engine=engine)
        supervisor = app.state.supervisor
        auth = {"Authorization": f"Bearer {token}"}
        try:
            with ServerThread(app) as server:
                api = httpx.Client(base_url=server.url, headers=auth, timeout=10)
                trial = api.post("/api/trials", json={
                    "scene": "cavity", "injection": "top-left", "seed": 4,
                    "mode": "closed-loop", "auto_approve": False, "realtime": True}).json()
                cookie = f"clearfield_session={settings.session_value}"
                process = None
                if clients:
                    process = subprocess.Popen(
                        [sys.executable, "-m", "bench.serve_clients",
                         f"ws://127.0.0.1:{server.port}/api/live", cookie,
                         "--seconds", str(seconds), "--clients", str(clients), "--slow", "1"],
                        stdout=subprocess.PIPE, text=True)
                supervisor.tick_log_start()
                decisions = _Decisions(api)
                frames_in_browser = None
                if browser:
                    with sync_playwright() as p:
                        chromium = p.chromium.launch(executable_path="/usr/bin/chromium",
                                                     args=CHROMIUM_ARGS)
                        page = chromium.new_page(viewport={"width": 1400, "height": 1000})
                        page.add_init_script(SEEN_SCRIPT)
                        if settings.viser_port:
                            # The server runs the 3D view for its clients, but this browser
                            # would draw it with software WebGL (no GPU here), which takes
                            # a whole core and is no part of the server's cost.
                            page.route(f"http://127.0.0.1:{settings.viser_port}/**",
                                       lambda route: route.abort())
                        page.goto(f"{server.url}/#token={token}")
                        # Proposals made before the page showed its first frame would time
                        # the page's loading, not the live channel: they are not counted.
                        page.wait_for_function("document.body.dataset.frames > 0")
                        decisions.since = time.time()
                        end = time.monotonic() + seconds
                        while time.monotonic() < end:
                            decisions.act(page.evaluate("window.__seen"))
                            time.sleep(0.05)
                        frames_in_browser = page.evaluate(
                            "Number(document.body.dataset.frames)")
                        chromium.close()
                else:
                    end = time.monotonic() + seconds
                    while time.monotonic() < end:
                        current = api.get("/api/proposals/current")
                        if current.status_code == 200:
                            decisions.act({current.json()["id"]: None})
                        time.sleep(0.05)
                tick_log, slipped_s = supervisor.tick_log_stop()
                waits_ms = [e["detail"].get("lock_wait_ms") for e in
                            api.get("/api/events?limit=5000").json() if e["kind"] == "abort"]
                load = (json.loads(process.communicate(timeout=seconds + 60)[0]) if process
                        else {"clients": []})
                metrics = api.get(f"/api/trials/{trial['id']}").json()["metrics"]
        finally:
            if viser_server is not None:
                viser_server.stop()
    ticks = np.array(tick_log)
    late_ms = 1000.0 * ticks[:, 2]
    period_ms = 1000.0 * np.diff(ticks[:, 0])
    busy_ms = 1000.0 * ticks[:, 1]
    normal = [c for c in load["clients"] if c["delay_s"] == 0]
    slow = [c for c in load["clients"] if c["delay_s"] > 0]
    every_latency = [v for c in load["clients"] for v in c["latency_ms"]]
    result = {
        "seconds": seconds, "clients_n": clients, "browser": browser, "view": view,
        "engine_process": engine,
        "ticks": len(ticks),
        "tick_late_ms": {"p50": _pct(late_ms, 50), "p99": _pct(late_ms, 99),
                         "max": float(late_ms.max())},
        "tick_period_ms": {"p50": _pct(period_ms, 50), "p99": _pct(period_ms, 99)},
        "tick_busy_ms": {"p50": _pct(busy_ms, 50), "p99": _pct(busy_ms, 99)},
        "clients": [{"delay_s": c["delay_s"], "fps": c["fps"], "frames": c["frames"],
                     "skipped": c["skipped"], "latency_ms_p50": _pct(c["latency_ms"], 50),
                     "latency_ms_p99": _pct(c["latency_ms"], 99),
                     "latency_ms_max": max(c["latency_ms"], default=float("nan"))}
                    for c in load["clients"]],
        "normal_fps_min": min((c["fps"] for c in normal), default=float("nan")),
        "slow_fps": [c["fps"] for c in slow],
        "latency_ms_max_all": max(every_latency, default=float("nan")),
        "latency_ms_p99_all": _pct(every_latency, 99),
        "proposal_to_browser_ms": decisions.shown_ms,
        "abort_hold_ms": decisions.hold_ms,
        "abort_lock_wait_ms": [w for w in waits_ms if w is not None],
        "slipped_s": slipped_s,
        "browser_frames": frames_in_browser,
        "published_frames": supervisor.hub.published,  # as the web server received them
        "trial_metrics": metrics,
    }
    _print(result)
    return result


def _print(r: dict) -> None:
    load = [f"{r['clients_n']} WebSocket clients (one acking at 5 frames/s)"] * bool(
        r["clients_n"]) + ["a chromium dashboard"] * r["browser"] + ["the 3D view"] * r["view"]
    where = "its own process" if r["engine_process"] else "the web server's process"
    print(f"Supervision app, {r['seconds']:.0f} s of a real-time trial (loop in {where}), "
          f"with {', '.join(load) or 'no load'}")
    t = r["tick_late_ms"]
    print(f"  control loop ({r['ticks']} ticks): start late vs the clock p50 {t['p50']:.2f} ms,"
          f" p99 {t['p99']:.2f} ms, max {t['max']:.1f} ms; period p50 "
          f"{r['tick_period_ms']['p50']:.2f} ms, p99 {r['tick_period_ms']['p99']:.2f} ms; "
          f"work per tick p50 {r['tick_busy_ms']['p50']:.2f} ms, "
          f"p99 {r['tick_busy_ms']['p99']:.2f} ms")
    print("  client  ack delay  frames/s  skipped  latency p50 / p99 / max (ms)")
    for i, c in enumerate(r["clients"]):
        print(f"  {i:>6}  {1000 * c['delay_s']:>6.0f} ms  {c['fps']:>8.1f}  {c['skipped']:>7}"
              f"  {c['latency_ms_p50']:>6.1f} / {c['latency_ms_p99']:>6.1f} / "
              f"{c['latency_ms_max']:>6.1f}")
    shown = r["proposal_to_browser_ms"]
    print(f"  normal clients >= {r['normal_fps_min']:.1f} frames/s; every frame's latency "
          f"<= {r['latency_ms_max_all']:.1f} ms (p99 {r['latency_ms_p99_all']:.1f} ms)")
    if shown:
        print(f"  proposal made -> shown in the browser: median {np.median(shown):.0f} ms, "
              f"max {max(shown):.0f} ms over {len(shown)} proposals")
    if r["abort_hold_ms"]:
        print(f"  abort -> arm holding (the API's own timing): median "
              f"{np.median(r['abort_hold_ms']):.1f} ms, max {max(r['abort_hold_ms']):.1f} ms "
              f"over {len(r['abort_hold_ms'])} aborts, of which waiting for the tick in "
              f"progress: median {np.median(r['abort_lock_wait_ms']):.1f} ms")
    print(f"  the simulation fell {r['slipped_s']:.1f} s behind real time")
    print(f"  frames published {r['published_frames']}, drawn by the browser "
          f"{r['browser_frames']}")


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(prog="python -m bench.serve", description=__doc__)
    parser.add_argument("--clients", type=int, default=10)
    parser.add_argument("--no-browser", action="store_true")
    parser.add_argument("--no-view", action="store_true")
    parser.add_argument("--seconds", type=float, default=SECONDS)
    parser.add_argument("--in-process", action="store_true",
                        help="the trial loop in the web server's process (for comparison)")
    a = parser.parse_args()
    out = Path("bench-out")
    out.mkdir(exist_ok=True)
    result = run(out, a.clients, not a.no_browser, not a.no_view, a.seconds,
                 engine=not a.in_process)
    (out / "serve.json").write_text(json.dumps(result, indent=1))
