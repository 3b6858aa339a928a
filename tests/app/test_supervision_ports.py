"""The supervision seams hold method by method: the in-process `Supervisor` and the
engine's client offer every call of `SupervisorPort` with its parameters (no attribute
looked up by name at run time), and every session kind is a `Session`."""

from __future__ import annotations

import inspect

import pytest

from app.supervision.ports import Session, SupervisorPort
from app.supervision.supervisor import Supervisor
from app.web.engine import EngineClient

CALLS = [name for name, member in vars(SupervisorPort).items()
         if callable(member) and not name.startswith("_")]


def test_the_port_names_the_calls():
    assert {"approve", "veto", "abort", "resume", "start_trial", "state"} <= set(CALLS)


@pytest.mark.parametrize("implementation", [Supervisor, EngineClient])
@pytest.mark.parametrize("name", CALLS)
def test_each_implementation_has_each_call_with_its_parameters(implementation, name):
    method = inspect.getattr_static(implementation, name)  # defined, not __getattr__'d
    assert callable(method), (implementation, name)
    want = list(inspect.signature(getattr(SupervisorPort, name)).parameters)
    have = list(inspect.signature(method).parameters)
    assert have == want, (implementation.__name__, name, have, want)


def test_every_session_kind_is_a_session():
    from app.ros.session import RosSession
    from app.supervision.session import SimSession, VideoSession

    wanted = {n for n in dir(Session) if not n.startswith("_")} - {"kind", "loop"}
    for kind in (SimSession, VideoSession, RosSession):
        assert wanted <= set(dir(kind)), (kind.__name__, wanted - set(dir(kind)))
        assert isinstance(kind.kind, str)
