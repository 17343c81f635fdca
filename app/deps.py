"""Request dependencies: settings, database session, artifact store, broker, the caller."""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Annotated, Iterator

from fastapi import Depends, Header, Query, Request
from sqlalchemy.orm import Session

from app.orm import ApiKey
from app.problems import Problem
from app.security import authenticate
from app.settings import Settings
from app.store import LocalStore


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_session(request: Request) -> Iterator[Session]:
    with request.app.state.sessions() as session:
        yield session


def get_store(request: Request) -> LocalStore:
    return request.app.state.store


@dataclass(frozen=True)
class Caller:
    lab_id: str
    key_id: str
    is_admin: bool


def get_caller(session: Annotated[Session, Depends(get_session)],
               x_api_key: Annotated[str | None, Header(description="your lab's API key")] = None) -> Caller:
    unauthorized = {"WWW-Authenticate": "X-API-Key"}
    if not x_api_key:
        raise Problem(401, "Unauthorized", "send your API key in the X-API-Key header", slug="unauthorized",
                      headers=unauthorized)
    key: ApiKey | None = authenticate(session, x_api_key)
    if key is None:
        raise Problem(401, "Unauthorized", "the API key is not valid", slug="unauthorized", headers=unauthorized)
    return Caller(key.lab_id, key.key_id, key.is_admin)


def get_admin(caller: Annotated[Caller, Depends(get_caller)]) -> Caller:
    if not caller.is_admin:
        raise Problem(403, "Forbidden", "this route needs an admin key", slug="forbidden")
    return caller


_ID = re.compile(r"[0-9a-f]{32}")  # app.orm.new_id


def is_id(value: str | None) -> bool:
    """Whether `value` can be one of our ids. Anything else is answered as unknown before it reaches
    a query (PostgreSQL refuses a NUL in text outright, and a 10 kB id is no id)."""
    return value is not None and _ID.fullmatch(value) is not None


# Pages: both backends take OFFSET as a signed 64-bit number; nobody pages past a billion rows.
Limit = Annotated[int, Query(ge=1, le=200)]
Offset = Annotated[int, Query(ge=0, le=1_000_000_000)]

# The schema states what app.idempotency accepts (checked there, so a bad key gets its clear 400).
IdempotencyKey = Annotated[str | None, Header(
    description="makes the POST safe to retry: the same key with the same request gets the first answer again",
    json_schema_extra={"minLength": 1, "maxLength": 200, "pattern": "^[ -~]+$"})]

SettingsDep = Annotated[Settings, Depends(get_settings)]
SessionDep = Annotated[Session, Depends(get_session)]
StoreDep = Annotated[LocalStore, Depends(get_store)]
CallerDep = Annotated[Caller, Depends(get_caller)]
AdminDep = Annotated[Caller, Depends(get_admin)]
