"""Datasets: an upload checked (in a pool process), deduplicated by content, stored and then
committed; listed, read, and deleted (softly, with their fits)."""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass

from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.core.ids import new_id
from app.db.orm import Dataset, utcnow
from app.db.repositories import Datasets
from app.ingest.metadata import metadata_from_form
from app.ingest.offload import IngestPool, IngestUnavailable
from app.ingest.pipeline import ingest
from app.ingest.problems import dataset_problem, unavailable_problem
from app.schemas.datasets import DatasetList, DatasetOut
from app.services import jobs as job_rows
from app.services import quotas
from app.services.idempotency import Answer, IdempotentRequest, remember, replay
from app.services.registry import default_spec_of_registry
from app.storage import keys
from app.storage.store import Store
from models.data.contract import DataContractError

CREATE_ENDPOINT = "POST /v1/datasets"


@dataclass(frozen=True)
class Upload:
    """An upload as the endpoint received it."""

    content: bytes
    filename: str | None
    content_type: str | None
    metadata: str | None  # the metadata form field, JSON text


def dataset_out(row: Dataset) -> DatasetOut:
    return DatasetOut(
        id=row.id,
        name=row.name,
        filename=row.filename,
        content_hash=row.content_hash,
        n_trials=row.n_trials,
        n_steps=row.n_steps,
        dt=row.dt,
        world=row.world,
        summary=row.summary,
        created_at=row.created_at,
        links={"self": f"/v1/datasets/{row.id}", "fits": f"/v1/fits?dataset={row.id}"},
    )


def _label(filename: str | None) -> str | None:
    """The uploaded file's name, kept only as a label: no folders, no control characters."""
    if not filename:
        return None
    name = re.split(r"[\\/]", filename)[-1]
    name = "".join(ch for ch in name if ch.isprintable())[:255]
    return name or None


def create(
    session: Session,
    store: Store,
    pool: IngestPool,
    upload: Upload,
    lab_id: str,
    max_rows: int,
    idempotency_key: str | None,
    rules: quotas.Policy,
) -> Answer:
    """201 with the new dataset, or 200 with the lab's dataset of the same content; 507 when its
    files would take the lab past its stored-bytes quota. The files are stored before the row
    commits: a crash in between leaves only an orphan folder (cleanup)."""
    meta = metadata_from_form(upload.metadata)
    request = IdempotentRequest(
        lab_id,
        CREATE_ENDPOINT,
        idempotency_key,
        hashlib.sha256(upload.content + b"\0" + (upload.metadata or "").encode()).hexdigest(),
    )
    replayed = replay(session, request)
    if replayed is not None:
        return replayed
    spec = default_spec_of_registry(session)
    try:
        # In a pool process (app.ingest.offload): checking the upload holds the GIL for its whole run.
        ingested = pool.run(ingest, upload.content, upload.filename, upload.content_type, max_rows, meta, spec)
    except DataContractError as e:
        raise dataset_problem(e) from None
    except IngestUnavailable as e:
        raise unavailable_problem(e) from None
    repo = Datasets(session, lab_id)
    existing = repo.by_content(ingested.digest)
    if existing is not None:
        return _existing(existing)
    quotas.check_stored(session, store, lab_id, rules, len(ingested.canonical) + len(upload.content))
    row = Dataset(
        id=new_id(),
        lab_id=lab_id,
        name=meta.name,
        filename=_label(upload.filename),
        content_hash=ingested.digest,
        n_trials=ingested.summary["n_trials"],
        n_steps=ingested.summary["n_steps"],
        dt=ingested.dt,
        world=ingested.world,
        declared=json.loads(meta.model_dump_json()),
        summary=ingested.summary,
    )
    store.put(keys.dataset_canonical_key(row.id), ingested.canonical)
    store.put(keys.dataset_upload_key(row.id), upload.content)
    session.add(row)
    try:
        session.flush()
        answer = Answer(201, json.loads(dataset_out(row).model_dump_json()), f"/v1/datasets/{row.id}")
        remember(session, request, answer)
        session.commit()
    except IntegrityError:  # a concurrent upload of the same content won
        session.rollback()
        store.delete_prefix(keys.dataset_prefix(row.id))
        existing = repo.by_content(ingested.digest)
        if existing is None:
            raise
        return _existing(existing)
    except BaseException:
        session.rollback()
        store.delete_prefix(keys.dataset_prefix(row.id))
        raise
    return answer


def _existing(row: Dataset) -> Answer:
    return Answer(200, json.loads(dataset_out(row).model_dump_json()), f"/v1/datasets/{row.id}")


def page(session: Session, lab_id: str, limit: int, offset: int) -> DatasetList:
    rows, total = Datasets(session, lab_id).page(limit, offset)
    return DatasetList(items=[dataset_out(r) for r in rows], total=total, limit=limit, offset=offset)


def get(session: Session, lab_id: str, dataset_id: str) -> DatasetOut:
    return dataset_out(Datasets(session, lab_id).get(dataset_id))


def delete(session: Session, lab_id: str, dataset_id: str) -> None:
    """Soft: the dataset and its fits disappear; every job of it still to end (fits, group fits,
    recovery checks, beliefs, designs, with their children) is cancelled, running ones asked to stop."""
    datasets = Datasets(session, lab_id)
    row = datasets.get(dataset_id)
    now = utcnow()
    for job in datasets.unfinished_jobs(row, job_rows.TERMINAL):
        job_rows.cancel(session, job)
    datasets.soft_delete(row, now)
    session.commit()
