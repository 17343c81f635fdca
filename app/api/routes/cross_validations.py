"""Cross-validations of a fit's model: start one (202 + Location), poll it, list them, cancel it."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse

from app.api.deps import CallerDep, CeleryDep, IdempotencyKey, Limit, Offset, SessionDep, SettingsDep, respond
from app.core.problems import PROBLEM_RESPONSE as PROBLEM
from app.schemas.common import JobStatus
from app.schemas.cross_validations import CrossValidationCreate, CrossValidationList, CrossValidationOut
from app.services import cross_validations, quotas

router = APIRouter(tags=["cross-validations"])
LINKS = {
    "links": {
        "GetCrossValidation": {
            "operationId": "get_cross_validation",
            "parameters": {"cross_validation_id": "$response.body#/id"},
        },
        "CancelCrossValidation": {
            "operationId": "cancel_cross_validation",
            "parameters": {"cross_validation_id": "$response.body#/id"},
        },
    }
}


@router.post(
    "/v1/fits/{fit_id}/cross-validation",
    status_code=202,
    response_model=CrossValidationOut,
    operation_id="create_cross_validation",
    summary="How well does this fit's model predict trials it was not fitted to? Fit it on k − 1 "
    "folds and score the held-out fold, `folds` times, each as its own job",
    description="Cross-validate two fits of one dataset with the same `folds` and `seed` and "
    "POST /v1/comparisons compares them trial by trial on held-out trials (`cross_validated`).",
    responses={202: LINKS, 404: PROBLEM, 409: PROBLEM, 422: PROBLEM, 429: PROBLEM},
)
def create_cross_validation(
    fit_id: str,
    celery: CeleryDep,
    session: SessionDep,
    settings: SettingsDep,
    caller: CallerDep,
    body: CrossValidationCreate | None = None,
    idempotency_key: IdempotencyKey = None,
) -> JSONResponse:
    return respond(
        cross_validations.create(
            session,
            celery,
            fit_id,
            body or CrossValidationCreate(),
            caller.lab_id,
            settings.max_attempts,
            idempotency_key,
            quotas.policy(settings),
        )
    )


@router.get(
    "/v1/cross-validations",
    response_model=CrossValidationList,
    operation_id="list_cross_validations",
    summary="Your lab's cross-validations, newest first",
)
def list_cross_validations(
    session: SessionDep,
    caller: CallerDep,
    dataset: str | None = None,
    status: JobStatus | None = None,
    limit: Limit = 50,
    offset: Offset = 0,
) -> CrossValidationList:
    return cross_validations.page(session, caller.lab_id, limit, offset, dataset, status)


@router.get(
    "/v1/cross-validations/{cross_validation_id}",
    response_model=CrossValidationOut,
    operation_id="get_cross_validation",
    summary="A cross-validation: its folds' progress and, once all are fitted, the held-out "
    "log-likelihood of every trial and its sum",
    responses={404: PROBLEM},
)
def get_cross_validation(cross_validation_id: str, session: SessionDep, caller: CallerDep) -> CrossValidationOut:
    return cross_validations.get(session, caller.lab_id, cross_validation_id)


@router.post(
    "/v1/cross-validations/{cross_validation_id}/cancel",
    response_model=CrossValidationOut,
    operation_id="cancel_cross_validation",
    summary="Cancel a cross-validation and its folds",
    responses={404: PROBLEM},
)
def cancel_cross_validation(cross_validation_id: str, session: SessionDep, caller: CallerDep) -> CrossValidationOut:
    return cross_validations.cancel(session, caller.lab_id, cross_validation_id)
