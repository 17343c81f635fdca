"""Tasks `irc.fit` and `irc.train`: claim the job row, heartbeat its lease, run, write the result.

A duplicate delivery (the row is already claimed or finished) exits at once; a task that lost its
lease stops writing (every write is fenced by the lease owner); cancellation is checked between
EM iterations (fits) and between vector steps (trainings).
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import traceback
import uuid

from celery.exceptions import SoftTimeLimitExceeded

from app import jobs as job_rows
from app.broker import FIT_TASK, TRAIN_TASK
from app.db import session_factory
from app.settings import get_settings
from app.store import LocalStore
from worker.celery_app import app, settings

log = logging.getLogger("irc.worker")


class LeaseLost(Exception):
    pass


class Lease:
    """Renews the job's lease every heartbeat from a thread; tells the task when to stop."""

    def __init__(self, sessions, job_id: str, owner: str):
        self.sessions, self.job_id, self.owner = sessions, job_id, owner
        self.cancelled = threading.Event()
        self.lost = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"lease-{job_id[:8]}", daemon=True)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(timeout=5)

    def _run(self):
        while not self._stop.wait(settings.heartbeat_seconds):
            try:
                with self.sessions() as session:
                    owner, cancel = job_rows.heartbeat(session, self.job_id, self.owner, settings.lease_seconds)
            except Exception as e:  # database blip: the lease has slack for a few missed beats
                log.warning("heartbeat for %s failed: %s", self.job_id, e)
                continue
            if not owner:
                self.lost.set()
            if cancel:
                self.cancelled.set()

    def should_stop(self) -> bool:
        if self.lost.is_set():
            raise LeaseLost(self.job_id)
        return self.cancelled.is_set()


def _owner() -> str:
    return f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"


def run_job(job_id: str, body) -> str:
    """Claim, run `body(job, lease, sessions, store) -> result dict`, finish. Returns the outcome."""
    cfg = get_settings()
    sessions = session_factory(cfg.resolved_database_url)
    store = LocalStore(cfg.resolved_artifact_dir)
    owner = _owner()
    with sessions() as session:
        job = job_rows.claim(session, job_id, owner, cfg.lease_seconds)
    if job is None:
        log.info("job %s: not claimable (duplicate delivery, finished or cancelled); skipping", job_id)
        return "skipped"
    log.info("job %s: claimed by %s (attempt %d)", job_id, owner, job.attempts)
    status, result, error = "failed", None, None
    try:
        with Lease(sessions, job_id, owner) as lease:
            if job.cancel_requested:
                raise CancelledBeforeStart(job_id)
            result = body(job, lease, sessions, store)
            status = "succeeded"
    except LeaseLost:
        log.warning("job %s: lease lost to another worker; stopping without writing", job_id)
        return "lease-lost"
    except SoftTimeLimitExceeded:
        error = {"title": "Time limit", "detail": "the job ran past its time limit"}
    except Exception as e:
        if isinstance(e, _cancellations()):
            status, error = "cancelled", None
        else:
            log.error("job %s failed:\n%s", job_id, traceback.format_exc())
            error = {"title": type(e).__name__, "detail": str(e) or type(e).__name__}
    with sessions() as session:
        written = job_rows.finish(session, job_id, owner, status, result=result, error=error)
    if not written:
        log.warning("job %s: finished as %s but the lease had moved on; result not written", job_id, status)
        return "lease-lost"
    return status


class CancelledBeforeStart(Exception):
    """The job was cancelled while it waited in the queue."""


def _cancellations() -> tuple[type[Exception], ...]:
    # Imported when first needed: the Celery parent process never loads torch, its children do.
    from models.inference import FitCancelled
    from models.agent.training import TrainingCancelled
    return CancelledBeforeStart, FitCancelled, TrainingCancelled


@app.task(name=FIT_TASK, acks_late=True, reject_on_worker_lost=True,
          soft_time_limit=settings.fit_soft_time_limit_s, time_limit=settings.fit_soft_time_limit_s + 120)
def fit_task(job_id: str) -> str:
    from worker.fit import run_fit
    return run_job(job_id, run_fit)


@app.task(name=TRAIN_TASK, acks_late=True, reject_on_worker_lost=True,
          soft_time_limit=settings.train_soft_time_limit_s, time_limit=settings.train_soft_time_limit_s + 120)
def train_task(job_id: str) -> str:
    from worker.train import after_training, run_train
    outcome = run_job(job_id, run_train)
    after_training(job_id)
    return outcome
