"""Real worker and server processes in tests: a Celery worker on the test's settings, polling a
fit until it reaches a state, the `irc` command, process liveness."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

IRC = str(Path(sys.executable).parent / "irc")

# The service's machinery, not the science: the classical EM, one start, few particles and
# iterations. The refinement after EM (up to 3 more filter pairs at 16 × particles) is off where a
# test is about something else: test_fit_runs_in_a_real_worker_embedded runs it.
FAST = {
    "particles": 8,
    "max_iterations": 3,
    "seed": 5,
    "report": False,
    "refine_iterations": 0,
    "optimizer": "adam",
    "starts": 1,
}


def worker_env(settings) -> dict:
    env = {
        **os.environ,
        "IRC_HOME": str(settings.home),
        "IRC_DATABASE_URL": settings.resolved_database_url,
        "IRC_STORE": settings.store,
        "IRC_LEASE_SECONDS": str(settings.lease_seconds),
        "IRC_HEARTBEAT_SECONDS": str(settings.heartbeat_seconds),
        "IRC_TORCH_THREADS": "1",
        "OMP_NUM_THREADS": "1",
    }
    if settings.broker_url:
        env["IRC_BROKER_URL"] = settings.broker_url
    return env


class Worker:
    def __init__(self, settings, log_path):
        from app.cli import worker_command

        self.log = open(log_path, "ab")
        self.proc = subprocess.Popen(
            worker_command(settings, "fit,train", concurrency=1),
            env=worker_env(settings),
            stdout=self.log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )

    def kill(self):
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        self.proc.wait(timeout=10)

    def stop(self):
        # Killed, not shut down warm: a warm shutdown of even an idle worker takes 5–8 s (the
        # suite has dozens), and the tests need the worker gone, not its goodbye. The warm shutdown
        # itself is tested through `irc serve` (tests/app/test_cli.py).
        self.kill()
        self.log.close()


def stop_server(server: subprocess.Popen, log: Path) -> None:
    """Stop an `irc serve` of a test: SIGTERM, and its embedded workers (their pids from its log)
    killed rather than left to their warm shutdown (see Worker.stop)."""
    server.send_signal(signal.SIGTERM)
    for pid in re.findall(r"irc serve: worker started \(pid (\d+)\)", log.read_text(errors="replace")):
        try:
            os.killpg(int(pid), signal.SIGKILL)
        except ProcessLookupError:
            pass
    try:
        server.wait(timeout=30)
    except subprocess.TimeoutExpired:
        server.kill()
        server.wait(timeout=10)


def wait_for(client, key, fit_id, predicate, timeout=180, log=None):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = client.get(f"/v1/fits/{fit_id}", headers={"X-API-Key": key}).json()
        if predicate(job):
            return job
        time.sleep(0.3)
    text = log.read_text()[-3000:] if log is not None and log.exists() else ""
    raise AssertionError(f"fit {fit_id} never reached the state; last: {job['status']} {job.get('error')}\n{text}")


def alive(pid: int) -> bool:
    """Running (a zombie waiting for its adopter to reap it is not)."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        return False
    return "\nState:\tZ" not in status


def until(predicate, timeout: float, what: str, log: Path):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.3)
    raise AssertionError(f"timed out waiting for {what}\n{log.read_text()[-3000:]}")
