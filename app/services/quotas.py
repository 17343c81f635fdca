"""Quotas per lab (docs/operations/quotas.md): queued + running jobs, jobs holding a worker while
other labs wait (the fair share), and bytes stored. Each has a setting (app/core/settings.py) that
an admin overrides per lab (labs.quotas); a lab reads its own limits and use at GET /v1/quotas.

- Active jobs are counted on submit (app.services.jobs.submit), with the new rows already in the
  transaction: on PostgreSQL under a lock of the lab's row, on SQLite under its one writer, so two
  submissions at once cannot both pass the last free place. Over it: 429 with Retry-After.
- Running jobs are enforced where a worker claims (app.services.jobs.claim): a lab at its quota
  keeps its jobs queued while another lab under its own quota has work waiting; with nobody else
  waiting it may use every idle worker (a quota must not keep workers idle).
- Stored bytes are summed from the artifact store over the lab's dataset and fit folders when an
  upload is checked and when use is read: exact (reports, surfaces and belief tables the worker
  writes later count as soon as they exist), no column to keep in step, and the cost is one
  directory scan per folder (docs/operations/quotas.md has the measurement). Soft-deleted
  datasets and fits count until they are purged: their files are still stored.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
from dataclasses import dataclass
from typing import Any, Iterable

from sqlalchemy import ColumnElement, and_, func, select
from sqlalchemy.orm import Session, aliased

from app.core.problems import Problem, not_found
from app.core.settings import Settings
from app.db.orm import Dataset, Job, Lab, utcnow
from app.schemas.quotas import QuotaOverrides, QuotasOut, QuotaUse
from app.services import audit
from app.storage import keys
from app.storage.store import Store

QUOTAS = ("max_active_jobs", "max_running_jobs", "max_stored_bytes")
ACTIVE = ("queued", "running")


@dataclass(frozen=True)
class Limits:
    max_active_jobs: int
    max_running_jobs: int
    max_stored_bytes: int


@dataclass(frozen=True)
class Policy:
    """The quota settings: each quota's default, and the Retry-After of a 429 over active jobs."""

    defaults: Limits
    retry_after_seconds: int


def policy(settings: Settings) -> Policy:
    return Policy(
        Limits(settings.quota_active_jobs, settings.quota_running_jobs, settings.quota_stored_bytes),
        settings.quota_retry_after_seconds,
    )


def overrides_of(lab: Lab) -> dict[str, int]:
    """The lab's overrides that name a quota (anything else in the column is ignored)."""
    stored = lab.quotas or {}
    return {k: int(v) for k, v in stored.items() if k in QUOTAS and isinstance(v, int) and not isinstance(v, bool)}


def limits_of(lab: Lab, defaults: Limits) -> Limits:
    return dataclasses.replace(defaults, **overrides_of(lab))


def limits_by_lab(session: Session, lab_ids: Iterable[str], defaults: Limits) -> dict[str, Limits]:
    ids = set(lab_ids)
    if not ids:
        return {}
    labs = session.scalars(select(Lab).where(Lab.id.in_(ids))).all()
    return {lab.id: limits_of(lab, defaults) for lab in labs}


def lock_lab(session: Session, lab_id: str) -> Lab | None:
    """The lab's row, locked until the transaction ends on PostgreSQL (FOR NO KEY UPDATE: rows
    that refer to it can still be inserted); SQLite has no row locks and one writer at a time."""
    return session.scalar(
        select(Lab).where(Lab.id == lab_id).with_for_update(key_share=True).execution_options(populate_existing=True)
    )


# -- use -------------------------------------------------------------------------------------------


def active_jobs(session: Session, lab_id: str) -> int:
    """The lab's queued and running jobs: the resources a user submitted (a child, a member of a
    training, is part of its parent's)."""
    return int(
        session.scalar(
            select(func.count())
            .select_from(Job)
            .where(Job.lab_id == lab_id, Job.parent_id.is_(None), Job.status.in_(ACTIVE))
        )
        or 0
    )


def holding_worker(job: Any, now: dt.datetime) -> ColumnElement[bool]:
    """The job (Job or an alias of it) holds a worker now: a live lease (a running job, or a
    succeeded fit whose report is being built). A lease that expired holds nothing: its worker died."""
    return and_(job.lease_owner.is_not(None), job.lease_expires_at.is_not(None), job.lease_expires_at >= now)


def running_jobs(session: Session, lab_id: str, now: dt.datetime) -> int:
    return running_by_lab(session, [lab_id], now).get(lab_id, 0)


def running_by_lab(session: Session, lab_ids: Iterable[str], now: dt.datetime) -> dict[str, int]:
    ids = set(lab_ids)
    if not ids:
        return {}
    rows = session.execute(
        select(Job.lab_id, func.count()).where(Job.lab_id.in_(ids), holding_worker(Job, now)).group_by(Job.lab_id)
    ).all()
    return {lab_id: int(n) for lab_id, n in rows}


