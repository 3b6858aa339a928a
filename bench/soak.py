"""The soak: `clearfield serve` for 10 minutes of real-time closed-loop trials, one after
another, under 10 dashboard clients; memory and latency at the start and at the end.
Before them, the engine's memory per trial: 8 paper-mode trials, headless and
auto-approved, with the engine's resident memory before the first and after each.

The server runs as a user starts it (its own process, the engine in another, the 3D view
on), allowed to auto-approve so that the simulated arm executes without a person. Ten
WebSocket clients hold the live channel for the whole run (one acknowledges at 5 frames/s).
Every 2 s the driver times a `GET /api/state`; every 15 s, during an execution when there
is one, an abort. Each trial runs until it ends (the field is clear, or its time is up),
and the next one starts. Reported for the first and the last minute: the resident memory
of the server and of the engine, the state's and the abort's latency; over the run: the
trials, their outcome, the engine's memory at each trial's end, and any answer that was
not a success.

    python -m bench.soak [--seconds 600] [--paper-trials 8]   (part of `python -m bench all`)

`--seconds 0` runs the paper-mode trials alone.
"""

from __future__ import annotations

import json
import os
import secrets
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

from app.web.users import OPERATOR, digest, session_cookie
from bench.serve import _free_port

SECONDS = 600.0
WINDOW_S = 60.0  # "start" is the first minute, "end" the last
PAPER_TRIALS = 8  # the memory per trial: this many paper-mode trials before the soak


def rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def children(pid: int) -> list[int]:
    try:
        return [int(p) for p in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


def _median(values: list[float]) -> float:
    return statistics.median(values) if values else float("nan")


def _p99(values: list[float]) -> float:
    if not values:
        return float("nan")
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(0.99 * len(ordered)))]


def engine_mb(server_pid: int) -> float:
    """The engine's resident memory (the server's child processes), MB."""
    engines = children(server_pid)
    return sum(rss_mb(p) for p in engines) if engines else float("nan")


def paper_trials(api: httpx.Client, server_pid: int, n: int, seed: int = 100) -> list[float]:
    """`n` paper-mode trials, headless and auto-approved, one after another: the engine's
    RSS (MB) before the first and after each has ended (n + 1 figures)."""
    memory = [engine_mb(server_pid)]
    for k in range(n):
        response = api.post("/api/trials", json={"mode": "paper", "auto_approve": True,
                                                 "realtime": False, "seed": seed + k})
        response.raise_for_status()
        trial_id = response.json()["id"]
        deadline = time.monotonic() + 300
        while api.get(f"/api/trials/{trial_id}").json()["status"] == "running":
            if time.monotonic() > deadline:
                raise RuntimeError(f"paper-mode trial {trial_id} did not end in 300 s")
            time.sleep(0.25)
        memory.append(engine_mb(server_pid))
    return memory


