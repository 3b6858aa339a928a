"""The REST routes: thin; the work is in app.supervision.supervisor and app.supervision.workflow."""

from __future__ import annotations

from contextlib import contextmanager
from typing import Annotated

import anyio
from fastapi import APIRouter, HTTPException, Query, Request, Response, status

from app.supervision.recorder import StoreUnavailable
from app.supervision.session import TrialRequest, TrialRequestError
from app.supervision.workflow import Conflict, NotFound
from app.web.api.deps import (
    COOKIE,
    Decider,
    Reader,
    SettingsDep,
    SupervisorDep,
    WriterGrant,
)
from app.web.api.schemas import (
    AbortResult,
    Decided,
    ErrorBody,
    EventView,
    Health,
    ProposalView,
    Resumed,
    SessionOpened,
    StateView,
    TrialCreate,
    TrialCreated,
    TrialView,
    VetoBody,
)

__all__ = ["answers", "router"]

_MEANING = {
    400: "the request is malformed (a Content-Length that is not a number)",
    401: "no access token: send 'Authorization: Bearer <token>'",
    403: "the access token (or session cookie) is not valid, or the server refuses this",
    404: "no such trial or proposal",
    409: "the proposal is closed, or executing: the decision cannot apply",
    413: "the body is larger than 64 kB",
    422: "the request's fields are invalid; `errors` lists them",
    429: "too many wrong tokens from this address; try again after Retry-After seconds",
    503: "the engine (the loop) is not running, or the records cannot take the decision "
         "(so it did not act); `detail` says which",
}


def answers(*codes: int) -> dict:
    """The error answers a route can give, for the spec: all with ErrorBody's shape."""
    return {code: {"model": ErrorBody, "description": _MEANING[code]} for code in codes}


# Every route behind the token, and every request the outer wall reads (app.web.guard).
READ = (400, 401, 403, 413, 429)
WRITE = (*READ, 422)

router = APIRouter(prefix="/api")


@contextmanager
def _refusals():
    """The workflow's refusals as HTTP: unknown ids 404, a closed proposal 409, a decision
    that could not be recorded (so did not act) 503."""
    try:
        yield
    except StoreUnavailable as error:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE,
                            f"{error}; nothing was approved and nothing moves") from None
    except NotFound as error:
        raise HTTPException(status.HTTP_404_NOT_FOUND, str(error)) from None
    except Conflict as error:
        raise HTTPException(status.HTTP_409_CONFLICT, str(error)) from None


@router.get("/health", response_model=Health, tags=["status"],
            responses=answers(400, 413, 429, 503))
def health(supervisor: SupervisorDep) -> Health:
    problem = supervisor.health()
    if problem is not None:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, problem)
    return Health()


@router.post("/session", response_model=SessionOpened, tags=["status"],
             responses=answers(*READ))
def open_session(request: Request, response: Response, who: WriterGrant) -> SessionOpened:
    """Trade the bearer token for an HttpOnly, SameSite=Strict session cookie, which the
    dashboard's video feed and live channel (read-only) present instead."""
    credentials = request.app.state.credentials
    response.set_cookie(COOKIE, credentials.cookie_for(who), httponly=True, samesite="strict",
                        path="/", max_age=int(credentials.cookie_lifetime_s))
    return SessionOpened(name=who.name, role=who.role)


@router.get("/state", response_model=StateView, dependencies=[Reader], tags=["status"],
            responses=answers(*READ, 503))
def state(supervisor: SupervisorDep) -> dict:
    """The phase, the open proposal, the arm and the live figures."""
    return supervisor.state()


@router.get("/events", response_model=list[EventView], dependencies=[Reader],
            tags=["status"], responses=answers(*READ, 422, 503))
def events(supervisor: SupervisorDep, after: Annotated[int, Query(ge=0, le=2**63 - 1)] = 0,
           limit: Annotated[int, Query(ge=1, le=5000)] = 500) -> list[dict]:
    """The audit log after sequence number `after`: the newest `limit` events, oldest
    first."""
    return supervisor.events(after=after, limit=limit)


@router.post("/trials", status_code=status.HTTP_201_CREATED, response_model=TrialCreated,
             tags=["trials"], responses=answers(*WRITE, 503))
