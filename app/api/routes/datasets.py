"""Datasets: upload (validated, converted to SI and the firefly frame, stored before 201), list, get, delete."""

from __future__ import annotations

import hashlib
import json
import re
from typing import Annotated

from fastapi import APIRouter, File, Form, Request, Response, UploadFile
from fastapi.responses import JSONResponse
from pydantic import ValidationError
from sqlalchemy import update
from sqlalchemy.exc import IntegrityError

from app import jobs as job_rows
from app.deps import CallerDep, IdempotencyKey, Limit, Offset, SessionDep, SettingsDep, StoreDep
from app.idempotency import remember, replay
from app.ingest import DatasetMetadata, IngestError
from app.offload import IngestUnavailable, ingest
from app.orm import Dataset, Job, new_id, utcnow
from app.problems import Problem
from app.registry import default_spec_of_registry
from app.repositories import Datasets, Jobs
from app.schemas import DatasetList, DatasetOut

router = APIRouter(prefix="/v1/datasets", tags=["datasets"])
PROBLEM = {"content": {"application/problem+json": {}}}
# OpenAPI links: what a client (or a stateful fuzzer) can do next with a new dataset.
LINKS = {"links": {
    "GetDataset": {"operationId": "get_dataset", "parameters": {"dataset_id": "$response.body#/id"}},
    "DeleteDataset": {"operationId": "delete_dataset", "parameters": {"dataset_id": "$response.body#/id"}},
    "FitDataset": {"operationId": "create_fit", "requestBody": {"dataset": "$response.body#/id"}},
    "ListFitsOfDataset": {"operationId": "list_fits", "parameters": {"dataset": "$response.body#/id"}},
}}
EXAMPLE_CSV = ("trial,t,x,y,heading,v,w,action_v,action_w,target_x,target_y\n"
               "1,0.0,0,0,0,0,0,0.5,0,1.5,0.2\n1,0.1,0.1,0,0,1,0,0,0,1.5,0.2\n")

METADATA_HELP = (
    'JSON: {"name", "length_unit": "m"|"cm"|"mm", "angle_unit": "rad"|"deg", "time_unit": "s"|"ms", "dt", '
    '"world", "columns": {"their_name": "our_name" or null to drop}, "resample": "none"|"hold"|"linear" '
    '(to the ensemble\'s Δt), "position_tolerance" (m, with resampling; default 0.1), "filters": '
    '{"duration_s": [min, max], "min_target_distance": m, "rewarded_only": true, "conditions": [...], '
    '"last_fraction_of_session": f}}; world, filters and tolerances in SI units')


def dataset_out(row: Dataset) -> DatasetOut:
    return DatasetOut(id=row.id, name=row.name, filename=row.filename, content_hash=row.content_hash,
                      n_trials=row.n_trials, n_steps=row.n_steps, dt=row.dt, world=row.world, summary=row.summary,
                      created_at=row.created_at, links={"self": f"/v1/datasets/{row.id}",
                                                        "fits": f"/v1/fits?dataset={row.id}"})


def _label(filename: str | None) -> str | None:
    """The uploaded file's name, kept only as a label: no folders, no control characters."""
    if not filename:
        return None
    name = re.split(r"[\\/]", filename)[-1]
    name = "".join(ch for ch in name if ch.isprintable())[:255]
    return name or None


def _metadata(text: str | None) -> DatasetMetadata:
    if text is None or text.strip() in ("", "null"):  # absent, empty or JSON null: nothing declared
        return DatasetMetadata()
    try:
        return DatasetMetadata.model_validate_json(text)
    except ValidationError as e:
        errors = [{"field": "metadata." + ".".join(str(p) for p in err["loc"]) if err["loc"] else "metadata",
                   "message": err["msg"].removeprefix("Value error, ")} for err in e.errors()]
        raise Problem(422, "Invalid metadata", "; ".join(f"{x['field']}: {x['message']}" for x in errors[:5]),
                      slug="invalid-metadata", errors=errors) from None


@router.post("", status_code=201, response_model=DatasetOut, operation_id="create_dataset",
             summary="Upload trials (CSV, Parquet or JSON in the tidy format)",
             responses={201: LINKS, 200: {"description": "the same content was uploaded before: that dataset",
                                          "model": DatasetOut, **LINKS}, 413: PROBLEM, 422: PROBLEM,
                        503: PROBLEM},
             openapi_extra={"requestBody": {"content": {"multipart/form-data": {"encoding": {"file": {
                 "contentType": "text/csv, application/vnd.apache.parquet, application/json"}}}}}})
