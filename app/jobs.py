"""Job rows as the source of truth: claim, heartbeat, progress, finish, reap.

Every transition is one conditional UPDATE, so two workers (or a worker and the reaper) never
both win: a claim succeeds only on a queued job or a running one whose lease expired; every later
write is fenced by the lease owner, so a worker that lost its lease cannot overwrite the result.
"""

from __future__ import annotations

import datetime as dt
import logging
from typing import Callable

from sqlalchemy import and_, func, or_, select, update
from sqlalchemy.orm import Session

from app.orm import Job, utcnow

log = logging.getLogger("irc.jobs")
TERMINAL = ("succeeded", "failed", "cancelled")


def claim(session: Session, job_id: str, owner: str, lease_seconds: float) -> Job | None:
    now = utcnow()
    stmt = (update(Job)
            .where(Job.id == job_id, Job.deleted_at.is_(None), Job.attempts < Job.max_attempts,
                   or_(Job.status == "queued", and_(Job.status == "running", Job.lease_expires_at < now)))
            .values(status="running", lease_owner=owner, lease_expires_at=now + dt.timedelta(seconds=lease_seconds),
                    attempts=Job.attempts + 1, started_at=func.coalesce(Job.started_at, now), updated_at=now))
    won = session.execute(stmt).rowcount == 1
    session.commit()
    return session.get(Job, job_id, populate_existing=True) if won else None


def heartbeat(session: Session, job_id: str, owner: str, lease_seconds: float) -> tuple[bool, bool]:
    """Extend the lease. Returns (still the owner, cancel requested)."""
    now = utcnow()
    rc = session.execute(update(Job).where(Job.id == job_id, Job.lease_owner == owner, Job.status == "running")
                         .values(lease_expires_at=now + dt.timedelta(seconds=lease_seconds))).rowcount
    session.commit()
    cancel = bool(session.scalar(select(Job.cancel_requested).where(Job.id == job_id)))
    return rc == 1, cancel


def write_progress(session: Session, job_id: str, owner: str, progress: dict) -> bool:
    now = utcnow()
    rc = session.execute(update(Job).where(Job.id == job_id, Job.lease_owner == owner, Job.status == "running")
                         .values(progress={**progress, "updated_at": now.isoformat()}, updated_at=now)).rowcount
    session.commit()
    return rc == 1


def finish(session: Session, job_id: str, owner: str, status: str, result: dict | None = None,
           error: dict | None = None) -> bool:
    assert status in TERMINAL
    now = utcnow()
    rc = session.execute(update(Job).where(Job.id == job_id, Job.lease_owner == owner, Job.status == "running")
                         .values(status=status, result=result, error=error, finished_at=now, updated_at=now,
                                 lease_expires_at=None)).rowcount
    session.commit()
    return rc == 1


def cancel(session: Session, job: Job) -> Job:
    """Queued: cancelled at once. Running: the worker sees the flag between EM iterations."""
    now = utcnow()
    session.execute(update(Job).where(Job.id == job.id, Job.status == "queued")
                    .values(status="cancelled", cancel_requested=True, finished_at=now, updated_at=now))
    session.execute(update(Job).where(Job.id == job.id, Job.status == "running")
                    .values(cancel_requested=True, updated_at=now))
    session.commit()
    return session.get(Job, job.id, populate_existing=True)


def reap(session: Session, enqueue: Callable[[str, str], None], requeue_after_seconds: float) -> dict[str, int]:
    """Requeue running jobs whose lease expired (their worker died), fail those past the attempts cap,
    and ring again for queued jobs nobody claimed (a lost broker message). Safe to run anywhere, often."""
    now = utcnow()
    counts = {"requeued": 0, "failed": 0, "reenqueued": 0}
    expired = session.execute(select(Job.id, Job.kind, Job.attempts, Job.max_attempts)
                              .where(Job.status == "running", Job.lease_expires_at < now)).all()
    to_enqueue: list[tuple[str, str]] = []
    for job_id, kind, attempts, max_attempts in expired:
        still_expired = and_(Job.id == job_id, Job.status == "running", Job.lease_expires_at < now)
        if attempts >= max_attempts:
            error = {"title": "Worker lost", "detail": f"the worker running this job stopped {attempts} times "
                     f"without finishing (lease expired); giving up after {max_attempts} attempts"}
            rc = session.execute(update(Job).where(still_expired).values(
                status="failed", error=error, finished_at=now, updated_at=now, lease_owner=None,
                lease_expires_at=None)).rowcount
            counts["failed"] += rc
        else:
            rc = session.execute(update(Job).where(still_expired).values(
                status="queued", lease_owner=None, lease_expires_at=None, enqueued_at=now, updated_at=now)).rowcount
            if rc:
                counts["requeued"] += 1
                to_enqueue.append((kind, job_id))
    stale = now - dt.timedelta(seconds=requeue_after_seconds)
    for job_id, kind in session.execute(select(Job.id, Job.kind).where(
            Job.status == "queued", Job.deleted_at.is_(None),
            or_(Job.enqueued_at.is_(None), Job.enqueued_at < stale))).all():
        rc = session.execute(update(Job).where(Job.id == job_id, Job.status == "queued",
                                               or_(Job.enqueued_at.is_(None), Job.enqueued_at < stale))
                             .values(enqueued_at=now)).rowcount
        if rc:
            counts["reenqueued"] += 1
            to_enqueue.append((kind, job_id))
    session.commit()
    for kind, job_id in to_enqueue:  # after commit: the row says queued before the doorbell rings
        try:
            enqueue(kind, job_id)
        except Exception as e:  # broker down: the next round rings again
            log.warning("could not enqueue %s %s: %s", kind, job_id, e)
    return counts
