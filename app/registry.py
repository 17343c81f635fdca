"""The ensemble registry: immutable versions, movable aliases, the shipped ensemble as firefly:1."""

from __future__ import annotations

import datetime as dt
import re
from dataclasses import dataclass
from typing import Callable

from sqlalchemy import func, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.orm import AliasAudit, EnsembleAlias, EnsembleVersion, Job, utcnow
from app.problems import Problem
from app.store import LocalStore
from models.agent.bundle import BundleError, Ensemble, load_bundle, read_manifest, shipped_path
from models.task.spec import TaskSpec

SHIPPED_NAME = "firefly"
DEFAULT_ALIAS = "default"
_REF = re.compile(r"^(?P<name>[a-z][a-z0-9-]{0,99})(?:@(?P<alias>[a-z][a-z0-9-]{0,99})|:(?P<version>[0-9]{1,9}))?$")


def bundle_key(name: str, version: int) -> str:
    return f"ensembles/{name}/{version}"


def checkpoint_key(name: str, version: int) -> str:
    """Where the training of name:version keeps its checkpoint, so a redelivered job resumes."""
    return f"ensembles/{name}/{version}.checkpoint"


def register_shipped(session: Session, store: LocalStore) -> EnsembleVersion:
    """Register the package's ensemble as firefly:1 with alias `default`, once (idempotent)."""
    existing = session.scalar(select(EnsembleVersion).where(EnsembleVersion.name == SHIPPED_NAME,
                                                            EnsembleVersion.version == 1))
    if existing is not None:
        return existing
    source = shipped_path("default")
    manifest = read_manifest(source)
    key = bundle_key(SHIPPED_NAME, 1)
    if not store.exists(key + "/manifest.json"):
        store.copy_tree(source, key)
    row = EnsembleVersion(name=SHIPPED_NAME, version=1, task=f'{manifest["task"]["name"]}/{manifest["task"]["version"]}',
                         
                          status="ready", sha256=manifest["weights_sha256"], manifest=manifest,
                          metrics=manifest.get("metrics"), training_config=manifest.get("training"),
                          seed=manifest.get("seed"), code_version=manifest.get("code_version"), location=key,
                          passed_quality=bool(manifest["metrics"]["passed"]),
                          created_by="shipped")
    session.add(row)
    session.add(EnsembleAlias(name=SHIPPED_NAME, alias=DEFAULT_ALIAS, version=1))
    session.add(AliasAudit(name=SHIPPED_NAME, alias=DEFAULT_ALIAS, from_version=None, to_version=1,
                           actor="shipped"))
    try:
        session.commit()
    except IntegrityError:  # another process registered it first
        session.rollback()
        return session.scalar(select(EnsembleVersion).where(EnsembleVersion.name == SHIPPED_NAME,
                                                            EnsembleVersion.version == 1))
    return row


@dataclass(frozen=True)
class Resolved:
    row: EnsembleVersion
    ref: str


def resolve(session: Session, ref: str, ready_only: bool = True) -> Resolved:
    m = _REF.match(ref or "")
    if not m:
        raise Problem(422, "Invalid ensemble reference", f"{ref!r}: use name@alias (e.g. firefly@default) or "
                      "name:version (e.g. firefly:1)", slug="invalid-ensemble-ref")
    name = m["name"]
    if m["version"] is not None:
        version = int(m["version"])
    else:
        alias = m["alias"] or DEFAULT_ALIAS
        row = session.scalar(select(EnsembleAlias).where(EnsembleAlias.name == name, EnsembleAlias.alias == alias))
        if row is None:
            raise Problem(404, "Unknown ensemble", f"no ensemble alias {name}@{alias}", slug="unknown-ensemble")
        version = row.version
    ens = session.scalar(select(EnsembleVersion).where(EnsembleVersion.name == name, EnsembleVersion.version == version))
    if ens is None:
        raise Problem(404, "Unknown ensemble", f"no ensemble version {name}:{version}", slug="unknown-ensemble")
    if ready_only and ens.status != "ready":
        raise Problem(409, "Ensemble not ready", f"{name}:{version} is {ens.status}", slug="ensemble-not-ready")
    return Resolved(ens, ref)


def next_version(session: Session, name: str) -> int:
    return int(session.scalar(select(func.coalesce(func.max(EnsembleVersion.version), 0))
                              .where(EnsembleVersion.name == name))) + 1


def load_ensemble(store: LocalStore, location: str, sha256: str) -> Ensemble:
    """Load a registered bundle. load_bundle checks the weights against the manifest's sha256, and the
    manifest's digest must be the registry's: a swapped bundle folder is refused too."""
    ens = load_bundle(store.path(location))
    if ens.sha256 != sha256:
        raise BundleError(f"bundle at {location} has weights {ens.sha256[:12]}…, the registry says {sha256[:12]}…")
    return ens


def spec_of(row: EnsembleVersion) -> TaskSpec:
    return TaskSpec.from_dict(row.manifest["task"])


def default_spec_of_registry(session: Session) -> TaskSpec:
    """The task spec uploads are validated against: that of the default ensemble."""
    return spec_of(resolve(session, f"{SHIPPED_NAME}@{DEFAULT_ALIAS}").row)


