"""The artifact store's two backends (app/storage/store.py): the same behavioural checks on the
folder (LocalStore) and on PostgreSQL (PostgresStore, table artifact_chunks), the latter with small
chunks so that every object of a few kB spans several rows; what only the database store has (its
rows, its cache of local copies, atomic writes under concurrent readers); IRC_STORE=postgres
refused on SQLite; a training's checkpoint stored back from its working folder; backup and restore
with the store in the database; and a fit through the API whose worker, on another "host" (its own
home, no access to the API's folder), shares nothing with the API but PostgreSQL and Redis."""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import pytest

from app.storage.store import LocalStore, PostgresStore

CHUNK = 1000  # bytes per row in these tests (the service's: 8 MiB)


def _pg_engine(url):
    from sqlalchemy import text

    from app.db.migrate import upgrade
    from app.db.session import engine_for

    upgrade(url)
    engine = engine_for(url)
    with engine.begin() as conn:
        conn.execute(text("TRUNCATE artifact_chunks"))
    return engine


@pytest.fixture(params=["local", "postgres"])
def store(request, tmp_path):
    if request.param == "local":
        return LocalStore(tmp_path / "artifacts")
    return PostgresStore(_pg_engine(request.getfixturevalue("postgres_url")), tmp_path / "cache", chunk_bytes=CHUNK)


@pytest.fixture
def pg_store(postgres_url, tmp_path):
    return PostgresStore(_pg_engine(postgres_url), tmp_path / "cache", chunk_bytes=CHUNK)


def _rows(engine, key):
    from sqlalchemy import text

    with engine.connect() as conn:
        return conn.execute(
            text("SELECT chunk, size, length(data), created_at FROM artifact_chunks WHERE key = :k ORDER BY chunk"),
            {"k": key},
        ).all()


# -- the same behaviour on both backends --------------------------------------------------------------


def test_put_get_replace_and_an_empty_object(store):
    data = bytes(range(256)) * 10  # 2560 bytes: three rows of the database store
    store.put("fits/a/result.json", data)
    assert store.get("fits/a/result.json") == data
    store.put("fits/a/result.json", b"second")
    assert store.get("fits/a/result.json") == b"second"
    store.put("fits/a/empty", b"")
    assert store.exists("fits/a/empty") and store.get("fits/a/empty") == b""
    assert store.size_under("fits/a/empty") == 0


def test_missing_objects_and_folders_are_errors_as_a_filesystem_gives_them(store):
    store.put("datasets/d1/canonical.csv", b"x")
    with pytest.raises(FileNotFoundError):
        store.get("datasets/d1/nothing")
    with pytest.raises(IsADirectoryError):
        store.get("datasets/d1")
    with pytest.raises(FileNotFoundError):
        store.modified("datasets/d2")
    with pytest.raises(OSError):  # an object where a folder of the key would be
        store.put("datasets/d1/canonical.csv/inner", b"y")
    with pytest.raises(OSError):  # a folder at the key
        store.put("datasets/d1", b"y")
    assert store.get("datasets/d1/canonical.csv") == b"x"


@pytest.mark.parametrize("key", ["", "/abs", "a//b", "../up", "a/../b", "a/./b", "sp ace", "a/b/"])
def test_keys_that_are_not_plain_relative_keys_are_refused(store, key):
    for call in (store.get, store.exists, store.delete_prefix, store.keys_under, store.local_tree):
        with pytest.raises(ValueError, match="invalid artifact key"):
            call(key)
    with pytest.raises(ValueError, match="invalid artifact key"):
        store.put(key, b"x")


