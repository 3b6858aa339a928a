"""Request and response bodies. Arrays become lists only here, at the boundary."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from core.autonomy import Mode

__all__ = ["AbortResult", "Decided", "Health", "TrialCreate", "TrialCreated", "VetoBody"]


class Health(BaseModel):
    status: Literal["ok"] = "ok"


class TrialCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    scene: str = Field("cavity", description="the scene; GET /api/state lists the valid ones")
    injection: str = Field("top-left", description="where the blood comes from")
    seed: int = Field(0, ge=0, le=2**31 - 1)
    mode: Mode = Field(
        "closed-loop", description="paper: one trajectory; closed-loop: keep going")
    auto_approve: bool = Field(False, description="approve every proposal at once: the "
                               "simulated arm only")
    realtime: bool = Field(True, description="pace the simulation to the wall clock")


class TrialCreated(BaseModel):
    id: str


class VetoBody(BaseModel):
    model_config = ConfigDict(extra="forbid")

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
