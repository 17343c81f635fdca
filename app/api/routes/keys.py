"""Admin routes for API keys and the audit trail (admin keys only): list, create, rotate and revoke
keys of any lab; read the audit events (app/services/keys.py, app/services/audit.py;
docs/operations/keys.md)."""

from __future__ import annotations

import datetime as dt
from typing import Annotated

from fastapi import APIRouter, Body, Query, Response

from app.api.deps import AdminDep, Limit, Offset, SessionDep, SettingsDep
from app.core.problems import PROBLEM_RESPONSE as PROBLEM
from app.schemas.audit import AuditList
from app.schemas.keys import KeyCreate, KeyIssued, KeyList, KeyOut, KeyRotate, KeyRotated
from app.services import audit, keys

router = APIRouter(prefix="/v1/admin", tags=["admin"])
LabName = Annotated[str | None, Query(min_length=1, max_length=200, description="only this lab's (its name)")]
Action = Annotated[
    str | None, Query(pattern=r"^[a-z][a-z0-9_.-]{0,63}$", description="only this action's, e.g. key.revoke")
]
# An answer that holds a key's secret is never stored by a cache on the way.
NO_STORE = {"Cache-Control": "no-store"}


@router.get(
    "/keys",
    response_model=KeyList,
    operation_id="list_keys",
    summary="Every lab's API keys (or one lab's): status, expiry, rotation, last use; never a secret",
    responses={403: PROBLEM, 404: PROBLEM},
)
def list_keys(session: SessionDep, admin: AdminDep, lab: LabName = None) -> KeyList:
    return keys.list_keys(session, lab)


@router.post(
    "/keys",
    status_code=201,
    response_model=KeyIssued,
    operation_id="create_key",
    summary="A new API key for a lab (a new name creates the lab); the key is shown in this answer only",
    responses={403: PROBLEM},
)
def create_key(body: KeyCreate, session: SessionDep, admin: AdminDep, response: Response) -> KeyIssued:
    response.headers.update(NO_STORE)
    return keys.create(session, body.lab, body.admin, actor=admin.key_id)


@router.post(
    "/keys/{key_id}/revoke",
    response_model=KeyOut,
    operation_id="revoke_key",
    summary="Revoke a key: refused from the next request on",
    responses={403: PROBLEM, 404: PROBLEM, 409: PROBLEM},
)
def revoke_key(key_id: str, session: SessionDep, admin: AdminDep) -> KeyOut:
    return keys.revoke(session, key_id, actor=admin.key_id)


@router.post(
    "/keys/{key_id}/rotate",
    status_code=201,
    response_model=KeyRotated,
    operation_id="rotate_key",
    summary="A new key for the same lab; the old one stays valid for the grace period, then is refused",
    responses={403: PROBLEM, 404: PROBLEM, 409: PROBLEM},
)
def rotate_key(
    key_id: str,
    session: SessionDep,
    settings: SettingsDep,
    admin: AdminDep,
    response: Response,
    body: Annotated[KeyRotate | None, Body()] = None,  # no body: the default grace
) -> KeyRotated:
    grace = body.grace_seconds if body is not None and body.grace_seconds is not None else None
    if grace is None:
        grace = settings.key_rotation_grace_seconds
    response.headers.update(NO_STORE)
    return keys.rotate(session, key_id, actor=admin.key_id, grace=dt.timedelta(seconds=grace))


@router.get(
    "/audit",
    response_model=AuditList,
    operation_id="list_audit_events",
    summary="The audit trail (key events, purges, quota changes), newest first",
    responses={403: PROBLEM, 404: PROBLEM},
)
def list_audit_events(
    session: SessionDep,
    admin: AdminDep,
    action: Action = None,
    lab: LabName = None,
    limit: Limit = 50,
    offset: Offset = 0,
) -> AuditList:
    return audit.page(session, limit, offset, action, lab)