def test_folders_exist_list_size_and_delete_without_touching_their_namesakes(store):
    """`fits/ab` is not `fits/abc`, nor `ensembles/f/3` its sibling `ensembles/f/3.checkpoint`."""
    store.put("fits/ab/result.json", b"12345")
    store.put("fits/ab/report/report.html", b"<html>")
    store.put("fits/ab/report/estimates.png", b"png!")
    store.put("fits/abc/result.json", b"other")
    store.put("fits/ab.x", b"not under fits/ab")
    store.put("ensembles/f/3.checkpoint/checkpoint.safetensors", b"ckpt")
    store.put("ensembles/f/3/manifest.json", b"{}")

    assert store.exists("fits/ab") and store.exists("fits/ab/report") and store.exists("fits/ab/result.json")
    assert not store.exists("fits/a") and not store.exists("fits/ab/report/none")
    assert store.keys_under("fits/ab") == [
        "fits/ab/report/estimates.png",
        "fits/ab/report/report.html",
        "fits/ab/result.json",
    ]
    assert store.keys_under("fits/ab/result.json") == ["fits/ab/result.json"]
    assert store.keys_under("fits/none") == []
    assert store.size_under("fits/ab") == 5 + 6 + 4
    assert store.size_under("fits/ab/report/report.html") == 6
    assert store.size_under("fits/none") == 0
    assert store.list_prefix("fits") == ["ab", "ab.x", "abc"]
    assert store.list_prefix("fits/ab") == ["report", "result.json"]
    assert store.list_prefix("fits/none") == []
    assert store.keys_under("ensembles/f/3") == ["ensembles/f/3/manifest.json"]

    store.delete_prefix("fits/ab")
    assert not store.exists("fits/ab") and store.keys_under("fits/ab") == []
    assert store.get("fits/abc/result.json") == b"other" and store.get("fits/ab.x") == b"not under fits/ab"
    store.delete_prefix("ensembles/f/3")
    assert store.exists("ensembles/f/3.checkpoint")
    store.delete_prefix("fits/ab.x")  # an object
    store.delete_prefix("fits/never")  # nothing there: no error
    assert store.list_prefix("fits") == ["abc"]


def test_modified_is_the_time_of_the_last_write(store):
    before = time.time()
    store.put("datasets/d/canonical.csv", b"x")
    first = store.modified("datasets/d")
    assert before - 5 <= first <= time.time() + 5  # the writer's clock (a file system's may lag a little)
    assert abs(store.modified("datasets/d/canonical.csv") - first) < 5


def test_copy_tree_copies_a_folders_files_whole_once(store, tmp_path):
    source = tmp_path / "bundle"
    (source / "nested").mkdir(parents=True)
    (source / "manifest.json").write_bytes(b'{"a": 1}')
    (source / "member-0.safetensors").write_bytes(os.urandom(3 * CHUNK + 17))
    (source / "nested" / "ignored").write_bytes(b"only the folder's own files")
    store.copy_tree(source, "ensembles/firefly/7")
    assert store.keys_under("ensembles/firefly/7") == [
        "ensembles/firefly/7/manifest.json",
        "ensembles/firefly/7/member-0.safetensors",
    ]
    assert store.get("ensembles/firefly/7/member-0.safetensors") == (source / "member-0.safetensors").read_bytes()
    with pytest.raises(OSError):  # a second copy onto it: the registry's "another process copied it first"
        store.copy_tree(source, "ensembles/firefly/7")


def test_local_files_follow_the_store(store, tmp_path):
    """local_path / local_tree give files to read; after a write they hold the new content."""
    store.put("ensembles/e/1/manifest.json", b"v1")
    store.put("ensembles/e/1/deep/w.bin", os.urandom(2 * CHUNK + 1))
    tree = store.local_tree("ensembles/e/1")
    assert (tree / "manifest.json").read_bytes() == b"v1"
    assert (tree / "deep" / "w.bin").read_bytes() == store.get("ensembles/e/1/deep/w.bin")
    assert store.local_path("ensembles/e/1/manifest.json").read_bytes() == b"v1"
    store.put("ensembles/e/1/manifest.json", b"version two")
    assert (store.local_tree("ensembles/e/1") / "manifest.json").read_bytes() == b"version two"
    assert store.local_path("ensembles/e/1/manifest.json").read_bytes() == b"version two"
    assert not store.local_tree("ensembles/e/none").exists()
    with pytest.raises(FileNotFoundError):
        store.local_path("ensembles/e/none").read_bytes()


