"""The ensemble registry, read side (everyone with a key)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter
from fastapi import Path as FastAPIPath

from app.api.deps import CallerDep, SessionDep
from app.core.problems import PROBLEM_RESPONSE as PROBLEM
from app.schemas.ensembles import EnsembleOut, EnsembleVersionOut
from app.services import registry

router = APIRouter(prefix="/v1/ensembles", tags=["ensembles"])


@router.get("", response_model=list[EnsembleOut], operation_id="list_ensembles")
def list_ensembles(session: SessionDep, caller: CallerDep) -> list[EnsembleOut]:
    return registry.list_ensembles(session)


@router.get(
    "/{ref}",
    response_model=EnsembleVersionOut,
    operation_id="get_ensemble_by_alias",
    responses={404: PROBLEM},
    summary="What name@alias (or name:version) resolves to",
)
def get_by_ref(ref: str, session: SessionDep, caller: CallerDep) -> EnsembleVersionOut:
    return registry.version_out(session, registry.resolve(session, ref, ready_only=False).row)


@router.get(
    "/{name}/versions",
    response_model=list[EnsembleVersionOut],
    operation_id="list_ensemble_versions",
    responses={404: PROBLEM},
)
def list_versions(name: str, session: SessionDep, caller: CallerDep) -> list[EnsembleVersionOut]:
    return registry.list_versions(session, name)


@router.get(
    "/{name}/versions/{version}",
    response_model=EnsembleVersionOut,
    operation_id="get_ensemble_version",
    responses={404: PROBLEM},
    summary="One version with its manifest and quality metrics",
)
def get_version(
    name: str, version: Annotated[int, FastAPIPath(ge=1, le=2**31 - 1)], session: SessionDep, caller: CallerDep
) -> EnsembleVersionOut:
    return registry.get_version(session, name, version)
