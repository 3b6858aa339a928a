"""The API contract: schemathesis against a real server on loopback (the loop in its
engine process, a trial running), every check it has, no failures.

Each operation gets generated requests, valid and not; the stateful phase follows the
spec's links (the open proposal's id into approve and veto). The answers must be in the
spec: their status codes, their bodies' schemas, their content types and Allow headers.
The MJPEG feed is left out: it is a stream that does not end (the spec says so).
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from app.supervision.session import TrialRequest
from app.web.settings import Settings
from tests.app.conftest import TOKEN, LiveServer

SCHEMATHESIS = Path(sys.executable).with_name("schemathesis")


@pytest.mark.slow
def test_schemathesis_finds_no_failures(tmp_path):
    assert SCHEMATHESIS.exists() or shutil.which("schemathesis"), "pip install -e '.[dev]'"
    settings = Settings(token=TOKEN, db_path=str(tmp_path / "records.db"), viser_port=0,
                        trial=TrialRequest(realtime=False), start_trial=True,
                        expiry_s=60.0, cooldown_s=0.5)
    with LiveServer(settings) as server:
        run = subprocess.run(
            [str(SCHEMATHESIS) if SCHEMATHESIS.exists() else "schemathesis", "run",
             f"{server.url}/openapi.json", "-H", f"Authorization: Bearer {TOKEN}",
             "--checks", "all", "--exclude-path", "/api/video.mjpg", "--max-examples", "25",
             "--workers", "1", "--seed", "1", "--no-color"],
            capture_output=True, text=True, timeout=600, cwd=tmp_path)
    report = run.stdout + run.stderr
    assert run.returncode == 0, report[-6000:]
    # Every operation but the MJPEG stream was tested, and each generated case passed.
    operations = re.search(r"Selected: (\d+)/(\d+)\s+Tested: (\d+)", report)
    assert operations, report[-2000:]
    selected, total, tested = map(int, operations.groups())
    assert selected == tested == total - 1 >= 13, report[-2000:]
    cases = re.search(r"(\d+) generated, (\d+) passed", report)
    assert cases and int(cases[1]) == int(cases[2]) > 100, report[-2000:]
