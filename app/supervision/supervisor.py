"""The live session: the one autonomy loop (core.autonomy) with the surgeon in its hook.

A single thread ticks the session (a simulated trial, or a user's video with no arm); in
real time it paces the loop's clock to the wall clock, headless it runs as fast as it can.
The HTTP side calls `approve`, `veto`, `abort` and `start_trial` from other threads; one
lock orders them between ticks, so a decision lands between two 10 ms control ticks and an
abort holds the arm before the next one.
Every decision is written to the store before it takes effect.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import sqlite3
import threading
import time
import traceback
import uuid
from collections.abc import Callable
from dataclasses import dataclass

from app.supervision.frames import FrameHub, encode_packet
from app.supervision.recorder import Recorder, StoreUnavailable
from app.supervision.session import (
    TRIAL_SCENES,
    SourceSpec,
    TrialRequest,
    TrialRequestError,
    make_session,
)
from app.supervision.store import Store
from app.supervision.workflow import (
    Conflict,
    Event,
    NotFound,
    Phase,
    ProposalRecord,
    ProposalStatus,
    Workflow,
    WorkflowError,
)
from core.autonomy import Decision, LoopEvent, LoopEventKind, Proposal

__all__ = ["TRIAL_SCENES", "Supervisor", "TrialRequest", "TrialRequestError"]

log = logging.getLogger("clearfield.supervisor")

STATE_PERIOD_S = 0.1  # the live state's refresh period (loop seconds)
MAX_BEHIND_S = 0.25  # real time: a loop this far behind the wall clock lets the debt go
# The loop's own events that go into the records (after the loop has acted on them).
EXPIRY_S = 30.0  # an undecided proposal expires after this long (session seconds)
COOLDOWN_S = 2.0  # after a veto, the next proposal waits this long
READ_WAIT_S = 0.5  # a read waits this long at most for the records queued before it
STORE_TIMEOUT_S = 5.0  # how long a decision that must be recorded first waits for the store
_K = LoopEventKind
RECORDED_LOOP_EVENTS = (_K.FAULT, _K.DECLINED, _K.SKIPPED, _K.VALVE, _K.REFERENCE, _K.STOP,
                        _K.PAUSED, _K.RESUME, _K.REGISTRATION, _K.REGISTRATION_HOLD,
                        _K.SCOPE_MOVED)

PHASE_TEXT = {
    Phase.DETECTING: "Watching for flowing blood",
    Phase.PROPOSED: "A suction trajectory waits for your decision",
    Phase.EXECUTING: "The arm follows the approved trajectory",
    Phase.HOLDING: "Holding: no more proposals in this trial",
    Phase.DONE: "Finished",
}


@dataclass
class _Live:
    """The running trial and what belongs to it alone."""

    id: str
    request: TrialRequest
    session: object  # app.supervision.session.SimSession | VideoSession
    workflow: Workflow
    status: str = "running"
    error: str | None = None
    execution_started: bool = False  # the trial took up the approved proposal
    wall_start: float = 0.0
    sim_start: float = 0.0
    last_frame: object = None
    arm: dict | None = None  # the arm's last state once the trial has ended
    view_s: float = -1.0  # the simulated time of the last 3D view update
    view_failed: bool = False


class Supervisor:
    """Owns the running trial, its workflow and the loop thread.

    Args:
        store: the records.
        hub: where encoded frames go.
        spec: what is supervised: the simulated cavity, or a video or camera (advisory).
        expiry_s, cooldown_s: the workflow's proposal expiry and post-veto cool-down.
        view: optional 3D view with `reset(trial)` and `update(trial)` (the viser scene).
        view_period_s: how often the 3D view is updated.
        allow_auto_approve: whether a trial may approve its own proposals (the simulated
            arm only, and only where the server was started so).
        sessions: makes a trial's session, `(request, spec, veto_cooldown_s) -> session`
            (app.supervision.session.make_session; a test's own world in memory).
    """

    def __init__(self, store: Store, hub: FrameHub, expiry_s: float = EXPIRY_S,
                 cooldown_s: float = COOLDOWN_S, view=None,
                 view_period_s: float = 1 / 15, spec: SourceSpec | None = None,
                 allow_auto_approve: bool = False, sessions=make_session) -> None:
        self.store, self.hub, self.spec = store, hub, spec or SourceSpec()
        self.allow_auto_approve = allow_auto_approve
        self.sessions = sessions
        self.expiry_s, self.cooldown_s = expiry_s, cooldown_s
        self.view, self.view_period_s = view, view_period_s
        self._lock = threading.RLock()
        self._live: _Live | None = None
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None
        self._seq = 0
        self.tick_log: list[tuple[float, float, float]] = []  # per tick, see _loop
        self.keep_tick_log = False
        self.slipped_s = 0.0  # real time: wall-clock seconds the simulation fell behind
        self.listeners: list[Callable[[int], None]] = []  # told each new state version
        self.last_event_seq = 0
        self._state: tuple[int, dict, str] | None = None
        self._state_sim_s = 0.0
        self._dirty = False
        self.recorder = Recorder(on_change=self._records_changed)

    def _records_changed(self) -> None:
        """The recorder's backlog or error changed (its own thread): the next tick shows
        it; with no trial ticking, now, if the lock is free. Never waits for the lock: a
        tick may be flushing the recorder under it."""
        self._dirty = True
        if (self._live is None or self._live.status != "running") and \
                self._lock.acquire(blocking=False):
            try:
                self._refresh_state()
            finally:
                self._lock.release()

    # -- lifecycle ------------------------------------------------------------------------
    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._loop, name="clearfield-trial",
                                            daemon=True)
            self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None
        with self._lock:
            if self._live is not None:
                self._end_trial(self._live, "aborted", "the server stopped")
                self._live = None
        self.recorder.close()

    def health(self) -> str | None:
        """None while the loop thread runs; otherwise why not."""
        if self._thread is None or not self._thread.is_alive():
            return "the trial loop is not running"
        return None

    def start_trial(self, request: TrialRequest) -> str:
        """Start a trial (a session on the supervised source), replacing the running one."""
        if request.auto_approve and not self.spec.simulated:
            raise TrialRequestError("auto_approve is for the simulated arm only")
        if request.auto_approve and not self.allow_auto_approve:
            # The policy is the supervisor's, whoever asks (the HTTP route says so first).
            raise TrialRequestError("auto_approve is off on this server (clearfield serve "
                                    "--allow-auto-approve; simulated arm only)")
        trial_id = uuid.uuid4().hex[:10]
        # Builds the world (about a second). Nothing is approved until the surgeon's hook
        # is in place below.
        session = self.sessions(request, self.spec, self.cooldown_s)
        control = session.loop.control_params  # the step law the proposals' durations follow
        workflow = Workflow(trial_id, self.expiry_s, self.cooldown_s,
                            single_execution=request.mode == "paper",
                            auto_approve=request.auto_approve,
                            probe_mm=1000.0 * control.probe_depth_m if control.probe else 0.0,
                            step_mm=1000.0 * control.step_m, rate_hz=control.rate_hz,
                            to_world_mm=session.to_world_mm)
        live = _Live(trial_id, request, session, workflow)
        session.loop.hook = lambda proposal: self._offer(live, proposal)  # the surgeon's
        session.loop.on_event = lambda event: self._loop_event(live, event)
        config = {**dataclasses.asdict(request), **session.describe()}
        with self._lock:
            if self._live is not None:
                self._end_trial(self._live, "aborted", f"replaced by trial {trial_id}")
            self.recorder.put(functools.partial(self.store.add_trial, trial_id, config))
            self._write(live, [Event("trial_started", 0.0, detail=config)])
            live.wall_start, live.sim_start = time.perf_counter(), session.time_s
            self.slipped_s = 0.0
            self._live = live
            if self.view is not None and session.kind == "sim":
                self.view.reset(session.trial)
            self._refresh_state()
        self._wake.set()
        return trial_id

    # -- the surgeon's decisions (any thread) ---------------------------------------------
    def approve(self, proposal_id: str, actor: str) -> tuple[ProposalRecord, bool]:
        """Approve the open proposal: recorded first, then it acts (the arm moves at the
        loop's next tick). The record is written outside the loop's lock, so a slow store
        delays this approval, never an abort.

        Raises:
            NotFound, Conflict: the proposal is unknown, or cannot be approved (says why).
            StoreUnavailable: the approval could not be recorded: nothing moves.
        """
        with self._lock:
            live = self._require_live(proposal_id)
            now = live.session.time_s
            record = live.workflow.check(proposal_id, now)
            if record.status is ProposalStatus.EXECUTING:
                return record, False  # approving the executing proposal again: no-op
            if live.session.loop.arm is None:
                raise Conflict(f"no arm is connected: ClearField advises on "
                               f"{live.session.describe()['source']}, and nothing can move")
        self._write(live, [Event("approve", now, proposal_id, actor)], status="executing",
                    now=True)
        with self._lock:
            try:
                if self._live is not live:
                    raise Conflict(f"proposal {proposal_id} belongs to a trial that has ended")
                record = live.workflow.check(proposal_id, live.session.time_s)
                changed, _ = live.workflow.approve(proposal_id, live.session.time_s, actor)
            except WorkflowError as error:  # it closed while the record was being written
                self._write(live, [Event("approval_void", live.session.time_s, proposal_id,
                                         actor, {"reason": str(error)})])
                raise
            self._refresh_state()
            return record, changed

    def veto(self, proposal_id: str, actor: str, reason: str | None) -> ProposalRecord:
        """Veto the open proposal. A veto moves nothing: it acts, then it is recorded."""
        with self._lock:
            live = self._require_live(proposal_id)
            now = live.session.time_s
            record = live.workflow.check(proposal_id, now)
            if record.status is ProposalStatus.EXECUTING:
                raise Conflict(f"proposal {proposal_id} is executing: abort to stop the arm")
            live.workflow.veto(proposal_id, now, actor, reason)
            self._write(live, [Event("veto", now, proposal_id, actor,
                                     {"reason": reason or "vetoed"})], status="vetoed")
            self._refresh_state()
            return live.workflow.proposals[proposal_id]

    def resume(self, actor: str) -> dict:
        """Leave the loop's hold whose cause has cleared: recorded first (as an approval is),
        then the loop detects again; a new proposal still needs its approval.

        Raises:
            Conflict: no trial, nothing held, or the cause persists (says which).
            StoreUnavailable: the resume could not be recorded: nothing changes.
        """
        with self._lock:
            live = self._live
            if live is None:
                raise Conflict("no trial is running")
            refusal = live.session.loop.resume_refusal()
            if refusal is not None:
                raise Conflict(f"cannot resume: {refusal}")
            fault = live.session.loop.fault
            now = live.session.time_s
        self._write(live, [Event("resume_asked", now, None, actor, {"fault": fault})],
                    now=True)
        with self._lock:
            if self._live is not live:
                raise Conflict("the trial ended while the resume was being recorded")
            refusal = live.session.loop.resume(actor)
            if refusal is not None:
                raise Conflict(f"cannot resume: {refusal}")
            self._write(live, live.workflow.resume(live.session.time_s, actor))
            self._refresh_state()
            return {"resumed": True, "fault": fault}

    def abort(self, actor: str) -> dict:
        """Hold the arm now if it moves: executing an approved trajectory, or going to rest
        at its end point after one; otherwise nothing happens (and says so).

        The arm holds first; the record follows through the recorder, so neither a locked
        store nor a slow one delays the hold.
        """
        asked = time.perf_counter()
        with self._lock:
            live = self._live
            if live is None or not (live.workflow.phase is Phase.EXECUTING
                                    or live.session.loop.resting):
                return {"aborted": False, "detail": "nothing is executing"}
            waited_ms = 1000.0 * (time.perf_counter() - asked)
            live.session.loop.abort(f"aborted by {actor}")  # the arm holds: first
            held_ms = 1000.0 * (time.perf_counter() - asked)
            now = live.session.time_s
            record = live.workflow.current  # None while resting: no proposal runs then
            live.workflow.abort(now, actor)
            self._write(live, [Event("abort", now, record.id if record else None, actor,
                                     {"lock_wait_ms": waited_ms, "hold_latency_ms": held_ms})],
                        status="aborted")
            self._refresh_state()
            return {"aborted": True, "proposal_id": record.id if record else None,
                    "time_s": now, "hold_latency_ms": held_ms, "asked_s": asked,
                    "arm": live.session.arm()}

    # -- reading --------------------------------------------------------------------------
    def _caught_up(self) -> None:
        """Reads of the store see the records queued before them (if the store takes them
        within READ_WAIT_S; otherwise the read shows what is written, and `records` in the
        state says what is waiting)."""
        try:
            self.recorder.flush(READ_WAIT_S)
        except StoreUnavailable:
            pass

    def proposal(self, proposal_id: str) -> dict | None:
        with self._lock:
            live = self._live
            if live is not None and proposal_id in live.workflow.proposals:
                return _proposal_view(live.workflow.proposals[proposal_id], live.session.time_s)
        self._caught_up()
        return self.store.proposal(proposal_id)

    def current_proposal(self) -> dict | None:
        with self._lock:
            live = self._live
            if live is None:
                return None
            record = live.workflow.current
            if record is None or record.status is not ProposalStatus.OPEN:
                return None
            return _proposal_view(record, live.session.time_s)

    def trial_status(self, trial_id: str) -> dict | None:
        with self._lock:
            live = self._live
            if live is not None and live.id == trial_id:
                return self._trial_view(live)
        self._caught_up()
        row = self.store.trial(trial_id)
        return None if row is None else _stored_trial_view(row)

    def tick_log_start(self) -> None:
        """Record every tick from now on: (start, duration, lateness) in seconds."""
        self.tick_log.clear()
        self.keep_tick_log = True

    def tick_log_stop(self) -> tuple[list, float]:
        """Stop recording; the ticks and how far real time slipped (s)."""
        self.keep_tick_log = False
        return list(self.tick_log), self.slipped_s

    def events(self, after: int = 0, limit: int = 500) -> list[dict]:
        """The audit log, newest last."""
        self._caught_up()
        return self.store.events(after=after, limit=limit)

    def trials(self) -> list[dict]:
        self._caught_up()
        rows = [_stored_trial_view(r) for r in self.store.trials()]
        with self._lock:
            live = self._live
            if live is not None:
                rows = [self._trial_view(live) if r["id"] == live.id else r for r in rows]
        return rows

    def state(self) -> dict:
        """The phase, proposal, arm and live figures: a snapshot at most 0.1 s (simulated)
        old, and fresh after every decision. Computed once for every reader."""
        cached = self._state
        if cached is None:
            with self._lock:
                self._refresh_state()
                cached = self._state
        return cached[1]

    def state_json(self) -> tuple[int, str]:
        """(version, the state as JSON): encoded once for every live client."""
        self.state()
        version, _, text = self._state
        return version, text

    def _refresh_state(self) -> None:
        """Take the snapshot (under the lock) and tell the live clients."""
        state = self._snapshot()
        version = self._state[0] + 1 if self._state else 1
        self._state = (version, state, json.dumps({"type": "state", "state": state}))
        self._state_sim_s = self._live.session.time_s if self._live else 0.0
        for listener in list(self.listeners):
            listener(version)

    def _snapshot(self) -> dict:
        live = self._live
        if live is None:
            return {"phase": None, "phase_text": "No trial", "trial": None,
                    "session": None, "last_event": self.last_event_seq, "proposal": None,
                    "arm": None, "fault": None, "registration": None, "resume": None,
                    "records": self.recorder.status(),
                    "figures": None}
        session, wf = live.session, live.workflow
        now = session.time_s
        current = wf.current.summary(now) if wf.current is not None else None
        text = PHASE_TEXT[wf.phase]
        reason = live.error or session.end_reason()
        if wf.phase is Phase.DONE and reason:
            text = f"Finished: {reason}"
        elif session.loop.fault:
            text = f"Holding the arm: {session.loop.fault}"
        return {
            "phase": str(wf.phase), "phase_text": text,
            "last_event": self.last_event_seq,
            "trial": self._trial_view(live, with_metrics=False),
            "session": session.describe(),
            "proposal": current,
            "arm": live.arm if live.status != "running" else session.arm(),
            "fault": session.loop.fault,
            "registration": _registration_view(session.loop, now),
            "resume": _resume_view(session.loop),
            "records": self.recorder.status(),
            "figures": {**session.figures(),
                        "slipped_s": self.slipped_s},  # real time: how far the loop fell behind
        }

    # -- the loop -------------------------------------------------------------------------
    def _loop(self) -> None:
        while not self._stop.is_set():
            live = self._live
            if live is None or live.status != "running":
                self._wake.wait(0.1)
                self._wake.clear()
                continue
            lag = 0.0
            if live.request.realtime:
                lag = (live.session.time_s - live.sim_start) - (time.perf_counter()
                                                              - live.wall_start)
                if lag > 0:
                    self._stop.wait(lag)
                    continue
                if -lag > MAX_BEHIND_S:
                    # Too slow for real time here: the simulation falls behind instead of
                    # racing to catch up, so the feed stays live; the slip is counted.
                    live.wall_start += -lag
                    self.slipped_s += -lag
                    lag = 0.0
            tic = time.perf_counter()
            with self._lock:
                if self._live is not live or live.status != "running":
                    continue
                try:
                    self._tick(live)
                except Exception as error:  # noqa: BLE001 - a failed trial, not a server down
                    self._fail(live, error)
                    continue
                frame = self._capture_packet(live)
                if self._dirty or live.session.time_s - self._state_sim_s >= STATE_PERIOD_S:
                    self._dirty = False
                    self._refresh_state()
            if frame is not None:
                self._publish(*frame)
            if self.keep_tick_log:  # (start, duration, how late against the clock), s
                self.tick_log.append((tic, time.perf_counter() - tic, -lag))
            if not live.request.realtime:
                time.sleep(0)  # let the HTTP threads in between ticks

    def _tick(self, live: _Live) -> None:
        session, wf = live.session, live.workflow
        session.tick()
        now, phase = session.time_s, session.loop.phase
        if wf.phase is Phase.EXECUTING:
            if phase is Phase.EXECUTING:
                live.execution_started = True
            elif phase is not Phase.PROPOSED:  # it finished, or never started
                self._write(live, wf.execution_ended(now, live.execution_started,
                                                     phase is Phase.DETECTING,
                                                     session.loop.fault
                                                     or session.loop.interrupted))
                live.execution_started = False
        if (self.view is not None and session.kind == "sim"
                and now - live.view_s >= self.view_period_s):
            live.view_s = now
            try:
                self.view.update(session.trial)
            except Exception:  # noqa: BLE001 - the 3D view is a picture: it never stops a trial
                if not live.view_failed:
                    log.error("the 3D view failed:\n%s", traceback.format_exc())
                live.view_failed = True
        if session.done:
            aborted = session.loop.metrics.aborted
            self._end_trial(live, "aborted" if aborted else "done", None)

    def _fail(self, live: _Live, error: Exception) -> None:
        """An exception left the tick: hold the arm first, then end the trial with why."""
        try:
            live.session.loop.stop(f"the loop failed: {type(error).__name__}: {error}")
        except Exception:  # noqa: BLE001 - holding is all that is left to try
            log.error("holding after a failure failed too:\n%s", traceback.format_exc())
        log.error("trial %s failed:\n%s", live.id, traceback.format_exc())
        try:
            self._end_trial(live, "failed", f"{type(error).__name__}: {error}")
        except Exception:  # noqa: BLE001 - the loop stays able to run the next trial
            live.status, live.error = "failed", f"{type(error).__name__}: {error}"
            log.error("ending trial %s failed:\n%s", live.id, traceback.format_exc())

    def _offer(self, live: _Live, proposal: Proposal) -> Decision:
        """The loop's execution hook (called inside its tick, so under the lock)."""
        decision, events = live.workflow.offer(proposal, live.session.time_s)
        approves = [e for e in events if e.kind == "approve"]
        try:  # the auto-approval is recorded before the arm moves
            if approves and self.recorder.error is not None:
                raise StoreUnavailable(f"the records cannot be written: {self.recorder.error}")
            self._write(live, events, now=bool(approves))
        except StoreUnavailable as error:
            log.error("an automatic approval could not be recorded (%s): nothing moves", error)
            events = [e for e in events if e.kind != "approve"]
            events += live.workflow.void_approval(approves[0].proposal_id, live.session.time_s,
                                                  f"the approval could not be recorded: {error}")
            self._write(live, events)
            return Decision.VETO
        return decision

    def _loop_event(self, live: _Live, event: LoopEvent) -> None:
        """A loop event, recorded after the loop has acted on it (holds act first)."""
        if event.kind in RECORDED_LOOP_EVENTS:
            self._write(live, [Event(f"loop_{event.kind}", event.time_s,
                                     detail=dict(event.detail))])

    def _capture_packet(self, live: _Live):
        shown = live.session.image()
        if shown is None or shown[0] is live.last_frame:
            return None
        image, time_s = shown
        live.last_frame = image
        result = live.session.loop.last_result
        layers = None
        if result is not None:
            layers = {"probability": result.probability.copy(), "region": result.region.copy(),
                      "age": result.age.copy(), "start": result.start, "end": result.end,
                      "trajectory": result.trajectory.copy()}
        extra = {"trial_id": live.id, "phase": str(live.workflow.phase)}
        record = live.workflow.current
        if record is not None:
            extra["proposal"] = {"id": record.id, "status": str(record.status),
                                 "path_px": record.path_px_list}
        return image, layers, time_s, extra

    def _publish(self, image, layers, time_s, extra) -> None:
        self._seq += 1
        self.hub.publish(encode_packet(self._seq, image, layers, time_s, extra))

    def _end_trial(self, live: _Live, status: str, error: str | None) -> None:
        if live.status != "running":
            return
        live.status, live.error = status, error
        session = live.session
        if not session.done:
            session.loop.stop(error or status)  # the arm holds, the valve closes
        reason = error or session.end_reason() or status
        self._write(live, live.workflow.finish(session.time_s, reason))
        self.recorder.put(functools.partial(self.store.end_trial, live.id, status,
                                            self._metrics(live), error))
        live.arm = session.arm()  # the last reading: the world closes now
        session.close()
        if self._live is live:
            self._refresh_state()

    # -- records --------------------------------------------------------------------------
    def _write(self, live: _Live, events: list[Event], status: str | None = None,
               now: bool = False) -> None:
        """Record events: queued behind the recorder (default), or, with `now`, written
        before this returns, after everything queued before them (StoreUnavailable if the
        store refuses)."""
        writes = []
        for event in events:
            if event.kind == "proposal":
                record = live.workflow.proposals[event.proposal_id]
                summary = record.summary(event.time_s)
                writes.append(functools.partial(
                    self.store.put_proposal, live.id, summary, record.path_px_list,
                    record.path_world_mm_list))
            writes.append(functools.partial(self._add_event, live.id, event))
            if event.proposal_id is not None and event.kind != "proposal":
                record = live.workflow.proposals.get(event.proposal_id)
                new_status = status or (str(record.status) if record else None)
                if new_status:
                    writes.append(functools.partial(
                        self.store.set_proposal_status, event.proposal_id, new_status,
                        event.detail.get("reason")))
        self._dirty = True
        if not now:
            for write in writes:
                self.recorder.put(write)
            return
        self.recorder.flush(STORE_TIMEOUT_S)
        try:
            for write in writes:
                write()
        except sqlite3.Error as error:
            raise StoreUnavailable(f"the records cannot be written: {error}") from error

    def _add_event(self, trial_id: str, event: Event) -> None:
        self.last_event_seq = self.store.add_event(trial_id, event.kind, event.time_s,
                                                   event.proposal_id, event.actor,
                                                   event.detail)
        self._dirty = True

    def _require_live(self, proposal_id: str) -> _Live:
        live = self._live
        if live is None or proposal_id not in live.workflow.proposals:
            if self.store.proposal(proposal_id) is not None:
                raise Conflict(f"proposal {proposal_id} belongs to a trial that has ended")
            raise NotFound(f"no proposal {proposal_id!r}")
        return live

    def _metrics(self, live: _Live) -> dict:
        return {**live.session.metrics(), "aborts": live.workflow.aborts}

    def _trial_view(self, live: _Live, with_metrics: bool = True) -> dict:
        view = {"id": live.id, "status": live.status, "error": live.error,
                "time_s": live.session.time_s, **dataclasses.asdict(live.request),
                **live.session.describe()}
        if with_metrics:
            view["metrics"] = self._metrics(live)
        return view


def _proposal_view(record: ProposalRecord, now_s: float) -> dict:
    return {**record.summary(now_s), "path_px": record.path_px_list,
            "path_world_mm": record.path_world_mm_list,
            "decided_s": record.decided_s, "decided_by": record.decided_by}


def _stored_trial_view(row: dict) -> dict:
    return {"id": row["id"], "status": row["status"], "error": row["error"],
            "created_at": row["created_at"], "ended_at": row["ended_at"], **row["config"],
            "metrics": row["metrics"]}



def _registration_view(loop, now_s: float) -> dict | None:
    """The camera-to-arm registration as the dashboard shows it, or None without an arm."""
    if loop.T_base_camera is None or loop.advisory:
        return None
    if loop.registration is None:
        return {"mode": "fixed", "source": "prior", "pairs": 0}
    return {"mode": "online", **loop.registration.summary(now_s)}


def _resume_view(loop) -> dict | None:
    """Whether the loop's hold can be resumed now, and why not; None when not holding."""
    if loop.fault is None:
        return None
    refusal = loop.resume_refusal()
    return {"possible": refusal is None, "why": refusal}