def create_dataset(request: Request, response: Response, session: SessionDep, store: StoreDep,
                   settings: SettingsDep, caller: CallerDep,
                   file: Annotated[UploadFile, File(description="the trials: CSV, Parquet or JSON",
                                                    examples=[EXAMPLE_CSV])],
                   metadata: Annotated[str | None, Form(description=METADATA_HELP)] = None,
                   idempotency_key: IdempotencyKey = None):
    content = file.file.read()
    meta = _metadata(metadata)
    request_sha = hashlib.sha256(content + b"\0" + (metadata or "").encode()).hexdigest()
    replayed = replay(session, caller.lab_id, "POST /v1/datasets", idempotency_key, request_sha)
    if replayed is not None:
        return replayed
    spec = default_spec_of_registry(session)
    try:
        # In a pool process (app.offload): checking the upload holds the GIL for its whole run.
        ingested = request.app.state.ingest.run(ingest, content, file.filename, file.content_type,
                                                settings.max_upload_rows, meta, spec)
    except IngestError as e:
        raise Problem(422, "Invalid dataset", str(e), slug=e.code, row=e.row, column=e.column,
                      field=e.field) from None
    except IngestUnavailable as e:
        raise Problem(503, "Service unavailable", f"{e}; nothing was stored, retry shortly",
                      slug="ingest-unavailable", headers={"Retry-After": "1"}) from None
    digest = ingested.digest
    repo = Datasets(session, caller.lab_id)
    existing = repo.by_content(digest)
    if existing is not None:
        return _existing(existing)
    row = Dataset(id=new_id(), lab_id=caller.lab_id, name=meta.name, filename=_label(file.filename),
                  content_hash=digest, n_trials=ingested.summary["n_trials"], n_steps=ingested.summary["n_steps"],
                  dt=ingested.dt, world=ingested.world, declared=json.loads(meta.model_dump_json()),
                  summary=ingested.summary)
    prefix = f"datasets/{row.id}"
    # Files first, then the row: a crash in between leaves only an orphan folder, which cleanup removes.
    store.put(f"{prefix}/canonical.csv", ingested.canonical)
    store.put(f"{prefix}/upload", content)
    session.add(row)
    try:
        session.flush()
        body = json.loads(dataset_out(row).model_dump_json())
        remember(session, caller.lab_id, "POST /v1/datasets", idempotency_key, request_sha, 201, body,
                 f"/v1/datasets/{row.id}")
        session.commit()
    except IntegrityError:  # a concurrent upload of the same content won
        session.rollback()
        store.delete_prefix(prefix)
        existing = repo.by_content(digest)
        if existing is None:
            raise
        return _existing(existing)
    except BaseException:
        session.rollback()
        store.delete_prefix(prefix)
        raise
    response.headers["Location"] = f"/v1/datasets/{row.id}"
    return body


def _existing(row: Dataset) -> JSONResponse:
    return JSONResponse(json.loads(dataset_out(row).model_dump_json()), status_code=200,
                        headers={"Location": f"/v1/datasets/{row.id}"})


@router.get("", response_model=DatasetList, operation_id="list_datasets", summary="Your lab's datasets, newest first")
def list_datasets(session: SessionDep, settings: SettingsDep, caller: CallerDep,
                  limit: Limit = 50, offset: Offset = 0):
    rows, total = Datasets(session, caller.lab_id).page(limit, offset)
    return DatasetList(items=[dataset_out(r) for r in rows], total=total, limit=limit, offset=offset)


@router.get("/{dataset_id}", response_model=DatasetOut, operation_id="get_dataset", responses={404: PROBLEM})
def get_dataset(dataset_id: str, session: SessionDep, caller: CallerDep):
    return dataset_out(_dataset(session, caller, dataset_id))


def _dataset(session, caller, dataset_id: str) -> Dataset:
    return Datasets(session, caller.lab_id).get(dataset_id)


@router.delete("/{dataset_id}", status_code=204, operation_id="delete_dataset", responses={404: PROBLEM},
               summary="Delete a dataset and its fits (queued fits are cancelled, running ones asked to stop)")
def delete_dataset(dataset_id: str, session: SessionDep, caller: CallerDep):
    row = _dataset(session, caller, dataset_id)
    now = utcnow()
    fits, _ = Jobs(session, caller.lab_id, "fit").page(10_000, 0, dataset=row.id)
    for job in fits:
        if job.status not in job_rows.TERMINAL:
            job_rows.cancel(session, job)
    session.execute(update(Job).where(Job.dataset_id == row.id, Job.lab_id == caller.lab_id)
                    .values(deleted_at=now))
    session.execute(update(Dataset).where(Dataset.id == row.id).values(deleted_at=now))
    session.commit()
    return Response(status_code=204)
