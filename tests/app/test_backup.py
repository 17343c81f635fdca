"""`irc backup` and `irc restore` (app/services/backup.py, docs/operations/backups.md) on SQLite and
PostgreSQL: a service with a dataset, a fit with its report and the registered ensemble versions
backed up, restored into a fresh home and database, and started again: every resource answers the
same bytes, the store holds the same files, and the fit rerun gives the same estimates. A damaged
backup, and a target that is not empty, are refused before anything changes. One test backs up a
real `irc serve` process while it runs a fit.

The trained version: the shipped versions the fixture registers (firefly:1, firefly:2) stand for
it; training one, even the quick preset, would cost minutes."""

from __future__ import annotations

import hashlib
import itertools
import json
import os
import shutil
import subprocess
import uuid

import httpx
import pytest
from sqlalchemy import create_engine, select, text

from app.cli import main
from app.core.settings import Settings, get_settings
from app.services.backup import MANIFEST, backup, restore
from tests.conftest import POSTGRES_ADMIN_URL
from tests.helpers.api import free_port, new_key, upload
from tests.helpers.jobs import run_here
from tests.helpers.processes import IRC, stop_server, until

# The service's machinery, not the science: few particles, one EM iteration, no refinement.
CHEAP = {"particles": 8, "max_iterations": 1, "seed": 5, "refine_iterations": 0, "optimizer": "adam", "starts": 1}


@pytest.fixture
def target(tmp_path, database_url):
    """Settings for a fresh home and an empty database to restore into: SQLite under the home, or a
    second database on the PostgreSQL server (created as conftest's postgres_url does, dropped after)."""
    home = tmp_path / "restored"
    if database_url.startswith("sqlite"):
        yield Settings(home=home, database_url=None, artifact_dir=None)  # the embedded default: home/irc.db
        return
    from app.db.session import engine_for

    name = f"irc_restore_{uuid.uuid4().hex[:10]}"
    admin = create_engine(POSTGRES_ADMIN_URL, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))
    url = f"{POSTGRES_ADMIN_URL.rsplit('/', 1)[0]}/{name}"
    try:
        yield Settings(home=home, database_url=url)
    finally:
        engine_for(url).dispose()
        with admin.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()


@pytest.fixture
def irc(monkeypatch, capsys):
    """irc(settings, *argv) → (exit status, stdout, stderr): `irc …` in-process on those settings."""

    def run(settings: Settings, *argv: str) -> tuple[int, str, str]:
        monkeypatch.setenv("IRC_HOME", str(settings.home))
        monkeypatch.setenv("IRC_DATABASE_URL", settings.resolved_database_url)
        get_settings.cache_clear()
        capsys.readouterr()
        code = main(list(argv))
        out = capsys.readouterr()
        return code, out.out, out.err

    yield run
    get_settings.cache_clear()


def store_files(settings: Settings) -> dict[str, str]:
    root = settings.resolved_artifact_dir
    if not root.exists():
        return {}
    return {
        p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in root.rglob("*")
        if p.is_file()
    }


def answers(client, key: str, dataset: str, fit: str) -> dict[str, tuple[int, bytes]]:
    """Every resource of the lab and the registry: path → (status, body)."""
    h = {"X-API-Key": key}
    got = client.get(f"/v1/fits/{fit}", headers=h).json()
    paths = [
        "/v1/datasets",
        f"/v1/datasets/{dataset}",
        "/v1/fits",
        f"/v1/fits/{fit}",
        f"/v1/fits/{fit}/report",
        f"/v1/fits/{fit}/report.json",
        *(f"/v1/fits/{fit}/report/{name}.png" for name in got["result"]["report"]["figures"]),
        "/v1/ensembles",
        "/v1/ensembles/firefly/versions",
    ]
    versions = client.get("/v1/ensembles/firefly/versions", headers=h).json()
    paths += [f"/v1/ensembles/firefly/versions/{v['version']}" for v in versions]
    out = {}
    for path in paths:
        r = client.get(path, headers=h)
        out[path] = (r.status_code, r.content)
    return out


def run_fit_here(settings: Settings, fit_id: str) -> None:
    """The fit's task body in-process, its report included (worker.tasks, without the worker)."""
    from app.db.session import session_factory
    from app.services.jobs import claim
    from app.storage.store import LocalStore
    from worker.fit import run_fit
    from worker.tasks import _run_claimed

    sessions = session_factory(settings.resolved_database_url)
    with sessions() as session:
        job = claim(session, fit_id, "test-owner", 60)
        assert job is not None
        session.expunge(job)
    assert _run_claimed(job, run_fit, sessions, LocalStore(settings.resolved_artifact_dir), "test-owner", 60, 0.5) == (
        "succeeded"
    )


