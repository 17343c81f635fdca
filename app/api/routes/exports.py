"""A fit's results in the formats a lab's own tools read: ArviZ InferenceData as netCDF and the
per-trial table as Parquet, computed on first request and then served from the store
(app/services/exports.py; what they hold: docs/science/exports.md)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Response

from app.api.deps import CallerDep, SessionDep, StoreDep
from app.core.problems import PROBLEM_RESPONSE as PROBLEM
from app.services import exports

router = APIRouter(prefix="/v1/fits", tags=["exports"])
ERRORS: dict[int | str, dict[str, Any]] = {404: PROBLEM, 409: PROBLEM}


def _answer(export: exports.Export) -> Response:
    return Response(
        export.content,
        media_type=export.media_type,
        headers={
            "Content-Disposition": f'attachment; filename="{export.filename}"',
            "X-Cache": "hit" if export.cached else "miss",
        },
    )


@router.get(
    "/{fit_id}/inference-data",
    operation_id="get_fit_inference_data",
    response_class=Response,
    responses={200: {"content": {exports.MEDIA_TYPES[exports.INFERENCE_DATA]: {}}}, **ERRORS},
    summary="The fit as ArviZ InferenceData (netCDF), for arviz.waic and arviz.compare",
    description="One netCDF-4 file with the groups `posterior` (the parametric bootstrap's refits where "
    "the fit ran one, else the estimate θ̂ as one draw: a maximum likelihood fit has no posterior, and "
    "the group's `draws` attribute says which), `log_likelihood` (`trials`: each trial's log-likelihood "
    "at θ̂, one draw, the dataset's trial ids as the `trial` coordinate) and `constant_data` (θ̂, "
    "intervals, standard errors, fixed components, motor noise, trial lengths). Open it with "
    "`arviz.from_netcdf`. 409 until the fit has succeeded.",
)
def get_inference_data(fit_id: str, session: SessionDep, store: StoreDep, caller: CallerDep) -> Response:
    return _answer(exports.inference_data(session, store, caller.lab_id, fit_id))


@router.get(
    "/{fit_id}/trials.parquet",
    operation_id="get_fit_trials_table",
    response_class=Response,
    responses={200: {"content": {exports.MEDIA_TYPES[exports.TRIALS]: {}}}, **ERRORS},
    summary="The fit's per-trial table as Parquet",
    description="One row per trial of the fit, in its order: `trial` (the dataset's id), `log_likelihood` "
    "(at θ̂), `steps` (its recorded rows) and, where the fit has a goodness of fit, "
    "`expected_log_likelihood` (what the model's own simulated behaviour gives for as many rows), `z` and "
    "`misfit` (z below −3). 409 until the fit has succeeded.",
)
def get_trials_table(fit_id: str, session: SessionDep, store: StoreDep, caller: CallerDep) -> Response:
    return _answer(exports.trials_table(session, store, caller.lab_id, fit_id))
