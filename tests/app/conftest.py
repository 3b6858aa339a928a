"""Fixtures for the supervision app: its settings, a test client, a real server on loopback."""

from __future__ import annotations

import time
from collections.abc import Callable

import pytest

from app.web.serve import ServerThread
from app.web.settings import Settings

TOKEN = "test-token-0123456789abcdef"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture
def settings(tmp_path) -> Settings:
    return Settings(token=TOKEN, db_path=str(tmp_path / "clearfield.db"), viser_port=0,
                    allowed_hosts=("testserver", "127.0.0.1", "localhost"), start_trial=False,
                    expiry_s=60.0, cooldown_s=0.5)


@pytest.fixture
def client(settings):
    from fastapi.testclient import TestClient

    from app.web.application import create_app

    with TestClient(create_app(settings)) as c:
        yield c


def wait_for(condition: Callable[[], object], timeout_s: float = 60.0, what: str = "it"):
    """Poll until `condition()` is truthy; its value. Fails after timeout_s."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.02)
    pytest.fail(f"timed out after {timeout_s:g} s waiting for {what}")


class LiveServer(ServerThread):
    """The app as `clearfield serve` runs it (the trial loop in its engine process), under
    uvicorn in a thread, on a free loopback port."""

    def __init__(self, settings: Settings) -> None:
        from app.web.serve import build

        self.settings = settings
        self.app, _ = build(settings, engine=True)
        super().__init__(self.app)


@pytest.fixture
def live_server(settings):
    with LiveServer(settings) as server:
        yield server
