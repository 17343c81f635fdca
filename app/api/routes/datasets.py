"""Datasets: upload (validated, converted to SI and the firefly frame, stored before 201), list, get, delete."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, File, Form, Query, Response, UploadFile
from fastapi.responses import JSONResponse

from app.api.deps import (
    CallerDep,
    IdempotencyKey,
    IngestPoolDep,
    Limit,
    Offset,
    SessionDep,
    SettingsDep,
    StoreDep,
    respond,
)
from app.core.problems import PROBLEM_RESPONSE as PROBLEM
from app.schemas.datasets import DatasetList, DatasetOut
from app.services import datasets, purge, quotas

router = APIRouter(prefix="/v1/datasets", tags=["datasets"])
# OpenAPI links: what a client (or a stateful fuzzer) can do next with a new dataset.
LINKS = {
    "links": {
        "GetDataset": {"operationId": "get_dataset", "parameters": {"dataset_id": "$response.body#/id"}},
        "DeleteDataset": {"operationId": "delete_dataset", "parameters": {"dataset_id": "$response.body#/id"}},
        "FitDataset": {"operationId": "create_fit", "requestBody": {"dataset": "$response.body#/id"}},
        "ListFitsOfDataset": {"operationId": "list_fits", "parameters": {"dataset": "$response.body#/id"}},
    }
}
EXAMPLE_CSV = (
    "trial,t,x,y,heading,v,w,action_v,action_w,target_x,target_y\n"
    "1,0.0,0,0,0,0,0,0.5,0,1.5,0.2\n1,0.1,0.1,0,0,1,0,0,0,1.5,0.2\n"
)

METADATA_HELP = (
    'JSON: {"name", "length_unit": "m"|"cm"|"mm", "angle_unit": "rad"|"deg", "time_unit": "s"|"ms", "dt", '
    '"world", "columns": {"their_name": "our_name" or null to drop}, "resample": "none"|"hold"|"linear" '
    '(to the ensemble\'s Δt), "position_tolerance" (m, with resampling; default 0.1), "filters": '
    '{"duration_s": [min, max], "min_target_distance": m, "rewarded_only": true, "conditions": [...], '
    '"last_fraction_of_session": f}}; world, filters and tolerances in SI units'
)


@router.post(
    "",
    status_code=201,
    response_model=DatasetOut,
    operation_id="create_dataset",
    summary="Upload trials (CSV, Parquet or JSON in the tidy format)",
    responses={
        201: LINKS,
        200: {"description": "the same content was uploaded before: that dataset", "model": DatasetOut, **LINKS},
        413: PROBLEM,
        422: PROBLEM,
        503: PROBLEM,
        507: PROBLEM,
    },
    openapi_extra={
        "requestBody": {
            "content": {
                "multipart/form-data": {
                    "encoding": {"file": {"contentType": "text/csv, application/vnd.apache.parquet, application/json"}}
                }
            }
        }
    },
)
def create_dataset(
    pool: IngestPoolDep,
    session: SessionDep,
    store: StoreDep,
    settings: SettingsDep,
    caller: CallerDep,
    file: Annotated[UploadFile, File(description="the trials: CSV, Parquet or JSON", examples=[EXAMPLE_CSV])],
    metadata: Annotated[str | None, Form(description=METADATA_HELP)] = None,
    idempotency_key: IdempotencyKey = None,
) -> JSONResponse:
    upload = datasets.Upload(file.file.read(), file.filename, file.content_type, metadata)
    return respond(
        datasets.create(
            session,
            store,
            pool,
            upload,
            caller.lab_id,
            settings.max_upload_rows,
            idempotency_key,
            quotas.policy(settings),
        )
    )


@router.get("", response_model=DatasetList, operation_id="list_datasets", summary="Your lab's datasets, newest first")
def list_datasets(
    session: SessionDep, settings: SettingsDep, caller: CallerDep, limit: Limit = 50, offset: Offset = 0
) -> DatasetList:
    return datasets.page(session, caller.lab_id, limit, offset)


@router.get("/{dataset_id}", response_model=DatasetOut, operation_id="get_dataset", responses={404: PROBLEM})
def get_dataset(dataset_id: str, session: SessionDep, caller: CallerDep) -> DatasetOut:
    return datasets.get(session, caller.lab_id, dataset_id)


PURGE_HELP = (
    "true: delete for good, with its fits, their files and the records naming them (audited); a "
    "job of it that still holds a worker is cancelled and the answer is 409 with Retry-After: send "
    "the request again. Works on a dataset deleted softly before. false (the default): soft delete"
)


@router.delete(
    "/{dataset_id}",
    status_code=204,
    operation_id="delete_dataset",
    responses={404: PROBLEM, 409: PROBLEM},
    summary="Delete a dataset and its fits (queued fits are cancelled, running ones asked to stop); "
    "with purge=true for good",
)
def delete_dataset(
    dataset_id: str,
    session: SessionDep,
    store: StoreDep,
    settings: SettingsDep,
    caller: CallerDep,
    purge_: Annotated[bool, Query(alias="purge", description=PURGE_HELP)] = False,
) -> Response:
    if purge_:
        purge.purge_dataset(session, store, caller.lab_id, dataset_id, caller.key_id, settings.heartbeat_seconds)
    else:
        datasets.delete(session, caller.lab_id, dataset_id)
    return Response(status_code=204)
