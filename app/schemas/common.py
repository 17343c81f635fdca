"""Shapes several resources share: pages, job statuses, the ensemble a job used, health."""

from __future__ import annotations

import datetime as dt
from typing import Any, Literal

from pydantic import BaseModel, Field

JobStatus = Literal["queued", "running", "succeeded", "failed", "cancelled"]


class Page(BaseModel):
    total: int
    limit: int
    offset: int


class EnsembleRef(BaseModel):
    ref: str | None
    name: str | None
    version: int | None
    sha256: str | None


class JobFields(BaseModel):
    """What every job (a fit, a training, a recovery check, a cross-validation or a group fit)
    shows. FitOut and TrainingOut narrow `kind` and type `result` (a field redeclared in a subclass
    keeps its place, so the JSON keeps this order)."""

    id: str
    kind: Literal["fit", "train", "recovery", "crossval", "group-fit"]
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


class Health(BaseModel):
    status: str
    checks: dict[str, str] = Field(default_factory=dict)
