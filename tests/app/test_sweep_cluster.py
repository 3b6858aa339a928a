"""`clearfield sweep --address` on a Ray cluster of two nodes, started as a lab starts one
(`ray start --head` on one machine, `ray start --address` on the others; here both on this
machine, one CPU each): every row ok and each naming the node that ran it, two nodes
among them; a node whose raylet is killed mid-task loses no row; a node without the
packages fails its task in a sentence; and a results file from before rows named their
node gains the column.

The nodes cannot see this checkout: their Python runs a `sitecustomize` that takes the
venv's editable install of ClearField off the import path (as on a machine that holds
the venv's packages and not the checkout), and the sweep runs from a folder of its own
with PYTHONPATH unset, so the workers have ClearField's code from the runtime environment
or not at all. The cluster is stopped by the ids of its own processes, not `ray stop`,
which stops every Ray process on the machine (its `--help`: "Stop Ray processes manually
on the local machine"), another's included.
"""

from __future__ import annotations

import json
import os
import re
import secrets
import shutil
import signal
import socket
import sqlite3
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from app.cli import main
from app.lab.sweep import ResultStore

BIN = Path(sys.executable).parent  # the venv's `ray` and `clearfield`
HIDE = """import sys
sys.meta_path[:] = [f for f in sys.meta_path if "__editable__" not in getattr(f, "__module__", "")]
sys.path[:] = [p for p in sys.path if "__editable__" not in p]
"""
# Six tasks of the cheapest kind (12 frames of the channel scene, about 0.7 s each here:
# the head cannot finish them all before the other node's worker has started), and two
# that take about 9 s each (240 frames), long enough to be killed mid-way.
SHORT = ('kind = "detect"\nseeds = [0, 1]\n[grid]\n"pipeline.hmm.gamma_o" = [0.3, 0.4, 0.5]\n'
         '[fixed]\n"detect.scene" = "channel"\n"detect.frames" = 12\n')
