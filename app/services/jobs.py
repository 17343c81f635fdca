"""Job rows as the source of truth: claim, heartbeat, progress, finish, cancel, reap; submitting
new jobs (the broker is rung only after their rows committed); the fields every job shows; job
metrics read from the rows.

Every transition is one conditional UPDATE, so two workers (or a worker and the reaper) never
both win: a claim succeeds only on a queued job or a running one whose lease expired; every later
write is fenced by the lease owner, so a worker that lost its lease cannot overwrite the result.
"""

from __future__ import annotations

import datetime as dt
import logging
from typing import Any, Callable, Iterator

from celery import Celery
from prometheus_client.core import GaugeMetricFamily, HistogramMetricFamily, Metric
from sqlalchemy import CursorResult, Executable, and_, func, or_, select, update
from sqlalchemy.orm import Session, sessionmaker

from app.core.broker import enqueue
from app.db.orm import Job, utcnow
from app.services.idempotency import Answer, IdempotentRequest, remember

log = logging.getLogger("irc.jobs")
TERMINAL = ("succeeded", "failed", "cancelled")
DURATION_BUCKETS = (1, 5, 10, 30, 60, 120, 300, 600, 1800, 3600, float("inf"))


def _changed(session: Session, statement: Executable) -> int:
    """Rows an UPDATE changed."""
    result = session.execute(statement)
    assert isinstance(result, CursorResult)
    return result.rowcount


# -- the worker's side: claim, heartbeat, progress, finish -----------------------------------------

def claim(session: Session, job_id: str, owner: str, lease_seconds: float) -> Job | None:
    now = utcnow()
    stmt = (update(Job)
            .where(Job.id == job_id, Job.deleted_at.is_(None), Job.attempts < Job.max_attempts,
                   or_(Job.status == "queued", and_(Job.status == "running", Job.lease_expires_at < now)))
            .values(status="running", lease_owner=owner, lease_expires_at=now + dt.timedelta(seconds=lease_seconds),
                    attempts=Job.attempts + 1, started_at=func.coalesce(Job.started_at, now), updated_at=now))
    won = _changed(session, stmt) == 1
    session.commit()
    return session.get(Job, job_id, populate_existing=True) if won else None


def heartbeat(session: Session, job_id: str, owner: str, lease_seconds: float) -> tuple[bool, bool]:
    """Extend the lease. Returns (still the owner, cancel requested)."""
    now = utcnow()
    rc = _changed(session, update(Job).where(Job.id == job_id, Job.lease_owner == owner, Job.status == "running")
                  .values(lease_expires_at=now + dt.timedelta(seconds=lease_seconds)))
    session.commit()
    cancel = bool(session.scalar(select(Job.cancel_requested).where(Job.id == job_id)))
    return rc == 1, cancel


def write_progress(session: Session, job_id: str, owner: str, progress: dict[str, Any]) -> bool:
    now = utcnow()
    rc = _changed(session, update(Job).where(Job.id == job_id, Job.lease_owner == owner, Job.status == "running")
                  .values(progress={**progress, "updated_at": now.isoformat()}, updated_at=now))
    session.commit()
    return rc == 1


def finish(session: Session, job_id: str, owner: str, status: str, result: dict[str, Any] | None = None,
           error: dict[str, Any] | None = None) -> bool:
    assert status in TERMINAL
    now = utcnow()
    rc = _changed(session, update(Job).where(Job.id == job_id, Job.lease_owner == owner, Job.status == "running")
                  .values(status=status, result=result, error=error, finished_at=now, updated_at=now,
                          lease_expires_at=None))
    session.commit()
    return rc == 1


# -- the API's side: submit, cancel, what a job shows ----------------------------------------------

def submit(session: Session, celery: Celery, jobs: list[Job], request: IdempotentRequest,
           answer_of: Callable[[], Answer]) -> Answer:
    """Commit the job rows with the idempotency record of their answer (`answer_of()`, built once
    the rows are flushed), then ring the broker for each."""
    now = utcnow()
    for job in jobs:
        job.enqueued_at = now
        session.add(job)
    session.flush()
    answer = answer_of()
    remember(session, request, answer)
    session.commit()
    for job in jobs:
        _ring(session, celery, job)
    return answer


def _ring(session: Session, celery: Celery, job: Job) -> None:
    try:
        enqueue(celery, job.kind, job.id)
    except Exception as e:  # the broker is down: the job is safe in the database; the reaper rings later
        log.warning("enqueue of %s failed (%s); the reaper will retry", job.id, e)
        session.execute(update(Job).where(Job.id == job.id, Job.status == "queued").values(enqueued_at=None))
        session.commit()


def cancel(session: Session, job: Job) -> Job:
    """Queued: cancelled at once. Running: the worker sees the flag between EM iterations."""
    now = utcnow()
    session.execute(update(Job).where(Job.id == job.id, Job.status == "queued")
                    .values(status="cancelled", cancel_requested=True, finished_at=now, updated_at=now))
    session.execute(update(Job).where(Job.id == job.id, Job.status == "running")
                    .values(cancel_requested=True, updated_at=now))
    session.commit()
    refreshed = session.get(Job, job.id, populate_existing=True)
    assert refreshed is not None  # rows are never removed, only marked deleted
    return refreshed


