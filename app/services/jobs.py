"""Job rows as the source of truth: claim, heartbeat, progress, finish, cancel, reap; submitting
new jobs (the broker is rung only after their rows committed); the fields every job shows; job
metrics read from the rows; parents and their children.

Every transition is one conditional UPDATE, so two workers (or a worker and the reaper) never
both win: a claim succeeds only on a queued job or a running one whose lease expired; every later
write is fenced by the lease owner, so a worker that lost its lease cannot overwrite the result.

A job may have children (rows whose parent_id is its id: the members of an ensemble training,
the replicates of a fit's recovery check). The children run in parallel, each
a job like any other (claimed, leased, retried after a worker's death up to its attempts). The
parent is the resource a user polls and the only one the API shows. It turns running when its
first child is claimed; its progress is its children's rolled up (`roll_up`: counts, sums, each
child's own progress); a cancel of the parent cancels its children; a child that fails (its error
is final, or the reaper gave up on it) fails the parent with its error and cancels its siblings
(`settle_family`). The parent itself runs, claimed and leased like any job, only once every child
has succeeded: its own body is the join (for a training: assemble the members and register the
version). The last child to succeed rings its doorbell, and the reaper rings it again if that
ring was lost.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import logging
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Iterator

from celery import Celery
from prometheus_client.core import GaugeMetricFamily, HistogramMetricFamily, Metric
from sqlalchemy import ColumnElement, CursorResult, Executable, and_, func, or_, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, aliased, sessionmaker

from app.core.broker import enqueue
from app.core.ids import new_id
from app.core.problems import Problem
from app.db.orm import Job, utcnow
from app.db.repositories import Jobs
from app.services import quotas
from app.services.idempotency import Answer, IdempotentRequest, remember

log = logging.getLogger("irc.jobs")
TERMINAL = ("succeeded", "failed", "cancelled")
DURATION_BUCKETS = (1, 5, 10, 30, 60, 120, 300, 600, 1800, 3600, float("inf"))


def _changed(session: Session, statement: Executable) -> int:
    """Rows an UPDATE changed."""
    result = session.execute(statement)
    assert isinstance(result, CursorResult)
    return result.rowcount


_Child = aliased(Job, name="child")


def _children_pending() -> ColumnElement[bool]:
    """The job (Job) has a child that has not succeeded: it cannot run yet (or never will)."""
    return select(_Child.id).where(_Child.parent_id == Job.id, _Child.status != "succeeded").exists()


def _runnable(now: dt.datetime) -> ColumnElement[bool]:
    """What a worker may claim: a queued job, a running one whose lease expired (its worker died) or
    a parent running on its children's behalf (no lease of its own yet); never one with a child that
    has not succeeded."""
    return and_(
        Job.deleted_at.is_(None),
        Job.attempts < Job.max_attempts,
        or_(
            Job.status == "queued",
            and_(Job.status == "running", Job.lease_expires_at < now),
            and_(Job.status == "running", Job.lease_owner.is_(None)),
        ),
        ~_children_pending(),
    )


# -- the worker's side: claim, heartbeat, progress, finish -----------------------------------------


def claim(
    session: Session, job_id: str, owner: str, lease_seconds: float, rules: quotas.Policy | None = None
) -> Job | None:
    """Take the job (see _runnable) under a lease. A child's claim turns its queued parent running.

    With `rules` (the worker always passes them) the fair share applies: while another lab under
    its own running quota has work waiting, a lab at its running quota gets no further worker;
    the job stays queued (not failed, no attempt spent) with its doorbell marked unrung, and is
    rung again when a place frees (ring_waiting, and the reaper). The count is taken in the claim's
    own UPDATE, after the lab's row is locked on PostgreSQL, so two workers cannot both take the
    last place."""
    now = utcnow()
    share: list[ColumnElement[bool]] = []
    if rules is not None:
        lab_id = session.scalar(select(Job.lab_id).where(Job.id == job_id))
        limit = running_limits(session, [lab_id], rules, now).get(lab_id) if lab_id is not None else None
        if lab_id is not None and limit is not None:
            quotas.lock_lab(session, lab_id)
            share.append(quotas.running_count_of(lab_id, now) < limit)
    stmt = (
        update(Job)
        .where(Job.id == job_id, _runnable(now), *share)
        .values(
            status="running",
            lease_owner=owner,
            lease_expires_at=now + dt.timedelta(seconds=lease_seconds),
            attempts=Job.attempts + 1,
            started_at=func.coalesce(Job.started_at, now),
            updated_at=now,
        )
    )
    won = _changed(session, stmt) == 1
    if not won and share:
        # Runnable but for the share: wait unrung (enqueued_at NULL), as after a lost ring.
        deferred = _changed(
            session,
            update(Job).where(Job.id == job_id, _runnable(now), Job.lease_owner.is_(None)).values(enqueued_at=None),
        )
        if deferred:
            log.info("job %s: its lab is at its running quota while other labs wait; it stays queued", job_id)
    if won:
        parent_id = session.scalar(select(Job.parent_id).where(Job.id == job_id))
        if parent_id is not None:
            session.execute(
                update(Job)
                .where(Job.id == parent_id, Job.status == "queued")
                .values(status="running", started_at=func.coalesce(Job.started_at, now), updated_at=now)
            )
    session.commit()
    return session.get(Job, job_id, populate_existing=True) if won else None


def heartbeat(session: Session, job_id: str, owner: str, lease_seconds: float) -> tuple[bool, bool]:
    """Extend the lease. Returns (still the owner, cancel requested)."""
    now = utcnow()
    rc = _changed(
        session,
        update(Job)
        .where(Job.id == job_id, Job.lease_owner == owner, Job.status == "running")
        .values(lease_expires_at=now + dt.timedelta(seconds=lease_seconds)),
    )
    session.commit()
    cancel = bool(session.scalar(select(Job.cancel_requested).where(Job.id == job_id)))
    return rc == 1, cancel


def write_progress(session: Session, job_id: str, owner: str, progress: dict[str, Any]) -> bool:
    now = utcnow()
    rc = _changed(
        session,
        update(Job)
        .where(Job.id == job_id, Job.lease_owner == owner, Job.status == "running")
        .values(progress={**progress, "updated_at": now.isoformat()}, updated_at=now),
    )
    session.commit()
    return rc == 1


def finish(
    session: Session,
    job_id: str,
    owner: str,
    status: str,
    result: dict[str, Any] | None = None,
    error: dict[str, Any] | None = None,
) -> bool:
    assert status in TERMINAL
    now = utcnow()
    rc = _changed(
        session,
        update(Job)
        .where(Job.id == job_id, Job.lease_owner == owner, Job.status == "running")
        .values(status=status, result=result, error=error, finished_at=now, updated_at=now, lease_expires_at=None),
    )
    session.commit()
    return rc == 1


def hand_off(
    session: Session, job_id: str, owner: str, result: dict[str, Any], children: list[Job], celery: Celery | None
) -> bool:
    """The running job held by `owner` waits for children it made (a fit's bootstrap replicates):
    in one transaction the row keeps `result` so far and stays running with no lease — a parent
    running on its children's behalf, claimable again (its join) once every child has succeeded —
    its attempts start again for the join, and the children are queued; then their doorbells ring
    (with `celery`; None: the caller runs them). False, and nothing written, when the lease had
    moved on."""
    now = utcnow()
    for child in children:
        child.parent_id, child.enqueued_at = job_id, now
    rc = _changed(
        session,
        update(Job)
        .where(Job.id == job_id, Job.lease_owner == owner, Job.status == "running")
        .values(
            result=result,
            lease_owner=None,
            lease_expires_at=None,
            attempts=0,
            updated_at=now,
            progress={**roll_up(children), "updated_at": now.isoformat()},
        ),
    )
    if rc != 1:
        session.rollback()
        return False
    session.add_all(children)
    session.commit()
    for child in children if celery is not None else ():
        _ring(session, celery, child)
    return True


# -- the API's side: submit, cancel, what a job shows ----------------------------------------------


def submit(
    session: Session,
    celery: Celery,
    jobs: list[Job],
    request: IdempotentRequest,
    answer_of: Callable[[], Answer],
    rules: quotas.Policy | None = None,
) -> Answer:
    """Commit the job rows with the idempotency record of their answer (`answer_of()`, built once
    the rows are flushed), then ring the broker for each that can run now: a parent among them
    waits for its children (their last one rings it). With `rules` (every API route passes them)
    the lab's active-jobs quota is checked with the rows flushed: 429, and nothing kept, past it."""
    now = utcnow()
    for job in jobs:
        job.enqueued_at = now
        session.add(job)
    session.flush()
    if rules is not None and jobs:
        try:
            quotas.check_active(session, jobs[0].lab_id, rules, sum(1 for j in jobs if j.parent_id is None))
        except BaseException:
            session.rollback()
            raise
    answer = answer_of()
    remember(session, request, answer)
    session.commit()
    parents = {job.parent_id for job in jobs if job.parent_id is not None}
    for job in jobs:
        if job.id not in parents:
            _ring(session, celery, job)
    return answer


def succeeded_fit(session: Session, lab_id: str, fit_id: str, why: str) -> Job:
    """The lab's fit (404 for another lab's or an unknown id), succeeded (see require_succeeded)."""
    return require_succeeded(Jobs(session, lab_id, "fit").get(fit_id), why)


def require_succeeded(fit: Job, why: str, name_it: bool = False) -> Job:
    """The fit, or 409 naming its status unless it has succeeded with a result; `why` ends the
    detail: what needs the succeeded fit; `name_it`: the detail names the fit (one of several)."""
    if fit.status != "succeeded" or not fit.result:
        raise Problem(
            409,
            "Fit not succeeded",
            f"{f'fit {fit.id}' if name_it else 'the fit'} is {fit.status}; {why}",
            slug="fit-not-succeeded",
            fit=fit.id,
            fit_status=fit.status,
        )
    return fit


def job_on_fit(
    fit: Job, *, id: str, kind: str, options: dict[str, Any], max_attempts: int, parent_id: str | None = None
) -> Job:
    """A new queued job about a fit (a recovery check and its replicates, a fit's beliefs or
    design): the fit's lab, dataset and exact ensemble version, so it runs on what the fit ran on."""
    return Job(
        id=id,
        kind=kind,
        parent_id=parent_id,
        lab_id=fit.lab_id,
        dataset_id=fit.dataset_id,
        ensemble_ref=fit.ensemble_ref,
        ensemble_name=fit.ensemble_name,
        ensemble_version=fit.ensemble_version,
        ensemble_sha256=fit.ensemble_sha256,
        options=options,
        max_attempts=max_attempts,
        status="queued",
        attempts=0,
        cancel_requested=False,
    )


def settled(session: Session, job: Job) -> Job:
    """A parent job as its children now have it (their latest progress, and a failure), re-read."""
    settle_family(session, job.id)
    return session.get(Job, job.id, populate_existing=True) or job


def family_on_fit(
    fit: Job, kind: str, options: dict[str, Any], child_kind: str, children: list[dict[str, Any]], max_attempts: int
) -> list[Job]:
    """A parent job about a fit and its children (a recovery check's replicates, a
    cross-validation's folds), all on the fit's lab, dataset and ensemble, the parent's progress
    rolled up from the children: [parent, *children], ready for `submit`."""
    parent = job_on_fit(fit, id=new_id(), kind=kind, options=options, max_attempts=max_attempts)
    rows = [
        job_on_fit(fit, id=new_id(), kind=child_kind, parent_id=parent.id, options=o, max_attempts=max_attempts)
        for o in children
    ]
    parent.progress = roll_up(rows)
    return [parent, *rows]


def job_of_fit(
    session: Session,
    celery: Celery,
    fit: Job,
    *,
    kind: str,
    endpoint: str,
    identity: str,
    options: dict[str, Any],
    latest: Job | None,
    stored: Callable[[], bool],
    earlier: int,
    retry: bool,
    max_attempts: int,
    rules: quotas.Policy | None,
) -> Job:
    """A fit's cached-artifact job (beliefs, a design): `latest` where it is queued, running, failed
    (unless `retry`) or succeeded with its artifact stored (`stored()`, asked only then), else a
    new one, queued and rung after its row committed. The new job's id follows from the kind, the
    fit, `identity` (what else tells such jobs apart) and the `earlier` jobs of that identity, so two
    requests racing to start one insert the same row and one of them gets the other's."""
    if latest is not None and (
        latest.status in ("queued", "running")
        or (latest.status == "failed" and not retry)
        or (latest.status == "succeeded" and stored())
    ):
        return latest
    job = job_on_fit(
        fit,
        id=hashlib.sha256(f"{kind}:{fit.id}:{identity}{earlier}".encode()).hexdigest()[:32],
        kind=kind,
        options=options,
        max_attempts=max_attempts,
    )
    request = IdempotentRequest(fit.lab_id, endpoint, None, "")  # a GET: nothing to replay
    try:
        submit(session, celery, [job], request, lambda: Answer(202, {}), rules=rules)
    except IntegrityError:  # another request started it first: its row is the one
        session.rollback()
        found = session.get(Job, job.id, populate_existing=True)
        if found is None:
            raise
        return found
    return job


def failed_job_problem(job: Job, what: str, slug: str, retry: str) -> Problem:
    """The 500 a request for a cached artifact gets while its job has failed: the job's error, and
    how to start another (`retry`)."""
    error = job.error or {}
    return Problem(
        500,
        str(error.get("title") or f"{what} failed"),
        str(error.get("detail") or f"the job computing the {what.lower()} failed"),
        slug=slug,
        job=job.id,
        retry=retry,
    )


def _ring(session: Session, celery: Celery, job: Job) -> None:
    try:
        enqueue(celery, job.kind, job.id)
    except Exception as e:  # the broker is down: the job is safe in the database; the reaper rings later
        log.warning("enqueue of %s failed (%s); the reaper will retry", job.id, e)
        session.execute(update(Job).where(Job.id == job.id, Job.status == "queued").values(enqueued_at=None))
        session.commit()


def cancel(session: Session, job: Job) -> Job:
    """Queued: cancelled at once. Running: the worker sees the flag between EM iterations. With the
    job its children: a parent running on its children's behalf is cancelled once they stopped."""
    _cancel_where(session, or_(Job.id == job.id, Job.parent_id == job.id))
    session.commit()
    return settled(session, job)


def cancel_where(session: Session, which: ColumnElement[bool]) -> None:
    """Cancel the jobs matched, in the session's transaction (the caller commits): queued ones at
    once, running ones by their flag."""
    _cancel_where(session, which)


def _cancel_where(session: Session, which: ColumnElement[bool]) -> None:
    now = utcnow()
    session.execute(
        update(Job)
        .where(which, Job.status == "queued")
        .values(status="cancelled", cancel_requested=True, finished_at=now, updated_at=now)
    )
    session.execute(update(Job).where(which, Job.status == "running").values(cancel_requested=True, updated_at=now))


def job_fields(job: Job, base: str) -> dict[str, Any]:
    """What every job shows (app.schemas.common.JobFields) but its result; `base`: its URL."""
    links = {"self": base, "cancel": base + "/cancel"}
    if job.dataset_id:
        links["dataset"] = f"/v1/datasets/{job.dataset_id}"
    return {
        "id": job.id,
        "kind": job.kind,
        "status": job.status,
        "dataset": job.dataset_id,
        "ensemble": {
            "ref": job.ensemble_ref,
            "name": job.ensemble_name,
            "version": job.ensemble_version,
            "sha256": job.ensemble_sha256,
        },
        "options": job.options,
        "attempts": job.attempts,
        "cancel_requested": job.cancel_requested,
        "progress": job.progress,
        "error": job.error,
        "created_at": job.created_at,
        "started_at": job.started_at,
        "finished_at": job.finished_at,
        "links": links,
    }


# -- the reaper's round ----------------------------------------------------------------------------


def reap(
    session: Session,
    ring: Callable[[str, str], None],
    requeue_after_seconds: float,
    rules: quotas.Policy | None = None,
) -> dict[str, int]:
    """Requeue running jobs whose lease expired (their worker died), fail those past the attempts cap,
    and ring again for jobs nobody claimed (a lost broker message, or a job the fair share kept
    waiting): queued ones, and parents whose children have all succeeded; with `rules`, only as
    many of a lab's as the share lets run now (within_share), so that waiting jobs are not rung
    round after round for nothing. Then bring every parent up to date with its children
    (settle_parents). Safe to run anywhere, often. `ring(kind, job_id)` rings the broker."""
    now = utcnow()
    counts = {"requeued": 0, "failed": 0, "reenqueued": 0}
    to_ring = _requeue_expired(session, now, counts)
    stale = now - dt.timedelta(seconds=requeue_after_seconds)
    unclaimed = and_(_runnable(now), Job.lease_owner.is_(None), or_(Job.enqueued_at.is_(None), Job.enqueued_at < stale))
    candidates = _oldest_first(session, unclaimed)
    if rules is not None:
        candidates = within_share(session, candidates, rules, now)
    for job_id, kind, _ in candidates:
        rc = _changed(session, update(Job).where(Job.id == job_id, unclaimed).values(enqueued_at=now))
        if rc:
            counts["reenqueued"] += 1
            to_ring.append((kind, job_id))
    session.commit()
    counts["parents_settled"] = settle_parents(session)
    for kind, job_id in to_ring:  # after commit: the row says queued before the doorbell rings
        try:
            ring(kind, job_id)
        except Exception as e:  # broker down: the next round rings again
            log.warning("could not enqueue %s %s: %s", kind, job_id, e)
    return counts


# -- the fair share (app/services/quotas.py) -------------------------------------------------------


def running_limits(
    session: Session, lab_ids: Iterable[str], rules: quotas.Policy, now: dt.datetime
) -> dict[str, int | None]:
    """For each lab, the most jobs it may hold workers with now: its running quota while another
    lab, under its own running quota, has work waiting (a job _runnable now); else None, no limit
    (with nobody else waiting an idle worker serves whoever has work)."""
    ids = set(lab_ids)
    waiting = set(session.scalars(select(Job.lab_id).distinct().where(_runnable(now))).all())
    labs = ids | waiting
    running = quotas.running_by_lab(session, labs, now)
    limits = quotas.limits_by_lab(session, labs, rules.defaults)

    def limit(lab_id: str) -> int:
        return (limits.get(lab_id) or rules.defaults).max_running_jobs

    open_labs = {lab_id for lab_id in waiting if running.get(lab_id, 0) < limit(lab_id)}
    return {lab_id: limit(lab_id) if open_labs - {lab_id} else None for lab_id in ids}


def _oldest_first(session: Session, which: ColumnElement[bool]) -> list[tuple[str, str, str]]:
    """(id, kind, lab) of the jobs, oldest first."""
    rows = session.execute(select(Job.id, Job.kind, Job.lab_id).where(which).order_by(Job.created_at, Job.id)).all()
    return [(job_id, kind, lab_id) for job_id, kind, lab_id in rows]


def within_share(
    session: Session, candidates: list[tuple[str, str, str]], rules: quotas.Policy, now: dt.datetime
) -> list[tuple[str, str, str]]:
    """Of the (id, kind, lab) candidates to ring, oldest first, those the fair share lets run now:
    of a lab with a running limit, as many as its free places; of any other, all."""
    labs = {lab_id for _, _, lab_id in candidates}
    limits = running_limits(session, labs, rules, now)
    running = quotas.running_by_lab(session, labs, now)
    kept = []
    for job_id, kind, lab_id in candidates:
        limit = limits.get(lab_id)
        if limit is None or running.get(lab_id, 0) < limit:
            kept.append((job_id, kind, lab_id))
            running[lab_id] = running.get(lab_id, 0) + 1
    return kept


def ring_waiting(session: Session, ring: Callable[[str, str], None], rules: quotas.Policy) -> int:
    """Ring the jobs waiting unrung (kept waiting by the fair share, or whose ring was lost) that
    may run now (within_share). A worker calls it after each job, when its place frees; the
    reaper does the same each round. Returns how many were rung."""
    now = utcnow()
    unrung = and_(_runnable(now), Job.lease_owner.is_(None), Job.enqueued_at.is_(None))
    candidates = _oldest_first(session, unrung)
    if not candidates:
        return 0
    to_ring = []
    for job_id, kind, _ in within_share(session, candidates, rules, now):
        if _changed(session, update(Job).where(Job.id == job_id, unrung).values(enqueued_at=now)):
            to_ring.append((kind, job_id))
    session.commit()
    for kind, job_id in to_ring:  # after commit, as in reap
        try:
            ring(kind, job_id)
        except Exception as e:  # broker down: unrung again, for the reaper
            log.warning("could not enqueue %s %s: %s", kind, job_id, e)
            session.execute(update(Job).where(Job.id == job_id, Job.lease_owner.is_(None)).values(enqueued_at=None))
            session.commit()
    return len(to_ring)


def _requeue_expired(session: Session, now: dt.datetime, counts: dict[str, int]) -> list[tuple[str, str]]:
    """Running jobs whose lease expired: queued again, or failed past their attempts cap. Returns
    the (kind, id) of those to ring for."""
    expired = session.execute(
        select(Job.id, Job.kind, Job.attempts, Job.max_attempts).where(
            Job.status == "running", Job.lease_expires_at < now
        )
    ).all()
    to_ring: list[tuple[str, str]] = []
    for job_id, kind, attempts, max_attempts in expired:
        still_expired = and_(Job.id == job_id, Job.status == "running", Job.lease_expires_at < now)
        if attempts >= max_attempts:
            error = {
                "title": "Worker lost",
                "detail": f"the worker running this job stopped {attempts} times "
                f"without finishing (lease expired); giving up after {max_attempts} attempts",
            }
            counts["failed"] += _changed(
                session,
                update(Job)
                .where(still_expired)
                .values(
                    status="failed",
                    error=error,
                    finished_at=now,
                    updated_at=now,
                    lease_owner=None,
                    lease_expires_at=None,
                ),
            )
        elif _changed(
            session,
            update(Job)
            .where(still_expired)
            .values(status="queued", lease_owner=None, lease_expires_at=None, enqueued_at=now, updated_at=now),
        ):
            counts["requeued"] += 1
            to_ring.append((kind, job_id))
    return to_ring


# -- parents and children --------------------------------------------------------------------------


@dataclass(frozen=True)
class Rollup:
    """How a parent shows its children of one kind: under `label` (the list of children, and
    `<label>_total`, `<label>_done`, `<label>_running`), ordered by their options' `index`, each with
    the options named in `options` and its own progress; the progress fields in `sums` added up
    over the children and those in `maxima` the largest of them; `stage` while children run."""

    label: str
    index: str
    options: tuple[str, ...] = ()
    sums: tuple[str, ...] = ()
    maxima: tuple[str, ...] = ("eta_s",)
    stage: str = "running"
    stage_done: str = "joining"
    phase: str | None = None  # with one, also `phase`, `step` (children done) of `steps`, and `replicate` of `of`


ROLLUPS: dict[str, Rollup] = {
    # The members of an ensemble training (app/services/trainings.py, worker/train.py).
    "train-member": Rollup(
        "members",
        "member",
        options=("member", "seed"),
        sums=("updates", "total_updates", "episodes", "env_steps"),
        stage="training",
        stage_done="assembling",
    ),
    # The replicates of a fit's recovery check (app/services/recoveries.py, worker/recovery.py).
    "recovery-rep": Rollup(
        "replicates", "replicate", options=("replicate",), stage="fitting", stage_done="summarising"
    ),
    # A fit's bootstrap replicates (worker/fit.py): the fit's own progress shape for its bootstrap
    # phase (phase, step of steps; replicate of `of` for older clients).
    "bootstrap-rep": Rollup(
        "replicates",
        "replicate",
        options=("replicate",),
        stage="bootstrap",
        stage_done="summarising",
        phase="bootstrap",
    ),
    # The folds of a cross-validation (app/services/cross_validations.py, worker/cross_validation.py).
    "crossval-fold": Rollup("folds", "fold", options=("fold",), stage="fitting", stage_done="joining"),
    # The cells of a group fit (app/services/group_fits.py, worker/group.py).
    "group-cell": Rollup(
        "cells", "cell", options=("cell", "subject", "condition"), stage="fitting", stage_done="joining"
    ),
}
_DEFAULT_ROLLUP = Rollup("children", "index")


def children(session: Session, parent_id: str) -> list[Job]:
    """The parent's children in their order (their rollup's index, then creation)."""
    rows = list(
        session.scalars(
            select(Job)
            .where(Job.parent_id == parent_id)
            .order_by(Job.created_at, Job.id)
            .execution_options(populate_existing=True)
        )
    )
    rollup = ROLLUPS.get(rows[0].kind, _DEFAULT_ROLLUP) if rows else _DEFAULT_ROLLUP
    return sorted(rows, key=lambda j: (j.options or {}).get(rollup.index, 0))


def _number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def roll_up(rows: list[Job]) -> dict[str, Any]:
    """The parent's progress from its children's rows (see Rollup)."""
    rollup = ROLLUPS.get(rows[0].kind, _DEFAULT_ROLLUP) if rows else _DEFAULT_ROLLUP
    items = []
    for c in rows:
        own = {k: v for k, v in (c.progress or {}).items() if k not in ("updated_at", "attempt")}
        item: dict[str, Any] = {k: (c.options or {}).get(k) for k in rollup.options}
        item.update({"job": c.id, "status": c.status, "attempts": c.attempts, **own})
        if c.error:
            item["error"] = c.error
        items.append(item)
    statuses = [c.status for c in rows]
    done = statuses.count("succeeded")
    out: dict[str, Any] = {
        "stage": rollup.stage_done if rows and done == len(rows) else rollup.stage,
        f"{rollup.label}_total": len(rows),
        f"{rollup.label}_done": done,
        f"{rollup.label}_running": statuses.count("running"),
    }
    if rollup.phase is not None:
        out.update(phase=rollup.phase, step=done, steps=len(rows), replicate=done, of=len(rows))
    for key in rollup.sums:
        values = [i[key] for i in items if _number(i.get(key))]
        out[key] = sum(values) if values else None
    for key in rollup.maxima:
        values = [i[key] for i in items if _number(i.get(key)) and i["status"] != "succeeded"]
        out[key] = max(values) if values else None
    out[rollup.label] = items
    return out


def write_rolled_up(session: Session, parent_id: str) -> bool:
    """The parent's progress rolled up from its children, written while no lease holds the parent
    (once its join runs, the join writes its own). Returns whether it was written."""
    rows = children(session, parent_id)
    if not rows:
        return False
    now = utcnow()
    progress = {**roll_up(rows), "updated_at": now.isoformat()}
    rc = _changed(
        session,
        update(Job)
        .where(Job.id == parent_id, Job.status.in_(("queued", "running")), Job.lease_owner.is_(None))
        .values(progress=progress),
    )
    session.commit()
    return rc == 1


def settle_family(session: Session, parent_id: str) -> bool:
    """Bring a parent up to date with its children (nothing happens to a job without any): its
    progress rolled up; a failed child fails it with that child's error (the first in order) and
    cancels the other children; once its children all stopped after a cancel (of the parent, or
    of one of them) it is cancelled. Only a parent that no worker holds is changed: a running join
    settles itself. Returns True when every child has succeeded and the parent waits to be run."""
    rows = children(session, parent_id)
    if not rows:
        return False
    parent = session.get(Job, parent_id, populate_existing=True)
    assert parent is not None
    free = (Job.id == parent_id, Job.status.in_(("queued", "running")), Job.lease_owner.is_(None))
    if parent.status in TERMINAL or parent.lease_owner is not None:
        return False
    rollup = ROLLUPS.get(rows[0].kind, _DEFAULT_ROLLUP)
    now = utcnow()
    failed = [c for c in rows if c.status == "failed"]
    stopped = all(c.status in TERMINAL for c in rows)
    if failed:
        child = failed[0]
        error = dict(child.error or {"title": "Failed", "detail": "a child job failed"})
        index = (child.options or {}).get(rollup.index)
        what = rollup.label[:-1] if rollup.label.endswith("s") else rollup.label
        error["detail"] = f"{what} {index} failed: {error.get('detail') or error.get('title')}"
        error["child"] = child.id
        won = _changed(
            session,
            update(Job)
            .where(*free)
            .values(
                status="failed",
                error=error,
                finished_at=now,
                updated_at=now,
                progress={**roll_up(rows), "updated_at": now.isoformat()},
            ),
        )
        if won:
            _cancel_where(session, and_(Job.parent_id == parent_id, Job.id != child.id))
        session.commit()
        return False
    if stopped and (parent.cancel_requested or any(c.status == "cancelled" for c in rows)):
        _changed(
            session,
            update(Job)
            .where(*free)
            .values(
                status="cancelled",
                cancel_requested=True,
                finished_at=now,
                updated_at=now,
                progress={**roll_up(rows), "updated_at": now.isoformat()},
            ),
        )
        session.commit()
        return False
    write_rolled_up(session, parent_id)
    return all(c.status == "succeeded" for c in rows) and not parent.cancel_requested


def settle_parents(session: Session) -> int:
    """settle_family for every parent that is not finished. Returns how many it finished (failed or
    cancelled)."""
    parent = aliased(Job, name="parent")
    ids = session.scalars(
        select(Job.parent_id)
        .distinct()
        .join(parent, parent.id == Job.parent_id)
        .where(parent.status.in_(("queued", "running")), parent.lease_owner.is_(None))
    ).all()
    finished = 0
    for parent_id in ids:
        assert parent_id is not None
        settle_family(session, parent_id)
        finished += session.scalar(select(Job.status).where(Job.id == parent_id)) in TERMINAL
    return finished


def mark_rung(session: Session, job_id: str) -> bool:
    """Record that the job's doorbell rings now, if it is still unclaimed (so the reaper does not ring
    it again at once). Returns whether it was."""
    rc = _changed(
        session,
        update(Job)
        .where(Job.id == job_id, Job.status.in_(("queued", "running")), Job.lease_owner.is_(None))
        .values(enqueued_at=utcnow()),
    )
    session.commit()
    return rc == 1


# -- metrics ---------------------------------------------------------------------------------------


class JobCollector:
    """Prometheus families read from the rows at scrape time, so they are right whichever process
    (the API or any worker) did the work: jobs by kind and status, durations of finished ones."""

    def __init__(self, sessions: sessionmaker[Session]):
        self.sessions = sessions

    def collect(self) -> Iterator[Metric]:
        jobs = GaugeMetricFamily("irc_jobs", "Jobs by kind and status", labels=["kind", "status"])
        durations = HistogramMetricFamily(
            "irc_job_duration_seconds", "Wall time of finished jobs (started → finished)", labels=["kind"]
        )
        try:
            with self.sessions() as session:
                for kind, status, n in session.execute(
                    select(Job.kind, Job.status, func.count()).group_by(Job.kind, Job.status)
                ).all():
                    jobs.add_metric([kind, status], n)
                rows = session.execute(
                    select(Job.kind, Job.started_at, Job.finished_at)
                    .where(Job.status == "succeeded", Job.started_at.is_not(None))
                    .order_by(Job.finished_at.desc())
                    .limit(10_000)
                ).all()
        except Exception:  # database down: metrics still answer, without these families
            return
        for kind in sorted({r[0] for r in rows}):
            secs = [(f - s).total_seconds() for k, s, f in rows if k == kind and f is not None and s is not None]
            buckets = [(str(b), sum(1 for x in secs if x <= b)) for b in DURATION_BUCKETS]
            durations.add_metric([kind], buckets=buckets, sum_value=sum(secs))
        yield jobs
        yield durations