def test_a_working_tree_written_and_uploaded_is_the_stored_folder(store):
    """A training's checkpoint folder: fetched, written, stored back (replacing what was there)."""
    with store.working_tree("ensembles/t/1.checkpoint") as folder:
        assert not (folder / "checkpoint.safetensors").exists()
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "checkpoint.safetensors").write_bytes(b"updates=500")
        (folder / "old.bin").write_bytes(b"goes")
        store.upload_tree(folder, "ensembles/t/1.checkpoint")
    assert store.get("ensembles/t/1.checkpoint/checkpoint.safetensors") == b"updates=500"
    with store.working_tree("ensembles/t/1.checkpoint") as folder:
        assert (folder / "checkpoint.safetensors").read_bytes() == b"updates=500"
        (folder / "checkpoint.safetensors").write_bytes(b"updates=1000")
        (folder / "old.bin").unlink()
        store.upload_tree(folder, "ensembles/t/1.checkpoint")
    assert store.keys_under("ensembles/t/1.checkpoint") == ["ensembles/t/1.checkpoint/checkpoint.safetensors"]
    assert store.get("ensembles/t/1.checkpoint/checkpoint.safetensors") == b"updates=1000"


def test_uploading_a_folder_replaces_the_stored_one(store, tmp_path):
    store.put("ensembles/u/1.checkpoint/stale.bin", b"old")
    folder = tmp_path / "written"
    (folder / "inner").mkdir(parents=True)
    (folder / "checkpoint.safetensors").write_bytes(os.urandom(CHUNK + 1))
    (folder / "inner" / "state.json").write_bytes(b"{}")
    store.upload_tree(folder, "ensembles/u/1.checkpoint")
    assert store.keys_under("ensembles/u/1.checkpoint") == [
        "ensembles/u/1.checkpoint/checkpoint.safetensors",
        "ensembles/u/1.checkpoint/inner/state.json",
    ]
    assert (
        store.get("ensembles/u/1.checkpoint/checkpoint.safetensors") == (folder / "checkpoint.safetensors").read_bytes()
    )


def test_a_reader_never_sees_half_an_object(store):
    """Objects of 40 rows replaced again and again while another thread reads them: every read is
    one whole version, never a mixture, never missing."""
    size = 40 * CHUNK
    versions = [bytes([v]) * size for v in range(8)]
    store.put("fits/r/result.json", versions[0])
    done, seen, errors = threading.Event(), set(), []

    def write():
        try:
            for i in range(1, 41):
                store.put("fits/r/result.json", versions[i % len(versions)])
        finally:
            done.set()

    writer = threading.Thread(target=write)
    writer.start()
    try:
        while not done.is_set():
            data = store.get("fits/r/result.json")
            if data not in versions:
                errors.append((len(data), set(data)))
                break
            seen.add(data[0])
    finally:
        writer.join()
    assert errors == [] and seen
    assert store.get("fits/r/result.json") == versions[40 % len(versions)]


# -- the database store's own ---------------------------------------------------------------------------


def test_an_object_is_its_chunks_written_at_one_time(pg_store):
    data = os.urandom(2 * CHUNK + 500)
    pg_store.put("datasets/c/upload", data)
    rows = _rows(pg_store.bind, "datasets/c/upload")
    assert [(r[0], r[1], r[2]) for r in rows] == [(0, CHUNK, CHUNK), (1, CHUNK, CHUNK), (2, 500, 500)]
    assert len({r[3] for r in rows}) == 1
    pg_store.put("datasets/c/upload", b"short")  # the old chunks go with the old object
    assert [(r[0], r[1]) for r in _rows(pg_store.bind, "datasets/c/upload")] == [(0, 5)]