LONG = ('kind = "detect"\nseeds = [0, 1]\n'
        '[fixed]\n"detect.scene" = "channel"\n"detect.frames" = 240\n')


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _processes() -> dict[int, tuple[int, int, str, str]]:
    """pid -> (parent pid, process group, start time in ticks, command line), from /proc."""
    out = {}
    for name in os.listdir("/proc"):
        if not name.isdigit():
            continue
        try:
            with open(f"/proc/{name}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            with open(f"/proc/{name}/cmdline", "rb") as f:
                cmdline = f.read().replace(b"\0", b" ").decode(errors="replace").strip()
        except OSError:
            continue
        out[int(name)] = (int(fields[1]), int(fields[2]), fields[19], cmdline)
    return out


class Cluster:
    """Two Ray nodes started with the CLI under `root` (a short path: Ray's socket paths
    must stay under 107 bytes), and every process they started, remembered by id and
    start time so that stop() ends those and nothing else."""

    def __init__(self, root: Path) -> None:
        self.root, self.port = root, _free_port()
        self.address = f"127.0.0.1:{self.port}"
        self.dirs = {"head": root / "h", "worker": root / "w"}
        self.groups: set[int] = set()  # each `ray start`'s session: its daemons stay in it
        self.seen: dict[int, str] = {}  # pid -> start time, of every process ours
        (root / "hide").mkdir()
        (root / "hide" / "sitecustomize.py").write_text(HIDE)
        (root / "run").mkdir()
        # Ray 2.61 authenticates every node and driver by a shared token (RAY_AUTH_MODE is
        # "token" unless set otherwise): the cluster's own, in its folder, not ~/.ray's.
        (root / "auth_token").write_text(secrets.token_hex(32))
        base = {k: v for k, v in os.environ.items()
                if k not in ("RAY_ADDRESS", "PYTHONPATH", "RAY_AUTH_TOKEN", "RAY_AUTH_MODE")}
        base["RAY_AUTH_TOKEN_PATH"] = str(root / "auth_token")
        self.node_env = {**base, "PYTHONPATH": str(root / "hide")}
        self.sweep_env = base

    def start(self) -> None:
        self._ray_start("head", "--head", f"--port={self.port}", "--include-dashboard=false")
        self._ray_start("worker", f"--address={self.address}")

    def _ray_start(self, which: str, *args: str) -> None:
        command = [str(BIN / "ray"), "start", *args, "--num-cpus=1", "--disable-usage-stats",
                   f"--temp-dir={self.dirs[which]}"]
        proc = subprocess.Popen(command, cwd=self.root, env=self.node_env, text=True,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                start_new_session=True)
        self.groups.add(proc.pid)
        try:
            text, _ = proc.communicate(timeout=90)
        finally:
            self.remember()
        if proc.returncode != 0:
            logs = sorted(self.dirs[which].glob("session_*/logs/*.err")) + sorted(
                self.dirs[which].glob("session_*/logs/*.out"))
            tails = "".join(f"\n--- {p.name}\n" + "\n".join(p.read_text(
                errors="replace").splitlines()[-15:]) for p in logs[:6])
            pytest.fail(f"the {which} node did not start ({' '.join(command)}):\n"
                        f"{text[-3000:]}{tails}")

    def remember(self) -> dict[int, tuple[int, int, str, str]]:
        """Adds the processes of the cluster running now to `seen`: those naming its folder,
        those of its sessions, and their descendants (workers, agents)."""
        procs = _processes()
        ours = {pid for pid, (_, group, _, cmd) in procs.items()
                if pid != os.getpid() and (group in self.groups or str(self.root) in cmd)}
        while True:
            more = {pid for pid, (parent, *_) in procs.items() if parent in ours} - ours
            if not more:
                break
            ours |= more
        self.seen.update({pid: procs[pid][2] for pid in ours})
        return procs

    def raylet(self, which: str) -> tuple[int, str]:
        """The raylet of the head or the worker node: its pid and its node id."""
        marker = f"{self.dirs[which]}/"
        for pid, (_, _, _, cmd) in self.remember().items():
            if cmd.split(" ", 1)[0].endswith("/raylet") and marker in cmd:
                return pid, re.search(r"--node_id=([0-9a-f]+)", cmd).group(1)
        raise AssertionError(f"no raylet of the {which} node is running")

    def sweep(self, spec: str, out: Path) -> subprocess.Popen:
        """`clearfield sweep SPEC --address ...` as a lab runs it, from a folder of its own."""
        path = self.root / "run" / f"{out.name}.toml"
        path.write_text(spec)
        return subprocess.Popen([str(BIN / "clearfield"), "sweep", str(path), "--address",
                                 self.address, "--out", str(out)], cwd=self.root / "run",
                                env=self.sweep_env, text=True, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, start_new_session=True)

    def stop(self) -> None:
        """SIGTERM to every process of the cluster still alive (same pid, same start time),
        then SIGKILL to what is left after 5 s (the autoscaler monitor outwaits a SIGTERM)."""
        self.remember()
        for sig, wait_s in ((signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
            alive = self._alive()
            for pid in alive:
                try:
                    os.kill(pid, sig)
                except OSError:
                    pass
            deadline = time.monotonic() + wait_s
            while self._alive() and time.monotonic() < deadline:
                time.sleep(0.2)

    def _alive(self) -> list[int]:
        procs = _processes()
        return [pid for pid, start in self.seen.items()
                if pid in procs and procs[pid][2] == start and procs[pid][3] != ""]


@pytest.fixture
def cluster():
    root = Path(tempfile.mkdtemp(prefix="cfr", dir="/tmp"))
    nodes = Cluster(root)
    try:
        nodes.start()
        yield nodes
    finally:
        nodes.stop()
        shutil.rmtree(root, ignore_errors=True)


def _finish(proc: subprocess.Popen, timeout_s: float = 240) -> str:
    try:
        text, _ = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        text, _ = proc.communicate()
        pytest.fail(f"the sweep did not finish in {timeout_s:.0f} s:\n{text[-3000:]}")
    return text


def _rows(out: Path) -> tuple[list[dict], dict[str, int]]:
    store = ResultStore(out)
    try:
        return store.rows(), store.runs()
    finally:
        store.close()


@pytest.mark.slow
def test_a_sweep_on_two_nodes_has_its_code_shipped_and_names_each_rows_node(cluster, capsys):
    hidden = subprocess.run([sys.executable, "-c", "import app"], cwd=cluster.root,
                            env=cluster.node_env, capture_output=True, text=True)
    assert "No module named 'app'" in hidden.stderr  # the nodes' Python lacks the checkout
    (_, head), (_, worker) = cluster.raylet("head"), cluster.raylet("worker")
    out = cluster.root / "run" / "short"
    text = _finish(cluster.sweep(SHORT, out))
    assert "6 tasks ran (0 failed)" in text, text[-3000:]
    rows, runs = _rows(out)
    assert len(rows) == 6 and all(r["status"] == "ok" for r in rows), rows
    assert sorted(runs.values()) == [1] * 6
    ids = {re.fullmatch(r".+ \(([0-9a-f]{8})\)", r["node"]).group(1) for r in rows}
    assert ids == {head[:8], worker[:8]}, [r["node"] for r in rows]
    # The code each node ran is the copy Ray unpacked there, weights and all.
    for which in ("head", "worker"):
        shipped = list(cluster.dirs[which].glob(
            "session_*/runtime_resources/py_modules_files/*/core/weights/observation.npz"))
        assert shipped, f"no py_modules copy of core/ on the {which} node"
    assert main(["sweep", "report", str(out), "--json"]) == 0
    printed = capsys.readouterr().out.strip().splitlines()
    with capsys.disabled():  # the node of each task, for whoever runs this with -s
        print("".join(f"\nseed {r['seed']}, gamma_o {r['params']['pipeline.hmm.gamma_o']}: "
                      f"{r['node']}, the {'head' if head[:8] in r['node'] else 'worker'}"
                      for r in rows))
    assert any(line.startswith("ran on: ") for line in printed), printed
    listed = json.loads(printed[-1])["rows"]
    assert {r["node"] for r in listed} == {r["node"] for r in rows}


@pytest.mark.slow
def test_a_node_killed_mid_task_loses_no_row(cluster):
    """The worker node's raylet is killed while a task runs on it: the task runs once more
    on the head (app.lab.executor's retry of a system failure) and its row is ok there.
    A row failed with Ray's reason, what a second death gives, passes the checks before
    the last two, which then say that the retry did not happen. Never a row missing."""
    raylet, worker = cluster.raylet("worker")
    _, head = cluster.raylet("head")
    out = cluster.root / "run" / "long"
    proc = cluster.sweep(LONG, out)
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline and proc.poll() is None:
        procs = cluster.remember()  # the worker's processes, before the kill orphans them
        if any(parent == raylet and cmd.startswith("ray::_on_node")
               for parent, _, _, cmd in procs.values()):
            break
        time.sleep(0.2)
    else:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        pytest.fail(f"no task ran on the worker node:\n{proc.communicate()[0][-3000:]}")
    os.kill(raylet, signal.SIGKILL)
    text = _finish(proc)
    rows, runs = _rows(out)
    assert len(rows) == 2 and sorted(runs.values()) == [1, 1], (rows, text[-3000:])
    for row in rows:
        if row["status"] == "ok":
            assert row["node"].endswith(f"({head[:8]})"), row["node"]
        else:  # the retry died as well: recorded, with Ray's reason
            assert re.search(r"NodeDiedError|WorkerCrashedError", row["error"]), row
    print("\n".join(f"seed {r['seed']}: {r['status']} on {r['node']} (head {head[:8]}, "
                    f"killed {worker[:8]})"
                    + (f": {r['error'][:120]}" if r["error"] else "") for r in rows),
          file=sys.stderr)
    assert all(r["status"] == "ok" for r in rows), text[-3000:]
    assert "2 tasks ran (0 failed)" in text


def test_a_results_file_from_before_rows_named_their_node_gains_the_column(tmp_path):
    with sqlite3.connect(tmp_path / "results.sqlite") as db:
        db.executescript(
            "CREATE TABLE results (key TEXT PRIMARY KEY, kind TEXT NOT NULL, seed INTEGER "
            "NOT NULL, params TEXT NOT NULL, status TEXT NOT NULL CHECK (status IN ('ok', "
            "'failed')), metrics TEXT, error TEXT, seconds REAL, commit_id TEXT, "
            "finished_s REAL);"
            "INSERT INTO results VALUES ('k0', 'detect', 0, '{}', 'ok', '{\"mean_iou\": 0.5}',"
            " NULL, 1.0, 'abc', 0.0);")
    db.close()
    from app.lab.executor import Task

    store = ResultStore(tmp_path)
    try:
        store.record(Task("detect", {"detect.frames": 3}, 1),
                     {"status": "ok", "metrics": {"mean_iou": 0.6}, "seconds": 1.0,
                      "node": "lab-pc2 10.0.0.5 (a1b2c3d4)"}, "abc")
        rows = store.rows()
    finally:
        store.close()
    assert [r["node"] for r in rows] == ["lab-pc2 10.0.0.5 (a1b2c3d4)", None]
    ResultStore(tmp_path).close()  # a second open finds the column there


def test_a_node_without_the_packages_or_the_code_fails_its_task_in_a_sentence(monkeypatch):
    import app.lab.executor as executor

    monkeypatch.setattr(executor, "_this_node", lambda: "lab-pc2 10.0.0.5 (a1b2c3d4)")
    task = executor.Task("detect", {"detect.scene": "channel", "detect.frames": 2}, 0)
    lacking = executor._on_node("app.lab.kinds:run_task", task, (("no-such-package", "1.0"),))
    assert lacking["status"] == "failed" and lacking["node"] == "lab-pc2 10.0.0.5 (a1b2c3d4)"
    assert lacking["error"].startswith("node lab-pc2 10.0.0.5 (a1b2c3d4) cannot run "
                                       "ClearField's tasks: no-such-package 1.0 is not "
                                       "installed; every node needs the packages of")
    import numpy

    older = executor._on_node("app.lab.kinds:run_task", task, (("numpy", "0.0.1"),))
    assert f"numpy is {numpy.__version__}, not the driver's 0.0.1" in older["error"]
    unknown = executor._on_node("no_such_module:run", task, ())
    assert "ModuleNotFoundError: No module named 'no_such_module'" in unknown["error"]
    # What this machine has is what the driver asks of the nodes: the task runs.
    ran = executor._on_node("app.lab.kinds:run_task", task, executor._requirements())
    assert ran["status"] == "ok" and ran["node"] == "lab-pc2 10.0.0.5 (a1b2c3d4)"
    assert dict(executor._requirements())["numpy"] == numpy.__version__
