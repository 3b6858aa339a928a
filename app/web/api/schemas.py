"""Request and response bodies: the API's contract, as the OpenAPI spec publishes it.

Arrays become lists only here, at the boundary. Response bodies name every field a client
may rely on; a session kind may add figures of its own (a video session counts frames, the
simulator litres), so the figure and metric tables are open, and so are the models.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field

from app.supervision.session import TRIAL_SCENES, TrialRequest
from app.supervision.workflow import ProposalStatus
from core.autonomy import Mode, Phase
from sim.scenes import get_scene

__all__ = ["AbortResult", "ArmView", "Decided", "ErrorBody", "EventView", "FieldError",
           "Health", "ProposalSummary", "ProposalView", "RecordsView", "SessionOpened",
           "SessionView", "StateView", "TrialCreate", "TrialCreated", "TrialView", "VetoBody",
           "ConfigView"]

Scalar = float | int | bool | str | None
SCENES = tuple(TRIAL_SCENES)
INJECTIONS = tuple(dict.fromkeys(i for scene in SCENES for i in get_scene(scene).injections))


def _whole(value):
    """A number with nothing after the point is an integer (as JSON Schema has it): 5.0 is
    5; "5" and true are still refused (the model is strict)."""
    return int(value) if isinstance(value, float) and value.is_integer() else value


Whole = Annotated[int, BeforeValidator(_whole)]
TrialStatus = Literal["running", "done", "aborted", "failed"]


class _Out(BaseModel):
    """A response body: its documented fields, and whatever a session kind adds."""

    model_config = ConfigDict(extra="allow")


# -- errors ---------------------------------------------------------------------------------
class FieldError(BaseModel):
    loc: list[str | int] = Field(description="where: 'body', 'query' or 'path', then the "
                                 "field")
    msg: str
    type: str


class ErrorBody(BaseModel):
    """Every error answer has this shape: `detail` says what went wrong, in a sentence;
    a 422 also lists the fields (never echoing the input back)."""

    detail: str
    errors: list[FieldError] | None = Field(None, description="422 only: each invalid "
                                            "field")


# -- requests -------------------------------------------------------------------------------
class TrialCreate(BaseModel):
    """A trial to start: the wire form of app.supervision.session.TrialRequest (its defaults).
    Strict: no "yes" for true, no "5" for 5."""

    model_config = ConfigDict(extra="forbid", strict=True)

    scene: Literal[SCENES] = Field(TrialRequest.scene, description="the simulated scene")
    injection: Literal[INJECTIONS] = Field(TrialRequest.injection, description="where the "
                                           "blood comes from; GET /api/config lists each "
                                           "scene's own")
    seed: Whole = Field(TrialRequest.seed, ge=0, le=2**31 - 1)
    mode: Mode = Field(TrialRequest.mode,
                       description="paper: one trajectory; closed-loop: keep going")
    auto_approve: bool = Field(TrialRequest.auto_approve, description="approve every proposal "
                               "at once: the simulated arm only, and only on a server started "
                               "with --allow-auto-approve")
    realtime: bool = Field(TrialRequest.realtime, description="pace the loop to the wall clock")


class VetoBody(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)

    reason: str | None = Field(None, max_length=500)


# -- responses ------------------------------------------------------------------------------
class Health(BaseModel):
    status: Literal["ok"] = "ok"


class SessionOpened(BaseModel):
    ok: bool = True
    name: str = Field(description="whose credential this is: decisions are recorded under it")
    role: str = Field("surgeon", description="surgeon: approves, vetoes and aborts; observer: "
                      "watches only")


class TrialCreated(BaseModel):
    id: str


class Decided(BaseModel):
    id: str
    status: ProposalStatus
    changed: bool = Field(description="False when it was already so (a repeated approve)")


class ArmView(_Out):
    state: str = Field(description="the CRTK operating state: ENABLED, DISABLED, FAULT, ...")
    is_homed: bool
    is_busy: bool
    holding: bool = Field(description="true unless an approved execution is moving it")
    tip_world_mm: list[float]
    joints: list[float]


class RegistrationView(_Out):
    mode: Literal["fixed", "online"] = Field(description="online: estimated from the tool seen "
                                              "in the image, the calibration its prior")
    source: Literal["prior", "estimated"] = Field(description="where the transform in use "
                                                  "comes from")
    confirmed: bool = Field(False, description="a well-conditioned estimate has agreed with "
                            "the transform in use (within 1 mm where the tool works) or "
                            "replaced it")
    pairs: int = Field(description="sightings of the tool paired with measured_cp, kept")
    rms_mm: float | None = None
    sigma_mm: float | None = Field(None, description="the estimate's 1-sigma where the tool "
                                   "worked")
    correction_mm: float | None = None
    correction_deg: float | None = None
    age_s: float | None = Field(None, description="since the newest solve, session clock")


class ResumeView(_Out):
    possible: bool = Field(description="the hold's cause has cleared: a surgeon may resume")
    why: str | None = Field(description="why not, while it persists")


class Resumed(BaseModel):
    resumed: bool
    fault: str | None = Field(description="the hold that was left")


class AbortResult(BaseModel):
    aborted: bool = Field(description="false: nothing was executing (a harmless no-op)")
    detail: str | None = None
    proposal_id: str | None = None
    time_s: float | None = Field(None, description="the trial's clock when the arm held")
    hold_latency_ms: float | None = Field(None, description="from the request's arrival at "
                                          "the server to the arm holding")
    arm: ArmView | None = None


class SessionView(_Out):
    kind: str = Field(description="sim, video or camera")
    source: str
    arm: str
    advisory: bool = Field(description="true: no arm is connected, nothing can move")


class TrialView(SessionView):
    id: str
    status: TrialStatus
    error: str | None = Field(description="why it ended, when it did not simply finish")
    scene: str
    injection: str
    seed: int
    mode: Mode
    auto_approve: bool
    realtime: bool
    width: int
    height: int
    time_s: float | None = Field(None, description="the running trial's clock")
    created_at: float | None = Field(None, description="Unix seconds (ended trials)")
    ended_at: float | None = None
    metrics: dict[str, Scalar] | None = Field(None, description="the trial's figures so far "
                                              "(liquid, timings, penetration; per kind)")


class ProposalSummary(_Out):
    id: str = Field(description="<trial id>.<n>")
    status: ProposalStatus
    reason: str | None
    created_s: float
    expires_s: float
    age_s: float | None = None
    waypoints: int | None = None
    length_mm: float | None = None
    expected_duration_s: float | None = None


class ProposalView(ProposalSummary):
    path_px: list[list[int]] = Field(description="[[row, col], ...] in the endoscope image")
    path_world_mm: list[list[float]] = Field(description="[[x, y, z], ...], the 3D goals")
    decided_s: float | None = None
    decided_by: str | None = Field(None, description="the name of whoever decided")


class RecordsView(BaseModel):
    backlog: int = Field(description="records waiting for the store")
    error: str | None = Field(description="why the store refuses writes, while it does")
    written: int


class StateView(_Out):
    phase: Phase | None = Field(description="null before the first trial")
    phase_text: str
    last_event: int = Field(description="the newest audit event's sequence number")
    trial: TrialView | None
    session: SessionView | None
    proposal: ProposalSummary | None = Field(description="the open or executing proposal")
    arm: ArmView | None
    fault: str | None = Field(description="why the loop holds the arm by itself")
    registration: RegistrationView | None = Field(None, description="the camera-to-arm "
                                                  "registration; null without an arm")
    resume: ResumeView | None = Field(None, description="while the loop holds on a fault: "
                                      "whether a surgeon may resume it now")
    records: RecordsView
    figures: dict[str, Scalar] | None


class EventView(BaseModel):
    seq: int
    at: float = Field(description="Unix seconds")
    trial_id: str | None
    time_s: float | None = Field(description="the trial's clock")
    kind: str = Field(description="trial_started, proposal, approve, veto, abort, expired, "
                      "executed, interrupted, fault, done, user_added, ...")
    proposal_id: str | None
    actor: str | None = Field(description="the credential's name, for decisions")
    detail: dict


class ConfigView(BaseModel):
    viser_url: str | None = Field(description="the 3D view (behind the token), if any")
    scenes: dict[str, list[str]] = Field(description="scene: its injection points")
    modes: list[Mode]
    source: str
    arm: str
    simulated: bool
