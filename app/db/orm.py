"""The ORM: labs and their keys, datasets, jobs (fits and trainings), the ensemble registry."""

from __future__ import annotations

import datetime as dt
from datetime import datetime
from typing import Any

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    DateTime,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    String,
    TypeDecorator,
    UniqueConstraint,
    text,
)
from sqlalchemy.engine import Dialect
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

from app.core.ids import new_id


def utcnow() -> dt.datetime:
    return dt.datetime.now(dt.timezone.utc)


class UTCDateTime(TypeDecorator[dt.datetime]):
    """Aware UTC datetimes on every backend (SQLite keeps no zone; we store naive UTC, return aware)."""

    impl = DateTime
    cache_ok = True

    def process_bind_param(self, value: dt.datetime | None, dialect: Dialect) -> dt.datetime | None:
        if value is not None and value.tzinfo is not None:
            value = value.astimezone(dt.timezone.utc).replace(tzinfo=None)
        return value

    def process_result_value(self, value: Any, dialect: Dialect) -> dt.datetime | None:
        return value.replace(tzinfo=dt.timezone.utc) if value is not None else None


class Base(DeclarativeBase):
    type_annotation_map: dict[Any, Any] = {dt.datetime: UTCDateTime(), dict: JSON, list: JSON}


class Lab(Base):
    __tablename__ = "labs"
    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    name: Mapped[str] = mapped_column(String(200), unique=True)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    # An admin's overrides of the quota settings for this lab ({"max_active_jobs": 50, ...}); a
    # quota not named here takes its setting (app/core/settings.py).
    quotas: Mapped[dict | None] = mapped_column(JSON, default=None)


class ApiKey(Base):
    __tablename__ = "api_keys"
    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    key_id: Mapped[str] = mapped_column(String(32), unique=True)  # public part of the key, for lookup
    secret_sha256: Mapped[str] = mapped_column(String(64))
    lab_id: Mapped[str] = mapped_column(ForeignKey("labs.id"))
    is_admin: Mapped[bool] = mapped_column(Boolean, default=False)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    revoked_at: Mapped[dt.datetime | None] = mapped_column(default=None)
    # A rotated key stays valid until expires_at (a grace period for the lab to switch), then is refused.
    expires_at: Mapped[dt.datetime | None] = mapped_column(default=None)
    replaced_by: Mapped[str | None] = mapped_column(String(32), default=None)  # key_id of its rotation
    last_used_at: Mapped[dt.datetime | None] = mapped_column(default=None)


class Dataset(Base):
    __tablename__ = "datasets"
    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    lab_id: Mapped[str] = mapped_column(ForeignKey("labs.id"), index=True)
    name: Mapped[str | None] = mapped_column(String(200))
    filename: Mapped[str | None] = mapped_column(String(255))
    content_hash: Mapped[str] = mapped_column(String(64))
    n_trials: Mapped[int] = mapped_column(Integer)
    n_steps: Mapped[int] = mapped_column(Integer)
    dt: Mapped[float]
    world: Mapped[dict]
    declared: Mapped[dict]  # the metadata as uploaded
    summary: Mapped[dict]
    created_at: Mapped[datetime] = mapped_column(default=utcnow)  # `datetime`: this class's `dt` is a column
    deleted_at: Mapped[datetime | None] = mapped_column(default=None)
    __table_args__ = (
        # One live dataset per content per lab: a re-upload returns it (and a race cannot make two).
        Index(
            "uq_datasets_live_content",
            "lab_id",
            "content_hash",
            unique=True,
            sqlite_where=text("deleted_at IS NULL"),
            postgresql_where=text("deleted_at IS NULL"),
        ),
    )


class Job(Base):
    """A fit or a training, or a child of one (a member of an ensemble training). The row is the
    truth; the broker only rings the doorbell. A job with children (parent_id pointing at it) runs
    only once every child has succeeded (app/services/jobs.py)."""

    __tablename__ = "jobs"
    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    kind: Mapped[str] = mapped_column(String(16))  # fit, train, recovery, crossval, their children, …
    parent_id: Mapped[str | None] = mapped_column(
        ForeignKey("jobs.id", name="fk_jobs_parent_id_jobs"), index=True, default=None
    )
    lab_id: Mapped[str] = mapped_column(ForeignKey("labs.id"), index=True)
    dataset_id: Mapped[str | None] = mapped_column(ForeignKey("datasets.id"), index=True)
    ensemble_name: Mapped[str | None] = mapped_column(String(100))
    ensemble_version: Mapped[int | None] = mapped_column(Integer)
    ensemble_sha256: Mapped[str | None] = mapped_column(String(64))
    ensemble_ref: Mapped[str | None] = mapped_column(String(200))  # as asked, e.g. "firefly@default"
    options: Mapped[dict]
    status: Mapped[str] = mapped_column(String(16), default="queued", index=True)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    max_attempts: Mapped[int] = mapped_column(Integer, default=3)
    lease_owner: Mapped[str | None] = mapped_column(String(200))
    lease_expires_at: Mapped[dt.datetime | None]
    cancel_requested: Mapped[bool] = mapped_column(Boolean, default=False)
    progress: Mapped[dict | None] = mapped_column(JSON, default=None)
    result: Mapped[dict | None] = mapped_column(JSON, default=None)
    error: Mapped[dict | None] = mapped_column(JSON, default=None)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    enqueued_at: Mapped[dt.datetime | None]
    started_at: Mapped[dt.datetime | None]
    finished_at: Mapped[dt.datetime | None]
    updated_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    deleted_at: Mapped[dt.datetime | None] = mapped_column(default=None)
    __table_args__ = (Index("ix_jobs_status_lease", "status", "lease_expires_at"),)