def job_fields(job: Job, base: str) -> dict[str, Any]:
    """What every job shows (app.schemas.common.JobFields) but its result; `base`: its URL."""
    links = {"self": base, "cancel": base + "/cancel"}
    if job.dataset_id:
        links["dataset"] = f"/v1/datasets/{job.dataset_id}"
    return {"id": job.id, "kind": job.kind, "status": job.status, "dataset": job.dataset_id,
            "ensemble": {"ref": job.ensemble_ref, "name": job.ensemble_name, "version": job.ensemble_version,
                         "sha256": job.ensemble_sha256},
            "options": job.options, "attempts": job.attempts, "cancel_requested": job.cancel_requested,
            "progress": job.progress, "error": job.error, "created_at": job.created_at,
            "started_at": job.started_at, "finished_at": job.finished_at, "links": links}


# -- the reaper's round ----------------------------------------------------------------------------

def reap(session: Session, ring: Callable[[str, str], None], requeue_after_seconds: float) -> dict[str, int]:
    """Requeue running jobs whose lease expired (their worker died), fail those past the attempts cap,
    and ring again for queued jobs nobody claimed (a lost broker message). Safe to run anywhere, often.
    `ring(kind, job_id)` rings the broker."""
    now = utcnow()
    counts = {"requeued": 0, "failed": 0, "reenqueued": 0}
    to_ring = _requeue_expired(session, now, counts)
    stale = now - dt.timedelta(seconds=requeue_after_seconds)
    for job_id, kind in session.execute(select(Job.id, Job.kind).where(
            Job.status == "queued", Job.deleted_at.is_(None),
            or_(Job.enqueued_at.is_(None), Job.enqueued_at < stale))).all():
        rc = _changed(session, update(Job).where(Job.id == job_id, Job.status == "queued",
                                                 or_(Job.enqueued_at.is_(None), Job.enqueued_at < stale))
                      .values(enqueued_at=now))
        if rc:
            counts["reenqueued"] += 1
            to_ring.append((kind, job_id))
    session.commit()
    for kind, job_id in to_ring:  # after commit: the row says queued before the doorbell rings
        try:
            ring(kind, job_id)
        except Exception as e:  # broker down: the next round rings again
            log.warning("could not enqueue %s %s: %s", kind, job_id, e)
    return counts


def _requeue_expired(session: Session, now: dt.datetime, counts: dict[str, int]) -> list[tuple[str, str]]:
    """Running jobs whose lease expired: queued again, or failed past their attempts cap. Returns
    the (kind, id) of those to ring for."""
    expired = session.execute(select(Job.id, Job.kind, Job.attempts, Job.max_attempts)
                              .where(Job.status == "running", Job.lease_expires_at < now)).all()
    to_ring: list[tuple[str, str]] = []
    for job_id, kind, attempts, max_attempts in expired:
        still_expired = and_(Job.id == job_id, Job.status == "running", Job.lease_expires_at < now)
        if attempts >= max_attempts:
            error = {"title": "Worker lost", "detail": f"the worker running this job stopped {attempts} times "
                     f"without finishing (lease expired); giving up after {max_attempts} attempts"}
            counts["failed"] += _changed(session, update(Job).where(still_expired).values(
                status="failed", error=error, finished_at=now, updated_at=now, lease_owner=None,
                lease_expires_at=None))
        elif _changed(session, update(Job).where(still_expired).values(
                status="queued", lease_owner=None, lease_expires_at=None, enqueued_at=now, updated_at=now)):
            counts["requeued"] += 1
            to_ring.append((kind, job_id))
    return to_ring


# -- metrics ---------------------------------------------------------------------------------------

class JobCollector:
    """Prometheus families read from the rows at scrape time, so they are right whichever process
    (the API or any worker) did the work: jobs by kind and status, durations of finished ones."""

    def __init__(self, sessions: sessionmaker[Session]):
        self.sessions = sessions

    def collect(self) -> Iterator[Metric]:
        jobs = GaugeMetricFamily("irc_jobs", "Jobs by kind and status", labels=["kind", "status"])
        durations = HistogramMetricFamily("irc_job_duration_seconds", "Wall time of finished jobs (started → "
                                          "finished)", labels=["kind"])
        try:
            with self.sessions() as session:
                for kind, status, n in session.execute(select(Job.kind, Job.status, func.count())
                                                       .group_by(Job.kind, Job.status)).all():
                    jobs.add_metric([kind, status], n)
                rows = session.execute(select(Job.kind, Job.started_at, Job.finished_at)
                                       .where(Job.status == "succeeded", Job.started_at.is_not(None))
                                       .order_by(Job.finished_at.desc()).limit(10_000)).all()
        except Exception:  # database down: metrics still answer, without these families
            return
        for kind in sorted({r[0] for r in rows}):
            secs = [(f - s).total_seconds() for k, s, f in rows if k == kind and f is not None and s is not None]
            buckets = [(str(b), sum(1 for x in secs if x <= b)) for b in DURATION_BUCKETS]
            durations.add_metric([kind], buckets=buckets, sum_value=sum(secs))
        yield jobs
        yield durations
