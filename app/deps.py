"""Request dependencies: settings, database session, artifact store, broker, the caller."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Iterator

from fastapi import Depends, Header, Request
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


SettingsDep = Annotated[Settings, Depends(get_settings)]
SessionDep = Annotated[Session, Depends(get_session)]
StoreDep = Annotated[LocalStore, Depends(get_store)]
CallerDep = Annotated[Caller, Depends(get_caller)]
AdminDep = Annotated[Caller, Depends(get_admin)]
