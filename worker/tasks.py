"""Tasks `irc.fit`, `irc.train`, `irc.train_member`, `irc.beliefs`, `irc.design`,
`irc.recovery_replicate`, `irc.recovery`, `irc.crossval_fold`, `irc.crossval`,
`irc.bootstrap_replicate`, `irc.group_cell` and `irc.group_fit`: claim the job row, heartbeat its
lease, run, write the result (and then, for a fit, build its report: see `Followed`).

A duplicate delivery (the row is already claimed or finished) exits at once; a task that lost its
lease stops writing (every write is fenced by the lease owner); cancellation is checked between
EM iterations (fits) and between vector steps (trainings). After a child job (an ensemble
training's member, a fit's bootstrap replicate, a recovery check's replicate, a cross-validation's
fold, a group fit's cell) its parent is brought up to date (a failure fails it) and, once every
child has succeeded, its doorbell rung: the parent's own run is the join. A body may hand its job
off to children it makes (`HandOff`: a fit with a bootstrap): the row then waits for them like any
parent, and the same body runs again as the join.
"""

from __future__ import annotations

import logging
import traceback
from typing import Any, Callable

from celery.exceptions import SoftTimeLimitExceeded
from sqlalchemy import select, update
from sqlalchemy.orm import Session, sessionmaker

from app.core.broker import (
    BELIEFS_TASK,
    BOOTSTRAP_REPLICATE_TASK,
    CROSSVAL_FOLD_TASK,
    CROSSVAL_TASK,
    DESIGN_TASK,
    FIT_TASK,
    GROUP_CELL_TASK,
    GROUP_FIT_TASK,
    RECOVERY_REPLICATE_TASK,
    RECOVERY_TASK,
    TRAIN_MEMBER_TASK,
    TRAIN_TASK,
    enqueue,
)
from app.core.settings import get_settings
from app.db.orm import Job
from app.db.session import session_factory
from app.services import jobs as job_rows
from app.services import purge, quotas, reports
from app.services.stores import open_store
from app.storage.store import Store
from worker.celery_app import app, settings
from worker.lease import Followed, HandOff, JobLease, Lease, LeaseLost, new_owner

log = logging.getLogger("irc.worker")

JobBody = Callable[[Job, JobLease, sessionmaker[Session], Store], "dict[str, Any] | Followed | HandOff"]


class CancelledBeforeStart(Exception):
    """The job was cancelled while it waited in the queue."""


def run_job(job_id: str, body: JobBody) -> str:
    """Claim, run `body(job, lease, sessions, store) -> result dict`, finish. Returns the outcome."""
    cfg = get_settings()
    sessions = session_factory(cfg.resolved_database_url)
    store = open_store(cfg)
    owner = new_owner()
    rules = quotas.policy(cfg)
    with sessions() as session:
        job = job_rows.claim(session, job_id, owner, cfg.lease_seconds, rules)  # the fair share applies
    if job is None:
        log.info(
            "job %s: not claimable (duplicate delivery, finished, cancelled, waiting for its children "
            "or for its lab's share of the workers); skipping",
            job_id,
        )
        settle_parent_of(sessions, job_id)  # a redelivered child whose finish was not followed up
        return "skipped"
    outcome = _run_claimed(job, body, sessions, store, owner, cfg.lease_seconds, cfg.heartbeat_seconds)
    settle_parent_of(sessions, job_id)
    ring_waiting(sessions, rules)
    return outcome


