"""`irc serve`, the embedded service of `make run`, as a real process: first start sets everything
up; a fit runs; its worker child killed mid-fit is restarted and the job finishes; SIGTERM stops
the worker too."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import time
from pathlib import Path

import httpx
import pytest

from tests.helpers.api import free_port
from tests.helpers.processes import IRC, alive, until

pytestmark = pytest.mark.integration  # the real `irc serve` process


def _worker_pids(log: Path) -> list[int]:
    return [int(p) for p in re.findall(r"worker started \(pid (\d+)\)", log.read_text())]


@pytest.mark.fault
def test_embedded_service_restarts_a_killed_worker_and_finishes_the_fit(tmp_path, simulated_csv):
    port = free_port()
    env = {
        **os.environ,
        "IRC_HOME": str(tmp_path / "var"),
        "IRC_PORT": str(port),
        "IRC_LEASE_SECONDS": "4",
        "IRC_HEARTBEAT_SECONDS": "1",
        "IRC_REAPER_INTERVAL_SECONDS": "0.5",
        "IRC_TORCH_THREADS": "1",
        "OMP_NUM_THREADS": "1",
    }
    env.pop("IRC_DATABASE_URL", None), env.pop("IRC_BROKER_URL", None)
    log = tmp_path / "serve.log"
    with open(log, "wb") as out:
        server = subprocess.Popen([IRC, "serve"], env=env, stdout=out, stderr=subprocess.STDOUT, cwd=tmp_path)
    base = f"http://127.0.0.1:{port}"
    try:
        until(lambda: "Uvicorn running" in log.read_text(), 90, "the server", log)
        assert "/docs" in log.read_text() and "irc keys create" in log.read_text()
        keys = subprocess.run(
            [IRC, "keys", "create", "--lab", "serve-lab"],
            env=env,
            capture_output=True,
            text=True,
            timeout=60,
            cwd=tmp_path,
        )
        assert keys.returncode == 0, keys.stderr
        key = {"X-API-Key": keys.stdout.strip().splitlines()[-1]}
        with httpx.Client(base_url=base, timeout=30) as client:
            assert client.get("/readyz").status_code == 200
            ds = client.post("/v1/datasets", files={"file": ("t.csv", simulated_csv, "text/csv")}, headers=key)
            assert ds.status_code == 201, ds.text
            fit = client.post(
                "/v1/fits",
                json={
                    "dataset": ds.json()["id"],
                    "options": {
                        "particles": 8,
                        "max_iterations": 6,
                        "seed": 1,
                        "report": False,
                        "refine_iterations": 0,
                        "optimizer": "adam",
                        "starts": 1,
                    },
                },
                headers=key,
            ).json()

            def get():
                return client.get(f"/v1/fits/{fit['id']}", headers=key).json()

            until(lambda: (get()["progress"] or {}).get("iteration", 0) >= 1, 120, "the fit to start", log)
            first = _worker_pids(log)[-1]
            os.kill(first, signal.SIGKILL)
            until(lambda: len(_worker_pids(log)) >= 2, 30, "the worker restart", log)
            job = until(lambda: (j := get())["status"] in ("succeeded", "failed") and j, 180, "the fit", log)
        assert job["status"] == "succeeded", job["error"]
        assert job["attempts"] == 2  # the killed attempt, then the one after the lease expired
        assert "worker exited (-9); restarting" in log.read_text()
    finally:
        server.send_signal(signal.SIGTERM)
        server.wait(timeout=30)
    # No worker is left behind after the server stops.
    deadline = time.monotonic() + 15
    while any(alive(pid) for pid in _worker_pids(log)) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not any(alive(pid) for pid in _worker_pids(log)), log.read_text()[-2000:]


def test_serve_refuses_several_api_processes_with_the_embedded_worker(tmp_path):
    run = subprocess.run(
        [IRC, "serve", "--workers", "2"],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=tmp_path,
        env={**os.environ, "IRC_HOME": str(tmp_path / "var")},
    )
    assert run.returncode == 2 and "--no-worker" in run.stderr and len(run.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "var").exists()  # refused before touching anything
