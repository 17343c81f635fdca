"""Shared fixtures for the service tests: real databases (SQLite and the machine's PostgreSQL),
a real broker (kombu's filesystem transport, or Redis), a real worker, simulated datasets. Helpers
the tests import are in tests/helpers/.

PostgreSQL and Redis tests skip when the servers are unreachable, unless IRC_REQUIRE_SERVICES=1
(set by .ci/run), which turns a missing server into a failure.

Markers (registered in pyproject.toml): a test on PostgreSQL or Redis (the `postgresql` database,
or the postgres_url / redis_url fixtures) is `integration` wherever it is; tests that start worker
or server processes are marked `integration`, `fault` or `browser` in their files; every other test
is `unit` (in-process, SQLite at most: what `make check` runs).
"""

from __future__ import annotations

import os
import shutil
import uuid
from pathlib import Path

import numpy as np
import pytest

from tests.helpers.api import new_key, to_csv, upload
from tests.helpers.processes import Worker

KINDS = ("integration", "browser", "fault")
SERVICE_FIXTURES = {"postgres_url", "redis_url", "redis_settings"}
# The folders whose tests are `unit` unless marked otherwise (the science tests at tests/ root are
# not marked yet).
UNIT_BY_DEFAULT = tuple(Path(__file__).parent / d for d in ("app", "worker", "models"))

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
    from app.db.session import engine_for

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


@pytest.fixture(scope="session")
def sqlite_template(tmp_path_factory):
    """A SQLite database set up as `irc migrate` leaves it (migrated, the shipped ensemble registered,
    its bundle in the artifact store), once per session: each test starts from a copy of it and of
    its artifacts, which is what the `service` fixture would make (in a tenth of the time; hundreds
    of tests start from a fresh service)."""
    from app.cli import setup_database
    from app.core.settings import Settings
    from app.db.session import engine_for

    root = tmp_path_factory.mktemp("template")
    url = f"sqlite:///{root / 'irc.db'}"
    setup_database(Settings(home=root / "home", database_url=url))
    engine_for(url).dispose()  # its last connection closed: the database file is complete
    return root


@pytest.fixture(params=["sqlite", "postgresql"])
def database_url(request, tmp_path):
    if request.param == "sqlite":
        template = request.getfixturevalue("sqlite_template")
        shutil.copyfile(template / "irc.db", tmp_path / "irc.db")
        # The artifacts of the settings fixture's home (tmp_path / "home").
        shutil.copytree(template / "home" / "artifacts", tmp_path / "home" / "artifacts")
        return f"sqlite:///{tmp_path / 'irc.db'}"
    url = request.getfixturevalue("postgres_url")
    # Each test starts from empty tables on the session's PostgreSQL database.
    from sqlalchemy import text

    from app.db.migrate import upgrade
    from app.db.session import engine_for

    upgrade(url)
    with engine_for(url).begin() as conn:
        conn.execute(
            text(
                "TRUNCATE ensemble_alias_audit, ensemble_aliases, ensemble_versions, idempotency_keys, "
                "jobs, datasets, api_keys, labs, audit_events, artifact_chunks CASCADE"
            )
        )
    return url


@pytest.fixture
def settings(tmp_path, database_url):
    from app.core.settings import Settings

    return Settings(
        home=tmp_path / "home",
        database_url=database_url,
        lease_seconds=30,
        heartbeat_seconds=1,
        reaper_interval_seconds=0.5,
        requeue_after_seconds=60,
    )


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


@pytest.fixture
def lab_key(service, settings):
    return new_key(settings, "lab-a")


@pytest.fixture
def other_key(service, settings):
    return new_key(settings, "lab-b")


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


@pytest.fixture
def two_subjects(service, lab_key, simulated):
    """The simulated dataset uploaded with two subjects (odd trials m1, even m2)."""
    cols = dict(simulated)
    cols["subject"] = np.where(np.asarray(simulated["trial"]) % 2 == 0, "m2", "m1")
    r = upload(service, lab_key, to_csv(cols))
    assert r.status_code == 201, r.text
    return r.json()


@pytest.fixture
def worker(settings, tmp_path):
    """start(settings=None): a real Celery worker on the test's settings (or those given), logging to
    tmp_path/worker.log; every worker started is stopped afterwards."""
    workers = []

    def start(for_settings=None):
        w = Worker(for_settings or settings, tmp_path / "worker.log")
        workers.append(w)
        return w

    yield start
    for w in workers:
        w.stop()


def pytest_collection_modifyitems(config, items):
    """`integration` for every test on PostgreSQL or Redis; `unit` for every other test of
    tests/app, tests/worker and tests/models that is of no other kind."""
    for item in items:
        params = getattr(getattr(item, "callspec", None), "params", {})
        if params.get("database_url") == "postgresql" or SERVICE_FIXTURES & set(item.fixturenames):
            item.add_marker(pytest.mark.integration)
        if not any(item.get_closest_marker(kind) for kind in KINDS) and any(
            Path(item.path).is_relative_to(d) for d in UNIT_BY_DEFAULT
        ):
            item.add_marker(pytest.mark.unit)
