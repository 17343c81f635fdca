"""Known vulnerabilities in the installed environment: `pip-audit --strict` must find none.

pip-audit asks PyPI's vulnerability data about every installed distribution (the project itself,
installed editable, is skipped: it is not on PyPI). Where that service cannot be reached the test
skips, unless IRC_REQUIRE_AUDIT=1, which makes it a failure. (It has its own switch: the machine
that runs .ci/run reaches a PyPI mirror for installs but no vulnerability database.) A vulnerability found is a
failure naming the package, the advisory and the fixed versions: upgrade the pin, don't silence it.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import urllib.request
from importlib.metadata import version
from pathlib import Path

import pytest

REQUIRE_AUDIT = os.environ.get("IRC_REQUIRE_AUDIT") == "1"
pytestmark = pytest.mark.integration  # asks PyPI's vulnerability data

PIP_AUDIT = Path(sys.executable).parent / "pip-audit"


def _unavailable(why: str):
    if REQUIRE_AUDIT:
        pytest.fail(f"{why}; IRC_REQUIRE_AUDIT=1 makes this a failure")
    pytest.skip(why)


def _service_problem() -> str | None:
    """None if PyPI answers what pip-audit asks (a release's JSON with its vulnerabilities), for a
    release that certainly exists: pip-audit's own."""
    url = f"https://pypi.org/pypi/pip-audit/{version('pip-audit')}/json"
    try:
        with urllib.request.urlopen(url, timeout=10) as r:
            json.load(r)["vulnerabilities"]
        return None
    except Exception as e:  # no route, DNS, a mirror answering 404, not JSON: pip-audit could not audit
        return f"{url}: {type(e).__name__}: {e}"


def test_no_known_vulnerabilities(tmp_path):
    if not PIP_AUDIT.exists():
        _unavailable("pip-audit is not installed (pip install -e '.[dev]')")
    problem = _service_problem()
    if problem:
        _unavailable(f"the vulnerability service (PyPI's JSON API) is unreachable: {problem}")
    report = tmp_path / "audit.json"
    run = subprocess.run(
        [
            str(PIP_AUDIT),
            "--strict",
            "--progress-spinner",
            "off",
            "--skip-editable",
            "--format",
            "json",
            "--output",
            str(report),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    data = json.loads(report.read_text()) if report.exists() and report.stat().st_size else {}
    found = [
        f"{d['name']} {d.get('version')}: {v['id']} (fixed in {', '.join(v.get('fix_versions') or []) or '—'})"
        for d in data.get("dependencies", [])
        for v in d.get("vulns", [])
    ]
    assert not found, "known vulnerabilities:\n" + "\n".join(found)
    # --strict: a distribution that could not be audited is a failure too (stderr names it).
    assert run.returncode == 0, f"pip-audit exited {run.returncode}:\n{run.stderr[-4000:]}"
