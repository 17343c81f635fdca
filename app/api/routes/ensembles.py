"""The ensemble registry, read side (everyone with a key)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path as FastAPIPath
from sqlalchemy import func, select

from app.deps import CallerDep, SessionDep
from app.orm import EnsembleAlias, EnsembleVersion
from app.problems import Problem
from app.registry import resolve
from app.schemas import EnsembleOut, EnsembleVersionOut

router = APIRouter(prefix="/v1/ensembles", tags=["ensembles"])
PROBLEM = {"content": {"application/problem+json": {}}}


def version_out(session, row: EnsembleVersion, full: bool = False) -> EnsembleVersionOut:
    aliases = session.scalars(select(EnsembleAlias.alias).where(EnsembleAlias.name == row.name,
                                                                EnsembleAlias.version == row.version)).all()
    return EnsembleVersionOut(name=row.name, version=row.version, task=row.task, status=row.status, sha256=row.sha256,
                              passed_quality=row.passed_quality, seed=row.seed, parent_version=row.parent_version,
                              code_version=row.code_version, created_by=row.created_by, created_at=row.created_at,
                              aliases=sorted(aliases), metrics=row.metrics if full else None,
                              manifest=row.manifest if full else None)


@router.get("", response_model=list[EnsembleOut], operation_id="list_ensembles")
def list_ensembles(session: SessionDep, caller: CallerDep):
    counts = session.execute(select(EnsembleVersion.name, func.count()).group_by(EnsembleVersion.name)
                             .order_by(EnsembleVersion.name)).all()
    out = []
    for name, n in counts:
        aliases = session.execute(select(EnsembleAlias.alias, EnsembleAlias.version)
                                  .where(EnsembleAlias.name == name)).all()
        out.append(EnsembleOut(name=name, versions=n, aliases={a: v for a, v in aliases}))
    return out


@router.get("/{ref}", response_model=EnsembleVersionOut, operation_id="get_ensemble_by_alias",
            responses={404: PROBLEM}, summary="What name@alias (or name:version) resolves to")
def get_by_ref(ref: str, session: SessionDep, caller: CallerDep):
    return version_out(session, resolve(session, ref, ready_only=False).row)


@router.get("/{name}/versions", response_model=list[EnsembleVersionOut], operation_id="list_ensemble_versions",
            responses={404: PROBLEM})
def list_versions(name: str, session: SessionDep, caller: CallerDep):
    rows = session.scalars(select(EnsembleVersion).where(EnsembleVersion.name == name)
                           .order_by(EnsembleVersion.version)).all()
    if not rows:
        raise Problem(404, "Unknown ensemble", f"no ensemble named {name!r}", slug="unknown-ensemble")
    return [version_out(session, r) for r in rows]


@router.get("/{name}/versions/{version}", response_model=EnsembleVersionOut, operation_id="get_ensemble_version",
            responses={404: PROBLEM}, summary="One version with its manifest and quality metrics")
def get_version(name: str, version: Annotated[int, FastAPIPath(ge=1, le=2**31 - 1)], session: SessionDep,
                caller: CallerDep):
    row = session.scalar(select(EnsembleVersion).where(EnsembleVersion.name == name,
                                                       EnsembleVersion.version == version))
    if row is None:
        raise Problem(404, "Unknown ensemble", f"no ensemble version {name}:{version}", slug="unknown-ensemble")
    return version_out(session, row, full=True)
