"""Fits: start one, or one per subject of a dataset as a group; read them, list them, cancel them,
delete them (softly; a purge is app/services/purge.py), and put several side by side (a group,
or the fits named)."""

from __future__ import annotations

import hashlib
import json
from typing import Any

from celery import Celery
from sqlalchemy import or_, update
from sqlalchemy.orm import Session

from app.core.ids import is_id, new_id
from app.core.problems import Problem, not_found
from app.db.orm import Dataset, Job, utcnow
from app.db.repositories import Datasets, Jobs
from app.schemas.fit_result import FitResultOut
from app.schemas.fits import (
    FitComparisonOut,
    FitComparisonRow,
    FitCreate,
    FitGroupOut,
    FitList,
    FitOut,
    ParameterEstimate,
)
from app.services import jobs as job_rows
from app.services import quotas
from app.services.idempotency import Answer, IdempotentRequest, replay
from app.services.registry import check_compatible, resolve, spec_of
from app.services.reports import report_state
from models.task.spec import TaskSpec

CREATE_ENDPOINT = "POST /v1/fits"
MAX_SUBJECTS = 100  # fits one per-subject request may queue
MAX_COMPARED = 100  # fits one comparison may name
# Left out of list items (GET one fit has them): they grow with iterations and trials.
LIST_OMITS = ("trace", "per_trial_log_likelihood", "correlation")


def fit_out(job: Job, listing: bool = False) -> FitOut:
    result = job.result
    if listing and result is not None:
        result = {k: v for k, v in result.items() if k not in LIST_OMITS}
        if isinstance(result.get("bootstrap"), dict):  # its draws grow with the replicates too
            result["bootstrap"] = {k: v for k, v in result["bootstrap"].items() if k != "draws"}
    fields = job_rows.job_fields(job, f"/v1/fits/{job.id}")
    state, error = report_state(job)
    return FitOut(
        **fields,
        result=None if result is None else FitResultOut.model_validate(result),
        report=state,
        report_error=error,
    )


def create(
    session: Session,
    celery: Celery,
    body: FitCreate,
    lab_id: str,
    max_attempts: int,
    idempotency_key: str | None,
    rules: quotas.Policy,
) -> Answer:
    """Queue a fit of a dataset of the lab (or, with per_subject, one per subject, as a group);
    429 past the lab's active-jobs quota (each fit of a group counts)."""
    # per_subject left out when false: the same request hashes as it did before the field existed.
    dumped = body.model_dump_json(exclude=None if body.per_subject else {"per_subject"})
    request = IdempotentRequest(lab_id, CREATE_ENDPOINT, idempotency_key, hashlib.sha256(dumped.encode()).hexdigest())
    replayed = replay(session, request)
    if replayed is not None:
        return replayed
    try:
        dataset = Datasets(session, lab_id).get(body.dataset)
    except Problem:
        raise Problem(
            422, "Unknown dataset", f"no dataset {body.dataset!r} in your lab", slug="unknown-dataset", field="dataset"
        ) from None
    ens = resolve(session, body.ensemble).row
    check_compatible(ens, dataset.dt, dataset.world)
    spec = spec_of(ens)
    _check_theta_values(spec, body.options.fixed, "options.fixed")
    _check_theta_values(spec, body.options.start or {}, "options.start")

    def make_job(**extra: Any) -> Job:
        return Job(
            id=new_id(),
            kind="fit",
            lab_id=lab_id,
            dataset_id=dataset.id,
            ensemble_ref=body.ensemble,
            ensemble_name=ens.name,
            ensemble_version=ens.version,
            ensemble_sha256=ens.sha256,
            options={**body.options.model_dump(), **extra},
            max_attempts=max_attempts,
        )

    if not body.per_subject:
        job = make_job()

        def one() -> Answer:
            out = fit_out(job)
            return Answer(202, json.loads(out.model_dump_json()), out.links["self"])

        return job_rows.submit(session, celery, [job], request, one, rules)
    subjects = _subjects(dataset)
    group = new_id()
    jobs = [make_job(subject=subject, group=group) for subject in subjects]

    def grouped() -> Answer:
        compare = f"/v1/fits/compare?group={group}"
        out = FitGroupOut(
            group=group,
            dataset=dataset.id,
            subjects=subjects,
            fits=[fit_out(j) for j in jobs],
            links={"compare": compare, "dataset": f"/v1/datasets/{dataset.id}"},
        )
        return Answer(202, json.loads(out.model_dump_json()), compare)

    return job_rows.submit(session, celery, jobs, request, grouped, rules)


def _subjects(dataset: Dataset) -> list[str]:
    subjects: list[str] = (dataset.summary or {}).get("subjects") or []
    if not subjects:
        raise Problem(
            422,
            "Invalid fit request",
            "per_subject needs a dataset with a subject column; this one has "
            "none (upload it with one, or fit it as a whole)",
            slug="invalid-fit-options",
            field="per_subject",
        )
    if len(subjects) > MAX_SUBJECTS:
        raise Problem(
            422,
            "Invalid fit request",
            f"the dataset has {len(subjects)} subjects; one request fits at most {MAX_SUBJECTS}",
            slug="invalid-fit-options",
            field="per_subject",
        )
    return subjects


