"""Request and response bodies. Arrays become lists only here, at the boundary."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from app.web.session import TrialRequest
from core.autonomy import Mode

__all__ = ["AbortResult", "Decided", "Health", "TrialCreate", "TrialCreated", "VetoBody"]


class Health(BaseModel):
    status: Literal["ok"] = "ok"


class TrialCreate(BaseModel):
    """A trial to start: the wire form of app.web.session.TrialRequest (its defaults).
    Strict: no "yes" for true, no "5" for 5."""

    model_config = ConfigDict(extra="forbid", strict=True)

    scene: str = Field(TrialRequest.scene,
                       description="the scene; GET /api/config lists the valid ones")
    injection: str = Field(TrialRequest.injection, description="where the blood comes from")
    seed: int = Field(TrialRequest.seed, ge=0, le=2**31 - 1)
    mode: Mode = Field(TrialRequest.mode,
                       description="paper: one trajectory; closed-loop: keep going")
    auto_approve: bool = Field(TrialRequest.auto_approve, description="approve every proposal "
                               "at once: the simulated arm only")
    realtime: bool = Field(TrialRequest.realtime, description="pace the loop to the wall clock")


class TrialCreated(BaseModel):
    id: str


class VetoBody(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)

    reason: str | None = Field(None, max_length=500)


class Decided(BaseModel):
    id: str
    status: str
    changed: bool = Field(description="False when it was already so (a repeated approve)")


class AbortResult(BaseModel):
    aborted: bool
    detail: str | None = None
    proposal_id: str | None = None
    time_s: float | None = None
    hold_latency_ms: float | None = None
    arm: dict | None = None
