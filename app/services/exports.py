"""A fit's results in the formats a lab's own tools read (docs/api.md#exports): the fit as ArviZ
InferenceData in one netCDF file (`GET /v1/fits/{id}/inference-data`: what `arviz.waic` and
`arviz.compare` read) and its per-trial table as Parquet (`GET /v1/fits/{id}/trials.parquet`).

Both are computed from the fit's stored result and its dataset's trials (their ids and lengths, in
the fit's order: models.data.trials.from_columns, as the worker loads them) on first request, by
models.inference.inference_data, and then served from the store under the fit's folder
(`fits/<id>/exports/`), so a purge of the fit removes them with the rest. What the groups and
columns mean: docs/science/exports.md.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.core.problems import Problem, not_found
from app.db.orm import Job
from app.ingest.canonical import load_canonical, subject_rows
from app.services import jobs as job_rows
from app.services.beliefs import table_parquet
from app.services.registry import spec_of, version_of_fit
from app.storage import keys
from app.storage.store import Store

INFERENCE_DATA, TRIALS = keys.EXPORTS
MEDIA_TYPES = {INFERENCE_DATA: "application/x-netcdf", TRIALS: "application/vnd.apache.parquet"}


@dataclass(frozen=True)
class Export:
    content: bytes
    media_type: str
    filename: str  # for Content-Disposition
    cached: bool  # served from the store (else computed by this request)


def inference_data(session: Session, store: Store, lab_id: str, fit_id: str) -> Export:
    """The fit as ArviZ InferenceData (netCDF): its groups are models.inference.inference_data's."""

    def build(job: Job) -> bytes:
        from models.inference.inference_data import netcdf_bytes, to_inference_data

        assert job.result is not None  # succeeded
        ids, steps = _trials(store, job)
        spec = spec_of(version_of_fit(session, job))
        return netcdf_bytes(to_inference_data(job.result, spec, ids, steps, fit_id=job.id, dataset_id=job.dataset_id))

    return _export(session, store, lab_id, fit_id, INFERENCE_DATA, build)


def trials_table(session: Session, store: Store, lab_id: str, fit_id: str) -> Export:
    """The fit's per-trial table (Parquet): trial, log_likelihood, steps and, where the fit has a
    goodness of fit, expected_log_likelihood, z and misfit."""

    def build(job: Job) -> bytes:
        from models.inference.inference_data import trial_table

        assert job.result is not None  # succeeded
        ids, steps = _trials(store, job)
        return table_parquet(trial_table(job.result, ids, steps))

    return _export(session, store, lab_id, fit_id, TRIALS, build)


def _export(
    session: Session, store: Store, lab_id: str, fit_id: str, name: str, build: Callable[[Job], bytes]
) -> Export:
    from models.inference.inference_data import ExportError

    job = job_rows.succeeded_fit(session, lab_id, fit_id, "its exports are computed once it has succeeded")
    key = keys.export_key(job.id, name)
    cached = store.exists(key)
    if cached:
        content = store.get(key)
    else:
        try:
            content = build(job)
        except ExportError as e:
            raise Problem(
                404, "Export unavailable", f"this fit cannot be exported: {e}", slug="export-unavailable"
            ) from None
        store.put(key, content)
        if session.scalar(select(Job.id).where(Job.id == job.id)) is None:
            # purged while this request computed (app.services.purge): what it wrote goes too
            store.delete_prefix(keys.fit_prefix(job.id))
            raise not_found("fit")
    return Export(content, MEDIA_TYPES[name], f"fit-{job.id}-{name}", cached)


def _trials(store: Store, job: Job) -> tuple[list[Any], list[int]]:
    """The ids and lengths (recorded rows) of the fit's trials, in the order it fitted them (a
    per-subject fit: its subject's)."""
    from models.data.trials import from_columns

    assert job.dataset_id is not None  # a fit is always of a dataset; purged with it
    columns = load_canonical(store.get(keys.dataset_canonical_key(job.dataset_id)))
    trials = from_columns(subject_rows(columns, (job.options or {}).get("subject")))
    return list(trials.ids), [int(n) for n in trials.lengths.tolist()]
