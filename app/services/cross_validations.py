"""Cross-validations of a fit's model: how well does it predict trials it was not fitted to?

A cross-validation of a succeeded fit is one parent job (kind "crossval", the resource) with one
child job per fold (kind "crossval-fold"): each fits the model of the lab's fit (its ensemble, its
options and fixed components) on the other folds' trials and scores its own fold's trials at that
estimate (models.inference.crossval.cv_fold). The folds run in parallel on any fit workers; the
parent's run is the join, which sums the held-out log-likelihoods (worker/cross_validation.py).
Two fits cross-validated with the same folds and seed are compared trial by trial in
POST /v1/comparisons. Progress, cancel, retries and a fold's failure failing the whole are the
parent/child machinery of app/services/jobs.py.
"""

from __future__ import annotations

import json

from celery import Celery
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.core.problems import Problem
from app.db.orm import Job
from app.db.repositories import Jobs
from app.schemas.cross_validations import (
    CrossValidationCreate,
    CrossValidationList,
    CrossValidationOut,
    CrossValidationResult,
)
from app.services import jobs as job_rows
from app.services import quotas
from app.services.idempotency import Answer, IdempotentRequest, replay

KIND, FOLD_KIND = "crossval", "crossval-fold"


def cross_validation_out(job: Job) -> CrossValidationOut:
    fit_id = str(job.options["fit_id"])
    fields = job_rows.job_fields(job, f"/v1/cross-validations/{job.id}")
    fields["links"]["fit"] = f"/v1/fits/{fit_id}"
    return CrossValidationOut(
        **fields,
        fit=fit_id,
        result=None if job.result is None else CrossValidationResult.model_validate(job.result),
    )


def create(
    session: Session,
    celery: Celery,
    fit_id: str,
    body: CrossValidationCreate,
    lab_id: str,
    max_attempts: int,
    idempotency_key: str | None,
    rules: quotas.Policy,
) -> Answer:
    """Queue a cross-validation of a succeeded fit of the lab: its folds, then their join. 404 for
    another lab's fit, 409 for a fit that has not succeeded, 422 for more folds than the fit has
    trials, 429 past the lab's active-jobs quota (the cross-validation counts as one job)."""
    endpoint = f"POST /v1/fits/{fit_id}/cross-validation"
    request = IdempotentRequest.of_body(lab_id, endpoint, idempotency_key, body)
    replayed = replay(session, request)
    if replayed is not None:
        return replayed
    fit = job_rows.succeeded_fit(
        session, lab_id, fit_id, "a cross-validation fits its model again, so it needs a succeeded fit"
    )
    assert fit.result is not None
    n_trials = fit.result.get("n_trials")
    if isinstance(n_trials, int) and body.folds > n_trials:
        raise Problem(
            422,
            "Invalid cross-validation",
            f"the fit has {n_trials} trials: at most {n_trials} folds, got {body.folds}",
            slug="invalid-cross-validation",
            field="folds",
        )
    options = {"fit_id": fit.id, "folds": body.folds, "seed": body.seed}
    family = job_rows.family_on_fit(
        fit, KIND, options, FOLD_KIND, [{**options, "fold": j} for j in range(body.folds)], max_attempts
    )

    def answer() -> Answer:
        out = cross_validation_out(family[0])
        return Answer(202, json.loads(out.model_dump_json()), out.links["self"])

    return job_rows.submit(session, celery, family, request, answer, rules)


def get(session: Session, lab_id: str, cross_validation_id: str) -> CrossValidationOut:
    return cross_validation_out(job_rows.settled(session, Jobs(session, lab_id, KIND).get(cross_validation_id)))


def page(
    session: Session, lab_id: str, limit: int, offset: int, dataset: str | None, status: str | None
) -> CrossValidationList:
    rows, total = Jobs(session, lab_id, KIND).page(limit, offset, dataset=dataset, status=status)
    return CrossValidationList(items=[cross_validation_out(r) for r in rows], total=total, limit=limit, offset=offset)


def cancel(session: Session, lab_id: str, cross_validation_id: str) -> CrossValidationOut:
    """The cross-validation and its folds: queued ones at once, running ones at their next EM iteration."""
    job = job_rows.cancel(session, Jobs(session, lab_id, KIND).get(cross_validation_id))
    return cross_validation_out(job)


def latest_pair(session: Session, a: Job, b: Job) -> tuple[Job, Job] | None:
    """The newest succeeded cross-validations of fits a and b (of one dataset of one lab) with the
    same folds and seed (each trial held out by both in the same fold), or None when there is none."""
    rows = session.scalars(
        select(Job)
        .where(Job.lab_id == a.lab_id, Job.dataset_id == a.dataset_id, Job.kind == KIND, Job.status == "succeeded")
        .order_by(Job.finished_at.desc(), Job.id)
    ).all()
    of = lambda fit: [r for r in rows if r.options.get("fit_id") == fit.id and r.result]
    split = lambda r: (r.options.get("folds"), r.options.get("seed"))
    for x in of(a):
        match = next((y for y in of(b) if split(y) == split(x)), None)
        if match is not None:
            return x, match
    return None
