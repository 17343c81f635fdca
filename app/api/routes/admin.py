"""Admin routes (admin keys only): train a new ensemble version, follow and cancel trainings, move
aliases (app/services/trainings.py, app/services/registry.py)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Header, Path
from fastapi.responses import JSONResponse

from app.api.deps import AdminDep, CeleryDep, Limit, Offset, SessionDep, SettingsDep, respond
from app.core.problems import PROBLEM_RESPONSE as PROBLEM
from app.schemas.common import JobStatus
from app.schemas.ensembles import AliasMove, AliasOut
from app.schemas.trainings import TrainingCreate, TrainingList, TrainingOut
from app.services import quotas, registry, trainings

router = APIRouter(prefix="/v1/admin", tags=["admin"])
NAME = r"^[a-z][a-z0-9-]{0,99}$"


@router.post(
    "/ensembles",
    status_code=202,
    response_model=TrainingOut,
    operation_id="create_training",
    summary="Train a new version of an ensemble (a job on queue train)",
    responses={403: PROBLEM, 404: PROBLEM, 409: PROBLEM, 422: PROBLEM},
)
def create_training(
    body: TrainingCreate,
    celery: CeleryDep,
    session: SessionDep,
    settings: SettingsDep,
    admin: AdminDep,
    idempotency_key: Annotated[str | None, Header()] = None,
) -> JSONResponse:
    return respond(
        trainings.create(
            session,
            celery,
            body,
            admin.lab_id,
            admin.key_id,
            settings.max_attempts,
            idempotency_key,
            quotas.policy(settings),
        )
    )


@router.get(
    "/trainings",
    response_model=TrainingList,
    operation_id="list_trainings",
    summary="Your lab's training jobs, newest first",
    responses={403: PROBLEM},
)
def list_trainings(
    session: SessionDep, admin: AdminDep, status: JobStatus | None = None, limit: Limit = 50, offset: Offset = 0
) -> TrainingList:
    return trainings.page(session, admin.lab_id, limit, offset, status)


@router.get(
    "/trainings/{training_id}",
    response_model=TrainingOut,
    operation_id="get_training",
    summary="A training job: status, progress (updates, episodes, return, success, ETA), result",
    responses={403: PROBLEM, 404: PROBLEM},
)
def get_training(training_id: str, session: SessionDep, admin: AdminDep) -> TrainingOut:
    return trainings.get(session, admin.lab_id, training_id)


@router.post(
    "/trainings/{training_id}/cancel",
    response_model=TrainingOut,
    operation_id="cancel_training",
    summary="Cancel a training: a queued one at once, a running one at its next step; its version becomes failed",
    responses={403: PROBLEM, 404: PROBLEM},
)
def cancel_training(training_id: str, session: SessionDep, admin: AdminDep) -> TrainingOut:
    return trainings.cancel(session, admin.lab_id, training_id)


@router.post(
    "/ensembles/{name}/aliases/{alias}",
    response_model=AliasOut,
    operation_id="move_alias",
    summary="Point an alias (e.g. default) at a version; audited",
    responses={403: PROBLEM, 404: PROBLEM, 409: PROBLEM, 422: PROBLEM},
)
def move_ensemble_alias(
    name: Annotated[str, Path(pattern=NAME)],
    alias: Annotated[str, Path(pattern=NAME)],
    body: AliasMove,
    session: SessionDep,
    admin: AdminDep,
) -> AliasOut:
    return registry.move_alias(session, name, alias, body.version, body.force, actor=admin.key_id)
