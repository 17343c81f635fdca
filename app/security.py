"""API keys: `irc_<key id>_<secret>`. Only sha256(secret) is stored; the key id finds the row.

The secret has 256 bits of entropy, so a fast hash is enough (no password stretching needed);
comparison is constant-time.
"""

from __future__ import annotations

import hashlib
import hmac
import re
import secrets

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.orm import ApiKey, Lab

PREFIX = "irc"
_KEY_ID = re.compile(r"[0-9a-f]{16}")  # secrets.token_hex(8)


def _hash(secret: str) -> str:
    return hashlib.sha256(secret.encode()).hexdigest()


def create_key(session: Session, lab_name: str, admin: bool = False) -> str:
    """Create (or reuse) the lab and a new key for it; returns the key (shown once)."""
    lab = session.scalar(select(Lab).where(Lab.name == lab_name))
    if lab is None:
        lab = Lab(name=lab_name)
        session.add(lab)
        session.flush()
    key_id, secret = secrets.token_hex(8), secrets.token_urlsafe(32)
    session.add(ApiKey(key_id=key_id, secret_sha256=_hash(secret), lab_id=lab.id, is_admin=admin))
    session.commit()
    return f"{PREFIX}_{key_id}_{secret}"


def authenticate(session: Session, presented: str) -> ApiKey | None:
    parts = presented.split("_", 2)
    if len(parts) != 3 or parts[0] != PREFIX or not _KEY_ID.fullmatch(parts[1]):
        return None  # before any query: a key id is 16 hex digits (a NUL would upset PostgreSQL)
    row = session.scalar(select(ApiKey).where(ApiKey.key_id == parts[1], ApiKey.revoked_at.is_(None)))
    # Compare even when no row matched, so timing does not tell which key ids exist.
    expected = row.secret_sha256 if row is not None else "0" * 64
    ok = hmac.compare_digest(expected, _hash(parts[2]))
    return row if (ok and row is not None) else None
