"""Datasets: upload (validated, converted to SI and the firefly frame, stored before 201), list, get, delete."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, File, Form, Response, UploadFile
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
from app.services import datasets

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
        datasets.create(session, store, pool, upload, caller.lab_id, settings.max_upload_rows, idempotency_key)
    )


@router.get("", response_model=DatasetList, operation_id="list_datasets", summary="Your lab's datasets, newest first")
def list_datasets(
    session: SessionDep, settings: SettingsDep, caller: CallerDep, limit: Limit = 50, offset: Offset = 0
) -> DatasetList:
    return datasets.page(session, caller.lab_id, limit, offset)


@router.get("/{dataset_id}", response_model=DatasetOut, operation_id="get_dataset", responses={404: PROBLEM})
def get_dataset(dataset_id: str, session: SessionDep, caller: CallerDep) -> DatasetOut:
    return datasets.get(session, caller.lab_id, dataset_id)


@router.delete(
    "/{dataset_id}",
    status_code=204,
    operation_id="delete_dataset",
    responses={404: PROBLEM},
    summary="Delete a dataset and its fits (queued fits are cancelled, running ones asked to stop)",
)
def delete_dataset(dataset_id: str, session: SessionDep, caller: CallerDep) -> Response:
    datasets.delete(session, caller.lab_id, dataset_id)
    return Response(status_code=204)