def test_a_restored_service_answers_the_same_and_refits_the_same(
    service, settings, lab_key, simulated_csv, target, irc, tmp_path, monkeypatch
):
    from fastapi.testclient import TestClient

    from app.main import create_app
    from worker.fit import run_fit

    # The report without its likelihood surface: half of the report's cost (minutes on a busy
    # machine), and files like the report's others to a backup.
    monkeypatch.setattr("worker.fit.REPORT_SURFACE", ("no-such-parameter", "gain_w"))
    h = {"X-API-Key": lab_key}
    dataset = upload(service, lab_key, simulated_csv).json()["id"]
    fit = service.post("/v1/fits", json={"dataset": dataset, "options": CHEAP}, headers=h).json()["id"]
    run_fit_here(settings, fit)
    done = service.get(f"/v1/fits/{fit}", headers=h).json()
    assert done["status"] == "succeeded" and done["report"] == "ready", done
    before, files = answers(service, lab_key, dataset, fit), store_files(settings)

    out = tmp_path / "backup"
    code, printed, err = irc(settings, "backup", "--out", str(out))
    assert code == 0, err
    manifest = json.loads((out / MANIFEST).read_text())
    assert manifest["database"]["kind"] == ("sqlite" if "sqlite" in settings.resolved_database_url else "postgresql")
    assert (out / manifest["database"]["file"]).is_file() and not (out.parent / "backup.partial").exists()
    assert manifest["alembic_revision"] and manifest["missing"] == []
    assert manifest["rows"]["datasets"] == 1 and manifest["rows"]["jobs"] == 1 and manifest["rows"]["api_keys"] == 1
    assert manifest["rows"]["ensemble_versions"] == 2  # the registered versions: firefly:1 and firefly:2
    assert {f["path"]: f["sha256"] for f in manifest["files"]} == files
    assert f"{manifest['artifacts']['files']} files" in printed

    code, printed, err = irc(target, "restore", str(out))
    assert code == 0, err
    assert "every dataset, fit and ready ensemble version has its artifacts" in printed
    assert store_files(target) == files
    with TestClient(create_app(target, run_reaper=False)) as restored:
        after = answers(restored, lab_key, dataset, fit)
        assert after.keys() == before.keys()
        for path in before:
            assert after[path] == before[path], path
        # The fit again, on the restored service, with the same options (no report this time).
        again = restored.post("/v1/fits", json={"dataset": dataset, "options": {**CHEAP, "report": False}}, headers=h)
        assert again.status_code == 202, again.text
        assert run_here(target, again.json()["id"], run_fit) == "succeeded"
        rerun = restored.get(f"/v1/fits/{again.json()['id']}", headers=h).json()
    assert rerun["result"]["estimates"] == done["result"]["estimates"]
    assert rerun["result"]["log_likelihood"] == done["result"]["log_likelihood"]


def _flip_a_byte(path):
    """A damaged copy: the file is rewritten (the backup's files may be hard links to the live store's)."""
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.unlink()
    path.write_bytes(bytes(data))


def _one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    return lines[0]


def test_a_damaged_backup_or_a_full_target_is_refused_before_anything_changes(service, settings, target, irc, tmp_path):
    out = tmp_path / "backup"
    assert irc(settings, "backup", "--out", str(out))[0] == 0
    code, _, err = irc(settings, "backup", "--out", str(out))
    assert code == 2 and "exists and is not empty" in _one_line(err)
    manifest = json.loads((out / MANIFEST).read_text())

    damaged = tmp_path / "damaged"
    shutil.copytree(out, damaged)
    weights = damaged / "artifacts" / "ensembles" / "firefly" / "2" / "member-0.safetensors"
    _flip_a_byte(weights)
    code, _, err = irc(target, "restore", str(damaged))
    assert code == 2 and _one_line(err) == f"irc: error: {weights} is damaged: its sha256 is not the manifest's"
    assert store_files(target) == {} and not list(target.resolved_artifact_dir.parent.glob("*.restore-partial"))
    assert store_files(settings) == {f["path"]: f["sha256"] for f in manifest["files"]}  # the live store untouched

    no_database = tmp_path / "no-database"
    shutil.copytree(out, no_database)
    (no_database / manifest["database"]["file"]).unlink()
    code, _, err = irc(target, "restore", str(no_database))
    missing = no_database / manifest["database"]["file"]
    assert code == 2 and _one_line(err) == f"irc: error: {missing} is missing from the backup"
    assert store_files(target) == {}

    # Into a database with rows, or a store with files, only with --force.
    assert irc(target, "restore", str(out))[0] == 0
    code, _, err = irc(target, "restore", str(out))
    assert code == 2 and "the configured database is not empty" in _one_line(err) and "--force" in err
    fresh = Settings(home=tmp_path / "other", database_url=target.resolved_database_url)  # the same database
    code, _, err = irc(fresh, "restore", str(out))
    assert code == 2 and "not empty" in _one_line(err)
    other = Settings(home=tmp_path / "other-home", database_url=f"sqlite:///{tmp_path / 'other-home' / 'irc.db'}")
    if "sqlite" in target.resolved_database_url:  # an empty database, and a store with a file in it
        (other.resolved_artifact_dir / "datasets").mkdir(parents=True)
        (other.resolved_artifact_dir / "datasets" / "x").write_bytes(b"left over")
        code, _, err = irc(other, "restore", str(out))
        assert code == 2 and f"the artifact folder {other.resolved_artifact_dir} is not empty" in _one_line(err)
        assert not (other.home / "irc.db").exists()
    else:  # a backup of PostgreSQL into SQLite
        code, _, err = irc(other, "restore", str(out))
        assert code == 2 and "holds a postgresql database; the configured database is sqlite" in _one_line(err)
    (target.resolved_artifact_dir / "datasets").mkdir(parents=True, exist_ok=True)
    (target.resolved_artifact_dir / "datasets" / "orphan").write_bytes(b"not in the backup")
    code, printed, err = irc(target, "restore", str(out), "--force")
    assert code == 0, err
    assert store_files(target) == {f["path"]: f["sha256"] for f in manifest["files"]}  # the stray file replaced


