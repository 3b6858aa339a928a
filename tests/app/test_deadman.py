"""The dead-man's own thread against a supervisor that fails it: a state that cannot be
read, an abort that raises. (Through the server, with the simulated arm:
tests/app/test_security_round2.py; over ROS: tests/ros/test_serve_ros.py.)"""

from __future__ import annotations

import threading
import time

from app.web.deadman import ACTOR, DeadMan, Heartbeats


class Supervisor:
    """An execution running; `state_fails` and `abort_fails` make those calls raise (the
    latter that many times)."""

    def __init__(self, state_fails: bool = False, abort_fails: int = 0,
                 resting: bool = False) -> None:
        self.state_fails, self.abort_fails, self.resting = state_fails, abort_fails, resting
        self.aborts: list[str] = []
        self.executing = True
        self.aborted = threading.Event()

    def state(self) -> dict:
        if self.state_fails:
            raise ConnectionError("the engine does not answer")
        if self.resting:  # the tool moving to rest after an execution: no proposal runs
            return {"phase": "DETECTING", "arm": {"holding": not self.executing}}
        return {"phase": "EXECUTING" if self.executing else "DETECTING"}

    def abort(self, actor: str) -> dict:
        self.aborts.append(actor)
        if self.abort_fails:
            self.abort_fails -= 1
            raise RuntimeError("the engine's pipe broke")
        was, self.executing = self.executing, False
        self.aborted.set()
        return {"aborted": was, "proposal_id": "p1" if was else None}


def held(supervisor: Supervisor, why: str) -> DeadMan:
    """A dead-man over `supervisor` with nobody answering, run until it has aborted (or 2 s
    have passed: `why` fails the test); stopped, and returned for its record."""
    deadman = DeadMan(supervisor, Heartbeats(), limit_s=0.2, period_s=0.02)
    deadman.start()
    try:
        assert supervisor.aborted.wait(2.0), why
        assert deadman._thread.is_alive()
    finally:
        deadman.stop()
    return deadman


def test_an_unreadable_state_with_nobody_answering_still_aborts():
    supervisor = Supervisor(state_fails=True)
    deadman = held(supervisor, "the dead-man never asked for the abort")
    assert supervisor.aborts[0] == ACTOR and deadman.holds


def test_an_abort_that_raises_is_asked_again_and_the_thread_lives_on():
    supervisor = Supervisor(abort_fails=3)
    deadman = held(supervisor, "the dead-man gave up after a failed abort")
    assert supervisor.aborts == [ACTOR] * 4 and len(deadman.holds) == 1


def test_a_dashboard_that_answers_keeps_it_from_aborting():
    supervisor = Supervisor()
    heartbeats = Heartbeats()

    class Surgeon:
        may_decide, name, role = True, "sam", "operator"
    beat = heartbeats.connect(Surgeon())
    deadman = DeadMan(supervisor, heartbeats, limit_s=0.2, period_s=0.02)
    deadman.start()
    try:
        for _ in range(25):  # half a second of "alive" every 20 ms
            beat.alive()
            time.sleep(0.02)
        assert supervisor.aborts == []
        assert supervisor.aborted.wait(2.0)  # silent now: held
    finally:
        deadman.stop()


def test_the_tools_move_to_rest_is_held_too_with_nobody_answering():
    supervisor = Supervisor(resting=True)
    held(supervisor, "the dead-man let the rest move run unwatched")
    assert supervisor.aborts == [ACTOR]
