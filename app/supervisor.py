"""The live session: the one trial loop (sim.trial) with the surgeon in its execution hook.

A single thread ticks the trial; in real time it paces the simulated clock to the wall
clock, headless it runs as fast as it can. The HTTP side calls `approve`, `veto`, `abort`
and `start_trial` from other threads; one lock orders them between ticks, so a decision
lands between two 10 ms control ticks and an abort holds the arm before the next one.
Every decision is written to the store before it takes effect.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import threading
import time
import traceback
import uuid
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from app.frames import FrameHub, encode_packet
from app.settings import Settings
from app.store import Store
from app.workflow import (
    Conflict,
    Event,
    NotFound,
    Phase,
    ProposalRecord,
    ProposalStatus,
    Supervision,
)
from core import PipelineConfig
from sim.scenes import get_scene
from sim.trial import Decision, Proposal, Trial, TrialConfig

__all__ = ["TRIAL_SCENES", "Supervisor", "TrialRequest", "TrialRequestError"]

log = logging.getLogger("clearfield.supervisor")

STATE_PERIOD_S = 0.1  # the live state's refresh period (simulated seconds)
MAX_BEHIND_S = 0.25  # real time: a loop this far behind the wall clock lets the debt go
TRIAL_SCENES = ("cavity",)  # the scenes built for suction trials (the paper's cavity)

PHASE_TEXT = {
    Phase.DETECTING: "Watching for flowing blood",
    Phase.PROPOSED: "A suction trajectory waits for your decision",
    Phase.EXECUTING: "The arm follows the approved trajectory",
    Phase.DONE: "Finished",
}


class TrialRequestError(ValueError):
    """A trial request names something that does not exist; the message lists the options."""


@dataclass(frozen=True)
class TrialRequest:
    scene: str = "cavity"
    injection: str = "top-left"
    seed: int = 0
    mode: str = "closed-loop"
    auto_approve: bool = False
    realtime: bool = True
    width: int = 320
    height: int = 240

    def validate(self) -> None:
        if self.scene not in TRIAL_SCENES:
            raise TrialRequestError(f"unknown scene {self.scene!r}; valid scenes: "
                                    f"{', '.join(TRIAL_SCENES)}")
        injections = get_scene(self.scene).injections
        if self.injection not in injections:
            raise TrialRequestError(f"unknown injection {self.injection!r} for scene "
                                    f"{self.scene!r}; valid injections: {', '.join(injections)}")
        if self.mode not in ("paper", "closed-loop"):
            raise TrialRequestError(f"unknown mode {self.mode!r}; valid modes: paper, closed-loop")

    def trial_config(self) -> TrialConfig:
        # The working resolution stays the pipeline's 160x120 at the app's 320x240 input,
        # as in the suction benchmark (app/suction_bench.py).
        scale = 160.0 / self.width
        return TrialConfig(scene=self.scene, injection=self.injection, seed=self.seed,
                           mode=self.mode, width=self.width, height=self.height,
                           render_always=True,
                           # A surgeon takes time to decide: the trial waits longer for
                           # progress than the benchmark's automatic approvals need.
                           stall_s=60.0, max_duration_s=900.0,
                           pipeline=dataclasses.replace(PipelineConfig(), flow_scale=scale))


@dataclass
class _Live:
    """The running trial and what belongs to it alone."""

    id: str
    request: TrialRequest
    trial: Trial
    workflow: Supervision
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
        expiry_s, cooldown_s: the workflow's proposal expiry and post-veto cool-down.
        view: optional 3D view with `reset(trial)` and `update(trial)` (the viser scene).
        view_period_s: how often the 3D view is updated.
    """

    def __init__(self, store: Store, hub: FrameHub, expiry_s: float = Settings.expiry_s,
                 cooldown_s: float = Settings.cooldown_s, view=None,
                 view_period_s: float = 1 / 15) -> None:
        self.store, self.hub = store, hub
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

    def start_trial(self, request: TrialRequest) -> str:
        """Start a trial, replacing the running one. Returns its id."""
        request.validate()
        trial_id = uuid.uuid4().hex[:10]
        config = dataclasses.replace(request.trial_config(), veto_cooldown_s=self.cooldown_s)
        # Builds the field and the arm (about a second). Nothing is approved until the
        # surgeon's hook is in place below.
        trial = Trial(config, hook=lambda proposal: Decision.WAIT)
        control = trial.control_params  # the step law the proposals' durations follow
        workflow = Supervision(trial_id, self.expiry_s, self.cooldown_s,
                               single_execution=request.mode == "paper",
                               auto_approve=request.auto_approve,
                               probe_mm=1000.0 * control.probe_depth_m if control.probe else 0.0,
                               step_mm=1000.0 * control.step_m, rate_hz=control.rate_hz)
        live = _Live(trial_id, request, trial, workflow)
        trial.hook = lambda proposal: self._offer(live, proposal)  # the surgeon's decision
        with self._lock:
            if self._live is not None:
                self._end_trial(self._live, "aborted", f"replaced by trial {trial_id}")
            self.store.add_trial(trial_id, dataclasses.asdict(request))
            self._write(live, [Event("trial_started", 0.0, detail=dataclasses.asdict(request))])
            live.wall_start, live.sim_start = time.perf_counter(), trial.time_s
            self.slipped_s = 0.0
            self._live = live
            if self.view is not None:
                self.view.reset(trial)
            self._refresh_state()
        self._wake.set()
        return trial_id

    # -- the surgeon's decisions (any thread) ---------------------------------------------
    def approve(self, proposal_id: str, actor: str) -> tuple[ProposalRecord, bool]:
        with self._lock:
            live = self._require_live(proposal_id)
            now = live.trial.time_s
            record = live.workflow.check(proposal_id, now)
            if record.status is ProposalStatus.EXECUTING:
                return record, False  # approving the executing proposal again: no-op
            # Written first: the arm moves only at the trial's next tick, after this.
            self._write(live, [Event("approve", now, proposal_id, actor)], status="executing")
            changed, _ = live.workflow.approve(proposal_id, now, actor)
            self._refresh_state()
            return record, changed

    def veto(self, proposal_id: str, actor: str, reason: str | None) -> ProposalRecord:
        with self._lock:
            live = self._require_live(proposal_id)
            now = live.trial.time_s
            record = live.workflow.check(proposal_id, now)
            if record.status is ProposalStatus.EXECUTING:
                raise Conflict(f"proposal {proposal_id} is executing: abort to stop the arm")
            self._write(live, [Event("veto", now, proposal_id, actor,
                                     {"reason": reason or "vetoed"})], status="vetoed")
            live.workflow.veto(proposal_id, now, actor, reason)
            self._refresh_state()
            return live.workflow.proposals[proposal_id]

    def abort(self, actor: str) -> dict:
        """Hold the arm now if it is executing; otherwise nothing happens (and says so)."""
        asked = time.perf_counter()
        with self._lock:
            live = self._live
            if live is None or live.workflow.phase is not Phase.EXECUTING:
                return {"aborted": False, "detail": "nothing is executing"}
            now = live.trial.time_s
            record = live.workflow.current
            waited_ms = 1000.0 * (time.perf_counter() - asked)
            self._write(live, [Event("abort", now, record.id if record else None, actor,
                                     {"lock_wait_ms": waited_ms})], status="aborted")
            live.workflow.abort(now, actor)
            live.trial.abort()  # the arm holds before the next control tick
            held_ms = 1000.0 * (time.perf_counter() - asked)
            self._refresh_state()
            return {"aborted": True, "proposal_id": record.id if record else None,
                    "time_s": now, "hold_latency_ms": held_ms,
                    "arm": _arm_state(live.trial)}

    # -- reading --------------------------------------------------------------------------
    def proposal(self, proposal_id: str) -> dict | None:
        with self._lock:
            live = self._live
            if live is not None and proposal_id in live.workflow.proposals:
                return _proposal_view(live.workflow.proposals[proposal_id], live.trial.time_s)
        return self.store.proposal(proposal_id)

    def current_proposal(self) -> dict | None:
        with self._lock:
            live = self._live
            if live is None:
                return None
            record = live.workflow.current
            if record is None or record.status is not ProposalStatus.OPEN:
                return None
            return _proposal_view(record, live.trial.time_s)

    def trial_status(self, trial_id: str) -> dict | None:
        with self._lock:
            live = self._live
            if live is not None and live.id == trial_id:
                return self._trial_view(live)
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
        return self.store.events(after=after, limit=limit)

    def trials(self) -> list[dict]:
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
        self._state_sim_s = self._live.trial.time_s if self._live else 0.0
        for listener in list(self.listeners):
            listener(version)

    def _snapshot(self) -> dict:
        live = self._live
        if live is None:
            return {"phase": None, "phase_text": "No trial", "trial": None,
                    "last_event": self.last_event_seq, "proposal": None, "arm": None,
                    "figures": None}
        trial, wf = live.trial, live.workflow
        now = trial.time_s
        current = wf.current.summary(now) if wf.current is not None else None
        result = trial.last_result
        blood_pct = float(result.region.mean() * 100.0) if result is not None else 0.0
        fluid = trial.field.fluid
        m = trial.metrics
        return {
            "phase": str(wf.phase), "phase_text": PHASE_TEXT[wf.phase],
            "last_event": self.last_event_seq,
            "trial": self._trial_view(live, with_metrics=False),
            "proposal": current,
            "arm": live.arm if live.status != "running" else _arm_state(trial),
            "figures": {
                "time_s": now,
                "blood_area_pct": blood_pct,
                "liquid_injected_ml": fluid.injected_ml,
                "liquid_remaining_ml": fluid.present_ml,
                "liquid_suctioned_pct": m.liquid_suctioned_pct,
                "time_to_react_s": m.time_to_react_s,
                "max_penetration_mm": m.max_penetration_mm,
                "executions": m.executions,
                "slipped_s": self.slipped_s,  # real time: how far the simulation fell behind
            },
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
                lag = (live.trial.time_s - live.sim_start) - (time.perf_counter()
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
                except Exception as error:  # a failed trial must not take the server down
                    log.error("trial %s failed:\n%s", live.id, traceback.format_exc())
                    self._end_trial(live, "failed", f"{type(error).__name__}: {error}")
                    continue
                frame = self._capture_packet(live)
                if self._dirty or live.trial.time_s - self._state_sim_s >= STATE_PERIOD_S:
                    self._dirty = False
                    self._refresh_state()
            if frame is not None:
                self._publish(*frame)
            if self.keep_tick_log:  # (start, duration, how late against the clock), s
                self.tick_log.append((tic, time.perf_counter() - tic, -lag))
            if not live.request.realtime:
                time.sleep(0)  # let the HTTP threads in between ticks

    def _tick(self, live: _Live) -> None:
        trial, wf = live.trial, live.workflow
        trial.tick()
        now = trial.time_s
        if wf.phase is Phase.EXECUTING:
            if trial.phase == "executing":
                live.execution_started = True
            elif trial.phase != "proposed":  # it finished, or never started
                self._write(live, wf.execution_ended(now, live.execution_started,
                                                     trial.phase == "detecting"))
                live.execution_started = False
        if self.view is not None and now - live.view_s >= self.view_period_s:
            live.view_s = now
            try:
                self.view.update(trial)
            except Exception:  # the 3D view is a picture: it never stops a trial
                if not live.view_failed:
                    log.error("the 3D view failed:\n%s", traceback.format_exc())
                live.view_failed = True
        if trial.done:
            self._end_trial(live, "aborted" if trial.metrics.aborted else "done", None)

    def _offer(self, live: _Live, proposal: Proposal) -> Decision:
        """The trial's execution hook (called inside its tick, so under the lock)."""
        decision, events = live.workflow.offer(proposal, live.trial.time_s)
        self._write(live, events)  # the auto-approval too, before the arm moves
        return decision

    def _capture_packet(self, live: _Live):
        frame = live.trial.last_frame
        if frame is None or frame is live.last_frame:
            return None
        live.last_frame = frame
        result = live.trial.last_result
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
        return frame.image, layers, frame.time_s, extra

    def _publish(self, image, layers, time_s, extra) -> None:
        self._seq += 1
        self.hub.publish(encode_packet(self._seq, image, layers, time_s, extra))

    def _end_trial(self, live: _Live, status: str, error: str | None) -> None:
        if live.status != "running":
            return
        live.status, live.error = status, error
        self._write(live, live.workflow.finish(live.trial.time_s, error or status))
        self.store.end_trial(live.id, status, self._metrics(live), error)
        live.arm = _arm_state(live.trial)  # the last reading: the client closes now
        live.trial.close()
        if self._live is live:
            self._refresh_state()

    # -- records --------------------------------------------------------------------------
    def _write(self, live: _Live, events: list[Event], status: str | None = None) -> None:
        for event in events:
            if event.kind == "proposal":
                record = live.workflow.proposals[event.proposal_id]
                self.store.put_proposal(live.id, record.summary(event.time_s),
                                        record.path_px_list, record.path_world_mm_list)
            seq = self.store.add_event(live.id, event.kind, event.time_s, event.proposal_id,
                                       event.actor, event.detail)
            self.last_event_seq = seq
            if event.proposal_id is not None and event.kind != "proposal":
                record = live.workflow.proposals.get(event.proposal_id)
                new_status = status or (str(record.status) if record else None)
                if new_status:
                    self.store.set_proposal_status(event.proposal_id, new_status,
                                                   event.detail.get("reason"))
            self._dirty = True

    def _require_live(self, proposal_id: str) -> _Live:
        live = self._live
        if live is None or proposal_id not in live.workflow.proposals:
            if self.store.proposal(proposal_id) is not None:
                raise Conflict(f"proposal {proposal_id} belongs to a trial that has ended")
            raise NotFound(f"no proposal {proposal_id!r}")
        return live

    def _metrics(self, live: _Live) -> dict:
        return {**live.trial.metrics.as_dict(), "aborts": live.workflow.aborts}

    def _trial_view(self, live: _Live, with_metrics: bool = True) -> dict:
        view = {"id": live.id, "status": live.status, "error": live.error,
                "time_s": live.trial.time_s, **dataclasses.asdict(live.request)}
        if with_metrics:
            view["metrics"] = self._metrics(live)
        return view


def _arm_state(trial: Trial) -> dict:
    state = trial.arm.operating_state()
    return {"state": state.state.name, "is_homed": state.is_homed, "is_busy": state.is_busy,
            "holding": trial.phase != "executing",
            "tip_world_mm": np.round(trial.tip_world_mm(), 2).tolist(),
            "joints": np.round(trial.arm.measured_js(), 5).tolist()}


def _proposal_view(record: ProposalRecord, now_s: float) -> dict:
    return {**record.summary(now_s), "path_px": record.path_px_list,
            "path_world_mm": record.path_world_mm_list,
            "decided_s": record.decided_s, "decided_by": record.decided_by}


def _stored_trial_view(row: dict) -> dict:
    return {"id": row["id"], "status": row["status"], "error": row["error"],
            "created_at": row["created_at"], "ended_at": row["ended_at"], **row["config"],
            "metrics": row["metrics"]}

