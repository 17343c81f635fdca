"""A fit's beliefs per time step (GET /v1/fits/{id}/beliefs): the agent's belief under θ̂ at every
step of every trial, averaged over the posterior of its unobserved observations, with its spread
across the posterior draws, the predicted action and its residual (models/inference/beliefs.py;
the columns: docs/science/belief.md).

The table is computed once per fit by a job of kind `beliefs` (worker/beliefs.py) and cached in
the artifact store under the fit's folder (`fits/<id>/beliefs.parquet`; for a dataset uploaded as
NWB also `beliefs.nwb`, the upload with the table added), so a purge of the fit removes it too.
Until the table is there a request answers 202 with the job's status and progress (the same URL
to poll); each fit has at most one such job queued or running, whoever asks. A failed job is
answered as a problem with its error, until a request with `retry=true` starts another. Every
format is served from the Parquet table, filtered to the trials asked for.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np
from celery import Celery
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.core.problems import Problem
from app.db.orm import Job
from app.db.repositories import Jobs
from app.ingest.canonical import load_canonical, subject_rows
from app.services import jobs as job_rows
from app.services import quotas
from app.storage import keys
from app.storage.store import Store

KIND = "beliefs"
FORMATS = ("csv", "parquet", "nwb")
MEDIA_TYPES = {
    "csv": "text/csv; charset=utf-8",
    "parquet": "application/vnd.apache.parquet",
    "nwb": "application/x-nwb",
}
RETRY_AFTER_S = 2  # what a 202 asks the client to wait before it polls again
MAX_TRIALS_ASKED = 1000  # trial ids one request may name
# Characters of the trials parameter: the request line must stay within what the HTTP server reads
# (uvicorn's h11 refuses a head over 16 KiB before any route sees it).
MAX_TRIALS_QUERY = 8000
MAX_TRIAL_ID = 100  # characters of one trial id
NWB_MODULE = "irc_beliefs"  # the processing module the NWB export adds
HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"  # an upload that starts so was read as NWB (app/ingest/formats.py)
ENDPOINT = "GET /v1/fits/{id}/beliefs"


@dataclass(frozen=True)
class Table:
    """The table (or the NWB file) to send."""

    content: bytes
    media_type: str
    filename: str


@dataclass(frozen=True)
class Pending:
    """The job computing the table: its status (queued or running) and progress."""

    job_id: str
    status: str
    progress: dict[str, Any] | None


def beliefs(
    session: Session,
    store: Store,
    celery: Celery,
    lab_id: str,
    fit_id: str,
    fmt: str,
    trials: str | None,
    retry: bool,
    particles: int,
    max_attempts: int,
    rules: quotas.Policy | None = None,
) -> Table | Pending:
    """The fit's belief table in `fmt` (only the `trials` named, comma-separated, where given),
    or the job computing it (started here when there is none, or, with `retry`, when it failed;
    a new job counts against the lab's active-jobs quota under `rules`, as a fit does)."""
    fit = Jobs(session, lab_id, "fit").get(fit_id)  # another lab's id, or a made-up one: 404
    wanted = parse_trials(trials)
    if fmt not in FORMATS:  # the route's type says so already; the service stands on its own
        raise _invalid(f"format must be one of {', '.join(FORMATS)}", "format")
    job_rows.require_succeeded(fit, "its beliefs are computed once it has succeeded")
    assert fit.dataset_id is not None  # a fit is always of a dataset
    if fmt == "nwb":
        if not from_nwb(store, fit.dataset_id):
            raise _invalid("nwb not offered for this dataset: it was not uploaded as NWB", "format")
        if wanted is not None:
            raise _invalid("the NWB file holds every trial; leave trials out with format=nwb", "trials")
    cached = store.exists(keys.beliefs_key(fit.id, "parquet"))
    if wanted is not None:
        _check_trials(wanted, _fit_trial_ids(store, fit, cached))
    if cached:
        return _serve(session, store, fit, fmt, wanted)
    job = _job_for(session, store, celery, fit, retry, particles, max_attempts, rules)
    if job.status == "succeeded":  # it finished since the look at the store above
        return _serve(session, store, fit, fmt, wanted)
    if job.status == "failed":
        raise job_rows.failed_job_problem(
            job, "Beliefs", "beliefs-failed", "send the request again with retry=true to compute them again"
        )
    return Pending(job.id, job.status, job.progress)


# -- the request ------------------------------------------------------------------------------------


def _invalid(detail: str, field: str) -> Problem:
    return Problem(422, "Invalid beliefs request", detail, slug="invalid-beliefs-request", field=field)


def parse_trials(text: str | None) -> list[str] | None:
    """The trial ids of `trials=1,2,5` in the order named, each once (None: every trial). Ids are
    compared as text with the dataset's, so ids that are not numbers work too."""
    if text is None:
        return None
    items = [item.strip() for item in text.split(",")]
    if len(items) > MAX_TRIALS_ASKED:
        raise _invalid(f"name at most {MAX_TRIALS_ASKED} trials (leave trials out for every trial)", "trials")
    for item in items:
        if not item:
            raise _invalid("trials is a comma-separated list of trial ids, without empty items", "trials")
        if len(item) > MAX_TRIAL_ID or not item.isprintable():
            raise _invalid(f"a trial id is 1–{MAX_TRIAL_ID} printable characters; {item[:20]!r}… is not one", "trials")
    return list(dict.fromkeys(items))


def _check_trials(wanted: list[str], known: set[str]) -> None:
    unknown = [t for t in wanted if t not in known]
    if unknown:
        shown = ", ".join(unknown[:5]) + (f" and {len(unknown) - 5} more" if len(unknown) > 5 else "")
        raise _invalid(f"no trial {shown} among the fit's trials", "trials")


def _fit_trial_ids(store: Store, fit: Job, cached: bool) -> set[str]:
    """The ids of the trials the fit was fitted to (a per-subject fit: its subject's), as text:
    from the cached table where there is one, else from the dataset."""
    if cached:
        import pyarrow.parquet as pq

        column = pq.read_table(io.BytesIO(store.get(keys.beliefs_key(fit.id, "parquet"))), columns=["trial"])
        return {str(v) for v in column.column("trial").unique().to_pylist()}
    assert fit.dataset_id is not None
    columns = subject_rows(
        load_canonical(store.get(keys.dataset_canonical_key(fit.dataset_id))), fit.options.get("subject")
    )
    return {str(v) for v in set(columns["trial"].tolist())}


def from_nwb(store: Store, dataset_id: str) -> bool:
    """Whether the dataset was uploaded as an NWB file (its upload is HDF5: only NWB is read as that)."""
    key = keys.dataset_upload_key(dataset_id)
    if not store.exists(key):
        return False
    with open(store.local_path(key), "rb") as f:
        return f.read(len(HDF5_MAGIC)) == HDF5_MAGIC


# -- the table --------------------------------------------------------------------------------------


def table_parquet(table: Mapping[str, np.ndarray]) -> bytes:
    """The belief table (columns of equal length, models.inference.beliefs) as Parquet."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    # Trial ids are Python objects (ints or text, as in the dataset): arrow infers their type from a list.
    arrays = {name: pa.array(v.tolist() if v.dtype == object else v) for name, v in table.items()}
    out = io.BytesIO()
    pq.write_table(pa.table(arrays), out)
    return out.getvalue()


def _serve(session: Session, store: Store, fit: Job, fmt: str, wanted: list[str] | None) -> Table:
    name = f"fit-{fit.id}-beliefs.{fmt}"
    if fmt == "nwb":
        key = keys.beliefs_key(fit.id, "nwb")
        if not store.exists(key):
            job = latest_job(session, fit)
            why = (job.result or {}).get("nwb_error") if job is not None else None
            raise Problem(
                500,
                "NWB export failed",
                "the beliefs were computed but could not be added to the dataset's NWB file"
                + (f": {why}" if why else ""),
                slug="beliefs-nwb-failed",
            )
        return Table(store.get(key), MEDIA_TYPES["nwb"], name)
    content = store.get(keys.beliefs_key(fit.id, "parquet"))
    if wanted is None and fmt == "parquet":
        return Table(content, MEDIA_TYPES["parquet"], name)
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.csv as pcsv
    import pyarrow.parquet as pq

    table = pq.read_table(io.BytesIO(content))
    if wanted is not None:
        ids = pc.cast(table.column("trial"), pa.string())
        table = table.filter(pc.is_in(ids, value_set=pa.array(wanted, pa.string())))
    out = io.BytesIO()
    if fmt == "parquet":
        pq.write_table(table, out)
    else:
        pcsv.write_csv(table, out, pcsv.WriteOptions(quoting_style="needed"))
    return Table(out.getvalue(), MEDIA_TYPES[fmt], name)


# -- the job ----------------------------------------------------------------------------------------


def _of_fit(fit: Job) -> Any:
    """The beliefs jobs of the fit (kept with its dataset and lab: scoped like every query)."""
    return select(Job).where(
        Job.kind == KIND,
        Job.lab_id == fit.lab_id,
        Job.dataset_id == fit.dataset_id,
        Job.options["fit_id"].as_string() == fit.id,
    )


def latest_job(session: Session, fit: Job) -> Job | None:
    return session.scalar(
        _of_fit(fit).order_by(Job.created_at.desc(), Job.id.desc()).limit(1).execution_options(populate_existing=True)
    )


def _job_for(
    session: Session,
    store: Store,
    celery: Celery,
    fit: Job,
    retry: bool,
    particles: int,
    max_attempts: int,
    rules: quotas.Policy | None,
) -> Job:
    """The fit's beliefs job (app.services.jobs.job_of_fit), the table stored where it succeeded."""
    earlier = session.scalar(select(func.count()).select_from(_of_fit(fit).subquery())) or 0
    return job_rows.job_of_fit(
        session,
        celery,
        fit,
        kind=KIND,
        endpoint=ENDPOINT,
        identity="",
        options={"fit_id": fit.id, "particles": particles},
        latest=latest_job(session, fit),
        stored=lambda: store.exists(keys.beliefs_key(fit.id, "parquet")),
        earlier=earlier,
        retry=retry,
        max_attempts=max_attempts,
        rules=rules,
    )
