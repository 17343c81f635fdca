"""Group fits: a hierarchical model over a dataset's subjects. Start one (202 + Location), poll it,
list them, cancel it, get its forest plot."""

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
from app.schemas.group_fits import GroupFitCreate, GroupFitList, GroupFitOut
from app.services import group_fits, quotas

router = APIRouter(tags=["group fits"])
LINKS = {
    "links": {
        "GetGroupFit": {"operationId": "get_group_fit", "parameters": {"group_fit_id": "$response.body#/id"}},
        "CancelGroupFit": {"operationId": "cancel_group_fit", "parameters": {"group_fit_id": "$response.body#/id"}},
    }
}


@router.post(
    "/v1/group-fits",
    status_code=202,
    response_model=GroupFitOut,
    operation_id="create_group_fit",
    summary="Fit a dataset's subjects as a group: each subject (or subject and condition) fitted as its "
    "own job, then the population's median, spread and condition effects and each subject's shrunk "
    "estimate",
    responses={202: LINKS, 404: PROBLEM, 409: PROBLEM, 422: PROBLEM, 429: PROBLEM},
)
def create_group_fit(
    body: GroupFitCreate,
    celery: CeleryDep,
    session: SessionDep,
    store: StoreDep,
    settings: SettingsDep,
    caller: CallerDep,
    idempotency_key: IdempotencyKey = None,
) -> JSONResponse:
    return respond(
        group_fits.create(
            session,
            celery,
            store,
            body,
            caller.lab_id,
            settings.max_attempts,
            settings.group_max_cells,
            idempotency_key,
            quotas.policy(settings),
        )
    )


@router.get(
    "/v1/group-fits",
    response_model=GroupFitList,
    operation_id="list_group_fits",
    summary="Your lab's group fits, newest first",
)
def list_group_fits(
    session: SessionDep,
    caller: CallerDep,
    dataset: str | None = None,
    status: JobStatus | None = None,
    limit: Limit = 50,
    offset: Offset = 0,
) -> GroupFitList:
    return group_fits.page(session, caller.lab_id, limit, offset, dataset, status)


@router.get(
    "/v1/group-fits/{group_fit_id}",
    response_model=GroupFitOut,
    operation_id="get_group_fit",
    summary="A group fit: its cells' progress and, once all are fitted, the population and each subject's "
    "shrunk estimate",
    responses={404: PROBLEM},
)
def get_group_fit(group_fit_id: str, session: SessionDep, caller: CallerDep) -> GroupFitOut:
    return group_fits.get(session, caller.lab_id, group_fit_id)


@router.post(
    "/v1/group-fits/{group_fit_id}/cancel",
    response_model=GroupFitOut,
    operation_id="cancel_group_fit",
    summary="Cancel a group fit and its cells",
    responses={404: PROBLEM},
)
def cancel_group_fit(group_fit_id: str, session: SessionDep, caller: CallerDep) -> GroupFitOut:
    return group_fits.cancel(session, caller.lab_id, group_fit_id)


@router.get(
    "/v1/group-fits/{group_fit_id}/plot",
    operation_id="get_group_fit_plot",
    summary="The group fit's forest plot: per component each subject's own estimate beside its shrunk one, "
    "and the population's median (PNG)",
    response_class=Response,
    responses={200: {"content": {"image/png": {}}}, 404: PROBLEM, 409: PROBLEM},
)
def get_group_fit_plot(group_fit_id: str, session: SessionDep, store: StoreDep, caller: CallerDep) -> Response:
    return Response(group_fits.plot(session, store, caller.lab_id, group_fit_id), media_type="image/png")