def _check_theta_values(spec: TaskSpec, values: dict[str, float], field: str) -> None:
    for name, value in values.items():
        if name not in spec.theta_names:
            raise Problem(
                422,
                "Invalid fit options",
                f"{field}: unknown parameter {name!r}; the ensemble's parameters are {', '.join(spec.theta_names)}",
                slug="invalid-fit-options",
                field=f"{field}.{name}",
            )
        c = spec.theta[spec.index(name)]
        if not (c.low <= value <= c.high):
            raise Problem(
                422,
                "Invalid fit options",
                f"{field}.{name}={value:g} is outside the ensemble's prior box [{c.low:g}, {c.high:g}]",
                slug="invalid-fit-options",
                field=f"{field}.{name}",
            )


def page(session: Session, lab_id: str, limit: int, offset: int, dataset: str | None, status: str | None) -> FitList:
    if dataset is not None and not is_id(dataset):
        return FitList(items=[], total=0, limit=limit, offset=offset)  # no dataset has that id
    rows, total = Jobs(session, lab_id, "fit").page(limit, offset, dataset=dataset, status=status)
    return FitList(items=[fit_out(r, listing=True) for r in rows], total=total, limit=limit, offset=offset)


def get(session: Session, lab_id: str, fit_id: str) -> FitOut:
    return fit_out(Jobs(session, lab_id, "fit").get(fit_id))


def cancel(session: Session, lab_id: str, fit_id: str) -> FitOut:
    return fit_out(job_rows.cancel(session, Jobs(session, lab_id, "fit").get(fit_id)))


def delete(session: Session, lab_id: str, fit_id: str) -> None:
    """Soft: the fit and its child jobs disappear (a queued fit is cancelled, a running one asked
    to stop); its files stay until a purge (app/services/purge.py)."""
    job = Jobs(session, lab_id, "fit").get(fit_id)
    if job.status not in job_rows.TERMINAL:
        job_rows.cancel(session, job)
    session.execute(
        update(Job)
        .where(or_(Job.id == job.id, Job.parent_id == job.id), Job.lab_id == lab_id)
        .values(deleted_at=utcnow())
    )
    session.commit()


# -- side by side ----------------------------------------------------------------------------------


def compare(session: Session, lab_id: str, group: str | None, ids: str | None) -> FitComparisonOut:
    """The fits of a per-subject group (by subject), or the fits named (in that order)."""
    if (group is None) == (ids is None):
        raise Problem(
            422,
            "Invalid comparison",
            "give either group=<id> or ids=<id>,<id>,…",
            slug="invalid-request",
            field="group",
        )
    repo = Jobs(session, lab_id, "fit")
    if group is not None:
        if not is_id(group):
            raise not_found("fit group")
        jobs = repo.in_group(group)
        if not jobs:
            raise not_found("fit group")
        jobs.sort(key=lambda j: str(j.options.get("subject")))
    else:
        assert ids is not None
        wanted = list(dict.fromkeys(x.strip() for x in ids.split(",") if x.strip()))
        if not 1 <= len(wanted) <= MAX_COMPARED:
            raise Problem(
                422, "Invalid comparison", f"name 1 to {MAX_COMPARED} fits", slug="invalid-request", field="ids"
            )
        jobs = [repo.get(i) for i in wanted]  # another lab's id, or a made-up one: 404
    return comparison(jobs, group)


def comparison(jobs: list[Job], group: str | None) -> FitComparisonOut:
    results = [j.result if j.status == "succeeded" and j.result else None for j in jobs]
    parameters: list[str] = []
    units: dict[str, str] = {}
    for result in results:  # the ensemble's order of θ, as the results list their units
        for name, unit in ((result or {}).get("units") or {}).items():
            if name not in units:
                parameters.append(name)
                units[name] = unit
    rows = []
    by_parameter: dict[str, list[ParameterEstimate]] = {name: [] for name in parameters}
    for job, result in zip(jobs, results):
        subject = job.options.get("subject")
        intervals = {k: tuple(v) for k, v in (result or {}).get("intervals_90", {}).items() if v is not None}
        rows.append(_comparison_row(job, result, intervals))
        for name in parameters:
            estimate = ((result or {}).get("estimates") or {}).get(name)
            by_parameter[name].append(
                ParameterEstimate(subject=subject, fit=job.id, estimate=estimate, interval_90=intervals.get(name))
            )
    return FitComparisonOut(group=group, parameters=parameters, units=units, rows=rows, by_parameter=by_parameter)


def _comparison_row(job: Job, result: dict[str, Any] | None, intervals: dict[str, Any]) -> FitComparisonRow:
    def value(key: str) -> Any:
        return result and result.get(key)

    return FitComparisonRow(
        fit=job.id,
        subject=job.options.get("subject"),
        status=job.status,
        estimates=value("estimates"),
        intervals_90=intervals if result else None,
        fixed=value("fixed"),
        sigma_a=value("sigma_a"),
        log_likelihood=value("log_likelihood"),
        log_likelihood_se=value("log_likelihood_se"),
        n_trials=value("n_trials"),
        converged=value("converged"),
        error=job.error,
        links={"self": f"/v1/fits/{job.id}", "report": f"/v1/fits/{job.id}/report"},
    )
