"""Fits: start one (202 + Location), or one per subject of a dataset as a group; poll them, list
them, compare them, cancel them."""

from __future__ import annotations

import hashlib
import json
import logging

from fastapi import APIRouter, Query, Request, Response
from sqlalchemy import update

from app import jobs as job_rows
from app.broker import enqueue
from app.deps import CallerDep, IdempotencyKey, Limit, Offset, SessionDep, SettingsDep, is_id
from app.idempotency import remember, replay
from app.orm import Job, new_id, utcnow
from app.problems import Problem, not_found
from app.registry import check_compatible, resolve, spec_of
from app.repositories import Datasets, Jobs
from app.schemas import (EnsembleRef, FitComparisonOut, FitComparisonRow, FitCreate, FitGroupOut, JobList, JobOut,
                         JobStatus, ParameterEstimate)

router = APIRouter(prefix="/v1/fits", tags=["fits"])
PROBLEM = {"content": {"application/problem+json": {}}}
LINKS = {"links": {  # OpenAPI links: what a client can do next with a new fit
    "GetFit": {"operationId": "get_fit", "parameters": {"fit_id": "$response.body#/id"}},
    "CancelFit": {"operationId": "cancel_fit", "parameters": {"fit_id": "$response.body#/id"}},
}}
log = logging.getLogger("irc.api")
MAX_SUBJECTS = 100  # fits one per-subject request may queue
MAX_COMPARED = 100  # fits one comparison may name


# Left out of list items (GET one fit has them): they grow with iterations and trials.
LIST_OMITS = ("trace", "per_trial_log_likelihood", "correlation")


