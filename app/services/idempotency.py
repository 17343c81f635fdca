"""Idempotency-Key for POSTs: a retry with the same key and body gets the first answer again.

A POST's answer (status, body, Location) is an Answer; `remember` stores it in the same
transaction as the resource it answers for, and `replay` finds it for a retry."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Any

from pydantic import BaseModel
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.core.problems import Problem
from app.db.orm import IdempotencyRecord

MAX_KEY = 200


@dataclass(frozen=True)
class Answer:
    """What a POST answered: the route sends it as JSON with its status and Location."""

    status_code: int
    body: dict[str, Any]
    location: str | None = None


@dataclass(frozen=True)
class IdempotentRequest:
    """Who asked what: the key is scoped by lab and endpoint, and bound to the request's hash."""

    lab_id: str
    endpoint: str
    key: str | None
    request_sha256: str

    @classmethod
    def of_body(cls, lab_id: str, endpoint: str, key: str | None, body: BaseModel) -> IdempotentRequest:
        """A request whose identity is its JSON body (as validated)."""
        return cls(lab_id, endpoint, key, hashlib.sha256(body.model_dump_json().encode()).hexdigest())


def replay(session: Session, request: IdempotentRequest) -> Answer | None:
    """The answer a first request with this key got, if any (None without a key)."""
    key = request.key
    if key is None:
        return None
    if not key or len(key) > MAX_KEY or not key.isprintable():
        raise Problem(
            400,
            "Invalid Idempotency-Key",
            f"the key must be 1–{MAX_KEY} printable characters",
            slug="invalid-idempotency-key",
        )
    row = session.scalar(
        select(IdempotencyRecord).where(
            IdempotencyRecord.lab_id == request.lab_id,
            IdempotencyRecord.endpoint == request.endpoint,
            IdempotencyRecord.key == key,
        )
    )
    if row is None:
        return None
    if row.request_sha256 != request.request_sha256:
        raise Problem(
            422,
            "Idempotency-Key reused",
            "this Idempotency-Key was used with a different request",
            slug="idempotency-key-reused",
        )
    return Answer(row.status_code, row.body, row.location)


def remember(session: Session, request: IdempotentRequest, answer: Answer) -> None:
    """Added to the same transaction as the resource it answers for."""
    if request.key is not None:
        session.add(
            IdempotencyRecord(
                lab_id=request.lab_id,
                endpoint=request.endpoint,
                key=request.key,
                request_sha256=request.request_sha256,
                status_code=answer.status_code,
                body=answer.body,
                location=answer.location,
            )
        )
