"""Faults with real processes: a private Redis restarted and a private PostgreSQL stopped under a
running service, a job that keeps killing its worker, an API killed mid-upload. Loopback only,
bounded in time. (A fit worker SIGKILLed mid-fit: tests/worker/test_tasks.py; the embedded worker
child killed: tests/app/test_cli.py.)"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import threading
import time
from pathlib import Path

import httpx
import pytest
from sqlalchemy import func, select

from tests.conftest import REQUIRE_SERVICES
from tests.helpers.api import assert_problem, free_port, new_key, upload
from tests.helpers.processes import FAST, IRC, Worker, wait_for
from tests.helpers.processes import until as _until

pytestmark = pytest.mark.fault

PG_BIN = Path("/usr/lib/postgresql/15/bin")


def _missing(what: str):
    if REQUIRE_SERVICES:
        pytest.fail(f"{what} is needed for the fault tests")
    pytest.skip(f"{what} not available")


class PrivateRedis:
    def __init__(self, port: int):
        if shutil.which("redis-server") is None:
            _missing("redis-server")
        self.port, self.proc = port, None

    def start(self):
        self.proc = subprocess.Popen(
            ["redis-server", "--port", str(self.port), "--bind", "127.0.0.1", "--save", "", "--appendonly", "no"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", self.port)) == 0:
                    return
            time.sleep(0.05)
        raise AssertionError("private redis did not start")

    def kill(self):
        self.proc.kill()
        self.proc.wait(timeout=10)


class PrivatePostgres:
    """A throwaway cluster owned by the postgres user (initdb refuses to run as root)."""

    def __init__(self, root: Path, port: int):
        if not (PG_BIN / "initdb").exists():
            _missing("PostgreSQL server binaries")
        self.root, self.port = root, port
        self.data = root / "data"
        root.mkdir(parents=True, exist_ok=True)
        self.as_owner = ["runuser", "-u", "postgres", "--"] if os.geteuid() == 0 else []
        if self.as_owner:
            shutil.chown(root, "postgres")
        subprocess.run(
            self.as_owner
            + [str(PG_BIN / "initdb"), "-D", str(self.data), "-A", "trust", "-U", "postgres", "--no-sync"],
            check=True,
            capture_output=True,
            timeout=60,
        )
        self.url = f"postgresql+psycopg://postgres@127.0.0.1:{port}/postgres"

    def _ctl(self, *args):
        subprocess.run(
            self.as_owner + [str(PG_BIN / "pg_ctl"), "-D", str(self.data), *args],
            check=True,
            capture_output=True,
            timeout=60,
        )

    def start(self):
        self._ctl(
            "-o",
            f"-p {self.port} -k {self.root} -c listen_addresses=127.0.0.1 -c fsync=off",
            "-l",
            str(self.root / "log"),
            "-w",
            "start",
        )

    def stop(self):
        self._ctl("-m", "immediate", "-w", "stop")


@pytest.fixture
def private_postgres(tmp_path):
    pg = PrivatePostgres(Path(f"/tmp/irc-pg-{os.getpid()}-{free_port()}"), free_port())
    pg.start()
    yield pg
    try:
        pg.stop()
    except subprocess.CalledProcessError:
        pass
    shutil.rmtree(pg.root, ignore_errors=True)


@pytest.fixture
def private_redis():
    r = PrivateRedis(free_port())
    r.start()
    yield r
    if r.proc.poll() is None:
        r.kill()


def _service(settings):
    from fastapi.testclient import TestClient

    from app.cli import setup_database
    from app.main import create_app

    setup_database(settings)
    return TestClient(create_app(settings, run_reaper=True))


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
def test_redis_restart_loses_no_job(settings, private_redis, tmp_path, simulated_csv):
    """Redis here keeps nothing on disk: a restart drops the queued messages. The rows keep the jobs,
    and the reaper rings again for every queued job nobody claimed."""
    cfg = settings.model_copy(
        update={
            "broker_url": f"redis://127.0.0.1:{private_redis.port}/0",
            "requeue_after_seconds": 3.0,
            "reaper_interval_seconds": 0.5,
        }
    )
    with _service(cfg) as client:
        key = new_key(cfg, "lab-r")
        ds = upload(client, key, simulated_csv).json()
        worker = Worker(cfg, tmp_path / "worker.log")
        try:
            fits = [
                client.post(
                    "/v1/fits", json={"dataset": ds["id"], "options": {**FAST, "seed": s}}, headers={"X-API-Key": key}
                ).json()
                for s in range(3)
            ]
            wait_for(client, key, fits[0]["id"], lambda j: j["status"] == "running", log=tmp_path / "worker.log")
            private_redis.kill()
            time.sleep(2)
            private_redis.start()
            done = [
                wait_for(
                    client,
                    key,
                    f["id"],
                    lambda j: j["status"] in ("succeeded", "failed"),
                    timeout=240,
                    log=tmp_path / "worker.log",
                )
                for f in fits
            ]
        finally:
            worker.stop()
    assert [j["status"] for j in done] == ["succeeded"] * 3, [j["error"] for j in done]


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
def test_poisoned_job_fails_after_the_attempts_cap_and_does_not_block_the_queue(settings, tmp_path, simulated_csv):
    """Every time the poisoned job runs, its worker process dies (SIGKILL, as an OOM kill would)."""
    cfg = settings.model_copy(
        update={"lease_seconds": 3.0, "heartbeat_seconds": 1.0, "max_attempts": 2, "reaper_interval_seconds": 0.5}
    )
    log = tmp_path / "worker.log"
    with _service(cfg) as client:
        key = new_key(cfg, "lab-p")
        ds = upload(client, key, simulated_csv).json()
        poisoned = client.post(
            "/v1/fits",
            json={"dataset": ds["id"], "options": {**FAST, "max_iterations": 50, "uncertainty": False}},
            headers={"X-API-Key": key},
        ).json()
        healthy = client.post(
            "/v1/fits", json={"dataset": ds["id"], "options": FAST}, headers={"X-API-Key": key}
        ).json()
        kills = 0
        deadline = time.monotonic() + 240
        worker = Worker(cfg, log)
        try:
            while time.monotonic() < deadline:
                job = client.get(f"/v1/fits/{poisoned['id']}", headers={"X-API-Key": key}).json()
                if job["status"] == "failed":
                    break
                if job["status"] == "running" and job["attempts"] > kills:
                    worker.kill()
                    kills += 1
                    worker = Worker(cfg, log)
                time.sleep(0.2)
            final = wait_for(
                client, key, healthy["id"], lambda j: j["status"] in ("succeeded", "failed"), timeout=240, log=log
            )
        finally:
            worker.stop()
        job = client.get(f"/v1/fits/{poisoned['id']}", headers={"X-API-Key": key}).json()
    assert job["status"] == "failed" and job["attempts"] == 2 and kills == 2
    assert "2 attempts" in job["error"]["detail"]
    assert final["status"] == "succeeded"


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)  # replaced by the private cluster
def test_postgres_outage_answers_503_and_recovers(settings, private_postgres, simulated_csv):
    cfg = settings.model_copy(update={"database_url": private_postgres.url})
    with _service(cfg) as client:
        key = new_key(cfg, "lab-o")
        headers = {"X-API-Key": key}
        assert upload(client, key, simulated_csv).status_code == 201
        private_postgres.stop()
        try:
            t0 = time.monotonic()
            r = client.get("/v1/datasets", headers=headers)
            assert_problem(r, 503, "database-unavailable")
            assert time.monotonic() - t0 < 10 and r.headers["retry-after"]
            assert_problem(client.get("/readyz"), 503)
            # An upload during the outage: 503, and (checked below) no row or file left of it.
            assert_problem(upload(client, key, simulated_csv, metadata={"name": "during the outage"}), 503)
        finally:
            private_postgres.start()
        ok = _until(
            lambda: client.get("/v1/datasets", headers=headers).status_code == 200,
            30,
            "recovery",
            Path(private_postgres.root / "log"),
        )
        assert ok and client.get("/readyz").status_code == 200
        assert client.get("/v1/datasets", headers=headers).json()["total"] == 1  # nothing half-written
        assert len(client.app.state.store.list_prefix("datasets")) == 1


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
def test_api_killed_mid_upload_leaves_nothing_half_written(tmp_path, settings, simulated_csv):
    from app.db.orm import Dataset
    from app.db.session import session_factory
    from app.services.cleanup import sweep_orphans
    from app.storage.store import LocalStore

    port = free_port()
    env = {
        **os.environ,
        "IRC_HOME": str(settings.home),
        "IRC_DATABASE_URL": settings.resolved_database_url,
        "IRC_PORT": str(port),
        "IRC_TORCH_THREADS": "1",
        "OMP_NUM_THREADS": "1",
    }
    log = tmp_path / "api.log"
    from app.cli import setup_database

    setup_database(settings)
    key = new_key(settings, "lab-u")
    with open(log, "wb") as out:
        api = subprocess.Popen([IRC, "serve", "--no-worker"], env=env, stdout=out, stderr=subprocess.STDOUT)
    try:
        _until(lambda: "Uvicorn running" in log.read_text(), 60, "the API", log)
        sent = threading.Event()

        def slow_body():
            boundary = b"--b0undary\r\n"
            yield (
                boundary + b'Content-Disposition: form-data; name="file"; filename="t.csv"\r\n'
                b"Content-Type: text/csv\r\n\r\n"
            )
            for i in range(0, len(simulated_csv), 4096):
                yield simulated_csv[i : i + 4096]
                sent.set()
                time.sleep(0.05)
            yield b"\r\n--b0undary--\r\n"

        def post():
            try:
                httpx.post(
                    f"http://127.0.0.1:{port}/v1/datasets",
                    content=slow_body(),
                    timeout=30,
                    headers={"X-API-Key": key, "Content-Type": "multipart/form-data; boundary=b0undary"},
                )
            except httpx.HTTPError:
                pass

        thread = threading.Thread(target=post)
        thread.start()
        assert sent.wait(20)
        api.send_signal(signal.SIGKILL)
        api.wait(timeout=10)
        thread.join(timeout=30)
    finally:
        if api.poll() is None:
            api.kill()
    store = LocalStore(settings.resolved_artifact_dir)
    # An orphan left by a crash between writing files and committing the row is swept.
    store.put("datasets/0123456789abcdef0123456789abcdef/canonical.csv", b"trial\n")
    with session_factory(settings.resolved_database_url)() as session:
        assert session.scalar(select(func.count()).select_from(Dataset)) == 0
        removed = sweep_orphans(session, store, older_than_s=0)
    assert removed == ["datasets/0123456789abcdef0123456789abcdef"]
    assert store.list_prefix("datasets") == []