def create_trial(body: TrialCreate, supervisor: SupervisorDep, settings: SettingsDep,
                 who: Decider) -> TrialCreated:
    """Start a trial; it replaces the running one."""
    if body.auto_approve and not settings.allow_auto_approve:
        raise HTTPException(status.HTTP_403_FORBIDDEN, "auto_approve is off on this server "
                            "(start it with clearfield serve --allow-auto-approve; simulated "
                            "arm only)")
    request = TrialRequest(**body.model_dump())
    try:
        return TrialCreated(id=supervisor.start_trial(request))
    except TrialRequestError as error:
        raise HTTPException(422, str(error)) from None


@router.get("/trials", response_model=list[TrialView], dependencies=[Reader],
            tags=["trials"], responses=answers(*READ, 503))
def list_trials(supervisor: SupervisorDep) -> list[dict]:
    """Every trial in the records, this run's and earlier ones', oldest first."""
    return supervisor.trials()


def _or_404(found: dict | None, what: str) -> dict:
    if found is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, what)
    return found


@router.get("/trials/{trial_id}", response_model=TrialView, dependencies=[Reader],
            tags=["trials"], responses=answers(*READ, 404, 422, 503))
def get_trial(trial_id: str, supervisor: SupervisorDep) -> dict:
    return _or_404(supervisor.trial_status(trial_id), f"no trial {trial_id!r}")


_DECIDE = {"parameters": {"proposal_id": "$response.body#/id"}}


@router.get("/proposals/current", response_model=ProposalView, dependencies=[Reader],
            tags=["proposals"], responses={
                200: {"description": "the open proposal", "links": {
                    "Approve": {"operationId": "approve", **_DECIDE},
                    "Veto": {"operationId": "veto", **_DECIDE},
                    "Read": {"operationId": "get_proposal", **_DECIDE}}},
                **answers(*READ, 404, 503)})
def current_proposal(supervisor: SupervisorDep) -> dict:
    return _or_404(supervisor.current_proposal(), "no proposal is open")


@router.get("/proposals/{proposal_id}", response_model=ProposalView, dependencies=[Reader],
            tags=["proposals"], responses=answers(*READ, 404, 422, 503))
def get_proposal(proposal_id: str, supervisor: SupervisorDep) -> dict:
    return _or_404(supervisor.proposal(proposal_id), f"no proposal {proposal_id!r}")


@router.post("/proposals/{proposal_id}/approve", response_model=Decided, tags=["proposals"],
             responses=answers(*WRITE, 404, 409, 503))
def approve(proposal_id: str, supervisor: SupervisorDep, who: Decider) -> Decided:
    """Execute exactly this proposal. Approving the executing one again changes nothing."""
    with _refusals():
        record, changed = supervisor.approve(proposal_id, who)
    return Decided(id=record.id, status=record.status, changed=changed)


@router.post("/proposals/{proposal_id}/veto", response_model=Decided, tags=["proposals"],
             responses=answers(*WRITE, 404, 409, 503))
def veto(proposal_id: str, supervisor: SupervisorDep, who: Decider,
         body: VetoBody | None = None) -> Decided:
    with _refusals():
        record = supervisor.veto(proposal_id, who, body.reason if body else None)
    return Decided(id=record.id, status=record.status, changed=True)


@router.post("/resume", response_model=Resumed, tags=["control"],
             responses=answers(*WRITE, 409, 503))
def resume(supervisor: SupervisorDep, who: Decider) -> Resumed:
    """Leave a hold the loop made by itself (a late tick, a camera stall, a stale pose, the
    arm) once its cause has cleared; refused (409, saying why) while it persists. Recorded
    with who did it before it acts; nothing moves until a new proposal is approved."""
    with _refusals():
        result = supervisor.resume(who)
    return Resumed(**result)


# Aborts have threads of their own: they never wait for a worker that reads are holding.
_ABORT_THREADS = anyio.CapacityLimiter(4)


@router.post("/abort", response_model=AbortResult, tags=["control"],
             responses=answers(*READ, 503))
async def abort(request: Request, supervisor: SupervisorDep, who: Decider) -> AbortResult:
    """Hold the arm now; a harmless no-op when nothing is executing. `hold_latency_ms` is
    measured from the request's arrival at the server."""
    result = await anyio.to_thread.run_sync(supervisor.abort, who, limiter=_ABORT_THREADS)
    arrived_s = request.scope.get("state", {}).get("arrived_s")
    if result.get("aborted") and arrived_s is not None:
        result = {**result, "hold_latency_ms": result["hold_latency_ms"]
                  + 1000.0 * max(0.0, result.get("asked_s", arrived_s) - arrived_s)}
    result.pop("asked_s", None)
    return AbortResult(**result)
