"""A job's lease, held while a worker runs it: renewed by a heartbeat thread; `should_stop` tells
the job's code (between EM iterations, between vector steps) whether to stop, and raises LeaseLost
once another worker owns the job (a job that lost its lease must not write anything)."""

from __future__ import annotations

import logging
import os
import socket
import threading
import uuid
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Callable, Protocol

from sqlalchemy.orm import Session, sessionmaker

from app.services import jobs as job_rows

log = logging.getLogger("irc.worker")


class LeaseLost(Exception):
    """Another worker owns the job now (this one's lease expired and the job was claimed again)."""


class JobLease(Protocol):
    """What a job's code sees of its lease."""

    owner: str

    def should_stop(self) -> bool: ...


@dataclass(frozen=True)
class Followed:
    """A body's result with work that comes after it: a fit's report. The row is finished as
    succeeded with the result first (keeping its lease, app.services.reports.finish_with_report),
    then `after(lease_seconds, heartbeat_seconds)` runs in the same task and records its own
    outcome on the row.

    Why in the same task and not a task (or job) of its own: the report needs the fit's ensemble
    and trials, which this process has loaded already; a separate task would load them again and
    would need its own delivery, retries and lost-message handling, for a step whose failure must
    never touch the fit. A worker that dies here leaves the report pending under an expiring lease:
    the reaper fails it (and every reader sees it failed once the lease expired)."""

    result: dict[str, Any]
    after: Callable[[float, float], None]


@dataclass(frozen=True)
class HandOff:
    """A body's first phase is done and the rest runs as child jobs: the row keeps `result` so far
    and waits, leaseless, for `children` (new Job rows, queued by app.services.jobs.hand_off); once
    every child has succeeded the job is rung and claimed again, and its body runs as the join
    (it finds its children succeeded). A fit's bootstrap replicates run this way."""

    result: dict[str, Any]
    children: list[Any]


def new_owner() -> str:
    """This process's name on the rows it leases: host, pid and a random part."""
    return f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"


class Lease:
    """Renews the job's lease every `heartbeat_seconds` from a thread (for `lease_seconds` each
    time); records a cancel request and a lost lease for `should_stop`."""

    def __init__(
        self, sessions: sessionmaker[Session], job_id: str, owner: str, heartbeat_seconds: float, lease_seconds: float
    ):
        self.sessions, self.job_id, self.owner = sessions, job_id, owner
        self.heartbeat_seconds, self.lease_seconds = heartbeat_seconds, lease_seconds
        self.cancelled = threading.Event()
        self.lost = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"lease-{job_id[:8]}", daemon=True)

    def __enter__(self) -> Lease:
        self._thread.start()
        return self

    def __exit__(
        self, kind: type[BaseException] | None, value: BaseException | None, traceback: TracebackType | None
    ) -> None:
        self._stop.set()
        self._thread.join(timeout=5)

    def _run(self) -> None:
        while not self._stop.wait(self.heartbeat_seconds):
            try:
                with self.sessions() as session:
                    owner, cancel = self._beat(session)
            except Exception as e:  # database blip: the lease has slack for a few missed beats
                log.warning("heartbeat for %s failed: %s", self.job_id, e)
                continue
            if not owner:
                self.lost.set()
            if cancel:
                self.cancelled.set()

    def _beat(self, session: Session) -> tuple[bool, bool]:
        """One renewal: (still the owner, cancel requested)."""
        return job_rows.heartbeat(session, self.job_id, self.owner, self.lease_seconds)

    def should_stop(self) -> bool:
        """True once the job was asked to cancel; LeaseLost once the lease is gone."""
        if self.lost.is_set():
            raise LeaseLost(self.job_id)
        return self.cancelled.is_set()


class ReportLease(Lease):
    """The lease a succeeded fit's row keeps while its worker builds the report (app.services.reports):
    renewed the same way; a cancel no longer applies (the fit is done)."""

    def _beat(self, session: Session) -> tuple[bool, bool]:
        from app.services import reports

        return reports.renew_report_lease(session, self.job_id, self.owner, self.lease_seconds), False


def renew(sessions: sessionmaker[Session], lease: JobLease, job_id: str, lease_seconds: float) -> None:
    """Extend the lease now, before a step that must not run without it; LeaseLost if it is gone."""
    with sessions() as session:
        owner, _ = job_rows.heartbeat(session, job_id, lease.owner, lease_seconds)
    if not owner:
        raise LeaseLost(job_id)


def write_progress(
    sessions: sessionmaker[Session],
    lease: JobLease,
    job_id: str,
    progress: dict[str, object],
    parent_id: str | None = None,
) -> None:
    """The job's progress on its row, fenced by the lease; LeaseLost if it is gone. A child's
    (`parent_id`) is rolled up into its parent's row too."""
    with sessions() as session:
        if not job_rows.write_progress(session, job_id, lease.owner, progress):
            raise LeaseLost(job_id)
        if parent_id is not None:
            job_rows.write_rolled_up(session, parent_id)
