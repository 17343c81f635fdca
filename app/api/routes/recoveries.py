"""Recovery checks of a fit's design: start one (202 + Location), poll it, list them, cancel it,
get its figure."""

from __future__ import annotations

from fastapi import APIRouter, Response
from fastapi.responses import JSONResponse

from app.api.deps import (
    CallerDep,
    CeleryDep,
    IdempotencyKey,
    Limit,
    Offset,
    SessionDep,
    SettingsDep,
    StoreDep,
    respond,
)
from app.core.problems import PROBLEM_RESPONSE as PROBLEM
from app.schemas.common import JobStatus
from app.schemas.recoveries import RecoveryCreate, RecoveryList, RecoveryOut
from app.services import quotas, recoveries

router = APIRouter(tags=["recovery checks"])
LINKS = {
    "links": {
        "GetRecovery": {"operationId": "get_recovery", "parameters": {"recovery_id": "$response.body#/id"}},
        "CancelRecovery": {"operationId": "cancel_recovery", "parameters": {"recovery_id": "$response.body#/id"}},
    }
}


@router.post(
    "/v1/fits/{fit_id}/recovery",
    status_code=202,
    response_model=RecoveryOut,
    operation_id="create_recovery",
    summary="Can this design identify θ? Fit data simulated at θ̂ with the dataset's own trials, "
    "`replicates` times, each as its own job",
    responses={202: LINKS, 404: PROBLEM, 409: PROBLEM, 422: PROBLEM, 429: PROBLEM},
)
def create_recovery(
    fit_id: str,
    celery: CeleryDep,
    session: SessionDep,
    settings: SettingsDep,
    caller: CallerDep,
    body: RecoveryCreate | None = None,
    idempotency_key: IdempotencyKey = None,
) -> JSONResponse:
    return respond(
        recoveries.create(
            session,
            celery,
            fit_id,
            body or RecoveryCreate(),
            caller.lab_id,
            settings.max_attempts,
            idempotency_key,
            quotas.policy(settings),
        )
    )


@router.get(
    "/v1/recoveries",
    response_model=RecoveryList,
    operation_id="list_recoveries",
    summary="Your lab's recovery checks, newest first",
)
def list_recoveries(
    session: SessionDep,
    caller: CallerDep,
    dataset: str | None = None,
    status: JobStatus | None = None,
    limit: Limit = 50,
    offset: Offset = 0,
) -> RecoveryList:
    return recoveries.page(session, caller.lab_id, limit, offset, dataset, status)


@router.get(
    "/v1/recoveries/{recovery_id}",
    response_model=RecoveryOut,
    operation_id="get_recovery",
    summary="A recovery check: its replicates' progress and, once all are fitted, bias, spread and "
    "coverage per parameter",
    responses={404: PROBLEM},
)
def get_recovery(recovery_id: str, session: SessionDep, caller: CallerDep) -> RecoveryOut:
    return recoveries.get(session, caller.lab_id, recovery_id)


@router.post(
    "/v1/recoveries/{recovery_id}/cancel",
    response_model=RecoveryOut,
    operation_id="cancel_recovery",
    summary="Cancel a recovery check and its replicates",
    responses={404: PROBLEM},
)
def cancel_recovery(recovery_id: str, session: SessionDep, caller: CallerDep) -> RecoveryOut:
    return recoveries.cancel(session, caller.lab_id, recovery_id)


@router.get(
    "/v1/recoveries/{recovery_id}/plot",
    operation_id="get_recovery_plot",
    summary="The recovery check's figure: each replicate's estimate and 90 % interval against θ̂ (PNG)",
    response_class=Response,
    responses={200: {"content": {"image/png": {}}}, 404: PROBLEM, 409: PROBLEM},
)
def get_recovery_plot(recovery_id: str, session: SessionDep, store: StoreDep, caller: CallerDep) -> Response:
    return Response(recoveries.plot(session, store, caller.lab_id, recovery_id), media_type="image/png")
