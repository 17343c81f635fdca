"""Running a job's body as the worker runs it (claim, run, finish), in the test's process: the
worker's code without its process (tests/worker/test_tasks.py runs real worker processes)."""

from __future__ import annotations

from typing import Any, Callable

OWNER = "test-worker"


class HeldLease:
    """A lease that is never lost and never asked to stop."""

    owner = OWNER

    @staticmethod
    def should_stop() -> bool:
        return False


def run_here(settings: Any, job_id: str, body: Callable[..., Any]) -> str:
    """Claim the job, run `body(job, lease, sessions, store)`, finish it as succeeded with the body's
    result or as failed with its error, and settle its parent if it has one; returns the status. A
    body that hands off to children (worker.lease.HandOff) leaves them queued, unrung, and the job
    waiting for them: "handed-off"."""
    from app.db.session import session_factory
    from app.services.jobs import claim, finish, hand_off, settle_family
    from app.storage.store import LocalStore
    from worker.lease import HandOff

    sessions = session_factory(settings.resolved_database_url)
    with sessions() as session:
        job = claim(session, job_id, OWNER, 60)
        assert job is not None, f"job {job_id} is not claimable"
        session.expunge(job)
    status, result, error = "succeeded", None, None
    try:
        result = body(job, HeldLease, sessions, LocalStore(settings.resolved_artifact_dir))
    except Exception as e:
        status, error = "failed", {"title": type(e).__name__, "detail": str(e)}
    if isinstance(result, HandOff):
        with sessions() as session:
            assert hand_off(session, job_id, OWNER, result.result, result.children, None)
        return "handed-off"
    with sessions() as session:
        assert finish(session, job_id, OWNER, status, result=result, error=error)
        if job.parent_id is not None:
            settle_family(session, job.parent_id)
    return status
