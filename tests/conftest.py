"""Shared fixtures for the service tests: real databases (SQLite and the machine's PostgreSQL),
a real broker (kombu's filesystem transport, or Redis), simulated datasets.

PostgreSQL and Redis tests skip when the servers are unreachable, unless IRC_REQUIRE_SERVICES=1
(set by .ci/run), which turns a missing server into a failure.
"""

from __future__ import annotations

import io
import os
import uuid

import numpy as np
import pytest

POSTGRES_ADMIN_URL = os.environ.get("IRC_TEST_POSTGRES_URL", "postgresql+psycopg://127.0.0.1:5432/test")
# Under pytest-xdist (make test runs two processes) each process has its own Redis database: a
# session's flushdb must not empty another's queues.
_XDIST_INDEX = int(os.environ.get("PYTEST_XDIST_WORKER", "gw0")[2:])
REDIS_URL = os.environ.get("IRC_TEST_REDIS_URL", f"redis://127.0.0.1:6379/{15 - _XDIST_INDEX}")
if "PYTEST_XDIST_WORKER" in os.environ:  # two processes on two cores: one torch thread each
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("MKL_NUM_THREADS", "1")
REQUIRE_SERVICES = os.environ.get("IRC_REQUIRE_SERVICES") == "1"


def _unavailable(what: str, error: Exception):
    message = f"{what} unreachable ({type(error).__name__}: {error})"
    if REQUIRE_SERVICES:
        pytest.fail(message + "; IRC_REQUIRE_SERVICES=1 makes this a failure")
    pytest.skip(message)


@pytest.fixture(scope="session")
def postgres_url():
    """A fresh database on the machine's PostgreSQL for this test session, dropped afterwards."""
    from sqlalchemy import create_engine, text
    name = f"irc_test_{uuid.uuid4().hex[:10]}"
    admin = create_engine(POSTGRES_ADMIN_URL, isolation_level="AUTOCOMMIT", connect_args={"connect_timeout": 3})
    try:
        with admin.connect() as conn:
            conn.execute(text(f'CREATE DATABASE "{name}"'))
    except Exception as e:
        _unavailable("PostgreSQL", e)
    base, _ = POSTGRES_ADMIN_URL.rsplit("/", 1)
    yield f"{base}/{name}"
    from app.db import engine_for
    engine_for(f"{base}/{name}").dispose()
    with admin.connect() as conn:
        conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
    admin.dispose()


@pytest.fixture(scope="session")
def redis_url():
    import redis
    try:
        client = redis.Redis.from_url(REDIS_URL, socket_connect_timeout=2)
        client.ping()
        client.flushdb()
    except Exception as e:
        _unavailable("Redis", e)
    return REDIS_URL


@pytest.fixture(params=["sqlite", "postgresql"])
def database_url(request, tmp_path):
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'irc.db'}"
    url = request.getfixturevalue("postgres_url")
    # Each test starts from empty tables on the session's PostgreSQL database.
    from sqlalchemy import text
    from app.db import engine_for
    from app.migrate import upgrade
    upgrade(url)
    with engine_for(url).begin() as conn:
        conn.execute(text("TRUNCATE ensemble_alias_audit, ensemble_aliases, ensemble_versions, idempotency_keys, "
                          "jobs, datasets, api_keys, labs CASCADE"))
    return url


@pytest.fixture
def settings(tmp_path, database_url):
    from app.settings import Settings
    return Settings(home=tmp_path / "home", database_url=database_url, lease_seconds=30, heartbeat_seconds=1,
                    reaper_interval_seconds=0.5, requeue_after_seconds=60)


@pytest.fixture
def service(settings):
    """The app with a migrated database and the shipped ensemble registered."""
    from fastapi.testclient import TestClient
    from app.cli import setup_database
    from app.main import create_app
    setup_database(settings)
    app = create_app(settings, run_reaper=False)
    with TestClient(app) as client:
        yield client


def free_port() -> int:
    """A TCP port on loopback that nothing listens on now (for servers the tests start)."""
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def new_key(settings, lab: str, admin: bool = False) -> str:
    from app.db import session_factory
    from app.security import create_key
    with session_factory(settings.resolved_database_url)() as session:
        return create_key(session, lab, admin=admin)


@pytest.fixture
def lab_key(service, settings):
    return new_key(settings, "lab-a")


@pytest.fixture
def other_key(service, settings):
    return new_key(settings, "lab-b")


def to_csv(columns: dict) -> bytes:
    names = list(columns)
    out = io.StringIO()
    out.write(",".join(names) + "\n")
    for row in zip(*(columns[n] for n in names)):
        out.write(",".join(repr(float(v)) if isinstance(v, (float, np.floating)) else str(v) for v in row) + "\n")
    return out.getvalue().encode()


@pytest.fixture(scope="session")
def simulated():
    """A small simulated dataset (θ ≠ φ) from the shipped ensemble, as tidy columns."""
    from models.agent.bundle import load_bundle
    from models.data.simulate import simulate_dataset
    data = simulate_dataset(load_bundle("default"), theta={"gain_v": 1.6, "goal_radius": 0.5}, trials=24, seed=3)
    return data.columns


@pytest.fixture(scope="session")
def simulated_csv(simulated):
    return to_csv(simulated)
