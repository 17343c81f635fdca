"""Datasets: what an upload answers, and the list."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from pydantic import BaseModel

from app.schemas.common import Page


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
    created_at: datetime  # `datetime`: this class's `dt` is a field
    links: dict[str, str]


class DatasetList(Page):
    items: list[DatasetOut]