def running_count_of(lab_id: str, now: dt.datetime) -> Any:
    """running_jobs as a scalar subquery, for a claim's conditional UPDATE (counted atomically with it)."""
    other = aliased(Job, name="holding")
    return (
        select(func.count())
        .select_from(other)
        .where(other.lab_id == lab_id, holding_worker(other, now))
        .scalar_subquery()
    )


def stored_bytes(session: Session, store: Store, lab_id: str) -> int:
    """Bytes under the lab's dataset folders and fit folders (live and soft-deleted rows)."""
    datasets = session.scalars(select(Dataset.id).where(Dataset.lab_id == lab_id)).all()
    fits = session.scalars(select(Job.id).where(Job.lab_id == lab_id, Job.dataset_id.is_not(None))).all()
    return sum(store.size_under(keys.dataset_prefix(i)) for i in datasets) + sum(
        store.size_under(keys.fit_prefix(i)) for i in fits
    )


# -- checks ----------------------------------------------------------------------------------------


def check_active(session: Session, lab_id: str, rules: Policy, adding: int) -> None:
    """429 if the lab's active jobs, counting the `adding` top-level rows this transaction has
    flushed already, are over its quota. The lab's row is locked first (see the module's doc)."""
    lab = lock_lab(session, lab_id)
    if lab is None:
        return  # the jobs' foreign key refuses them at commit
    limit = limits_of(lab, rules.defaults).max_active_jobs
    now_active = active_jobs(session, lab_id)  # includes the rows being submitted
    if now_active > limit:
        used = now_active - adding
        raise Problem(
            429,
            "Over quota",
            f"your lab has {used} queued or running jobs and this request adds {adding}; its quota is "
            f"{limit} (max_active_jobs): wait for some to finish or cancel some, or ask an admin to raise it",
            slug="over-quota",
            headers={"Retry-After": str(rules.retry_after_seconds)},
            quota="max_active_jobs",
            limit=limit,
            used=used,
            requested=adding,
        )


def check_stored(session: Session, store: Store, lab_id: str, rules: Policy, adding: int) -> None:
    """507 if storing `adding` more bytes would take the lab past its stored-bytes quota."""
    lab = session.get(Lab, lab_id)
    if lab is None:
        return
    limit = limits_of(lab, rules.defaults).max_stored_bytes
    used = stored_bytes(session, store, lab_id)
    if used + adding > limit:
        raise Problem(
            507,
            "Over quota",
            f"your lab stores {used} bytes and this upload would add {adding}; its quota is {limit} bytes "
            "(max_stored_bytes). Datasets and fits deleted without purge still count: delete with "
            "?purge=true to free their space, or ask an admin to raise the quota",
            slug="over-quota",
            quota="max_stored_bytes",
            limit=limit,
            used=used,
            requested=adding,
        )


# -- reading and setting ---------------------------------------------------------------------------


def usage(session: Session, store: Store, lab: Lab, rules: Policy) -> QuotasOut:
    limits, overrides = limits_of(lab, rules.defaults), overrides_of(lab)
    used = {
        "max_active_jobs": active_jobs(session, lab.id),
        "max_running_jobs": running_jobs(session, lab.id, utcnow()),
        "max_stored_bytes": stored_bytes(session, store, lab.id),
    }
    return QuotasOut(
        lab=lab.id,
        name=lab.name,
        quotas={
            name: QuotaUse(
                limit=getattr(limits, name),
                used=used[name],
                setting=getattr(rules.defaults, name),
                override=overrides.get(name),
            )
            for name in QUOTAS
        },
    )


def of_caller(session: Session, store: Store, lab_id: str, rules: Policy) -> QuotasOut:
    lab = session.get(Lab, lab_id)
    if lab is None:
        raise not_found("lab")
    return usage(session, store, lab, rules)


def find_lab(session: Session, ref: str) -> Lab:
    """A lab by name (as `irc keys create --lab` names it) or by id; 404 for neither, and for text
    no lab name can be (checked before it reaches a query)."""
    if not ref or len(ref) > 200 or not ref.isprintable():
        raise Problem(404, "Not found", "no lab with that name or id", slug="not-found")
    lab = session.scalar(select(Lab).where(Lab.name == ref))
    lab = lab or (session.get(Lab, ref) if len(ref) <= 32 else None)
    if lab is None:
        raise Problem(404, "Not found", f"no lab named {ref!r} (nor with that id)", slug="not-found")
    return lab


def of_lab(session: Session, store: Store, ref: str, rules: Policy) -> QuotasOut:
    return usage(session, store, find_lab(session, ref), rules)


def set_overrides(
    session: Session, store: Store, ref: str, body: QuotaOverrides, actor: str, rules: Policy
) -> QuotasOut:
    """Replace the lab's overrides with the body's (a quota left out or null takes its setting),
    audited as "lab.quotas" with the overrides before and after."""
    lab = find_lab(session, ref)
    before = overrides_of(lab)
    after = {k: v for k, v in body.model_dump().items() if v is not None}
    lab = lock_lab(session, lab.id) or lab
    lab.quotas = after or None
    audit.record(session, "lab.quotas", actor, lab.id, lab.id, {"before": before, "after": after})
    session.commit()
    return usage(session, store, lab, rules)
