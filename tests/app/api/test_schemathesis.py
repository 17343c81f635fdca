"""Schemathesis against the live OpenAPI of a real server process: zero 5xx, zero schema violations.

A real `irc serve --no-worker` (embedded: SQLite, filesystem broker) on a free port, a lab key made
with `irc keys create`, and the schemathesis CLI with every phase (examples, coverage, fuzzing and
stateful, which follows the OpenAPI links from uploads to datasets and fits). The number of examples
is bounded (IRC_FUZZ_EXAMPLES per operation, default 25) and the seed fixed (IRC_FUZZ_SEED) so that
a failure reproduces; the JSON report is parsed and every failure is printed with its curl line.
Uploads come from tests/app/api/schemathesis_hooks.py, which makes tidy CSVs.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from tests.helpers.api import free_port

pytestmark = pytest.mark.integration  # a real server process, fuzzed

BIN = Path(sys.executable).parent
HOOKS = Path(__file__).with_name("schemathesis_hooks.py")
EXAMPLES = int(os.environ.get("IRC_FUZZ_EXAMPLES", "25"))
SEED = int(os.environ.get("IRC_FUZZ_SEED", "1"))
CHECKS = "not_a_server_error,response_schema_conformance,status_code_conformance,content_type_conformance"


@pytest.fixture
def live_server(tmp_path):
    """(base URL, lab key, server log) of a real server, stopped afterwards."""
    if not (BIN / "schemathesis").exists():
        pytest.skip("schemathesis is not installed (pip install -e '.[dev]')")
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("IRC_")}
    env.update(
        IRC_HOME=str(tmp_path / "home"),
        IRC_PORT=str(port),
        IRC_TORCH_THREADS="1",
        OMP_NUM_THREADS="1",
        # The fuzzer is one client sending as fast as it can: not what the rate limit is for.
        IRC_RATE_LIMIT_PER_MINUTE="10000000",
        IRC_RATE_LIMIT_BURST="1000000",
    )
    made = subprocess.run(
        [str(BIN / "irc"), "keys", "create", "--lab", "fuzz"],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    key = made.stdout.strip().splitlines()[-1]
    log_path = tmp_path / "server.log"
    with open(log_path, "wb") as log:
        server = subprocess.Popen(
            [str(BIN / "irc"), "serve", "--no-worker"],
            env=env,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                with urllib.request.urlopen(base + "/healthz", timeout=2) as r:
                    if r.status == 200:
                        break
            except OSError:
                pass
            if server.poll() is not None or time.monotonic() > deadline:
                pytest.fail(f"the server did not start:\n{log_path.read_text()[-3000:]}")
            time.sleep(0.3)
        yield base, key, log_path
    finally:
        server.terminate()
        try:
            server.wait(timeout=20)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait()


def test_schemathesis_finds_no_server_error_and_no_schema_violation(live_server, tmp_path):
    base, key, log_path = live_server
    report = tmp_path / "report.json"
    command = [
        str(BIN / "schemathesis"),
        "run",
        f"{base}/openapi.json",
        "--header",
        f"X-API-Key: {key}",
        "--checks",
        CHECKS,
        "--max-examples",
        str(EXAMPLES),
        "--seed",
        str(SEED),
        "--workers",
        "1",
        "--request-timeout",
        "30",
        "--report",
        "json",
        "--report-json-path",
        str(report),
        "--no-color",
        "--warnings",
        "off",
    ]
    env = {**os.environ, "SCHEMATHESIS_HOOKS": str(HOOKS), "OMP_NUM_THREADS": "1"}
    start = time.monotonic()
    run = subprocess.run(command, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=240)
    took = time.monotonic() - start
    assert report.exists(), f"no report (exit {run.returncode}):\n{run.stdout[-4000:]}\n{run.stderr[-2000:]}"
    result = json.loads(report.read_text())
    ops, cases = result["operations"], result["test_cases"]
    print(
        f"schemathesis: {ops['tested']}/{ops['selected']} operations, {cases['generated']} test cases, "
        f"{cases['with_failures']} with failures, {len(result['errors'])} errors, {took:.0f} s"
    )
    failures = "\n".join(
        f"{f['code']} {f['title']} ×{f['count']} in {', '.join(f['operations'])}" for f in result["failures"]
    )
    # The summary names them; the CLI's own output has each failing request as a curl line.
    assert not result["failures"], f"schemathesis failures:\n{failures}\n{run.stdout[-8000:]}"
    assert not result["errors"], f"schemathesis errors:\n{json.dumps(result['errors'], indent=1)[:4000]}"
    assert result["complete"] and run.returncode == 0, run.stdout[-4000:]
    assert ops["tested"] == ops["selected"] >= 15 and cases["generated"] >= 10 * ops["tested"]
    assert "unhandled error" not in log_path.read_text()  # nothing reached the 500 handler
