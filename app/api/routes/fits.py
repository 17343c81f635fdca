"""Fits: start one (202 + Location), or one per subject of a dataset as a group; poll them, list
them, compare them, cancel them."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Response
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
from app.schemas.fits import FitComparisonOut, FitCreate, FitGroupOut, FitList, FitOut
from app.services import fits, purge, quotas

router = APIRouter(prefix="/v1/fits", tags=["fits"])
LINKS = {
    "links": {  # OpenAPI links: what a client can do next with a new fit
        "GetFit": {"operationId": "get_fit", "parameters": {"fit_id": "$response.body#/id"}},
        "CancelFit": {"operationId": "cancel_fit", "parameters": {"fit_id": "$response.body#/id"}},
    }
}


@router.post(
    "",
    status_code=202,
    response_model=FitOut | FitGroupOut,
    operation_id="create_fit",
    summary="Start a fit of a dataset with an ensemble (or, with per_subject, one fit per subject)",
    responses={202: LINKS, 404: PROBLEM, 409: PROBLEM, 422: PROBLEM},
)
def create_fit(
    body: FitCreate,
    celery: CeleryDep,
    session: SessionDep,
    settings: SettingsDep,
    caller: CallerDep,
    idempotency_key: IdempotencyKey = None,
) -> JSONResponse:
    return respond(
        fits.create(
            session, celery, body, caller.lab_id, settings.max_attempts, idempotency_key, quotas.policy(settings)
        )
    )


@router.get(
    "",
    response_model=FitList,
    operation_id="list_fits",
    summary="Your lab's fits, newest first",
    description="Items carry their result without the trace, per-trial log-likelihoods and "
    "correlation matrix; GET /v1/fits/{id} has everything.",
)
def list_fits(
    session: SessionDep,
    caller: CallerDep,
    dataset: str | None = None,
    status: JobStatus | None = None,
    limit: Limit = 50,
    offset: Offset = 0,
) -> FitList:
    return fits.page(session, caller.lab_id, limit, offset, dataset, status)


@router.get(
    "/compare",
    response_model=FitComparisonOut,
    operation_id="compare_fits",
    summary="θ̂ with 90 % intervals side by side: the fits of a per-subject group, or the fits named",
    responses={404: PROBLEM, 422: PROBLEM},
)
def compare_fits(
    session: SessionDep,
    caller: CallerDep,
    group: str | None = Query(None, description="the group id of a per-subject fit request"),
    ids: str | None = Query(None, max_length=100 * 40, description="fit ids, comma-separated"),
) -> FitComparisonOut:
    return fits.compare(session, caller.lab_id, group, ids)


@router.get("/{fit_id}", response_model=FitOut, operation_id="get_fit", responses={404: PROBLEM})
def get_fit(fit_id: str, session: SessionDep, caller: CallerDep) -> FitOut:
    return fits.get(session, caller.lab_id, fit_id)


@router.post(
    "/{fit_id}/cancel",
    response_model=FitOut,
    operation_id="cancel_fit",
    responses={404: PROBLEM},
    summary="Cancel a fit: a queued one at once, a running one between EM iterations",
)
def cancel_fit(fit_id: str, session: SessionDep, caller: CallerDep) -> FitOut:
    return fits.cancel(session, caller.lab_id, fit_id)


PURGE_HELP = (
    "true: delete for good, with its child jobs, the jobs derived from it (its beliefs), every file "
    "under its folder (result, report, surfaces, beliefs) and the records naming it (audited); while "
    "a job of it holds a worker it is cancelled and the answer is 409 with Retry-After: send the "
    "request again. Works on a fit deleted softly before. false (the default): soft delete"
)


@router.delete(
    "/{fit_id}",
    status_code=204,
    operation_id="delete_fit",
    responses={404: PROBLEM, 409: PROBLEM},
    summary="Delete a fit (a queued one is cancelled, a running one asked to stop); with purge=true for good",
)
def delete_fit(
    fit_id: str,
    session: SessionDep,
    store: StoreDep,
    settings: SettingsDep,
    caller: CallerDep,
    purge_: Annotated[bool, Query(alias="purge", description=PURGE_HELP)] = False,
) -> Response:
    if purge_:
        purge.purge_fit(session, store, caller.lab_id, fit_id, caller.key_id, settings.heartbeat_seconds)
    else:
        fits.delete(session, caller.lab_id, fit_id)
    return Response(status_code=204)