def _run_claimed(
    job: Job,
    body: JobBody,
    sessions: sessionmaker[Session],
    store: Store,
    owner: str,
    lease_seconds: float,
    heartbeat_seconds: float,
) -> str:
    job_id = job.id
    log.info("job %s: claimed by %s (attempt %d)", job_id, owner, job.attempts)
    status, result, error = "failed", None, None
    followed: Followed | None = None
    handed: HandOff | None = None
    try:
        with Lease(sessions, job_id, owner, heartbeat_seconds, lease_seconds) as lease:
            if job.cancel_requested:
                raise CancelledBeforeStart(job_id)
            out = body(job, lease, sessions, store)
            if isinstance(out, HandOff):
                handed = out
            elif isinstance(out, Followed):
                followed, result = out, out.result
            else:
                result = out
            status = "succeeded"
    except LeaseLost:
        log.warning("job %s: lease lost to another worker; stopping without writing", job_id)
        discard_if_purged(sessions, store, job)
        return "lease-lost"
    except SoftTimeLimitExceeded:
        error = {"title": "Time limit", "detail": "the job ran past its time limit"}
    except Exception as e:
        if isinstance(e, _cancellations()):
            status, error = "cancelled", None
        else:
            log.error("job %s failed:\n%s", job_id, traceback.format_exc())
            error = {"title": type(e).__name__, "detail": str(e) or type(e).__name__}
    if handed is not None and status == "succeeded":
        with sessions() as session:
            if job_rows.hand_off(session, job_id, owner, handed.result, handed.children, app):
                log.info("job %s: waits for its %d child jobs", job_id, len(handed.children))
                return "handed-off"
        log.warning("job %s: its lease had moved on; its child jobs were not queued", job_id)
        discard_if_purged(sessions, store, job)
        return "lease-lost"
    with sessions() as session:
        if followed is not None and status == "succeeded":
            assert result is not None
            written = reports.finish_with_report(session, job_id, owner, result, lease_seconds)
        else:
            written = job_rows.finish(session, job_id, owner, status, result=result, error=error)
    if not written:
        log.warning("job %s: finished as %s but the lease had moved on; result not written", job_id, status)
        discard_if_purged(sessions, store, job)
        return "lease-lost"
    if followed is not None and status == "succeeded":
        try:
            followed.after(lease_seconds, heartbeat_seconds)
        except Exception:  # the job stands (the follow-up records its own failures; the reaper the rest)
            log.exception("job %s: the work after its result failed", job_id)
    return status


def discard_if_purged(sessions: sessionmaker[Session], store: Store, job: Job) -> None:
    """After a write this worker could not record: if the job (or the fit it wrote for, a beliefs
    job's `fit_id`) was purged meanwhile, remove what it wrote under the fit's folder, so that a
    purge stays a purge (app.services.purge). The orphan sweep is the backstop if this fails."""
    owners = [job.id, *([str(job.options["fit_id"])] if (job.options or {}).get("fit_id") else [])]
    try:
        with sessions() as session:
            for owner in owners:
                if purge.discard_if_purged(session, store, owner):
                    log.warning("job %s: %s was purged while the job ran; its files are removed", job.id, owner)
    except Exception:  # the database blinked: the orphan sweep removes the folder later
        log.exception("job %s: could not check whether it was purged", job.id)


def ring_waiting(sessions: sessionmaker[Session], rules: quotas.Policy) -> None:
    """This worker's place is free: ring the jobs the fair share kept waiting that may run now
    (app.services.jobs.ring_waiting); the reaper does the same each round if this fails."""
    try:
        with sessions() as session:
            job_rows.ring_waiting(session, lambda kind, job_id: enqueue(app, kind, job_id), rules)
    except Exception:
        log.exception("could not ring the jobs waiting for a place")


def settle_parent_of(sessions: sessionmaker[Session], job_id: str) -> None:
    """If the job is a child: its parent brought up to date with its children (app.services.jobs.
    settle_family), and rung when every child has succeeded. A lost ring is rung again by the reaper."""
    try:
        with sessions() as session:
            parent_id = session.scalar(select(Job.parent_id).where(Job.id == job_id))
            if parent_id is None or not job_rows.settle_family(session, parent_id):
                return
            kind = session.scalar(select(Job.kind).where(Job.id == parent_id))
            if kind is None or not job_rows.mark_rung(session, parent_id):
                return
        try:
            enqueue(app, kind, parent_id)
            log.info("job %s: the last child succeeded; parent %s rung", job_id, parent_id)
        except Exception as e:  # broker down: the reaper rings it
            log.warning("could not ring parent %s (%s); the reaper will", parent_id, e)
            with sessions() as session:
                session.execute(
                    update(Job).where(Job.id == parent_id, Job.lease_owner.is_(None)).values(enqueued_at=None)
                )
                session.commit()
    except Exception:  # the database blinked: the reaper settles the parent on its next round
        log.exception("job %s: could not settle its parent", job_id)


