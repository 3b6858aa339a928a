"""A hypothesis state machine over the workflow and the autonomy loop together, with the
world in memory (tests/mocks) and a store that may fail: random sequences of approve,
veto, abort, waiting past expiry, new trials and store failures.

Invariants, checked after every step:
- the arm is sent a setpoint only for an execution whose approval was recorded first, and
  never after an abort until the next recorded approval;
- an abort that reaches the loop ends motion before the next control tick;
- every decision that acted is in the records.
"""

from __future__ import annotations

from hypothesis import settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, invariant, precondition, rule

from app.web.workflow import ProposalStatus, Workflow, WorkflowError
from core.autonomy import AutonomyLoop, Decision, LoopConfig, Phase
from tests.mocks.arm import FakeArm
from tests.mocks.world import FakeValve, FlatDepth, ManualClock, ScriptedCamera, calibration
from tests.mocks.world import growing_stream as _stream

FRAMES, _ = _stream(frames=240, front_px_per_frame=4)


class WorkflowAndLoop(RuleBasedStateMachine):
    def __init__(self) -> None:
        super().__init__()
        self.store_ok = True
        self.records: list[tuple[str, str | None]] = []
        self.trials = 0
        self._new_trial()

    # -- the harness: what app.web.supervisor does, without threads or SQLite -----------
    def _new_trial(self) -> None:
        self.trials += 1
        self.clock = ManualClock()
        self.arm = FakeArm(clock=self.clock.now_s)
        self.workflow = Workflow(f"t{self.trials}", expiry_s=1.5, cooldown_s=0.2)
        self.loop = AutonomyLoop(ScriptedCamera(self.clock, FRAMES), calibration(),
                                 self.clock, arm=self.arm, depth=FlatDepth(),
                                 valve=FakeValve(), config=LoopConfig(mode="closed-loop"),
                                 hook=self._offer)
        self.armed_for: str | None = None  # the recorded approval the arm may move for
        self.started = False
        self.servos_seen = 0

    def _record(self, kind: str, proposal_id: str | None) -> bool:
        if not self.store_ok:
            return False
        self.records.append((kind, proposal_id))
        return True

    def _offer(self, proposal) -> Decision:
        decision, _events = self.workflow.offer(proposal, self.clock.now_s())
        current = self.workflow.current
        if decision is Decision.APPROVE:
            assert current is not None and ("approve", current.id) in self.records, \
                "the loop was told to execute an approval that is not recorded"
            self.armed_for = current.id
        return decision

    def _sync(self) -> None:
        """The supervisor's per-tick bookkeeping between the loop and the workflow."""
        wf, phase = self.workflow, self.loop.phase
        if wf.phase is Phase.EXECUTING:
            if phase is Phase.EXECUTING:
                self.started = True
            elif phase is not Phase.PROPOSED:
                wf.execution_ended(self.clock.now_s(), self.started, phase is Phase.DETECTING,
                                   self.loop.fault)
                self.started = False

    # -- rules ----------------------------------------------------------------------------
    @rule(ticks=st.integers(1, 40))
    def time_passes(self, ticks: int) -> None:
        for _ in range(ticks):
            before = len(self.arm.servos)
            self.clock.t_s += 0.01
            self.loop.step()
            self._sync()
            if len(self.arm.servos) > before:
                assert self.armed_for is not None, "the arm moved without a recorded approval"
                assert ("approve", self.armed_for) in self.records

    @precondition(lambda self: self.workflow.current is not None
                  and self.workflow.current.status is ProposalStatus.OPEN)
    @rule()
    def approve(self) -> None:
        record = self.workflow.current
        now = self.clock.now_s()
        try:
            self.workflow.check(record.id, now)
        except WorkflowError:
            return
        if not self._record("approve", record.id):
            return  # 503: not recorded, so it does not act
        self.workflow.approve(record.id, now, "surgeon")

    @precondition(lambda self: self.workflow.current is not None
                  and self.workflow.current.status is ProposalStatus.OPEN)
    @rule()
    def veto(self) -> None:
        record = self.workflow.current
        try:
            self.workflow.veto(record.id, self.clock.now_s(), "surgeon")
        except WorkflowError:
            return
        self._record("veto", record.id)

    @rule()
    def abort(self) -> None:
        executing = self.workflow.phase is Phase.EXECUTING
        self.loop.abort("aborted by the surgeon")  # the arm first
        self.armed_for = None
        held_at = len(self.arm.calls)
        assert self.arm.calls and self.arm.calls[-1][0] == "hold" or not executing
        changed, _ = self.workflow.abort(self.clock.now_s(), "surgeon")
        self._record("abort", None)  # after; it may wait for the store, the hold did not
        # The next control tick sends nothing: motion ended with the abort.
        self.clock.t_s += 0.01
        self.loop.step()
        self._sync()
        assert not any(name == "servo_cp" for name, _ in self.arm.calls[held_at:])

    @rule()
    def wait_past_expiry(self) -> None:
        self.time_passes(160)

    @rule(ok=st.booleans())
    def store_changes(self, ok: bool) -> None:
        self.store_ok = ok

    @rule()
    def new_trial(self) -> None:
        self.loop.stop("replaced")
        assert self.arm.calls == [] or self.arm.calls[-1][0] == "hold"
        self._new_trial()

    # -- invariants -----------------------------------------------------------------------
    @invariant()
    def motion_only_for_a_recorded_approval(self) -> None:
        if self.loop.phase is Phase.EXECUTING:
            assert self.armed_for is not None
            assert ("approve", self.armed_for) in self.records

    @invariant()
    def decisions_that_acted_are_recorded(self) -> None:
        for record in self.workflow.proposals.values():
            if record.status in (ProposalStatus.EXECUTING, ProposalStatus.EXECUTED):
                assert ("approve", record.id) in self.records


WorkflowAndLoop.TestCase.settings = settings(max_examples=25, stateful_step_count=25,
                                             deadline=None)
test_workflow_and_loop = WorkflowAndLoop.TestCase


def test_the_harness_reaches_an_execution_and_an_abort():
    """The machine is not vacuous: the same harness, driven by hand, proposes, executes an
    approved path, and an abort stops it."""
    machine = WorkflowAndLoop()
    for _ in range(20):
        machine.time_passes(40)
        if machine.workflow.current is not None:
            break
    assert machine.workflow.current is not None, "no proposal"
    machine.approve()
    machine.time_passes(20)
    assert machine.loop.phase is Phase.EXECUTING and machine.arm.servos
    machine.abort()
    assert machine.loop.metrics.aborted
    machine.store_changes(False)
    for _ in range(20):
        machine.time_passes(40)
        if machine.workflow.current is not None and \
                machine.workflow.current.status is ProposalStatus.OPEN:
            break
    sent = len(machine.arm.servos)
    machine.approve()  # the store refuses: not recorded, so nothing moves
    machine.time_passes(40)
    assert len(machine.arm.servos) == sent
