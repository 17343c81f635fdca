"""Request and response bodies (the OpenAPI contract)."""

from __future__ import annotations

import datetime as dt
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

JobStatus = Literal["queued", "running", "succeeded", "failed", "cancelled"]


class DatasetOut(BaseModel):
    id: str
    name: str | None
    filename: str | None
    content_hash: str
    n_trials: int
    n_steps: int
    dt: float
    world: dict[str, float]
    summary: dict[str, Any]
    created_at: dt.datetime
    links: dict[str, str]


class Page(BaseModel):
    total: int
    limit: int
    offset: int


class DatasetList(Page):
    items: list[DatasetOut]


class FitOptionsIn(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"fixed": {"action_cost_w": 0.0}, "particles": 32, "starts": 2, "bootstrap": 0, "seed": 1}]})

    fixed: dict[str, float] = Field(default_factory=dict, description="θ components held at these values")
    start: dict[str, float] | None = Field(None, description="initial θ (the rest: the prior centre)")
    starts: int = Field(1, ge=1, le=16, description="multi-start: best of this many prior draws")
    particles: int = Field(32, ge=4, le=512)
    max_iterations: int = Field(40, ge=1, le=500)
    estimator: Literal["mcem", "prior-samples"] = "mcem"
    proposal: Literal["linearised", "prior"] = "linearised"
    bootstrap: int = Field(0, ge=0, le=1000, description="parametric-bootstrap replicates (0: none, else ≥ 2)")
    seed: int = Field(0, ge=0, le=2**31 - 1)
    uncertainty: bool = True

    @model_validator(mode="after")
    def _bootstrap_size(self):
        if self.bootstrap == 1:
            raise ValueError("bootstrap needs 0 or at least 2 replicates")
        return self


class FitCreate(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"dataset": "5f0c…", "ensemble": "firefly@default", "options": {"particles": 32}}]})

    dataset: str = Field(min_length=1, max_length=64)
    ensemble: str = Field("firefly@default", max_length=200, description="name@alias or name:version")
    options: FitOptionsIn = Field(default_factory=FitOptionsIn)


class EnsembleRef(BaseModel):
    ref: str | None
    name: str | None
    version: int | None
    sha256: str | None


class JobOut(BaseModel):
    id: str
    kind: Literal["fit", "train"]
    status: JobStatus
    dataset: str | None
    ensemble: EnsembleRef
    options: dict[str, Any]
    attempts: int
    cancel_requested: bool
    progress: dict[str, Any] | None
    result: dict[str, Any] | None
    error: dict[str, Any] | None
    created_at: dt.datetime
    started_at: dt.datetime | None
    finished_at: dt.datetime | None
    links: dict[str, str]


class JobList(Page):
    items: list[JobOut]


class EnsembleVersionOut(BaseModel):
    name: str
    version: int
    task: str
    status: str
    sha256: str | None
    passed_quality: bool | None
    seed: int | None
    parent_version: int | None
    code_version: str | None
    created_by: str | None
    created_at: dt.datetime
    aliases: list[str]
    metrics: dict[str, Any] | None = None
    manifest: dict[str, Any] | None = None


class EnsembleOut(BaseModel):
    name: str
    versions: int
    aliases: dict[str, int]


class Health(BaseModel):
    status: str
    checks: dict[str, str] = Field(default_factory=dict)
