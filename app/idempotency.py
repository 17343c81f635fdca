"""Idempotency-Key for POSTs: a retry with the same key and body gets the first answer again."""

from __future__ import annotations

from fastapi.responses import JSONResponse
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.orm import IdempotencyRecord
from app.problems import Problem

MAX_KEY = 200


def replay(session: Session, lab_id: str, endpoint: str, key: str | None, request_sha256: str) -> JSONResponse | None:
    if key is None:
        return None
    if not key or len(key) > MAX_KEY or not key.isprintable():
        raise Problem(400, "Invalid Idempotency-Key", f"the key must be 1–{MAX_KEY} printable characters",
                      slug="invalid-idempotency-key")
    row = session.scalar(select(IdempotencyRecord).where(IdempotencyRecord.lab_id == lab_id,
                                                         IdempotencyRecord.endpoint == endpoint,
                                                         IdempotencyRecord.key == key))
    if row is None:
        return None
    if row.request_sha256 != request_sha256:
        raise Problem(422, "Idempotency-Key reused", "this Idempotency-Key was used with a different request",
                      slug="idempotency-key-reused")
    headers = {"Location": row.location} if row.location else None
    return JSONResponse(row.body, status_code=row.status_code, headers=headers)


def remember(session: Session, lab_id: str, endpoint: str, key: str | None, request_sha256: str, status_code: int,
             body: dict, location: str | None) -> None:
    """Added to the same transaction as the resource it answers for."""
    if key is not None:
        session.add(IdempotencyRecord(lab_id=lab_id, endpoint=endpoint, key=key, request_sha256=request_sha256,
                                      status_code=status_code, body=body, location=location))
