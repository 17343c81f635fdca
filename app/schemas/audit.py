"""The audit trail as admins read it (GET /v1/admin/audit; app/services/audit.py)."""

from __future__ import annotations

import datetime as dt
from typing import Any

from pydantic import BaseModel

from app.schemas.common import Page


class AuditEventOut(BaseModel):
    id: int
    at: dt.datetime
    action: str  # "key.create", "key.rotate", "key.revoke", "dataset.purge", ...
    actor: str | None  # the admin's key id, or "cli" for the operator's shell
    lab_id: str | None
    lab: str | None  # the lab's name, when the event belongs to a lab
    subject: str | None  # what the event is about: a key id, a dataset id, ...
    detail: dict[str, Any] | None


class AuditList(Page):
    items: list[AuditEventOut]
