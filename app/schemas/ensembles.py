"""The ensemble registry: versions, names with their aliases, alias moves."""

from __future__ import annotations

import datetime as dt
from typing import Any

from pydantic import BaseModel, ConfigDict, Field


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


class AliasMove(BaseModel):
    model_config = ConfigDict(extra="forbid")

    version: int = Field(ge=1, le=2**31 - 1)
    force: bool = Field(False, description="point the alias at a version that failed its quality checks")


class AliasOut(BaseModel):
    name: str
    alias: str
    version: int
    previous_version: int | None
    forced: bool
    moved: bool  # false when the alias already pointed there (no audit row then)
    actor: str | None
    at: dt.datetime
