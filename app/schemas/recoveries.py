"""A recovery check of a fit ("can this design identify θ?"): the request, and the check as a job
whose result is the replicates' bias, spread and interval coverage per parameter."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from app.schemas.common import JobFields, Page

MAX_REPLICATES = 100  # fits one check may queue: each is as long as the lab's own fit


class RecoveryCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    replicates: int = Field(
        20,
        ge=2,
        le=MAX_REPLICATES,
        description="datasets simulated at θ̂ with the dataset's own trials, each fitted as its own job "
        "(20 gives coverage to about ± 7 %)",
    )


class RecoveryParameter(BaseModel):
    truth: float = Field(description="the fit's θ̂, which the replicates were simulated at")
    bias: float = Field(description="mean of the replicates' estimates minus the truth")
    spread: float = Field(description="standard deviation of the replicates' estimates")
    median_abs_error: float
    relative_bias: float | None
    relative_spread: float | None
    coverage_90: float | None = Field(description="share of the replicates' 90 % intervals that held the truth")
    coverage_90_se: float | None = Field(description="its binomial standard error")
    held: int
    intervals: int


class RecoveryReplicate(BaseModel):
    replicate: int
    seed: int
    estimates: dict[str, float]
    intervals: dict[str, list[float]]
    converged: bool
    wall_s: float | None = Field(None, description="the replicate's simulation and fit, in seconds")


class RecoveryResult(BaseModel):
    fit: str
    replicates: int
    converged: int = Field(description="replicates whose fit converged")
    per_parameter: dict[str, RecoveryParameter]
    fits: list[RecoveryReplicate] = Field(description="each replicate's estimates and 90 % intervals")


class RecoveryOut(JobFields):
    kind: Literal["recovery"]
    fit: str
    result: RecoveryResult | None  # type: ignore[assignment]  # typed here


class RecoveryList(Page):
    items: list[RecoveryOut]
