"""API keys in the database: create, list, rotate and revoke them (`irc keys`, /v1/admin/keys), and
authenticate a presented one. Every create, rotate and revoke writes an audit row in the same
transaction (app/services/audit.py); docs/operations/keys.md is the operator's guide.

Authentication reads the key's row on every request (nothing is cached), so a revoked key is
refused from the very next request on.
"""

from __future__ import annotations

import datetime as dt

from sqlalchemy import or_, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session
from sqlalchemy.orm.attributes import set_committed_value

from app.core.problems import Problem
from app.core.security import KEY_ID, new_key, parse_key, secret_matches, secret_sha256
from app.db.orm import ApiKey, Lab, utcnow
from app.schemas.keys import KeyIssued, KeyList, KeyOut, KeyRotated, KeyStatus
from app.services.audit import record

# last_used_at is written at most once per this interval per key. Every authenticated request
# writing its key's row would turn reads into writes: on PostgreSQL a row lock, WAL and a dead tuple
# per GET, with a busy lab's concurrent requests queueing on that one row; on SQLite the database's
# single write lock, taken from uploads and job updates. A minute is as precise as "is this key
# still in use?" (before a revoke, after a rotation) needs to be.
LAST_USED_RESOLUTION = dt.timedelta(minutes=1)


def _status(row: ApiKey, now: dt.datetime) -> KeyStatus:
    if row.revoked_at is not None:
        return "revoked"
    if row.expires_at is not None:
        return "expired" if row.expires_at <= now else "expiring"
    return "active"


def key_out(row: ApiKey, lab: Lab, now: dt.datetime | None = None) -> KeyOut:
    """What may be shown of a key: never its secret nor its hash."""
    return KeyOut(
        key_id=row.key_id,
        lab=lab.name,
        lab_id=lab.id,
        admin=row.is_admin,
        status=_status(row, now or utcnow()),
        created_at=row.created_at,
        revoked_at=row.revoked_at,
        expires_at=row.expires_at,
        replaced_by=row.replaced_by,
        last_used_at=row.last_used_at,
    )


def _lab_named(session: Session, name: str) -> Lab:
    # Only printable names are created: anything else names no lab (and a NUL would upset PostgreSQL).
    lab = session.scalar(select(Lab).where(Lab.name == name)) if name.isprintable() else None
    if lab is None:
        raise Problem(404, "Not found", f"no lab named {name!r}", slug="not-found")
    return lab


def _key(session: Session, key_id: str) -> tuple[ApiKey, Lab]:
    found = (
        session.execute(select(ApiKey, Lab).join(Lab, Lab.id == ApiKey.lab_id).where(ApiKey.key_id == key_id)).first()
        if KEY_ID.fullmatch(key_id)  # checked before any query, like a presented key's id
        else None
    )
    if found is None:
        raise Problem(404, "Not found", f"no API key {key_id!r}", slug="not-found")
    return found[0], found[1]


def _issue(session: Session, lab: Lab, admin: bool) -> tuple[ApiKey, str]:
    key, presented = new_key()
    row = ApiKey(key_id=key.key_id, secret_sha256=secret_sha256(key.secret), lab_id=lab.id, is_admin=admin)
    session.add(row)
    session.flush()  # its created_at, for the answer
    return row, presented


def create(session: Session, lab_name: str, admin: bool, actor: str) -> KeyIssued:
    """A new key for the lab (created if new); the answer holds the key, shown once."""
    lab = session.scalar(select(Lab).where(Lab.name == lab_name))
    new_lab = lab is None
    if lab is None:
        lab = Lab(name=lab_name)
        session.add(lab)
        try:
            session.flush()
        except IntegrityError:  # created by a concurrent request a moment ago: use that one
            session.rollback()
            lab, new_lab = session.scalars(select(Lab).where(Lab.name == lab_name)).one(), False
    row, presented = _issue(session, lab, admin)
    record(session, "key.create", actor, lab.id, row.key_id, {"admin": admin, "new_lab": new_lab})
    session.commit()
    return KeyIssued(key=presented, **key_out(row, lab).model_dump())


def create_key(session: Session, lab_name: str, admin: bool = False, actor: str = "cli") -> str:
    """Create (or reuse) the lab and a new key for it; returns the key (shown once)."""
    return create(session, lab_name, admin, actor).key


def list_keys(session: Session, lab_name: str | None = None) -> KeyList:
    """Every key (or one lab's), by lab then age; without secrets or hashes."""
    query = select(ApiKey, Lab).join(Lab, Lab.id == ApiKey.lab_id)
    if lab_name is not None:
        query = query.where(Lab.id == _lab_named(session, lab_name).id)
    now = utcnow()
    rows = session.execute(query.order_by(Lab.name, ApiKey.created_at, ApiKey.key_id)).all()
    return KeyList(items=[key_out(row, lab, now) for row, lab in rows])