def test_a_copy_onto_a_key_fails_whole_and_stores_nothing(pg_store, tmp_path):
    """A bundle with a file whose name cannot be a key: refused, and none of its files appear."""
    source = tmp_path / "bundle"
    source.mkdir()
    (source / "manifest.json").write_bytes(b"{}")
    (source / "bad name.bin").write_bytes(b"x")
    with pytest.raises(ValueError, match="invalid artifact key"):
        pg_store.copy_tree(source, "ensembles/x/1")
    assert not pg_store.exists("ensembles/x/1")


def test_the_cache_drops_copies_past_its_size_and_older_copies_of_a_key(postgres_url, tmp_path):
    store = PostgresStore(_pg_engine(postgres_url), tmp_path / "cache", cache_bytes=3 * CHUNK, chunk_bytes=CHUNK)
    store.put("fits/a/x", b"a" * (2 * CHUNK))
    store.put("fits/b/x", b"b" * (2 * CHUNK))
    first = store.local_path("fits/a/x").parent
    hour_ago = time.time() - 3600
    os.utime(first, (hour_ago, hour_ago))  # not used for an hour
    second = store.local_path("fits/b/x").parent  # 4 kB > 3 kB: the least recently used goes
    assert not first.exists() and second.is_dir()
    store.put("fits/b/x", b"new")
    os.utime(second, (hour_ago, hour_ago))
    assert store.local_path("fits/b/x").read_bytes() == b"new"
    assert not second.exists()  # the copy of the older object is gone
    # One used within the grace period stays even past the size: a process may be reading it.
    store.put("fits/c/x", b"c" * (4 * CHUNK))
    kept = store.local_path("fits/b/x").parent
    store.local_path("fits/c/x")
    assert kept.is_dir()


def test_a_deleted_folder_leaves_no_copy_in_this_hosts_cache(pg_store):
    """As a purge needs: the cached copies of its objects, and of folders holding them, go too."""
    pg_store.put("datasets/p/upload", b"\x89HDF\r\n\x1a\n recorded trials")
    pg_store.put("datasets/q/upload", b"another lab's")
    copies = [
        pg_store.local_path("datasets/p/upload"),
        pg_store.local_tree("datasets/p"),
        pg_store.local_tree("datasets"),
    ]
    kept = pg_store.local_path("datasets/q/upload")
    assert all(c.exists() for c in copies)
    pg_store.delete_prefix("datasets/p")
    assert not any(c.exists() for c in copies)
    assert not any(b"recorded trials" in p.read_bytes() for p in pg_store.root.rglob("*") if p.is_file())
    assert kept.read_bytes() == b"another lab's"


def test_a_store_on_a_connection_reads_what_its_snapshot_sees(pg_store, tmp_path):
    """As a backup reads it: objects written after the snapshot are not there, and it cannot write."""
    from sqlalchemy import text

    pg_store.put("fits/s/result.json", b"before")
    with pg_store.bind.connect() as conn:
        conn = conn.execution_options(isolation_level="REPEATABLE READ")
        conn.execute(text("SELECT 1"))  # the snapshot is taken
        snapshot = PostgresStore(conn, tmp_path / "snapshot-cache", chunk_bytes=CHUNK)
        assert snapshot.get("fits/s/result.json") == b"before"
        pg_store.put("fits/s/result.json", b"after")
        pg_store.put("fits/t/result.json", b"new")
        assert snapshot.get("fits/s/result.json") == b"before" and not snapshot.exists("fits/t")
        assert snapshot.local_path("fits/s/result.json").read_bytes() == b"before"
        with pytest.raises(TypeError, match="cannot write"):
            snapshot.put("fits/u/result.json", b"x")
    assert pg_store.get("fits/s/result.json") == b"after"


# -- the setting ------------------------------------------------------------------------------------------


