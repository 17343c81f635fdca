"""Recovery checks of a lab's own design: "can this design identify θ?".

A check of a succeeded fit is one parent job (kind "recovery", the resource) with one child job per
replicate (kind "recovery-rep"): each simulates the fitted agent at θ̂ with the dataset's own trial
starts, count and world, and fits the simulated data as the lab's fit was fitted (its options, with
intervals). The replicates run in parallel on any fit workers; the parent's own run is the join:
bias, spread and 90 % interval coverage per parameter, and a figure (worker/recovery.py). Progress,
cancel, retries after a worker's death and a replicate's failure failing the check are the
parent/child machinery of app/services/jobs.py. The figure lives under the fit's folder in the
store, so a purge of the fit removes it.
"""

from __future__ import annotations

import json

from celery import Celery
from sqlalchemy.orm import Session

from app.core.problems import Problem
from app.db.orm import Job
from app.db.repositories import Jobs
from app.schemas.recoveries import RecoveryCreate, RecoveryList, RecoveryOut, RecoveryResult
from app.services import jobs as job_rows
from app.services import quotas
from app.services.idempotency import Answer, IdempotentRequest, replay
from app.storage import keys
from app.storage.store import Store

KIND, REPLICATE_KIND = "recovery", "recovery-rep"


def recovery_out(job: Job) -> RecoveryOut:
    fit_id = str(job.options["fit_id"])
    fields = job_rows.job_fields(job, f"/v1/recoveries/{job.id}")
    fields["links"]["fit"] = f"/v1/fits/{fit_id}"
    if job.status == "succeeded":
        fields["links"]["plot"] = f"/v1/recoveries/{job.id}/plot"
    return RecoveryOut(
        **fields,
        fit=fit_id,
        result=None if job.result is None else RecoveryResult.model_validate(job.result),
    )


def create(
    session: Session,
    celery: Celery,
    fit_id: str,
    body: RecoveryCreate,
    lab_id: str,
    max_attempts: int,
    idempotency_key: str | None,
    rules: quotas.Policy,
) -> Answer:
    """Queue a recovery check of a succeeded fit of the lab: its replicates, then their join (which
    waits for them). 404 for another lab's fit, 409 for a fit that has not succeeded, 429 past the
    lab's active-jobs quota (the check counts as one job)."""
    endpoint = f"POST /v1/fits/{fit_id}/recovery"
    request = IdempotentRequest.of_body(lab_id, endpoint, idempotency_key, body)
    replayed = replay(session, request)
    if replayed is not None:
        return replayed
    fit = job_rows.succeeded_fit(
        session, lab_id, fit_id, "a recovery check simulates at its estimates, so it needs a succeeded fit"
    )
    family = job_rows.family_on_fit(
        fit,
        KIND,
        {"fit_id": fit.id, "replicates": body.replicates},
        REPLICATE_KIND,
        [{"fit_id": fit.id, "replicate": b} for b in range(body.replicates)],
        max_attempts,
    )

    def answer() -> Answer:
        out = recovery_out(family[0])
        return Answer(202, json.loads(out.model_dump_json()), out.links["self"])

    return job_rows.submit(session, celery, family, request, answer, rules)


def get(session: Session, lab_id: str, recovery_id: str) -> RecoveryOut:
    return recovery_out(job_rows.settled(session, Jobs(session, lab_id, KIND).get(recovery_id)))


def page(
    session: Session, lab_id: str, limit: int, offset: int, dataset: str | None, status: str | None
) -> RecoveryList:
    rows, total = Jobs(session, lab_id, KIND).page(limit, offset, dataset=dataset, status=status)
    return RecoveryList(items=[recovery_out(r) for r in rows], total=total, limit=limit, offset=offset)


def cancel(session: Session, lab_id: str, recovery_id: str) -> RecoveryOut:
    """The check and its replicates: queued ones at once, running ones at their next EM iteration."""
    job = job_rows.cancel(session, Jobs(session, lab_id, KIND).get(recovery_id))
    return recovery_out(job)


def plot(session: Session, store: Store, lab_id: str, recovery_id: str) -> bytes:
    """The check's figure (PNG); 409 until the check has succeeded."""
    job = Jobs(session, lab_id, KIND).get(recovery_id)
    key = keys.recovery_plot_key(str(job.options["fit_id"]), job.id)
    if job.status != "succeeded" or not store.exists(key):
        raise Problem(
            409,
            "Recovery check not finished",
            f"the recovery check is {job.status}; its figure is drawn once every replicate has been fitted",
            slug="recovery-not-finished",
            recovery_status=job.status,
        )
    return store.get(key)
