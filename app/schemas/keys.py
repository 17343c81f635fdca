"""API keys as admins see them (/v1/admin/keys; app/services/keys.py). A key's secret is shown once,
in the answer that creates it, and never again: only its hash is stored."""

from __future__ import annotations

import datetime as dt
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from app.core.settings import MAX_KEY_ROTATION_GRACE_SECONDS

# active: valid; expiring: rotated, valid until expires_at; expired: rotated and past it; revoked.
KeyStatus = Literal["active", "expiring", "expired", "revoked"]


class KeyOut(BaseModel):
    key_id: str
    lab: str
    lab_id: str
    admin: bool
    status: KeyStatus
    created_at: dt.datetime
    revoked_at: dt.datetime | None
    expires_at: dt.datetime | None
    replaced_by: str | None  # the key id of its rotation
    last_used_at: dt.datetime | None  # to the minute: updated at most once a minute per key


class KeyList(BaseModel):
    items: list[KeyOut]


class KeyIssued(KeyOut):
    key: str = Field(description="the whole key, shown this once: send it as X-API-Key")


class KeyRotated(KeyIssued):
    replaces: KeyOut = Field(description="the rotated key, valid until its expires_at")


class KeyCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    lab: str = Field(min_length=1, max_length=200, description="the lab's name; a new name creates the lab")
    admin: bool = Field(False, description="an admin key (the /v1/admin routes, every lab)")

    @field_validator("lab")
    @classmethod
    def _printable(cls, v: str) -> str:
        v = v.strip()
        if not v or not v.isprintable():
            raise ValueError("the lab's name must be 1–200 printable characters")
        return v


class KeyRotate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    grace_seconds: int | None = Field(
        None,
        ge=0,
        le=MAX_KEY_ROTATION_GRACE_SECONDS,
        description="how long the old key stays valid; default IRC_KEY_ROTATION_GRACE_SECONDS (a day)",
    )