class IdempotencyRecord(Base):
    """A POST answered under an Idempotency-Key: a retry with the same key gets the same answer."""

    __tablename__ = "idempotency_keys"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    lab_id: Mapped[str] = mapped_column(ForeignKey("labs.id"))
    key: Mapped[str] = mapped_column(String(200))
    endpoint: Mapped[str] = mapped_column(String(200))
    request_sha256: Mapped[str] = mapped_column(String(64))
    status_code: Mapped[int] = mapped_column(Integer)
    body: Mapped[dict]
    location: Mapped[str | None] = mapped_column(String(300))
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    __table_args__ = (UniqueConstraint("lab_id", "endpoint", "key"),)


class EnsembleVersion(Base):
    """An immutable registered ensemble version."""

    __tablename__ = "ensemble_versions"
    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    name: Mapped[str] = mapped_column(String(100))
    version: Mapped[int] = mapped_column(Integer)
    task: Mapped[str] = mapped_column(String(100))
    status: Mapped[str] = mapped_column(String(16))  # training | ready | failed | archived
    sha256: Mapped[str | None] = mapped_column(String(64))
    manifest: Mapped[dict | None] = mapped_column(JSON, default=None)
    metrics: Mapped[dict | None] = mapped_column(JSON, default=None)
    training_config: Mapped[dict | None] = mapped_column(JSON, default=None)
    seed: Mapped[int | None] = mapped_column(Integer)
    parent_version: Mapped[int | None] = mapped_column(Integer)
    code_version: Mapped[str | None] = mapped_column(String(100))
    location: Mapped[str | None] = mapped_column(String(300))  # artifact-store key of the bundle folder
    passed_quality: Mapped[bool | None] = mapped_column(Boolean)
    job_id: Mapped[str | None] = mapped_column(ForeignKey("jobs.id"))
    created_by: Mapped[str | None] = mapped_column(String(200))
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    __table_args__ = (UniqueConstraint("name", "version"),)


class EnsembleAlias(Base):
    __tablename__ = "ensemble_aliases"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    name: Mapped[str] = mapped_column(String(100))
    alias: Mapped[str] = mapped_column(String(100))
    version: Mapped[int] = mapped_column(Integer)
    updated_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    __table_args__ = (UniqueConstraint("name", "alias"),)


class AliasAudit(Base):
    __tablename__ = "ensemble_alias_audit"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    name: Mapped[str] = mapped_column(String(100))
    alias: Mapped[str] = mapped_column(String(100))
    from_version: Mapped[int | None] = mapped_column(Integer)
    to_version: Mapped[int] = mapped_column(Integer)
    forced: Mapped[bool] = mapped_column(Boolean, default=False)
    actor: Mapped[str | None] = mapped_column(String(200))
    at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class AuditEvent(Base):
    """One operator-visible event (a key created, rotated or revoked; data purged; a quota changed).
    It names who and what, never the data itself."""

    __tablename__ = "audit_events"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    at: Mapped[dt.datetime] = mapped_column(default=utcnow, index=True)
    action: Mapped[str] = mapped_column(String(64))  # e.g. "key.create", "key.revoke", "dataset.purge"
    actor: Mapped[str | None] = mapped_column(String(200))  # a key id, or "cli" for the operator's shell
    lab_id: Mapped[str | None] = mapped_column(String(32), index=True)  # the lab the subject belongs to
    subject: Mapped[str | None] = mapped_column(String(200))  # the key id, dataset id, fit id, ...
    detail: Mapped[dict | None] = mapped_column(JSON, default=None)


class StoredChunk(Base):
    """One chunk of an object of the artifact store's PostgreSQL backend (IRC_STORE=postgres,
    app/storage/store.py PostgresStore): an object is its chunks 0…n-1, all written in one
    transaction with one `created_at`. The folder store (the embedded default) leaves it empty.
    The key sorts bytewise on PostgreSQL (collation "C"), so a folder's keys are one index range."""

    __tablename__ = "artifact_chunks"
    key: Mapped[str] = mapped_column(
        String(512).with_variant(String(512, collation="C"), "postgresql"), primary_key=True
    )
    chunk: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=False)
    data: Mapped[bytes] = mapped_column(LargeBinary)
    size: Mapped[int] = mapped_column(BigInteger)  # bytes of this chunk
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