def _cancellations() -> tuple[type[Exception], ...]:
    # Imported when first needed: the Celery parent process never loads torch, its children do.
    from models.agent.training import TrainingCancelled
    from models.inference import FitCancelled
    from worker.beliefs import BeliefsCancelled
    from worker.design import DesignCancelled

    return CancelledBeforeStart, FitCancelled, TrainingCancelled, BeliefsCancelled, DesignCancelled


def job_task(name: str, soft_limit_s: float) -> Callable[[Callable[[str], str]], Any]:
    """A Celery task over a job row: acknowledged when it ends (a dead worker's message comes
    back), its soft time limit raising SoftTimeLimitExceeded and a hard one two minutes later."""
    return app.task(
        name=name,
        acks_late=True,
        reject_on_worker_lost=True,
        soft_time_limit=soft_limit_s,
        time_limit=soft_limit_s + 120,
    )


@job_task(FIT_TASK, settings.fit_soft_time_limit_s)
def fit_task(job_id: str) -> str:
    from worker.fit import run_fit

    return run_job(job_id, run_fit)


@job_task(BELIEFS_TASK, settings.fit_soft_time_limit_s)
def beliefs_task(job_id: str) -> str:
    """A succeeded fit's belief table (worker/beliefs.py)."""
    from worker.beliefs import run_beliefs

    return run_job(job_id, run_beliefs)


@job_task(DESIGN_TASK, settings.fit_soft_time_limit_s)
def design_task(job_id: str) -> str:
    """A succeeded fit's experiment design (worker/design.py)."""
    from worker.design import run_design

    return run_job(job_id, run_design)


@job_task(RECOVERY_REPLICATE_TASK, settings.fit_soft_time_limit_s)
def recovery_replicate_task(job_id: str) -> str:
    """One replicate of a recovery check (a child job; worker/recovery.py)."""
    from worker.recovery import run_replicate

    return run_job(job_id, run_replicate)


@job_task(RECOVERY_TASK, settings.fit_soft_time_limit_s)
def recovery_task(job_id: str) -> str:
    """A recovery check's join, once every replicate has been fitted (worker/recovery.py)."""
    from worker.recovery import run_recovery

    return run_job(job_id, run_recovery)


@job_task(BOOTSTRAP_REPLICATE_TASK, settings.fit_soft_time_limit_s)
def bootstrap_replicate_task(job_id: str) -> str:
    """One parametric-bootstrap replicate of a fit (a child job; the fit's task joins them: worker/fit.py)."""
    from worker.fit import run_bootstrap_replicate

    return run_job(job_id, run_bootstrap_replicate)


@job_task(CROSSVAL_FOLD_TASK, settings.fit_soft_time_limit_s)
def crossval_fold_task(job_id: str) -> str:
    """One fold of a cross-validation (a child job; worker/cross_validation.py)."""
    from worker.cross_validation import run_fold

    return run_job(job_id, run_fold)


@job_task(CROSSVAL_TASK, settings.fit_soft_time_limit_s)
def crossval_task(job_id: str) -> str:
    """A cross-validation's join, once every fold has been fitted (worker/cross_validation.py)."""
    from worker.cross_validation import run_cross_validation

    return run_job(job_id, run_cross_validation)


@job_task(GROUP_CELL_TASK, settings.fit_soft_time_limit_s)
def group_cell_task(job_id: str) -> str:
    """One cell of a group fit: a fit of a subject's trials (a child job; worker/group.py)."""
    from worker.group import run_cell

    return run_job(job_id, run_cell)


@job_task(GROUP_FIT_TASK, settings.fit_soft_time_limit_s)
def group_fit_task(job_id: str) -> str:
    """A group fit's join, once every cell has been fitted (worker/group.py)."""
    from worker.group import run_group_fit

    return run_job(job_id, run_group_fit)


@job_task(TRAIN_TASK, settings.train_soft_time_limit_s)
def train_task(job_id: str) -> str:
    """A training: one network, or the join of an ensemble training's members."""
    from worker.train import after_training, run_train

    outcome = run_job(job_id, run_train)
    after_training(job_id)
    return outcome


@job_task(TRAIN_MEMBER_TASK, settings.train_soft_time_limit_s)
def train_member_task(job_id: str) -> str:
    """One member of an ensemble training (a child job)."""
    from worker.train import after_training, run_member

    outcome = run_job(job_id, run_member)
    after_training(job_id)
    return outcome
