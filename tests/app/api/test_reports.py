"""The report endpoints through a real worker (app/api/routes/reports.py, app/services/reports.py):
HTML, JSON, PNGs, surfaces on demand with their cache, and the 409/404/422 problems."""

from __future__ import annotations

import numpy as np
import pytest

from tests.helpers.api import assert_problem, new_key, upload
from tests.helpers.processes import Worker, wait_for

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
# model_check: the default ensemble has several networks, so the fit has a between-network share
FIGURES = ("estimates", "model_check", "convergence", "surface", "examples", "ppc", "identifiability")

pytestmark = pytest.mark.integration  # a real worker process


def _is_png(data: bytes) -> bool:
    return data[:8] == PNG_MAGIC and len(data) > 10_000


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
def test_report_endpoints_through_the_real_worker(service, settings, tmp_path, simulated_csv, other_key):
    key = new_key(settings, "lab-r")
    h = {"X-API-Key": key}
    ds = upload(service, key, simulated_csv).json()
    r = service.post(
        "/v1/fits",
        json={
            "dataset": ds["id"],
            "options": {
                "particles": 8,
                "max_iterations": 1,
                "seed": 5,
                "refine_iterations": 0,
                "optimizer": "adam",
                "starts": 1,
            },
        },
        headers=h,
    )
    assert r.status_code == 202, r.text
    fit_id = r.json()["id"]
    base = f"/v1/fits/{fit_id}"
    # No worker yet: the fit is queued, its report is not ready.
    for path in ("/report", "/report.json", "/report/surface.png", "/surface"):
        assert_problem(service.get(base + path, headers=h), 409, "report-not-ready")
    worker = Worker(settings, tmp_path / "worker.log")
    try:
        # The fit succeeds with its result first, its report built after (pending meanwhile).
        job = wait_for(
            service,
            key,
            fit_id,
            lambda j: j["status"] == "failed" or (j["status"] == "succeeded" and j["report"] != "pending"),
            log=tmp_path / "worker.log",
        )
    finally:
        worker.stop()
    assert job["status"] == "succeeded", job["error"]
    assert job["report"] == "ready" and job["report_error"] is None
    assert job["progress"]["stage"] == "report" and job["progress"]["section"] == "identifiability"
    assert job["progress"]["phase"] == "report" and job["progress"]["step"] <= job["progress"]["steps"]
    assert job["result"]["report"]["html"] == base + "/report", job["result"]["report"]
    assert set(job["result"]["report"]["figures"]) == set(FIGURES)

    page = service.get(base + "/report", headers=h)
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert page.text.count("data:image/png;base64,") == len(FIGURES) and "http" not in page.text
    data = service.get(base + "/report.json", headers=h)
    assert data.status_code == 200 and data.headers["content-type"].startswith("application/json")
    assert data.json()["meta"]["figures"] == list(FIGURES)
    se = data.json()["meta"]["log_likelihood_se"]  # the result's, in the page's header beside ln p̂
    assert se == job["result"]["log_likelihood_se"] > 0 and " ± " in page.text.split("</p>")[0]
    assert np.asarray(data.json()["surface"]["log_likelihood"]).shape == (11, 11)
    check = data.json()["model_check"]
    assert set(check["between_network"]["parameters"]) == set(job["result"]["between_network"]["share"])
    assert check["goodness_of_fit"]["z"] == job["result"]["goodness_of_fit"]["z"]
    assert "between networks" in page.text and "Goodness of fit" in page.text and "σ_v" in page.text
    for name in FIGURES:
        img = service.get(f"{base}/report/{name}.png", headers=h)
        assert img.status_code == 200 and img.headers["content-type"] == "image/png" and _is_png(img.content)
    assert_problem(service.get(f"{base}/report/secrets.png", headers=h), 404)
    # A report without the figure (a one-network fit without intervals has none): 404 naming it.
    (settings.resolved_artifact_dir / "fits" / fit_id / "report" / "model_check.png").unlink()
    missing = assert_problem(service.get(f"{base}/report/model_check.png", headers=h), 404, "not-found")
    assert "no model_check figure" in missing["detail"]

    # The report's own surface was cached by the worker; another pair is computed once, then served.
    assert service.get(base + "/surface", headers=h).headers["x-cache"] == "hit"
    query = "?x=goal_radius&y=obs_noise_v&n=3"
    cache = settings.resolved_artifact_dir / "fits" / fit_id / "surface" / "goal_radius.obs_noise_v.3.json"
    assert not cache.exists()
    first = service.get(base + "/surface" + query + "&format=json", headers=h)
    assert first.status_code == 200 and first.headers["x-cache"] == "miss", first.text
    s = first.json()
    assert s["x"] == "goal_radius" and s["y"] == "obs_noise_v" and s["y_log"]
    assert np.asarray(s["log_likelihood"]).shape == (3, 3) and s["trials_used"] == 24
    assert cache.exists() and cache.with_suffix(".png").exists()
    again = service.get(base + "/surface" + query, headers=h)
    assert again.status_code == 200 and again.headers["content-type"] == "image/png"
    assert again.headers["x-cache"] == "hit" and _is_png(again.content)
    assert service.get(base + "/surface" + query + "&format=json", headers=h).json() == s

    for bad, field in (
        ("?x=nope", "x"),
        ("?x=gain_v&y=gain_v", "y"),
        ("?n=2", "n"),
        ("?n=42", "n"),
        ("?y=../../etc", "y"),
    ):
        body = assert_problem(service.get(base + "/surface" + bad, headers=h), 422, "invalid-surface")
        assert body["field"] == field
    assert_problem(service.get(base + "/surface?n=abc", headers=h), 422)

    # Another lab's key sees nothing of this fit.
    other = {"X-API-Key": other_key}
    for path in ("/report", "/report.json", "/report/estimates.png", "/surface" + query):
        assert_problem(service.get(base + path, headers=other), 404, "not-found")