def job_out(job: Job, listing: bool = False) -> JobOut:
    result = job.result
    if listing and result is not None:
        result = {k: v for k, v in result.items() if k not in LIST_OMITS}
    base = f"/v1/{'fits' if job.kind == 'fit' else 'admin/trainings'}/{job.id}"
    links = {"self": base, "cancel": base + "/cancel"}
    if job.dataset_id:
        links["dataset"] = f"/v1/datasets/{job.dataset_id}"
    return JobOut(id=job.id, kind=job.kind, status=job.status, dataset=job.dataset_id,
                  ensemble=EnsembleRef(ref=job.ensemble_ref, name=job.ensemble_name, version=job.ensemble_version,
                                       sha256=job.ensemble_sha256),
                  options=job.options, attempts=job.attempts, cancel_requested=job.cancel_requested,
                  progress=job.progress, result=result, error=job.error, created_at=job.created_at,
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


@router.post("", status_code=202, response_model=JobOut | FitGroupOut, operation_id="create_fit",
             summary="Start a fit of a dataset with an ensemble (or, with per_subject, one fit per subject)",
             responses={202: LINKS, 404: PROBLEM, 409: PROBLEM, 422: PROBLEM})
def create_fit(body: FitCreate, request: Request, response: Response, session: SessionDep, settings: SettingsDep,
               caller: CallerDep, idempotency_key: IdempotencyKey = None):
    # per_subject left out when false: the same request hashes as it did before the field existed.
    request_sha = hashlib.sha256(body.model_dump_json(exclude=None if body.per_subject else {"per_subject"})
                                 .encode()).hexdigest()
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

    def make_job(**extra) -> Job:
        return Job(id=new_id(), kind="fit", lab_id=caller.lab_id, dataset_id=dataset.id, ensemble_ref=body.ensemble,
                   ensemble_name=ens.name, ensemble_version=ens.version, ensemble_sha256=ens.sha256,
                   options={**body.options.model_dump(), **extra}, max_attempts=settings.max_attempts)

    if not body.per_subject:
        return submit(request, session, settings, make_job(), caller.lab_id, "POST /v1/fits", idempotency_key,
                      request_sha, response)
    subjects = (dataset.summary or {}).get("subjects")
    if not subjects:
        raise Problem(422, "Invalid fit request", "per_subject needs a dataset with a subject column; this one has "
                      "none (upload it with one, or fit it as a whole)", slug="invalid-fit-options", field="per_subject")
    if len(subjects) > MAX_SUBJECTS:
        raise Problem(422, "Invalid fit request", f"the dataset has {len(subjects)} subjects; one request fits at "
                      f"most {MAX_SUBJECTS}", slug="invalid-fit-options", field="per_subject")
    group = new_id()
    jobs = [make_job(subject=subject, group=group) for subject in subjects]
    return submit_group(request, session, jobs, group, dataset.id, subjects, caller.lab_id, idempotency_key,
                        request_sha, response)


def submit_group(request: Request, session, jobs: list[Job], group: str, dataset_id: str, subjects: list[str],
                 lab_id: str, key: str | None, request_sha: str, response: Response) -> FitGroupOut:
    """submit() for several jobs: all rows (and the idempotency record) in one transaction, then
    the broker rung for each."""
    now = utcnow()
    for job in jobs:
        job.enqueued_at = now
        session.add(job)
    session.flush()
    compare = f"/v1/fits/compare?group={group}"
    out = FitGroupOut(group=group, dataset=dataset_id, subjects=subjects, fits=[job_out(j) for j in jobs],
                      links={"compare": compare, "dataset": f"/v1/datasets/{dataset_id}"})
    remember(session, lab_id, "POST /v1/fits", key, request_sha, 202, json.loads(out.model_dump_json()), compare)
    session.commit()
    for job in jobs:
        try:
            enqueue(request.app.state.celery, job.kind, job.id)
        except Exception as e:  # as in submit(): the reaper rings later
            log.warning("enqueue of %s failed (%s); the reaper will retry", job.id, e)
            session.execute(update(Job).where(Job.id == job.id, Job.status == "queued").values(enqueued_at=None))
            session.commit()
    response.headers["Location"] = compare
    return out


@router.get("", response_model=JobList, operation_id="list_fits", summary="Your lab's fits, newest first",
            description="Items carry their result without the trace, per-trial log-likelihoods and "
                        "correlation matrix; GET /v1/fits/{id} has everything.")
def list_fits(session: SessionDep, caller: CallerDep, dataset: str | None = None, status: JobStatus | None = None,
              limit: Limit = 50, offset: Offset = 0):
    if dataset is not None and not is_id(dataset):
        return JobList(items=[], total=0, limit=limit, offset=offset)  # no dataset has that id
    rows, total = Jobs(session, caller.lab_id, "fit").page(limit, offset, dataset=dataset, status=status)
    return JobList(items=[job_out(r, listing=True) for r in rows], total=total, limit=limit, offset=offset)


@router.get("/compare", response_model=FitComparisonOut, operation_id="compare_fits",
            summary="θ̂ with 90 % intervals side by side: the fits of a per-subject group, or the fits named",
            responses={404: PROBLEM, 422: PROBLEM})
def compare_fits(session: SessionDep, caller: CallerDep,
                 group: str | None = Query(None, description="the group id of a per-subject fit request"),
                 ids: str | None = Query(None, max_length=100 * 40, description="fit ids, comma-separated")):
    if (group is None) == (ids is None):
        raise Problem(422, "Invalid comparison", "give either group=<id> or ids=<id>,<id>,…", slug="invalid-request",
                      field="group")
    repo = Jobs(session, caller.lab_id, "fit")
    if group is not None:
        if not is_id(group):
            raise not_found("fit group")
        jobs = list(session.scalars(repo._live().where(Job.options["group"].as_string() == group)
                                    .order_by(Job.created_at, Job.id)))
        if not jobs:
            raise not_found("fit group")
        jobs.sort(key=lambda j: str(j.options.get("subject")))
    else:
        wanted = list(dict.fromkeys(x.strip() for x in ids.split(",") if x.strip()))
        if not 1 <= len(wanted) <= MAX_COMPARED:
            raise Problem(422, "Invalid comparison", f"name 1 to {MAX_COMPARED} fits", slug="invalid-request",
                          field="ids")
        jobs = [repo.get(i) for i in wanted]  # another lab's id, or a made-up one: 404
    return comparison(jobs, group)


def comparison(jobs: list[Job], group: str | None) -> FitComparisonOut:
    results = [j.result if j.status == "succeeded" and j.result else None for j in jobs]
    parameters, units = [], {}
    for result in results:  # the ensemble's order of θ, as the results list their units
        for name, unit in ((result or {}).get("units") or {}).items():
            if name not in units:
                parameters.append(name)
                units[name] = unit
    rows, by_parameter = [], {name: [] for name in parameters}
    for job, result in zip(jobs, results):
        subject = job.options.get("subject")
        intervals = {k: tuple(v) for k, v in (result or {}).get("intervals_90", {}).items() if v is not None}
        rows.append(FitComparisonRow(
            fit=job.id, subject=subject, status=job.status, estimates=result and result.get("estimates"),
            intervals_90=intervals if result else None, fixed=result and result.get("fixed"),
            sigma_a=result and result.get("sigma_a"), log_likelihood=result and result.get("log_likelihood"),
            log_likelihood_se=result and result.get("log_likelihood_se"),
            n_trials=result and result.get("n_trials"), converged=result and result.get("converged"),
            error=job.error, links={"self": f"/v1/fits/{job.id}", "report": f"/v1/fits/{job.id}/report"}))
        for name in parameters:
            estimate = ((result or {}).get("estimates") or {}).get(name)
            by_parameter[name].append(ParameterEstimate(subject=subject, fit=job.id, estimate=estimate,
                                                        interval_90=intervals.get(name)))
    return FitComparisonOut(group=group, parameters=parameters, units=units, rows=rows, by_parameter=by_parameter)


@router.get("/{fit_id}", response_model=JobOut, operation_id="get_fit", responses={404: PROBLEM})
def get_fit(fit_id: str, session: SessionDep, caller: CallerDep):
    return job_out(_fit(session, caller, fit_id))


def _fit(session, caller, fit_id: str) -> Job:
    return Jobs(session, caller.lab_id, "fit").get(fit_id)


@router.post("/{fit_id}/cancel", response_model=JobOut, operation_id="cancel_fit", responses={404: PROBLEM},
             summary="Cancel a fit: a queued one at once, a running one between EM iterations")
def cancel_fit(fit_id: str, session: SessionDep, caller: CallerDep):
    return job_out(job_rows.cancel(session, _fit(session, caller, fit_id)))
