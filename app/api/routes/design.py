"""A fit's experiment design: which trials to run next (candidate target distance × bearing, ranked
by how much they would shrink each interval), computed by a job on first request (202 + Location
to poll), then served from the store as JSON or as a figure (app/services/design.py)."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Query, Request, Response
from fastapi.responses import JSONResponse

from app.api.deps import CallerDep, CeleryDep, SessionDep, SettingsDep, StoreDep
from app.core.problems import PROBLEM_RESPONSE as PROBLEM
from app.schemas.design import DesignOut, DesignPending
from app.services import design, quotas
from app.services.design import DEFAULT_PER_CANDIDATE, MAX_CELLS, MAX_LIST_QUERY, PER_CANDIDATE, RETRY_AFTER_S

router = APIRouter(prefix="/v1/fits", tags=["design"])
PENDING: dict[str, Any] = {
    "model": DesignPending,
    "description": "Being computed: poll the Location (this URL) after Retry-After seconds",
    "headers": {
        "Location": {"description": "the URL to poll", "schema": {"type": "string"}},
        "Retry-After": {"description": "seconds to wait before polling", "schema": {"type": "integer"}},
    },
}
ERRORS: dict[int | str, dict[str, Any]] = {404: PROBLEM, 409: PROBLEM, 422: PROBLEM, 429: PROBLEM, 500: PROBLEM}
DESCRIPTION = (
    "For each candidate trial type (a target distance × bearing of the grid) the information one trial "
    "of it adds about θ at the fit's estimate, from trials simulated by the fitted agent; per candidate "
    "and parameter `interval_ratio`, the 90 % interval's width after as many more trials of the type as "
    "were recorded over its width now (lower is better); per parameter the best and worst type and the "
    "trials of the best (and of the recorded mix) that would halve the interval (null: none would, the "
    "uncertainty lies between the ensemble's networks). The first request for a grid starts the "
    "computation and answers 202; poll until 200. A failed computation answers 500 with its error; "
    "`retry=true` starts it again. The grid: distances within the task's target distances, bearings "
    f"within ± its target angle, at most {MAX_CELLS} cells (default: 5 × 5 over the task's range)."
)


def _ask(
    fit_id: str,
    request: Request,
    session: SessionDep,
    store: StoreDep,
    celery: CeleryDep,
    settings: SettingsDep,
    caller: CallerDep,
    distances: str | None,
    bearings: str | None,
    per_candidate: int,
    retry: bool,
    figure: bool,
) -> DesignOut | design.Figure | JSONResponse:
    out = design.design(
        session,
        store,
        celery,
        caller.lab_id,
        fit_id,
        distances,
        bearings,
        per_candidate,
        retry,
        settings.design_particles,
        settings.max_attempts,
        quotas.policy(settings),
        figure=figure,
    )
    if not isinstance(out, design.Pending):
        return out
    body = DesignPending.model_validate(
        {"status": out.status, "progress": out.progress, "fit": fit_id, "job": out.job_id}
    )
    # The same URL to poll, without retry: a poll of a job that failed again must not restart it.
    # The query as it was sent otherwise (its lists' commas kept as they came).
    query = "&".join(p for p in request.url.query.split("&") if p and p.partition("=")[0] != "retry")
    location = request.url.path + (f"?{query}" if query else "")
    return JSONResponse(
        body.model_dump(mode="json"), status_code=202, headers={"Location": location, "Retry-After": str(RETRY_AFTER_S)}
    )


Distances = Annotated[
    str | None,
    Query(
        max_length=MAX_LIST_QUERY,
        description="candidate target distances (m), comma-separated (default: 5 evenly over the task's range)",
    ),
]
Bearings = Annotated[
    str | None,
    Query(
        max_length=MAX_LIST_QUERY,
        description="candidate target bearings (degrees, + to the left), comma-separated (default: 5 evenly "
        "over ± the task's target angle)",
    ),
]
PerCandidate = Annotated[
    int, Query(ge=PER_CANDIDATE[0], le=PER_CANDIDATE[1], description="trials simulated per candidate type")
]
Retry = Annotated[bool, Query(description="start the computation again after it failed")]


@router.get(
    "/{fit_id}/design",
    operation_id="get_fit_design",
    response_model=DesignOut,
    responses={202: PENDING, **ERRORS},
    summary="Which trials to run next: candidate trial types ranked by how much they shrink each interval",
    description=DESCRIPTION,
)
def get_design(
    fit_id: str,
    request: Request,
    session: SessionDep,
    store: StoreDep,
    celery: CeleryDep,
    settings: SettingsDep,
    caller: CallerDep,
    distances: Distances = None,
    bearings: Bearings = None,
    per_candidate: PerCandidate = DEFAULT_PER_CANDIDATE,
    retry: Retry = False,
) -> Any:
    return _ask(
        fit_id, request, session, store, celery, settings, caller, distances, bearings, per_candidate, retry, False
    )


@router.get(
    "/{fit_id}/design.png",
    operation_id="get_fit_design_plot",
    response_class=Response,
    responses={200: {"content": {"image/png": {}}, "description": "The figure"}, 202: PENDING, **ERRORS},
    summary="The design as a figure: per free parameter, interval_ratio over distance × bearing",
    description="One heatmap per free parameter of `interval_ratio` (lower is better) over the grid, the best "
    "cell marked, the title giving the trials of the best type that would halve the interval. The same "
    "query and the same computation as GET /v1/fits/{id}/design: 202 until it is done.",
)
def get_design_plot(
    fit_id: str,
    request: Request,
    session: SessionDep,
    store: StoreDep,
    celery: CeleryDep,
    settings: SettingsDep,
    caller: CallerDep,
    distances: Distances = None,
    bearings: Bearings = None,
    per_candidate: PerCandidate = DEFAULT_PER_CANDIDATE,
    retry: Retry = False,
) -> Response:
    out = _ask(
        fit_id, request, session, store, celery, settings, caller, distances, bearings, per_candidate, retry, True
    )
    if isinstance(out, design.Figure):
        return Response(
            out.content, media_type="image/png", headers={"Content-Disposition": f'inline; filename="{out.filename}"'}
        )
    assert isinstance(out, JSONResponse)
    return out