def revoke(session: Session, key_id: str, actor: str) -> KeyOut:
    """Revoke a key: refused from the next request on. An unknown key is 404, a revoked one 409."""
    row, lab = _key(session, key_id)
    now = utcnow()
    # Conditional, so that of two concurrent revokes exactly one succeeds (and is audited).
    done = session.execute(
        update(ApiKey)
        .where(ApiKey.id == row.id, ApiKey.revoked_at.is_(None))
        .values(revoked_at=now)
        .execution_options(synchronize_session=False)
    )
    if done.rowcount != 1:  # type: ignore[attr-defined]
        session.rollback()
        raise Problem(409, "Key already revoked", f"API key {key_id!r} is already revoked", slug="key-revoked")
    record(session, "key.revoke", actor, lab.id, key_id, {"admin": row.is_admin, "status_before": _status(row, now)})
    session.commit()
    set_committed_value(row, "revoked_at", now)  # as written, without marking the row for another write
    return key_out(row, lab, now)


def rotate(session: Session, key_id: str, actor: str, grace: dt.timedelta) -> KeyRotated:
    """A new key for the same lab with the same admin flag; the old one stays valid for `grace`, then
    is refused. A revoked, expired or already rotated key is refused (409): rotating again would
    stretch the old key's life, so the replacement is the one to rotate."""
    row, lab = _key(session, key_id)
    now = utcnow()
    if row.revoked_at is not None:
        raise Problem(
            409, "Key revoked", f"API key {key_id!r} is revoked; create a new key instead", slug="key-revoked"
        )
    if row.replaced_by is not None:
        raise Problem(
            409,
            "Key already rotated",
            f"API key {key_id!r} was already rotated to {row.replaced_by!r}; rotate that one instead",
            slug="key-rotated",
        )
    if row.expires_at is not None and row.expires_at <= now:
        raise Problem(
            409, "Key expired", f"API key {key_id!r} has expired; create a new key instead", slug="key-expired"
        )
    new, presented = _issue(session, lab, row.is_admin)
    # An expiry already nearer than the grace stays (a rotation never lengthens a key's life).
    expires = now + grace if row.expires_at is None else min(row.expires_at, now + grace)
    done = session.execute(
        update(ApiKey)
        .where(ApiKey.id == row.id, ApiKey.revoked_at.is_(None), ApiKey.replaced_by.is_(None))
        .values(expires_at=expires, replaced_by=new.key_id)
        .execution_options(synchronize_session=False)
    )
    if done.rowcount != 1:  # type: ignore[attr-defined]  # revoked or rotated meanwhile
        session.rollback()
        raise Problem(409, "Key changed concurrently", f"API key {key_id!r} was changed by another request; retry")
    record(
        session,
        "key.rotate",
        actor,
        lab.id,
        key_id,
        {"new_key_id": new.key_id, "grace_seconds": int(grace.total_seconds()), "expires_at": expires.isoformat()},
    )
    session.commit()
    set_committed_value(row, "expires_at", expires)
    set_committed_value(row, "replaced_by", new.key_id)
    return KeyRotated(key=presented, replaces=key_out(row, lab, now), **key_out(new, lab, now).model_dump())


def authenticate(session: Session, presented: str) -> ApiKey | None:
    """The key's row if the key is valid (not revoked, not past its expiry), else None. Records its
    use (last_used_at, at most once a minute: see LAST_USED_RESOLUTION)."""
    key = parse_key(presented)
    if key is None:
        return None
    row = session.scalar(select(ApiKey).where(ApiKey.key_id == key.key_id))
    # Compared even when no row matched, so timing does not tell which key ids exist.
    if not secret_matches(row.secret_sha256 if row is not None else None, key.secret) or row is None:
        return None
    now = utcnow()
    if row.revoked_at is not None or (row.expires_at is not None and row.expires_at <= now):
        return None
    if row.last_used_at is None or now - row.last_used_at >= LAST_USED_RESOLUTION:
        # Conditional: of concurrent requests in the same minute, one writes and the rest match nothing.
        session.execute(
            update(ApiKey)
            .where(
                ApiKey.id == row.id,
                or_(ApiKey.last_used_at.is_(None), ApiKey.last_used_at <= now - LAST_USED_RESOLUTION),
            )
            .values(last_used_at=now)
            .execution_options(synchronize_session=False)
        )
        session.commit()
        # As written, without marking the row dirty: the route's own commit must not write it again.
        set_committed_value(row, "last_used_at", now)
    return row
