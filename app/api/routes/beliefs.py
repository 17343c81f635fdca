"""A fit's beliefs per time step: computed by a job on first request (202 + Location to poll),
then served from the store as CSV, Parquet or (for a dataset uploaded as NWB) NWB
(app/services/beliefs.py)."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, Query, Request, Response
from fastapi.responses import JSONResponse

from app.api.deps import CallerDep, CeleryDep, SessionDep, SettingsDep, StoreDep
from app.core.problems import PROBLEM_RESPONSE as PROBLEM
from app.schemas.beliefs import BeliefsPending
from app.services import beliefs, quotas
from app.services.beliefs import MAX_TRIALS_QUERY, RETRY_AFTER_S

router = APIRouter(prefix="/v1/fits", tags=["beliefs"])
RESPONSES: dict[int | str, dict[str, Any]] = {
    200: {"content": {media: {} for media in beliefs.MEDIA_TYPES.values()}, "description": "The table"},
    202: {
        "model": BeliefsPending,
        "description": "Being computed: poll the Location (this URL) after Retry-After seconds",
        "headers": {
            "Location": {"description": "the URL to poll", "schema": {"type": "string"}},
            "Retry-After": {"description": "seconds to wait before polling", "schema": {"type": "integer"}},
        },
    },
    404: PROBLEM,
    409: PROBLEM,
    422: PROBLEM,
    429: PROBLEM,
    500: PROBLEM,
}


@router.get(
    "/{fit_id}/beliefs",
    operation_id="get_fit_beliefs",
    response_class=Response,
    responses=RESPONSES,
    summary="The agent's beliefs per trial and time step under θ̂ (computed once, then cached)",
    description="One row per trial and recorded step: the belief averaged over the posterior of the "
    "agent's unobserved observations (believed position relative to the target, heading, speeds, "
    "their variances, believed distance and bearing to the target), its spread across the posterior "
    "draws, the predicted mean action and the recorded action's residual (columns: "
    "docs/science/belief.md). The first request starts the computation and answers 202; poll until "
    "200. A failed computation answers 500 with its error; `retry=true` starts it again. "
    "`format=nwb` (a dataset uploaded as NWB only): the upload with the table added as the "
    "processing module `irc_beliefs`.",
)
def get_beliefs(
    fit_id: str,
    request: Request,
    session: SessionDep,
    store: StoreDep,
    celery: CeleryDep,
    settings: SettingsDep,
    caller: CallerDep,
    format: Literal["csv", "parquet", "nwb"] = "csv",
    trials: Annotated[
        str | None,
        Query(
            max_length=MAX_TRIALS_QUERY,
            description="trial ids as in the dataset, comma-separated (default: every trial of the fit)",
        ),
    ] = None,
    retry: Annotated[bool, Query(description="start the computation again after it failed")] = False,
) -> Response:
    out = beliefs.beliefs(
        session,
        store,
        celery,
        caller.lab_id,
        fit_id,
        format,
        trials,
        retry,
        settings.beliefs_particles,
        settings.max_attempts,
        quotas.policy(settings),
    )
    if isinstance(out, beliefs.Pending):
        body = BeliefsPending.model_validate(
            {"status": out.status, "progress": out.progress, "fit": fit_id, "job": out.job_id}
        )
        # The same URL to poll, without retry: a poll of a job that failed again must not restart it.
        url = request.url.remove_query_params("retry")
        location = url.path + (f"?{url.query}" if url.query else "")
        return JSONResponse(
            body.model_dump(mode="json"),
            status_code=202,
            headers={"Location": location, "Retry-After": str(RETRY_AFTER_S)},
        )
    return Response(
        out.content,
        media_type=out.media_type,
        headers={"Content-Disposition": f'attachment; filename="{out.filename}"'},
    )