def check_compatible(row: EnsembleVersion, dataset_dt: float, world: dict) -> None:
    """Refuse a dataset whose Δt or world the ensemble was not trained for."""
    manifest = row.manifest
    ref = f"{row.name}:{row.version}"
    if abs(dataset_dt - manifest["dt"]) > 1e-6 * manifest["dt"]:
        raise Problem(422, "Ensemble does not match the dataset", f"the dataset's Δt is {dataset_dt:g} s; {ref} "
                      f"works at {manifest['dt']:g} s", slug="ensemble-mismatch", field="dt")
    for key, support in manifest["world_support"].items():
        if key == "dt" or key not in world:
            continue
        lo, hi = support
        value = float(world[key])
        if not (lo - 1e-9 <= value <= hi + 1e-9):
            raise Problem(422, "Ensemble does not match the dataset",
                          f"the dataset's world {key}={value:g} is outside what {ref} was trained for "
                          f"[{lo:g}, {hi:g}]: train an ensemble for that world", slug="ensemble-mismatch",
                          field=f"world.{key}")


# -- write side: training reservations, registration, aliases ------------------------------------

def reserve_version(session: Session, name: str, task: str, make_job: Callable[[int], Job],
                    **fields) -> tuple[Job, EnsembleVersion]:
    """Reserve the next version number of `name`: a row in status `training`, linked to the job
    `make_job(version)` builds, both flushed in the session's transaction (the caller commits them
    together). Two requests racing for one number: the loser's insert violates the unique
    (name, version), and it retries with the next number."""
    for _ in range(5):
        version = next_version(session, name)
        job = make_job(version)
        session.add(job)
        session.flush()
        row = EnsembleVersion(name=name, version=version, task=task, status="training", job_id=job.id, **fields)
        session.add(row)
        try:
            session.flush()
            return job, row
        except IntegrityError:
            session.rollback()
    raise Problem(409, "Version conflict", f"could not reserve a version number for {name!r}; retry",
                  slug="version-conflict")


def version_of_job(session: Session, job_id: str) -> EnsembleVersion | None:
    return session.scalar(select(EnsembleVersion).where(EnsembleVersion.job_id == job_id))


def register_trained(session: Session, job_id: str, lease_owner: str, **values) -> bool:
    """Mark the version a training job reserved `ready`, only while that job is still running
    under this lease owner: a worker that lost its lease registers nothing. Returns whether it did."""
    held = (Job.id == job_id, Job.lease_owner == lease_owner, Job.status == "running")
    session.execute(select(Job.id).where(*held).with_for_update())  # PostgreSQL: the reaper waits for us
    rc = session.execute(update(EnsembleVersion)
                         .where(EnsembleVersion.job_id == job_id, EnsembleVersion.status == "training",
                                select(Job.id).where(*held).exists())
                         .values(status="ready", **values)).rowcount
    session.commit()
    return rc == 1


def settle_trainings(session: Session) -> int:
    """Versions still `training` whose job ended without success become `failed`, with the reason
    in their metrics. Covers every way a training ends badly: an error or a cancel in the worker,
    a cancel while queued, the reaper giving up on a job whose workers kept dying."""
    rows = session.execute(select(EnsembleVersion.id, EnsembleVersion.job_id, Job.status, Job.error)
                           .join(Job, Job.id == EnsembleVersion.job_id)
                           .where(EnsembleVersion.status == "training", Job.status.in_(("failed", "cancelled")))
                           ).all()
    for version_id, job_id, status, error in rows:
        detail = (error or {}).get("detail") or ("the training job was cancelled" if status == "cancelled"
                                                 else "the training job failed")
        session.execute(update(EnsembleVersion).where(EnsembleVersion.id == version_id,
                                                      EnsembleVersion.status == "training")
                        .values(status="failed", metrics={"failure": {"reason": status, "detail": detail,
                                                                      "job": job_id}}))
    session.commit()
    return len(rows)


@dataclass(frozen=True)
class AliasMoved:
    name: str
    alias: str
    version: int
    previous_version: int | None
    forced: bool
    moved: bool
    actor: str | None
    at: dt.datetime


def move_alias(session: Session, name: str, alias: str, version: int, force: bool, actor: str) -> AliasMoved:
    """Point name@alias at a ready version (creating the alias if new), with an audit row. A version
    whose quality checks did not pass needs `force`; the audit records that it was forced."""
    row = session.scalar(select(EnsembleVersion).where(EnsembleVersion.name == name,
                                                       EnsembleVersion.version == version))
    if row is None:
        raise Problem(404, "Unknown ensemble", f"no ensemble version {name}:{version}", slug="unknown-ensemble")
    if row.status != "ready":
        raise Problem(409, "Ensemble not ready", f"{name}:{version} is {row.status}; an alias points only at a "
                      "ready version", slug="ensemble-not-ready")
    failed_quality = row.passed_quality is not True
    if failed_quality and not force:
        raise Problem(409, "Quality checks failed", f"{name}:{version} did not pass its quality checks; send "
                      '"force": true to point the alias at it anyway', slug="quality-checks-failed",
                      checks=(row.metrics or {}).get("checks"))
    current = session.scalar(select(EnsembleAlias).where(EnsembleAlias.name == name, EnsembleAlias.alias == alias)
                             .with_for_update())
    previous = current.version if current is not None else None
    now = utcnow()
    if previous == version:  # nothing moves, so nothing to audit
        session.rollback()
        return AliasMoved(name, alias, version, previous, False, False, actor, current.updated_at)
    if current is None:
        session.add(EnsembleAlias(name=name, alias=alias, version=version, updated_at=now))
    else:
        current.version, current.updated_at = version, now
    session.add(AliasAudit(name=name, alias=alias, from_version=previous, to_version=version,
                           forced=failed_quality, actor=actor, at=now))
    try:
        session.commit()
    except IntegrityError:  # another admin created the same alias at the same moment
        session.rollback()
        raise Problem(409, "Alias changed concurrently", f"{name}@{alias} was changed by another request; retry",
                      slug="alias-conflict") from None
    return AliasMoved(name, alias, version, previous, failed_quality, True, actor, now)
