"""Row ids: 32 lower-case hex digits (uuid4). A value that cannot be one of ours is answered as
unknown before it reaches a query."""

from __future__ import annotations

import re
import uuid

_ID = re.compile(r"[0-9a-f]{32}")


def new_id() -> str:
    return uuid.uuid4().hex


def is_id(value: str | None) -> bool:
    """Whether `value` can be one of our ids. Anything else is answered as unknown before it reaches
    a query (PostgreSQL refuses a NUL in text outright, and a 10 kB id is no id)."""
    return value is not None and _ID.fullmatch(value) is not None
