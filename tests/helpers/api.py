"""Talking to the API in tests: keys, uploads, problem answers, free ports."""

from __future__ import annotations

import io
import json
from typing import Any

import numpy as np

PROBLEM = "application/problem+json"


def new_key(settings: Any, lab: str, admin: bool = False) -> str:
    from app.db.session import session_factory
    from app.services.keys import create_key

    with session_factory(settings.resolved_database_url)() as session:
        return create_key(session, lab, admin=admin)


def to_csv(columns: dict) -> bytes:
    """Tidy columns as CSV, floats as repr (every digit)."""
    names = list(columns)
    out = io.StringIO()
    out.write(",".join(names) + "\n")
    for row in zip(*(columns[n] for n in names)):
        out.write(",".join(repr(float(v)) if isinstance(v, (float, np.floating)) else str(v) for v in row) + "\n")
    return out.getvalue().encode()


def upload(client, key, content: bytes, filename="trials.csv", metadata: dict | None = None, **headers):
    files = {"file": (filename, content, "text/csv")}
    data = {"metadata": json.dumps(metadata)} if metadata is not None else None
    return client.post("/v1/datasets", files=files, data=data, headers={"X-API-Key": key, **headers})


def assert_problem(r, status: int, slug: str | None = None):
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith(PROBLEM)
    body = r.json()
    assert body["status"] == status and body["title"]
    if slug:
        assert body["type"].endswith("/" + slug), body
    return body


def free_port() -> int:
    """A TCP port on loopback that nothing listens on now (for servers the tests start)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def snapshot(settings) -> dict:
    """Row counts of what a request could write, and every file in the artifact store."""
    from sqlalchemy import func, select

    from app.db.orm import ApiKey, AuditEvent, Dataset, EnsembleVersion, IdempotencyRecord, Job
    from app.db.session import session_factory

    with session_factory(settings.resolved_database_url)() as session:
        counts = {
            t.__tablename__: session.scalar(select(func.count()).select_from(t))
            for t in (Dataset, Job, IdempotencyRecord, EnsembleVersion, ApiKey, AuditEvent)
        }
    root = settings.resolved_artifact_dir
    files = sorted(str(p.relative_to(root)) for p in root.rglob("*")) if root.exists() else []
    return {"rows": counts, "files": files}