def test_the_postgres_store_is_refused_on_sqlite(tmp_path, monkeypatch, capsys):
    from pydantic import ValidationError

    from app.cli import main
    from app.core.settings import Settings, get_settings

    with pytest.raises(ValidationError, match="IRC_STORE=postgres keeps the artifacts in the database"):
        Settings(home=tmp_path, store="postgres")
    assert Settings(home=tmp_path).store == "local"
    monkeypatch.setenv("IRC_HOME", str(tmp_path / "home"))
    monkeypatch.setenv("IRC_STORE", "postgres")
    get_settings.cache_clear()
    try:
        assert main(["migrate"]) == 2
    finally:
        get_settings.cache_clear()
    err = capsys.readouterr().err.strip()
    assert err.startswith("irc: error: settings: IRC_STORE=postgres") and "PostgreSQL" in err
    assert len(err.splitlines()) == 1
    assert not (tmp_path / "home" / "irc.db").exists()  # refused before anything was made


# -- a training's checkpoint --------------------------------------------------------------------------


def test_a_new_checkpoint_is_stored_back_and_a_lost_lease_stores_nothing(pg_store):
    from worker.lease import LeaseLost
    from worker.train import CheckpointUpload

    class Lease:
        owner, lost = "w", False

        def should_stop(self):
            if self.lost:
                raise LeaseLost("job")
            return False

    lease = Lease()
    key = "ensembles/t/2.checkpoint"
    with pg_store.working_tree(key) as folder:
        saved = CheckpointUpload(pg_store, folder, key, lease)
        saved(force=True)
        assert not pg_store.exists(key)  # nothing written yet: nothing stored
        folder.mkdir(parents=True)
        (folder / "checkpoint.safetensors").write_bytes(b"500 updates")
        saved()  # looked at once per interval: too soon
        assert not pg_store.exists(key)
        saved(force=True)
        assert pg_store.get(f"{key}/checkpoint.safetensors") == b"500 updates"
        (folder / "checkpoint.safetensors").write_bytes(b"1000 updates")
        lease.lost = True
        with pytest.raises(LeaseLost):
            saved(force=True)
    assert pg_store.get(f"{key}/checkpoint.safetensors") == b"500 updates"
    with pg_store.working_tree(key) as folder:  # a redelivered job resumes from what was stored
        assert (folder / "checkpoint.safetensors").read_bytes() == b"500 updates"


# -- backup and restore -----------------------------------------------------------------------------------


@pytest.fixture
def pg_settings(settings):
    return settings.model_copy(update={"store": "postgres"})


@pytest.mark.parametrize("database_url", ["postgresql"], indirect=True)
def test_backup_and_restore_carry_the_store_in_the_database(pg_settings, tmp_path, simulated_csv):
    import uuid

    from fastapi.testclient import TestClient
    from sqlalchemy import create_engine, text

    from app.cli import setup_database
    from app.db.session import engine_for
    from app.main import create_app
    from app.services.backup import BackupError, backup, restore
    from app.services.stores import open_store
    from tests.conftest import POSTGRES_ADMIN_URL
    from tests.helpers.api import new_key, upload

    setup_database(pg_settings)
    with TestClient(create_app(pg_settings, run_reaper=False)) as client:
        ds = upload(client, new_key(pg_settings, "lab-b"), simulated_csv).json()
    source = open_store(pg_settings)
    canonical = source.get(f"datasets/{ds['id']}/canonical.csv")
    assert not pg_settings.resolved_artifact_dir.exists()  # nothing in a folder

    manifest = backup(pg_settings, tmp_path / "backup")
    assert manifest["store"] == "postgres" and manifest["files"] == [] and manifest["missing"] == []
    stored = manifest["artifacts"]["in_database"]
    assert stored["keys"] == len(source.keys_under("datasets")) + len(source.keys_under("ensembles"))
    assert stored["keys"] > 2 and manifest["rows"]["artifact_chunks"] >= stored["keys"]

    name = f"irc_restore_{uuid.uuid4().hex[:10]}"
    admin = create_engine(POSTGRES_ADMIN_URL, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))
    url = f"{POSTGRES_ADMIN_URL.rsplit('/', 1)[0]}/{name}"
    try:
        target = pg_settings.model_copy(update={"home": tmp_path / "restored", "database_url": url})
        with pytest.raises(BackupError, match="IRC_STORE=postgres; this service has IRC_STORE=local"):
            restore(target.model_copy(update={"store": "local"}), tmp_path / "backup")
        done = restore(target, tmp_path / "backup")
        assert done.missing == [] and (done.files, done.bytes) == (stored["keys"], stored["bytes"])
        restored = open_store(target)
        assert restored.get(f"datasets/{ds['id']}/canonical.csv") == canonical
        assert restored.keys_under("ensembles") == source.keys_under("ensembles")
        assert not target.resolved_artifact_dir.exists()
    finally:
        engine_for(url).dispose()
        with admin.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()


