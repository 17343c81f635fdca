"""The audit trail: one row per operator-visible event (a key created, rotated or revoked; data
purged; a quota changed), read by admins (GET /v1/admin/audit; docs/operations/keys.md).

`record` only adds the row to the caller's session: the event commits with the change it describes,
or neither does, so the trail never claims something that was rolled back.
"""

from __future__ import annotations

from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.core.problems import Problem
from app.db.orm import AuditEvent, Lab
from app.schemas.audit import AuditEventOut, AuditList


def record(
    session: Session,
    action: str,
    actor: str | None,
    lab_id: str | None,
    subject: str | None,
    detail: dict[str, Any] | None = None,
) -> AuditEvent:
    """Add an event to the session; the caller commits it with its change. `actor` is a key id, or
    "cli" for the operator's shell; `detail` holds what an operator needs, never secrets or lab data."""
    event = AuditEvent(action=action, actor=actor, lab_id=lab_id, subject=subject, detail=detail)
    session.add(event)
    return event


def page(session: Session, limit: int, offset: int, action: str | None = None, lab: str | None = None) -> AuditList:
    """Events newest first, optionally only one action's and/or one lab's (by name; 404 if unknown)."""
    where = []
    if action is not None:
        where.append(AuditEvent.action == action)
    if lab is not None:
        # Only printable names are ever created (app/services/keys.py): anything else names no lab,
        # and a NUL would upset PostgreSQL.
        lab_id = session.scalar(select(Lab.id).where(Lab.name == lab)) if lab.isprintable() else None
        if lab_id is None:
            raise Problem(404, "Not found", f"no lab named {lab!r}", slug="not-found")
        where.append(AuditEvent.lab_id == lab_id)
    total = session.scalar(select(func.count()).select_from(AuditEvent).where(*where)) or 0
    rows = session.execute(
        select(AuditEvent, Lab.name)
        .outerjoin(Lab, Lab.id == AuditEvent.lab_id)
        .where(*where)
        .order_by(AuditEvent.at.desc(), AuditEvent.id.desc())
        .limit(limit)
        .offset(offset)
    ).all()
    items = [
        AuditEventOut(
            id=e.id,
            at=e.at,
            action=e.action,
            actor=e.actor,
            lab_id=e.lab_id,
            lab=name,
            subject=e.subject,
            detail=e.detail,
        )
        for e, name in rows
    ]
    return AuditList(items=items, total=total, limit=limit, offset=offset)