def test_a_purge_between_the_snapshot_and_the_copy_makes_the_backup_start_again(
    service, settings, lab_key, simulated_csv, target, monkeypatch, tmp_path
):
    """The dataset purged after the database was taken and before the store was copied: that copy
    lacks the files of a row of its snapshot, and the backup is taken again, without the dataset."""
    import app.services.backup as backups

    dataset = upload(service, lab_key, simulated_csv).json()["id"]
    copy_store, calls = backups._copy_store, []

    def purge_first(root, dest):
        if not calls:
            r = service.delete(f"/v1/datasets/{dataset}?purge=true", headers={"X-API-Key": lab_key})
            assert r.status_code == 204, r.text
        calls.append(dest)
        return copy_store(root, dest)

    monkeypatch.setattr(backups, "_copy_store", purge_first)
    manifest = backup(settings, tmp_path / "backup")
    assert len(calls) == manifest["attempts"] == 2 and manifest["missing"] == []
    assert manifest["rows"]["datasets"] == 0 and not any(f["path"].startswith("datasets/") for f in manifest["files"])
    done = restore(target, tmp_path / "backup")
    assert done.missing == [] and done.rows == manifest["rows"]


@pytest.mark.integration  # a real server process with its worker (embedded: SQLite), and a fit
def test_a_backup_of_a_running_service_restores_every_row_with_its_files(tmp_path, simulated_csv):
    """Backups taken again and again while `irc serve` runs a fit (and builds its report), each
    restored into a fresh home: every row of every restore has its files."""
    from app.db.orm import Job
    from app.db.session import session_factory

    home = tmp_path / "var"
    port = free_port()
    env = {
        **os.environ,
        "IRC_HOME": str(home),
        "IRC_PORT": str(port),
        "IRC_TORCH_THREADS": "1",
        "OMP_NUM_THREADS": "1",
        "IRC_LEASE_SECONDS": "30",
        "IRC_HEARTBEAT_SECONDS": "1",
    }
    for name in ("IRC_DATABASE_URL", "IRC_BROKER_URL", "IRC_ARTIFACT_DIR"):
        env.pop(name, None)
    live = Settings(home=home, database_url=None, artifact_dir=None)
    log = tmp_path / "serve.log"
    with open(log, "wb") as sink:
        proc = subprocess.Popen([IRC, "serve"], env=env, stdout=sink, stderr=subprocess.STDOUT, cwd=tmp_path)
    seen = []
    try:
        until(lambda: "Uvicorn running" in log.read_text() or proc.poll() is not None, 120, "the server", log)
        assert proc.poll() is None, log.read_text()[-3000:]
        key = new_key(live, "backup-lab")
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", headers={"X-API-Key": key}, timeout=30) as client:
            dataset = upload(client, key, simulated_csv).json()["id"]
            options = {**CHEAP, "max_iterations": 3}
            fit = client.post("/v1/fits", json={"dataset": dataset, "options": options}).json()["id"]

            def moment():
                state = client.get(f"/v1/fits/{fit}").json()
                return state["status"], state.get("report"), state.get("progress")

            last = until(lambda: (m := moment())[0] != "queued" and m, 120, "the fit to start", log)
            for n in itertools.count():
                out = tmp_path / f"backup-{n}"
                manifest = backup(live, out)
                restored = Settings(home=tmp_path / f"restored-{n}", database_url=None, artifact_dir=None)
                done = restore(restored, out)
                assert done.missing == [] and manifest["missing"] == [], log.read_text()[-3000:]
                with session_factory(restored.resolved_database_url)() as session:
                    row = session.scalar(select(Job).where(Job.id == fit))
                    assert row is not None
                    seen.append((row.status, ((row.result or {}).get("report") or {}).get("state")))
                shutil.rmtree(out)
                if last[0] != "running" and last[1] != "pending":
                    break  # one backup after the fit and its report were done
                # The next backup at the fit's next step (an EM iteration, a report section, the end).
                last = until(lambda: (m := moment()) != last and m, 300, "the fit's next step", log)
    finally:
        stop_server(proc, log)
    assert seen[-1] == ("succeeded", "ready"), seen
    # At least one backup caught the fit unfinished: running, or succeeded with its report pending.
    assert any(s != ("succeeded", "ready") for s in seen), seen
