"""API keys: `irc_<key id>_<secret>`. Only sha256(secret) is stored; the key id finds the row
(app/services/keys.py stores and looks them up).

The secret has 256 bits of entropy, so a fast hash is enough (no password stretching needed);
comparison is constant-time.
"""

from __future__ import annotations

import hashlib
import hmac
import re
import secrets
from dataclasses import dataclass

PREFIX = "irc"
KEY_ID = re.compile(r"[0-9a-f]{16}")  # secrets.token_hex(8)
_NO_SECRET = "0" * 64  # compared against when no row matched, so timing does not tell which ids exist


@dataclass(frozen=True)
class PresentedKey:
    key_id: str
    secret: str


def secret_sha256(secret: str) -> str:
    return hashlib.sha256(secret.encode()).hexdigest()


def new_key() -> tuple[PresentedKey, str]:
    """A fresh key: its parts, and the text the caller is shown once."""
    key = PresentedKey(secrets.token_hex(8), secrets.token_urlsafe(32))
    return key, f"{PREFIX}_{key.key_id}_{key.secret}"


def parse_key(presented: str) -> PresentedKey | None:
    """The parts of a presented key, or None for anything not shaped like one (checked before any
    query: a key id is 16 hex digits, and a NUL would upset PostgreSQL)."""
    parts = presented.split("_", 2)
    if len(parts) != 3 or parts[0] != PREFIX or not KEY_ID.fullmatch(parts[1]):
        return None
    return PresentedKey(parts[1], parts[2])


def secret_matches(stored_sha256: str | None, secret: str) -> bool:
    """Constant-time comparison with the stored hash; `None` (no such key) compares too, and fails."""
    ok = hmac.compare_digest(stored_sha256 if stored_sha256 is not None else _NO_SECRET, secret_sha256(secret))
    return ok and stored_sha256 is not None
