"""ROS 2 over Cyclone DDS on loopback: each test session has a domain of its own, and only
the participants these fixtures make are on it."""

from __future__ import annotations

import hashlib
import os
import random
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from app.ros.ral2 import Ral2, loopback_config
from tests.app.conftest import wait_for as wait_until  # noqa: F401 - the ROS 2 tests' wait

MSG_DIR = Path(__file__).resolve().parents[2] / "app" / "ros" / "msg"


@pytest.fixture(scope="session")
def store():
    """rosbags' Jazzy store, a fresh instance (not app.ros.dds_types'), with crtk_msgs: the
    decoder the wire tests check ClearField's traffic against."""
    store = get_typestore(Stores.ROS2_JAZZY)
    for name in ("OperatingState", "StringStamped"):
        store.register(get_types_from_msg((MSG_DIR / f"{name}.msg").read_text(),
                                          f"crtk_msgs/msg/{name}"))
    return store


@pytest.fixture(scope="session")
def ros2_domain() -> int:
    """A domain id in 100..199 for this session, so that other runs and other DDS programs
    on this host stay apart: drawn once per run (pytest-xdist's workers share the run's
    uid) and each worker takes the next one, so that a run's workers stay apart too."""
    worker = int(os.environ.get("PYTEST_XDIST_WORKER", "gw0").removeprefix("gw") or 0)
    run = os.environ.get("PYTEST_XDIST_TESTRUNUID")
    base = int(hashlib.sha256(run.encode()).hexdigest(), 16) if run else random.randrange(100)
    return 100 + (base + worker) % 100


@pytest.fixture
def ros2_env(ros2_domain: int) -> dict[str, str]:
    """The environment of a second process on this session's domain, on loopback."""
    return {**os.environ, "ROS_DOMAIN_ID": str(ros2_domain),
            "CYCLONEDDS_URI": loopback_config()}


@pytest.fixture
def make_ral2(ros2_domain: int) -> Iterator[Callable[[str], Ral2]]:
    """Make Ral2s on this session's domain, found from $ROS_DOMAIN_ID as a node would find
    it (set only while each is made), on loopback; all shut down after the test."""
    made: list[Ral2] = []

    def make(name: str = "test") -> Ral2:
        with pytest.MonkeyPatch.context() as patch:
            patch.setenv("ROS_DOMAIN_ID", str(ros2_domain))
            ral = Ral2(name, config=loopback_config())
        made.append(ral)
        return ral

    yield make
    for ral in made:
        ral.shutdown()
