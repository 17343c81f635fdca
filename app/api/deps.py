"""Request dependencies: settings, database session, artifact store, broker, upload pool, the
caller (authenticated by API key), page bounds; and `respond`, which sends a service's Answer."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Iterator

from celery import Celery
from fastapi import Depends, Header, Query, Request
from fastapi.responses import JSONResponse
from sqlalchemy.orm import Session

from app.core.problems import Problem
from app.core.settings import Settings
from app.ingest.offload import IngestPool
from app.services.idempotency import Answer
from app.services.keys import authenticate
from app.storage.store import Store


def get_settings(request: Request) -> Settings:
    settings: Settings = request.app.state.settings
    return settings


def get_session(request: Request) -> Iterator[Session]:
    with request.app.state.sessions() as session:
        yield session


def get_store(request: Request) -> Store:
    store: Store = request.app.state.store
    return store


def get_celery(request: Request) -> Celery:
    celery: Celery = request.app.state.celery
    return celery


def get_ingest_pool(request: Request) -> IngestPool:
    pool: IngestPool = request.app.state.ingest
    return pool


@dataclass(frozen=True)
class Caller:
    lab_id: str
    key_id: str
    is_admin: bool


def get_caller(
    session: Annotated[Session, Depends(get_session)],
    x_api_key: Annotated[str | None, Header(description="your lab's API key")] = None,
) -> Caller:
    unauthorized = {"WWW-Authenticate": "X-API-Key"}
    if not x_api_key:
        raise Problem(
            401, "Unauthorized", "send your API key in the X-API-Key header", slug="unauthorized", headers=unauthorized
        )
    key = authenticate(session, x_api_key)
    if key is None:
        raise Problem(401, "Unauthorized", "the API key is not valid", slug="unauthorized", headers=unauthorized)
    return Caller(key.lab_id, key.key_id, key.is_admin)


def get_admin(caller: Annotated[Caller, Depends(get_caller)]) -> Caller:
    if not caller.is_admin:
        raise Problem(403, "Forbidden", "this route needs an admin key", slug="forbidden")
    return caller


def respond(answer: Answer) -> JSONResponse:
    """A POST's answer (fresh, or replayed for its Idempotency-Key) as JSON with its status and Location."""
    headers = {"Location": answer.location} if answer.location else None
    return JSONResponse(answer.body, status_code=answer.status_code, headers=headers)


# Pages: both backends take OFFSET as a signed 64-bit number; nobody pages past a billion rows.
Limit = Annotated[int, Query(ge=1, le=200)]
Offset = Annotated[int, Query(ge=0, le=1_000_000_000)]

# The schema states what app.services.idempotency accepts (checked there, so a bad key gets its clear 400).
IdempotencyKey = Annotated[
    str | None,
    Header(
        description="makes the POST safe to retry: the same key with the same request gets the first answer again",
        json_schema_extra={"minLength": 1, "maxLength": 200, "pattern": "^[ -~]+$"},
    ),
]

SettingsDep = Annotated[Settings, Depends(get_settings)]
SessionDep = Annotated[Session, Depends(get_session)]
StoreDep = Annotated[Store, Depends(get_store)]
CeleryDep = Annotated[Celery, Depends(get_celery)]
IngestPoolDep = Annotated[IngestPool, Depends(get_ingest_pool)]
CallerDep = Annotated[Caller, Depends(get_caller)]
AdminDep = Annotated[Caller, Depends(get_admin)]