# -- two hosts: the API and a worker sharing only PostgreSQL and Redis -----------------------------------------


@pytest.mark.integration  # a real worker process
@pytest.mark.parametrize("database_url", ["postgresql"], indirect=True)
def test_a_fit_runs_on_a_worker_that_shares_no_folder_with_the_api(
    settings, redis_url, worker, tmp_path, simulated_csv
):
    from fastapi.testclient import TestClient

    from app.cli import setup_database
    from app.main import create_app
    from tests.helpers.api import new_key, upload
    from tests.helpers.processes import FAST, wait_for

    api = settings.model_copy(update={"store": "postgres", "broker_url": redis_url, "home": tmp_path / "api-host"})
    elsewhere = api.model_copy(update={"home": tmp_path / "worker-host"})
    setup_database(api)
    with TestClient(create_app(api, run_reaper=False)) as client:
        key = new_key(api, "lab-2h")
        h = {"X-API-Key": key}
        ds = upload(client, key, simulated_csv).json()
        worker(elsewhere)
        r = client.post("/v1/fits", json={"dataset": ds["id"], "options": {**FAST, "report": True}}, headers=h)
        assert r.status_code == 202, r.text
        fit = wait_for(
            client,
            key,
            r.json()["id"],
            lambda j: j["status"] in ("failed", "cancelled") or j.get("report") in ("ready", "failed"),
            timeout=600,
            log=tmp_path / "worker.log",
        )
        assert fit["status"] == "succeeded", fit["error"]
        assert fit["report"] == "ready", fit.get("report_error")
        page = client.get(f"/v1/fits/{fit['id']}/report", headers=h)
        assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
        assert b"<html" in page.content[:2000].lower()
        figure = client.get(f"/v1/fits/{fit['id']}/report/estimates.png", headers=h)
        assert figure.status_code == 200 and figure.content[:8] == b"\x89PNG\r\n\x1a\n"
    store = PostgresStore(_engine(api), tmp_path / "check-cache")
    assert store.exists(f"fits/{fit['id']}/result.json") and store.exists(f"fits/{fit['id']}/report/report.html")
    # Neither host wrote an artifact folder; the worker loaded its ensemble from its own cache.
    for host in (api, elsewhere):
        assert not host.resolved_artifact_dir.exists()
    assert any(Path(elsewhere.resolved_store_cache_dir).iterdir())