def run(out_dir: Path, seconds: float = SECONDS, clients: int = 10,
        paper_n: int = PAPER_TRIALS) -> dict:
    token = secrets.token_urlsafe(24)
    port, viser_port = _free_port(), _free_port()
    url = f"http://127.0.0.1:{port}"
    auth = {"Authorization": f"Bearer {token}"}
    samples: list[dict] = []  # {t, kind, value}
    trials: list[dict] = []
    failures: list[str] = []
    with tempfile.TemporaryDirectory() as tmp:
        server = subprocess.Popen(
            [sys.executable, "-m", "app.cli", "serve", "--port", str(port), "--viser-port",
             str(viser_port), "--db", f"{tmp}/soak.db", "--no-trial", "--allow-auto-approve"],
            env={**os.environ, "CLEARFIELD_TOKEN": token}, stdout=subprocess.DEVNULL,
            stderr=open(f"{tmp}/server.log", "wb"))
        load = None
        try:
            api = httpx.Client(base_url=url, headers=auth, timeout=10)
            deadline = time.monotonic() + 60
            while True:
                try:
                    if api.get("/api/health").status_code == 200:
                        break
                except httpx.TransportError:
                    pass
                if time.monotonic() > deadline:
                    raise RuntimeError("the server did not start")
                time.sleep(0.2)
            paper_mb = paper_trials(api, server.pid, paper_n)
            cookie = f"clearfield_session={session_cookie(token, OPERATOR, digest(token))}"
            if seconds > 0:
                load = subprocess.Popen(
                    [sys.executable, "-m", "bench.serve_clients",
                     f"ws://127.0.0.1:{port}/api/live", cookie, "--seconds", str(seconds),
                     "--clients", str(clients), "--slow", "1"], stdout=subprocess.PIPE,
                    text=True)
            start = time.monotonic()
            next_state = next_abort = next_memory = start
            seed, trial_id = 0, None
            while (now := time.monotonic()) - start < seconds:
                t = now - start
                if trial_id is None:
                    response = api.post("/api/trials", json={
                        "mode": "closed-loop", "auto_approve": True, "realtime": True,
                        "seed": seed})
                    if response.status_code != 201:
                        failures.append(f"{t:.0f} s: POST /api/trials {response.status_code}")
                        time.sleep(1.0)
                        continue
                    trial_id, seed, began = response.json()["id"], seed + 1, t
                if now >= next_state:
                    asked = time.perf_counter()
                    response = api.get("/api/state")
                    samples.append({"t": t, "kind": "state_ms",
                                    "value": 1000 * (time.perf_counter() - asked)})
                    if response.status_code != 200:
                        failures.append(f"{t:.0f} s: GET /api/state {response.status_code}")
                    else:
                        state = response.json()
                        if state["phase"] == "EXECUTING" and now >= next_abort:
                            asked = time.perf_counter()
                            stop = api.post("/api/abort")
                            if stop.status_code != 200:
                                failures.append(f"{t:.0f} s: POST /api/abort "
                                                f"{stop.status_code}")
                            elif stop.json()["aborted"]:
                                samples.append({"t": t, "kind": "abort_ms", "value": 1000 * (
                                    time.perf_counter() - asked)})
                                samples.append({"t": t, "kind": "hold_ms",
                                                "value": stop.json()["hold_latency_ms"]})
                                next_abort = now + 15.0
                        if state["trial"] and state["trial"]["status"] != "running":
                            row = api.get(f"/api/trials/{trial_id}").json()
                            trials.append({"id": trial_id, "status": row["status"],
                                           "seconds": t - began, "suctioned_pct":
                                           row["metrics"].get("liquid_suctioned_pct"),
                                           "end": row["metrics"].get("end_reason"),
                                           "engine_mb": engine_mb(server.pid)})
                            trial_id = None
                    next_state = now + 2.0
                if now >= next_memory:
                    samples.append({"t": t, "kind": "server_mb", "value": rss_mb(server.pid)})
                    samples.append({"t": t, "kind": "engine_mb",
                                    "value": engine_mb(server.pid)})
                    next_memory = now + 10.0
                time.sleep(0.05)
            clients_report = (json.loads(load.communicate(timeout=120)[0])
                              if load is not None else None)
        finally:
            if load is not None and load.poll() is None:
                load.kill()
            server.terminate()
            server.wait(timeout=30)
        log_bytes = Path(f"{tmp}/server.log").stat().st_size
        log_tail = Path(f"{tmp}/server.log").read_text(errors="replace")[-3000:]
    end_t = max((s["t"] for s in samples), default=0.0)

    def window(kind: str, first: bool) -> list[float]:
        return [s["value"] for s in samples if s["kind"] == kind
                and (s["t"] < WINDOW_S if first else s["t"] >= end_t - WINDOW_S)]

    figures = {}
    for kind in ("server_mb", "engine_mb", "state_ms", "abort_ms", "hold_ms"):
        figures[kind] = {"start_median": _median(window(kind, True)),
                         "end_median": _median(window(kind, False)),
                         "start_p99": _p99(window(kind, True)),
                         "end_p99": _p99(window(kind, False)),
                         "n": sum(s["kind"] == kind for s in samples)}
    reported = clients_report["clients"] if clients_report else []
    frames = [c["fps"] for c in reported if c["delay_s"] == 0]
    memory = [[round(s["t"], 1), s["kind"], round(s["value"], 1)] for s in samples
              if s["kind"].endswith("_mb")]
    result = {"seconds": seconds, "clients_n": clients, "paper_engine_mb": paper_mb,
              "trials": trials, "memory": memory,
              "figures": figures, "failures": failures, "server_log_bytes": log_bytes,
              "server_log_tail": log_tail,
              "client_fps_min": min(frames, default=float("nan")),
              "client_latency_ms_p99": _p99([v for c in reported for v in c["latency_ms"]])}
    _print(result)
    return result


