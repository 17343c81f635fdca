"""Quotas per lab as the API shows and takes them (app/services/quotas.py, docs/operations/quotas.md)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

MAX_JOBS = 1_000_000  # bounds of what an admin may set: far past any deployment, inside every integer type
MAX_BYTES = 2**50  # 1 PiB


class QuotaUse(BaseModel):
    limit: int = Field(description="the limit in force: the lab's override, else the setting")
    used: int = Field(description="the lab's use now")
    setting: int = Field(description="the service-wide default (IRC_QUOTA_…)")
    override: int | None = Field(description="the lab's own limit, set by an admin; null: the setting applies")


class QuotaSet(BaseModel):
    max_active_jobs: QuotaUse = Field(description="queued + running jobs (429 on submit past it)")
    max_running_jobs: QuotaUse = Field(
        description="jobs holding a worker; past it the lab's further jobs wait while another lab's work waits"
    )
    max_stored_bytes: QuotaUse = Field(description="bytes of the lab's datasets and fits stored (507 on upload)")


class QuotasOut(BaseModel):
    lab: str = Field(description="the lab's id")
    name: str
    quotas: QuotaSet


class QuotaOverrides(BaseModel):
    """A lab's overrides, replacing its previous ones: a quota left out (or null) takes its setting."""

    model_config = ConfigDict(
        extra="forbid", json_schema_extra={"examples": [{"max_active_jobs": 50, "max_running_jobs": 2}]}
    )

    # strict: a JSON integer only (not true, "3" or 3.0)
    max_active_jobs: int | None = Field(None, ge=0, le=MAX_JOBS, strict=True)
    max_running_jobs: int | None = Field(None, ge=0, le=MAX_JOBS, strict=True)
    max_stored_bytes: int | None = Field(None, ge=0, le=MAX_BYTES, strict=True)
