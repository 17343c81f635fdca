"""Orphan sweep: artifact folders whose row never committed (the API died between writing the
files and committing the row) are removed once they are old enough not to be an upload in flight."""

from __future__ import annotations

import time

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.db.orm import Dataset, Job
from app.storage import keys
from app.storage.store import Store

OWNERS: dict[str, type[Dataset] | type[Job]] = {keys.DATASETS: Dataset, keys.FITS: Job}


def sweep_orphans(session: Session, store: Store, older_than_s: float = 3600.0) -> list[str]:
    removed = []
    now = time.time()
    for prefix, table in OWNERS.items():
        names = store.list_prefix(prefix)
        if not names:
            continue
        known = set(session.scalars(select(table.id).where(table.id.in_(names))).all())
        for name in names:
            key = f"{prefix}/{name}"
            if name in known or now - store.modified(key) < older_than_s:
                continue
            store.delete_prefix(key)
            removed.append(key)
    return removed
