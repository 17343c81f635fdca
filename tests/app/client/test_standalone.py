"""The client runs on a lab's laptop with httpx alone: in a fresh interpreter where the service's and
the science core's packages cannot be imported, `app.client` imports, reads a result and draws its
table, shows progress without tqdm and says what `beliefs` needs. (pyproject's import contracts
keep app.client off the rest of app/ and off models/; this checks the third-party side, which the
contracts do not see.)"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.integration  # a Python process of its own

ROOT = Path(__file__).resolve().parents[3]
BLOCKED = (
    "torch",
    "numpy",
    "fastapi",
    "starlette",
    "pydantic",
    "sqlalchemy",
    "celery",
    "kombu",
    "uvicorn",
    "matplotlib",
    "pyarrow",
    "pandas",
    "tqdm",
    "models",
    "worker",
    "app.core",
    "app.services",
    "app.db",
    "app.schemas",
    "app.api",
    "app.main",
    "app.ingest",
    "app.storage",
)

PROGRAM = f"""
import sys
BLOCKED = {BLOCKED!r}
class Block:
    def find_spec(self, name, path=None, target=None):
        if any(name == b or name.startswith(b + ".") for b in BLOCKED):
            raise ImportError(f"{{name}} is not installed here")
sys.meta_path.insert(0, Block())
import io
from app.client import Client, FitBar, FitResult, ProblemError
from app.client.results import Fit
result = FitResult.from_json({{"estimates": {{"gain_v": 1.5}}, "intervals_90": {{"gain_v": [1.2, 1.8]}}}})
print(result.table().splitlines()[1])
out = io.StringIO()
bar = FitBar(out, use_tqdm=True)  # tqdm missing: lines instead
bar.update(Fit(id="f1", status="running", progress={{"stage": "starting", "n_trials": 3}}))
print(out.getvalue().strip())
with Client("http://127.0.0.1:1", "k") as client:
    try:
        client.beliefs("f1")
    except Exception as e:  # before anything is sent
        print(type(e).__name__, e)
print(sorted(m for m in sys.modules if m.split(".")[0] in ("app", "models", "worker")))
"""


def test_the_client_imports_nothing_of_the_service():
    run = subprocess.run([sys.executable, "-c", PROGRAM], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert run.returncode == 0, run.stderr
    lines = run.stdout.splitlines()
    assert lines[0].split() == ["gain_v", "1.5", "[1.2,", "1.8]"]
    assert lines[1] == "fit f1: starting on 3 trials"
    assert lines[2] == "ClientError Client.beliefs returns a pandas DataFrame: pip install pandas"
    assert lines[3] == str(
        ["app", "app.client", "app.client.client", "app.client.errors", "app.client.progress", "app.client.results"]
    )