def _print(r: dict) -> None:
    paper = r["paper_engine_mb"]
    steps = [b - a for a, b in zip(paper[1:-1], paper[2:], strict=True)]  # after trial 1
    print(f"Engine memory per trial: {len(paper) - 1} paper-mode trials, headless, "
          "auto-approved (before the soak, no clients)")
    print("  engine RSS, MB, before the first and after each: "
          + ", ".join(f"{v:.0f}" for v in paper))
    if steps:
        print(f"  after the first trial: {statistics.mean(steps):+.1f} MB a trial on average "
              f"({paper[-1] - paper[1]:+.0f} MB over {len(steps)} trials)")
    if r["seconds"] <= 0:
        return
    done = r["trials"]
    print(f"Soak: {r['seconds']:.0f} s of real-time closed-loop trials under "
          f"{r['clients_n']} dashboard clients; {len(done)} trials ended")
    print(f"  {'':>18}  {'first minute':>22}  {'last minute':>22}")
    names = {"server_mb": "server RSS, MB", "engine_mb": "engine RSS, MB",
             "state_ms": "GET /api/state, ms", "abort_ms": "abort answered, ms",
             "hold_ms": "arm held, ms"}
    for kind, name in names.items():
        f = r["figures"][kind]
        print(f"  {name:>18}  median {f['start_median']:7.1f} p99 {f['start_p99']:7.1f}"
              f"  median {f['end_median']:7.1f} p99 {f['end_p99']:7.1f}   (n={f['n']})")
    outcomes: dict[str, int] = {}
    for t in done:
        outcomes[t["status"]] = outcomes.get(t["status"], 0) + 1
    pct = [t["suctioned_pct"] for t in done if t["suctioned_pct"] is not None]
    print(f"  trials: {outcomes}; liquid removed median {_median(pct):.2f} %; "
          f"trial length median {_median([t['seconds'] for t in done]):.0f} s")
    print("  engine RSS at each trial's end, MB: "
          + ", ".join(f"{t['engine_mb']:.0f}" for t in done))
    print(f"  live clients: slowest normal client {r['client_fps_min']:.1f} frames/s, "
          f"frame latency p99 {r['client_latency_ms_p99']:.0f} ms")
    print(f"  answers that were not a success: {len(r['failures'])}"
          + (f" (first: {r['failures'][0]})" if r["failures"] else "")
          + f"; server log {r['server_log_bytes']} bytes")


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(prog="python -m bench.soak", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=SECONDS)
    parser.add_argument("--clients", type=int, default=10)
    parser.add_argument("--paper-trials", type=int, default=PAPER_TRIALS,
                        help="paper-mode trials for the memory per trial, before the soak")
    a = parser.parse_args()
    out = Path("bench-out")
    out.mkdir(exist_ok=True)
    result = run(out, a.seconds, a.clients, a.paper_trials)
    (out / "soak.json").write_text(json.dumps(result, indent=1))
