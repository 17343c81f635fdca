"""The answer of GET /v1/fits/{id}/beliefs while the table is being computed (202)."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel


class BeliefsPending(BaseModel):
    """The job computing the fit's belief table: poll the same URL (Location) after Retry-After."""

    status: Literal["queued", "running"]
    progress: dict[str, Any] | None  # {"phase": "beliefs", "step": j, "steps": m, "trials_done", "trials"}
    fit: str
    job: str
