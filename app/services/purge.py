"""Real deletion: `DELETE /v1/datasets/{id}?purge=true` and `DELETE /v1/fits/{id}?purge=true`
(docs/operations/data-deletion.md). A purge removes the rows (the dataset, its fits and every job
of them, children included; the idempotency records whose answers name them) and every store key
derived from them (datasets/<id>/ and fits/<fit id>/: uploads, canonical files, results, reports,
surfaces, belief tables), and records who and when in the audit table, with counts, never data.
It works on a soft-deleted dataset or fit of the lab as well (soft delete stays the default).

Why a purge refuses (409) while a job of it holds a worker, rather than deleting under it: a
worker writes its files before it finishes its row (worker/fit.py: result.json, then the report),
so files written after a purge would outlive it. The purge asks such jobs to stop (queued ones are
cancelled at once, running ones flagged, as a cancel does) and answers 409 with Retry-After; once
the worker has let go (the job finished or was cancelled, a report's lease ended) the same request
purges. Rows are deleted in one transaction that first takes the rows' locks (PostgreSQL: the
dataset's or fit's row FOR UPDATE, so no fit of it can be inserted meanwhile; SQLite: its one
writer), so no worker can claim one of them in between. The files go after the commit: a crash
in between leaves folders without rows, which the orphan sweep removes (app/services/cleanup.py).

What is left is a worker that lost its lease without knowing it (stalled past its lease; the
reaper requeued its job, and the purge cancelled and deleted that): its writes after the purge
find no row when it finishes, and it removes the fit's folder itself (`discard_if_purged`, called
by worker/tasks.py and worker/fit.py); if it dies first, the orphan sweep does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable

from sqlalchemy import Text, and_, cast, delete, or_, select
from sqlalchemy.orm import Session

from app.core.ids import is_id
from app.core.problems import Problem, not_found
from app.db.orm import Dataset, IdempotencyRecord, Job, utcnow
from app.services import audit
from app.services import jobs as job_rows
from app.storage import keys
from app.storage.store import Store


@dataclass(frozen=True)
class Purged:
    """What a purge removed: counts only (the audit row's detail)."""

    datasets: int
    jobs: int
    idempotency_records: int
    store_keys: int
    store_bytes: int

    def detail(self) -> dict[str, Any]:
        return {
            "rows": {"datasets": self.datasets, "jobs": self.jobs, "idempotency_records": self.idempotency_records},
            "store_keys": self.store_keys,
            "store_bytes": self.store_bytes,
        }


def purge_dataset(
    session: Session, store: Store, lab_id: str, dataset_id: str, actor: str, retry_after: float
) -> Purged:
    """The dataset (live or soft-deleted, of the lab: else 404), every job of it and its files."""
    if not is_id(dataset_id):
        raise not_found("dataset")
    row = session.scalar(select(Dataset).where(Dataset.id == dataset_id, Dataset.lab_id == lab_id).with_for_update())
    if row is None:
        raise not_found("dataset")
    return _purge(
        session,
        store,
        lab_id,
        actor,
        "dataset.purge",
        row.id,
        lambda: list(session.scalars(select(Job.id).where(Job.dataset_id == row.id))),
        [row.id],
        retry_after,
    )


def purge_fit(session: Session, store: Store, lab_id: str, fit_id: str, actor: str, retry_after: float) -> Purged:
    """The fit (live or soft-deleted, of the lab: else 404), its child jobs and its files."""
    if not is_id(fit_id):
        raise not_found("fit")
    fit = session.execute(
        select(Job.id, Job.dataset_id)
        .where(Job.id == fit_id, Job.lab_id == lab_id, Job.kind == "fit", Job.parent_id.is_(None))
        .with_for_update()
    ).first()
    if fit is None:
        raise not_found("fit")

    def roots() -> list[str]:
        # The fit, and the jobs derived from it that are not its children: they name it in their
        # options (a beliefs job's fit_id) and write under its folder.
        derived = session.scalars(
            select(Job.id).where(
                Job.lab_id == lab_id,
                Job.dataset_id == fit.dataset_id,
                Job.id != fit.id,
                cast(Job.options, Text).contains(fit.id, autoescape=True),
            )
        ).all()
        return [fit.id, *derived]

    return _purge(session, store, lab_id, actor, "fit.purge", fit.id, roots, [], retry_after)


def _family(session: Session, roots: list[str]) -> list[list[str]]:
    """The jobs and their descendants, by generation (the roots first)."""
    generations, seen = [], set(roots)
    frontier = list(dict.fromkeys(roots))
    while frontier:
        generations.append(frontier)
        children = session.scalars(select(Job.id).where(Job.parent_id.in_(frontier))).all()
        frontier = [c for c in dict.fromkeys(children) if c not in seen]
        seen.update(frontier)
    return generations


def _purge(
    session: Session,
    store: Store,
    lab_id: str,
    actor: str,
    action: str,
    subject: str,
    roots: Callable[[], list[str]],
    dataset_ids: list[str],
    retry_after: float,
) -> Purged:
    ids = _stop(session, roots)
    now = utcnow()
    holding = session.execute(
        select(Job.id, Job.parent_id).where(
            Job.id.in_(ids),
            or_(
                and_(Job.status == "running", Job.lease_owner.is_not(None)),
                and_(Job.status == "succeeded", Job.lease_expires_at.is_not(None), Job.lease_expires_at >= now),
            ),
        )
    ).all()
    if holding:
        session.commit()  # the cancellations stand: the request asked for the jobs to go
        parents = session.scalars(select(Job.parent_id).distinct().where(Job.id.in_(ids), Job.parent_id.is_not(None)))
        for parent_id in list(parents):
            if parent_id is not None:
                job_rows.settle_family(session, parent_id)  # a parent whose children all stopped: cancelled
        raise _busy([job_id for job_id, _ in holding], retry_after)
    prefixes = [keys.dataset_prefix(i) for i in dataset_ids] + [keys.fit_prefix(i) for i in ids]
    stored = [key for prefix in prefixes for key in store.keys_under(prefix)]
    size = sum(store.size_under(prefix) for prefix in prefixes)
    records = _records_naming(session, lab_id, [*dataset_ids, *ids])
    if records:
        session.execute(delete(IdempotencyRecord).where(IdempotencyRecord.id.in_(records)))
    _delete_leaves_first(session, set(ids))
    if dataset_ids:
        session.execute(delete(Dataset).where(Dataset.id.in_(dataset_ids)))
    purged = Purged(len(dataset_ids), len(ids), len(records), len(stored), size)
    audit.record(session, action, actor, lab_id, subject, purged.detail())
    session.commit()
    for prefix in prefixes:
        store.delete_prefix(prefix)
    return purged


def _stop(session: Session, roots: Callable[[], list[str]]) -> list[str]:
    """Cancel every job of the family (see module doc) and return their ids. The family is read
    again after the first write: on SQLite that write holds the database's one writer, so a fit
    submitted in between is seen (on PostgreSQL the locked row keeps new ones out)."""
    ids = [i for g in _family(session, roots()) for i in g]
    job_rows.cancel_where(session, Job.id.in_(ids))
    again = [i for g in _family(session, roots()) for i in g]
    new = [i for i in again if i not in set(ids)]
    if new:
        job_rows.cancel_where(session, Job.id.in_(new))
    return again


def _delete_leaves_first(session: Session, ids: set[str]) -> None:
    """Delete the jobs, each after its children (the parent_id foreign key)."""
    while ids:
        parents = set(session.scalars(select(Job.parent_id).where(Job.id.in_(ids), Job.parent_id.in_(ids))))
        leaves = ids - parents
        session.execute(delete(Job).where(Job.id.in_(leaves)))
        ids -= leaves


def _records_naming(session: Session, lab_id: str, ids: list[str]) -> list[int]:
    """The lab's idempotency records whose stored answer (body or Location) names one of the ids:
    a replay would hand the purged data back. Ids are 32 hex digits, so a substring match is exact."""
    if not ids:
        return []
    naming = [
        or_(cast(IdempotencyRecord.body, Text).contains(i, autoescape=True), IdempotencyRecord.location.contains(i))
        for i in ids
    ]
    found: set[int] = set()
    for start in range(0, len(naming), 100):  # bounded statements for a dataset with many fits
        found.update(
            session.scalars(
                select(IdempotencyRecord.id).where(
                    IdempotencyRecord.lab_id == lab_id, or_(*naming[start : start + 100])
                )
            )
        )
    return sorted(found)


def _busy(job_ids: list[str], retry_after: float) -> Problem:
    shown = ", ".join(job_ids[:5]) + (f" and {len(job_ids) - 5} more" if len(job_ids) > 5 else "")
    return Problem(
        409,
        "Purge waits for running jobs",
        f"{len(job_ids)} job(s) of it still hold a worker ({shown}); they have been cancelled (a running "
        "job stops at its next step, a report being built finishes). Nothing was deleted yet: send the "
        "same request again once they have stopped",
        slug="purge-waits",
        headers={"Retry-After": str(max(1, math.ceil(retry_after)))},
        jobs=job_ids,
    )


def discard_if_purged(session: Session, store: Store, job_id: str) -> bool:
    """A worker's check after a write it could not record (its lease was gone): if the job's row
    no longer exists, it was purged while this worker still ran, and the files it wrote under the
    job's folder are removed. Returns whether it was."""
    if session.scalar(select(Job.id).where(Job.id == job_id)) is not None:
        return False
    store.delete_prefix(keys.fit_prefix(job_id))
    return True
