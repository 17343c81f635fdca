"""Uploads checked in a process pool (app/ingest/offload.py): same answers as inline, errors cross the process
boundary intact, a pool process killed mid-upload gives a 503 and a fresh pool, nothing is left
behind (on shutdown, or when the API process itself dies)."""

from __future__ import annotations

import os
import pickle
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from tests.helpers.api import assert_problem, snapshot, upload
from tests.helpers.processes import alive as _alive

SQLITE = pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)


def _until(predicate, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.05)
    return predicate()


def stall(content: bytes, *args):
    """Stands in for app.ingest.pipeline.ingest (in the pool process): says it started, then hangs."""
    Path(content.decode()).write_text(str(os.getpid()))
    time.sleep(60)


@pytest.mark.parametrize(
    "error",
    [
        dict(detail="not a number:\n 'x'", row=7, column="v", field="metadata.world", code="not-finite"),
        dict(detail="the file is empty", code="empty"),
        dict(detail="no rows", row=0),
    ],
)
def test_ingest_error_pickles_with_its_fields(error):
    from app.ingest import DataContractError

    e = DataContractError(error.pop("detail"), **error)
    back = pickle.loads(pickle.dumps(e))
    assert type(back) is DataContractError and str(back) == str(e) and back.detail == e.detail
    assert back.to_dict() == e.to_dict()


def test_pool_answers_exactly_as_inline(simulated_csv):
    from app.ingest import DataContractError, DatasetMetadata, ingest
    from app.ingest.offload import IngestPool
    from models.agent.bundle import load_bundle

    spec = load_bundle("default").spec
    bad = simulated_csv.replace(b"\n1,", b"\n1,nan-ish,", 1)
    cases = [
        (simulated_csv, DatasetMetadata(name="m")),
        (simulated_csv, DatasetMetadata(length_unit="cm")),
        (bad, DatasetMetadata()),
        (b"trial,t\n1,0\n", DatasetMetadata()),
        (b"", DatasetMetadata()),
    ]
    inline, pool = IngestPool(0), IngestPool(1, nice=5)
    pool.start()
    try:
        for content, meta in cases:
            answers = []
            for runner in (inline, pool):
                try:
                    answers.append(runner.run(ingest, content, "t.csv", "text/csv", 10_000, meta, spec))
                except DataContractError as e:
                    answers.append((type(e), e.to_dict()))
            assert answers[0] == answers[1]
        assert inline.run(os.getpid) == os.getpid()
        assert pool.run(os.getpid) in pool.pids() and os.getpid() not in pool.pids()
        assert int(Path(f"/proc/{pool.pids()[0]}/stat").read_text().split(")")[-1].split()[16]) >= 5  # niced
    finally:
        pool.stop()


@SQLITE
@pytest.mark.fault
def test_a_pool_process_killed_mid_upload_answers_503_and_the_next_upload_works(
    service, lab_key, settings, simulated_csv, tmp_path, monkeypatch
):
    from app.services import datasets

    pool = service.app.state.ingest
    before = snapshot(settings)
    started = tmp_path / "started"

    def kill_when_started():
        if _until(started.exists, 20):
            time.sleep(0.1)
            os.kill(int(started.read_text()), signal.SIGKILL)

    killer = threading.Thread(target=kill_when_started)
    killer.start()
    monkeypatch.setattr(datasets, "ingest", stall)
    t0 = time.monotonic()
    r = upload(service, lab_key, str(started).encode())
    killer.join()
    body = assert_problem(r, 503, "ingest-unavailable")
    assert r.headers["retry-after"] == "1" and "nothing was stored" in body["detail"]
    assert time.monotonic() - t0 < 15
    assert snapshot(settings) == before  # no row, no file
    monkeypatch.undo()
    again = upload(service, lab_key, simulated_csv)
    assert again.status_code == 201, again.text
    assert pool.pids() and int(started.read_text()) not in pool.pids()


@SQLITE
def test_inline_when_zero_and_no_process_outlives_the_app(settings, simulated_csv, lab_key):
    from fastapi.testclient import TestClient

    from app.main import create_app

    inline = settings.model_copy(update={"ingest_processes": 0})
    with TestClient(create_app(inline, run_reaper=False)) as client:
        assert client.app.state.ingest.pids() == []
        assert upload(client, lab_key, simulated_csv).status_code == 201
    app = create_app(settings.model_copy(update={"ingest_processes": 2}), run_reaper=False)
    with TestClient(app) as client:
        assert upload(client, lab_key, simulated_csv).status_code == 200  # the same content: that dataset
        pids = app.state.ingest.pids()
        assert 1 <= len(pids) <= 2
    assert _until(lambda: not any(_alive(p) for p in pids), 10)


API_STANDIN = """
import sys, time
from app.ingest.offload import IngestPool
if __name__ == "__main__":
    pool = IngestPool(1)
    pool.start()
    print(*pool.pids(), flush=True)
    time.sleep(120)
"""


@pytest.mark.fault
def test_pool_processes_exit_when_the_api_process_dies(tmp_path):
    script = tmp_path / "api.py"
    script.write_text(API_STANDIN)
    api = subprocess.Popen(
        [sys.executable, str(script)], stdout=subprocess.PIPE, text=True, cwd=Path(__file__).parents[1]
    )
    try:
        pids = [int(p) for p in api.stdout.readline().split()]
        assert pids and all(_alive(p) for p in pids)
    finally:
        api.kill()
        api.wait(timeout=10)
    # The pool process notices within its watchdog's second; with it the forkserver goes too.
    assert _until(lambda: not any(_alive(p) for p in pids), 10)
