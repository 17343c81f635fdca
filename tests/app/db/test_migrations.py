"""The Alembic migrations (migrations/versions/) on SQLite and PostgreSQL: head matches the ORM
(app/db/orm.py) exactly, and 0002 (jobs.parent_id, a job's children) is reversible: down to 0001
keeps every row (a family still in flight ends failed, since a service without children could
neither run nor join it) and up again restores the column; 0003 (operations) is reversible too."""

from __future__ import annotations

import pytest
from sqlalchemy import inspect, select, text

from app.core.ids import new_id


def _differences(url: str) -> list:
    from alembic.autogenerate import compare_metadata
    from alembic.migration import MigrationContext

    from app.db.orm import Base
    from app.db.session import engine_for

    with engine_for(url).connect() as conn:
        return compare_metadata(MigrationContext.configure(conn), Base.metadata)


def _columns(url: str) -> set[str]:
    from app.db.session import engine_for

    return {c["name"] for c in inspect(engine_for(url)).get_columns("jobs")}


@pytest.fixture
def url(database_url, tmp_path):
    if database_url.startswith("sqlite"):
        return f"sqlite:///{tmp_path / 'fresh.db'}"  # from nothing, not from the template
    return database_url


def test_head_matches_the_orm_and_0002_is_reversible(url):
    from alembic import command

    from app.db.migrate import alembic_config, upgrade
    from app.db.orm import Job, Lab
    from app.db.session import engine_for, session_factory

    upgrade(url)
    assert _differences(url) == []
    assert "parent_id" in _columns(url)
    with session_factory(url)() as session:
        lab = Lab(name=f"lab-{new_id()[:6]}")
        session.add(lab)
        session.flush()
        parent = Job(id=new_id(), kind="train", lab_id=lab.id, options={}, status="running")
        done = Job(id=new_id(), kind="train", lab_id=lab.id, options={}, status="succeeded")
        session.add_all([parent, done])
        session.flush()
        child = Job(
            id=new_id(),
            kind="train-member",
            lab_id=lab.id,
            options={},
            status="running",
            parent_id=parent.id,
            lease_owner="w",
            max_attempts=3,
        )
        session.add(child)
        session.commit()
        ids = (parent.id, child.id, done.id)
    engine_for(url).dispose()
    command.downgrade(alembic_config(url), "0001")
    assert "parent_id" not in _columns(url)
    with engine_for(url).connect() as conn:
        rows = dict(conn.execute(text("SELECT id, status FROM jobs")).all())
        error = conn.execute(text("SELECT error FROM jobs WHERE id = :id"), {"id": ids[1]}).scalar()
    assert rows == {ids[0]: "failed", ids[1]: "failed", ids[2]: "succeeded"}
    assert "Downgraded" in str(error)
    engine_for(url).dispose()
    upgrade(url)
    assert "parent_id" in _columns(url) and _differences(url) == []
    with session_factory(url)() as session:
        assert session.scalar(select(Job.status).where(Job.id == ids[2])) == "succeeded"


def test_0003_is_reversible_and_keys_survive_it(url):
    """Down to 0002 drops the audit table, the quota overrides and the keys' rotation columns, and
    keeps every key; up again restores the columns empty."""
    from alembic import command

    from app.db.migrate import alembic_config, upgrade
    from app.db.orm import ApiKey, AuditEvent, Lab
    from app.db.session import engine_for, session_factory

    upgrade(url)
    with session_factory(url)() as session:
        lab = Lab(name=f"lab-{new_id()[:6]}", quotas={"max_active_jobs": 3})
        session.add(lab)
        session.flush()
        key = ApiKey(key_id=new_id(), secret_sha256="0" * 64, lab_id=lab.id, replaced_by="k2")
        session.add_all([key, AuditEvent(action="key.create", actor="cli", lab_id=lab.id, subject=key.key_id)])
        session.commit()
        key_id = key.key_id
    engine_for(url).dispose()
    command.downgrade(alembic_config(url), "0002")
    inspector = inspect(engine_for(url))
    assert "audit_events" not in inspector.get_table_names()
    key_columns = {c["name"] for c in inspector.get_columns("api_keys")}
    assert key_columns.isdisjoint({"expires_at", "replaced_by", "last_used_at"})
    with engine_for(url).connect() as conn:
        assert conn.execute(text("SELECT count(*) FROM api_keys WHERE key_id = :k"), {"k": key_id}).scalar() == 1
    engine_for(url).dispose()
    upgrade(url)
    assert _differences(url) == []
    with session_factory(url)() as session:
        assert session.scalar(select(ApiKey.replaced_by).where(ApiKey.key_id == key_id)) is None
