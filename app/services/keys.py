"""API keys in the database: create one for a lab (`irc keys create`), authenticate a presented one."""

from __future__ import annotations

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.core.security import new_key, parse_key, secret_matches, secret_sha256
from app.db.orm import ApiKey, Lab


def create_key(session: Session, lab_name: str, admin: bool = False) -> str:
    """Create (or reuse) the lab and a new key for it; returns the key (shown once)."""
    lab = session.scalar(select(Lab).where(Lab.name == lab_name))
    if lab is None:
        lab = Lab(name=lab_name)
        session.add(lab)
        session.flush()
    key, presented = new_key()
    session.add(ApiKey(key_id=key.key_id, secret_sha256=secret_sha256(key.secret), lab_id=lab.id, is_admin=admin))
    session.commit()
    return presented


def authenticate(session: Session, presented: str) -> ApiKey | None:
    """The key's row if the key is valid and not revoked, else None."""
    key = parse_key(presented)
    if key is None:
        return None
    row = session.scalar(select(ApiKey).where(ApiKey.key_id == key.key_id, ApiKey.revoked_at.is_(None)))
    # Compared even when no row matched, so timing does not tell which key ids exist.
    return row if secret_matches(row.secret_sha256 if row is not None else None, key.secret) else None