@pytest.mark.integration
@pytest.mark.fault  # a real worker, killed
@pytest.mark.parametrize("database_url", ["postgresql"], indirect=True)
def test_a_training_killed_on_one_host_resumes_from_its_checkpoint_on_another(settings, redis_url, tmp_path):
    """Member 0's worker on host A is killed once its first checkpoint is in the database; the
    worker of host B (its own home) takes the job again and resumes from that checkpoint."""
    from fastapi.testclient import TestClient

    from app.cli import setup_database
    from app.main import create_app
    from app.storage.keys import bundle_key, member_checkpoint_key
    from tests.app.services.test_members import member_rows, wait_until
    from tests.app.services.test_registry import SMALL, train, wait_training
    from tests.app.shipped import NEXT
    from tests.helpers.api import new_key
    from tests.helpers.processes import Worker

    api = settings.model_copy(
        update={
            "store": "postgres",
            "broker_url": redis_url,
            "home": tmp_path / "api-host",
            "lease_seconds": 4.0,
            "heartbeat_seconds": 1.0,
            "reaper_interval_seconds": 0.5,
        }
    )
    host_a, host_b = (api.model_copy(update={"home": tmp_path / name}) for name in ("host-a", "host-b"))
    setup_database(api)
    key = new_key(api, "lab-admin", admin=True)
    store = PostgresStore(_engine(api), tmp_path / "check-cache")
    checkpoint = f"{member_checkpoint_key('firefly', NEXT, 0)}/checkpoint.safetensors"
    log = tmp_path / "worker.log"
    workers = []
    try:
        with TestClient(create_app(api, run_reaper=True)) as client:  # the API's reaper requeues
            workers.append(Worker(host_a, log))
            job = train(
                client,
                key,
                {"name": "firefly", "preset": "quick", "members": 2, "overrides": {**SMALL, "total_updates": 1200}},
            ).json()
            wait_until(lambda: store.exists(checkpoint), 180, "member 0's first checkpoint in the database", log)
            workers[0].kill()
            workers.append(Worker(host_b, log))
            done = wait_training(
                client, key, job["id"], lambda j: j["status"] not in ("queued", "running"), timeout=400, log=log
            )
    finally:
        for w in workers:
            w.stop()
    assert done["status"] == "succeeded", done["error"]
    killed = next(m for m in member_rows(api, job["id"]) if m.options["member"] == 0)
    assert killed.attempts == 2 and killed.progress["resumed_from"] >= SMALL["checkpoint_every"]
    assert killed.result["training"]["resumed_from_updates"] == killed.progress["resumed_from"]
    assert store.exists(f"{bundle_key('firefly', NEXT)}/manifest.json")
    assert not store.exists(member_checkpoint_key("firefly", NEXT, 0))  # registered: dropped
    for host in (api, host_a, host_b):
        assert not host.resolved_artifact_dir.exists()


def _engine(settings):
    from app.db.session import engine_for

    return engine_for(settings.resolved_database_url)


# -- the migration ----------------------------------------------------------------------------------------


@pytest.fixture
def fresh_url(database_url, tmp_path):
    if database_url.startswith("sqlite"):
        return f"sqlite:///{tmp_path / 'fresh.db'}"  # from nothing, not from the template
    return database_url


def test_0004_is_reversible_and_the_rest_survives_it(fresh_url):
    """Down to 0003 drops artifact_chunks (its objects with it) and keeps every other row; up again
    the table is back, empty, and the schema is the ORM's."""
    from alembic import command
    from alembic.autogenerate import compare_metadata
    from alembic.migration import MigrationContext
    from sqlalchemy import inspect, text

    from app.db.migrate import alembic_config, upgrade
    from app.db.orm import Base, Lab, StoredChunk
    from app.db.session import engine_for, session_factory

    upgrade(fresh_url)
    with session_factory(fresh_url)() as session:
        lab = Lab(name=f"lab-{os.urandom(3).hex()}")
        session.add_all([lab, StoredChunk(key="fits/x/result.json", chunk=0, data=b"{}", size=2)])
        session.commit()
        lab_id = lab.id
    engine_for(fresh_url).dispose()
    command.downgrade(alembic_config(fresh_url), "0003")
    assert "artifact_chunks" not in inspect(engine_for(fresh_url)).get_table_names()
    with engine_for(fresh_url).connect() as conn:
        assert conn.execute(text("SELECT count(*) FROM labs WHERE id = :i"), {"i": lab_id}).scalar() == 1
    engine_for(fresh_url).dispose()
    upgrade(fresh_url)
    with engine_for(fresh_url).connect() as conn:
        assert conn.execute(text("SELECT count(*) FROM artifact_chunks")).scalar() == 0
        assert compare_metadata(MigrationContext.configure(conn), Base.metadata) == []
