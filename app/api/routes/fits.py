"""Fits: start one (202 + Location), poll it, list them, cancel it."""

from __future__ import annotations

import hashlib
import json
import logging
from typing import Annotated

from fastapi import APIRouter, Header, Query, Request, Response
from sqlalchemy import update

from app import jobs as job_rows
from app.broker import enqueue
from app.deps import CallerDep, SessionDep, SettingsDep
from app.idempotency import remember, replay
from app.orm import Job, new_id, utcnow
from app.problems import Problem
from app.registry import check_compatible, resolve, spec_of
from app.repositories import Datasets, Jobs
from app.schemas import EnsembleRef, FitCreate, JobList, JobOut, JobStatus

router = APIRouter(prefix="/v1/fits", tags=["fits"])
PROBLEM = {"content": {"application/problem+json": {}}}
log = logging.getLogger("irc.api")


def job_out(job: Job) -> JobOut:
    base = f"/v1/{'fits' if job.kind == 'fit' else 'admin/trainings'}/{job.id}"
    links = {"self": base, "cancel": base + "/cancel"}
    if job.dataset_id:
        links["dataset"] = f"/v1/datasets/{job.dataset_id}"
    return JobOut(id=job.id, kind=job.kind, status=job.status, dataset=job.dataset_id,
                  ensemble=EnsembleRef(ref=job.ensemble_ref, name=job.ensemble_name, version=job.ensemble_version,
                                       sha256=job.ensemble_sha256),
                  options=job.options, attempts=job.attempts, cancel_requested=job.cancel_requested,
                  progress=job.progress, result=job.result, error=job.error, created_at=job.created_at,
                  started_at=job.started_at, finished_at=job.finished_at, links=links)


def _check_theta_values(spec, values: dict[str, float], field: str) -> None:
    for name, value in values.items():
        if name not in spec.theta_names:
            raise Problem(422, "Invalid fit options", f"{field}: unknown parameter {name!r}; the ensemble's "
                          f"parameters are {', '.join(spec.theta_names)}", slug="invalid-fit-options",
                          field=f"{field}.{name}")
        c = spec.theta[spec.index(name)]
        if not (c.low <= value <= c.high):
            raise Problem(422, "Invalid fit options", f"{field}.{name}={value:g} is outside the ensemble's prior "
                          f"box [{c.low:g}, {c.high:g}]", slug="invalid-fit-options", field=f"{field}.{name}")


def submit(request: Request, session, settings, job: Job, lab_id: str, endpoint: str, key: str | None,
           request_sha: str, response: Response) -> JobOut:
    """Commit the job row (with its idempotency record), then ring the broker."""
    job.enqueued_at = utcnow()
    session.add(job)
    session.flush()
    out = job_out(job)
    remember(session, lab_id, endpoint, key, request_sha, 202, json.loads(out.model_dump_json()), out.links["self"])
    session.commit()
    try:
        enqueue(request.app.state.celery, job.kind, job.id)
    except Exception as e:  # the broker is down: the job is safe in the database; the reaper rings later
        log.warning("enqueue of %s failed (%s); the reaper will retry", job.id, e)
        session.execute(update(Job).where(Job.id == job.id, Job.status == "queued").values(enqueued_at=None))
        session.commit()
    response.headers["Location"] = out.links["self"]
    return out


@router.post("", status_code=202, response_model=JobOut, operation_id="create_fit",
             summary="Start a fit of a dataset with an ensemble", responses={404: PROBLEM, 409: PROBLEM, 422: PROBLEM})
def create_fit(body: FitCreate, request: Request, response: Response, session: SessionDep, settings: SettingsDep,
               caller: CallerDep, idempotency_key: Annotated[str | None, Header()] = None):
    request_sha = hashlib.sha256(body.model_dump_json().encode()).hexdigest()
    replayed = replay(session, caller.lab_id, "POST /v1/fits", idempotency_key, request_sha)
    if replayed is not None:
        return replayed
    try:
        dataset = Datasets(session, caller.lab_id).get(body.dataset)
    except Problem:
        raise Problem(422, "Unknown dataset", f"no dataset {body.dataset!r} in your lab", slug="unknown-dataset",
                      field="dataset") from None
    resolved = resolve(session, body.ensemble)
    ens = resolved.row
    check_compatible(ens, dataset.dt, dataset.world)
    spec = spec_of(ens)
    _check_theta_values(spec, body.options.fixed, "options.fixed")
    _check_theta_values(spec, body.options.start or {}, "options.start")
    job = Job(id=new_id(), kind="fit", lab_id=caller.lab_id, dataset_id=dataset.id, ensemble_ref=body.ensemble,
              ensemble_name=ens.name, ensemble_version=ens.version, ensemble_sha256=ens.sha256,
              options=body.options.model_dump(), max_attempts=settings.max_attempts)
    return submit(request, session, settings, job, caller.lab_id, "POST /v1/fits", idempotency_key, request_sha,
                  response)


@router.get("", response_model=JobList, operation_id="list_fits", summary="Your lab's fits, newest first")
def list_fits(session: SessionDep, caller: CallerDep, dataset: str | None = None, status: JobStatus | None = None,
              limit: Annotated[int, Query(ge=1, le=200)] = 50, offset: Annotated[int, Query(ge=0)] = 0):
    rows, total = Jobs(session, caller.lab_id, "fit").page(limit, offset, dataset=dataset, status=status)
    return JobList(items=[job_out(r) for r in rows], total=total, limit=limit, offset=offset)


@router.get("/{fit_id}", response_model=JobOut, operation_id="get_fit", responses={404: PROBLEM})
def get_fit(fit_id: str, session: SessionDep, caller: CallerDep):
    return job_out(Jobs(session, caller.lab_id, "fit").get(fit_id))


@router.post("/{fit_id}/cancel", response_model=JobOut, operation_id="cancel_fit", responses={404: PROBLEM},
             summary="Cancel a fit: a queued one at once, a running one between EM iterations")
def cancel_fit(fit_id: str, session: SessionDep, caller: CallerDep):
    job = Jobs(session, caller.lab_id, "fit").get(fit_id)
    return job_out(job_rows.cancel(session, job))
