"""Fit reports: build_report on a small simulated fit (figures, numbers, self-contained HTML), the
worker's report stage (a report failure does not fail the fit) and the report endpoints through a
real worker (HTML, JSON, PNGs, surfaces on demand with their cache, 409/404/422 problems)."""

from __future__ import annotations

import base64
import json
import re

import numpy as np
import pytest
import torch

from tests.conftest import new_key
from tests.test_api import assert_problem, upload
from tests.test_worker import Worker, wait_for

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
FIGURES = ("estimates", "convergence", "surface", "examples", "ppc", "identifiability")
TRUTH = {"gain_v": 1.6, "goal_radius": 0.5}  # conftest's `simulated` dataset


def _is_png(data: bytes) -> bool:
    return data[:8] == PNG_MAGIC and len(data) > 10_000


@pytest.fixture(scope="module")
def fitted(simulated):
    from models.agent.bundle import load_bundle
    from models.inference import FitOptions, fit
    from models.data.trials import from_columns
    torch.set_num_threads(1)
    ens = load_bundle("default")
    trials = from_columns(simulated)
    result = fit(ens, trials, FitOptions.of(particles=8, scoring_particles=32, max_iterations=1, starts=2, start_iterations=1,
                                         sensory_check_iterations=1, refine_iterations=0, seed=5, optimizer="adam"))
    # Bootstrap intervals as the worker would attach them (a real bootstrap refits B times: too slow here).
    result.bootstrap = {"replicates": 2, "intervals": {n: (0.9 * result.theta[n], 1.1 * result.theta[n])
                                                       for n in result.free}}
    return ens, trials, result


@pytest.fixture(scope="module")
def report(fitted):
    from models.report import build_report
    ens, trials, result = fitted
    return build_report(ens, trials, result, seed=2, surface=("gain_v", "gain_w"), surface_n=7, examples=2)


def test_report_has_every_figure_as_png(report):
    assert tuple(report.figures) == FIGURES
    for name, data in report.figures.items():
        assert _is_png(data), name
        assert b"http" not in data, name  # no software URL in the PNG metadata either


def test_report_json_has_the_numbers_plotted(report, fitted):
    _, trials, result = fitted
    d = json.loads(json.dumps(report.data, allow_nan=False))  # plain JSON, no NaN
    assert d["meta"]["figures"] == list(FIGURES) and d["meta"]["n_trials"] == trials.n
    est = d["estimates"]["parameters"]
    assert est["gain_v"]["unit"] == "m/s" and est["gain_v"]["prior"] == [1.0, 3.0]
    assert est["obs_noise_v"]["log"] and est["gain_v"]["laplace_90"] and est["gain_v"]["bootstrap_90"]
    assert est["gain_v"]["value"] == pytest.approx(result.theta["gain_v"])
    runs = d["convergence"]["runs"]
    checks = [len(r["log_likelihood"]) for k, r in runs.items() if k.startswith("sensory check")]
    # three short runs, and the best one's EM run on all the trials
    assert len(checks) == 4 and sum(k.endswith("(continued)") for k in runs) == 1 and len(runs["main"]["log_likelihood"]) + sum(checks) == result.iterations
    # each estimate's number of trials (the figure plots per trial: phases run on different subsets)
    assert all(len(r["trials"]) == len(r["log_likelihood"]) and all(n >= 1 for n in r["trials"]) for r in runs.values())
    assert runs["main"]["trials"][-1] == trials.n
    s = d["surface"]
    ll = np.asarray(s["log_likelihood"], float)
    assert ll.shape == (7, 7) and np.isfinite(ll).all()
    assert s["x_values"][0] == pytest.approx(1.0) and s["x_values"][-1] == pytest.approx(3.0)  # the prior box
    assert s["trials_used"] == trials.n and s["em_path"]["x"]
    # On simulated data the surface peaks next to θ̂ (and the truth): within ~1.5 grid steps per axis.
    dx, dy = np.diff(s["x_values"])[0], np.diff(s["y_values"])[0]
    assert abs(s["max"]["x"] - result.theta["gain_v"]) <= 1.5 * dx
    assert abs(s["max"]["y"] - result.theta["gain_w"]) <= 1.5 * dy
    assert abs(s["max"]["x"] - TRUTH["gain_v"]) <= 1.5 * dx
    assert len(d["examples"]["trials"]) == 2
    ex = d["examples"]["trials"][0]
    assert len(ex["t"]) == len(ex["believed"]["x"]) == len(ex["actions"]["predicted_v"]) == len(ex["recorded"]["x"])
    ppc = d["ppc"]
    assert ppc["simulated_trials"] >= 10 * trials.n // 2
    for key in ("stop_distance", "radial", "duration", "speed"):
        m = ppc["metrics"][key]
        assert m["data"]["n"] == trials.n and m["simulated"]["n"] == ppc["simulated_trials"]
        assert 0.0 <= m["ks_statistic"] <= 1.0 and 0.0 <= m["ks_p_value"] <= 1.0
    # Simulated from θ̂ ≈ the truth, the check should not reject the model outright.
    assert ppc["metrics"]["duration"]["ks_statistic"] < 0.5
    ident = d["identifiability"]
    assert ident["names"] == result.free and np.asarray(ident["correlation"]).shape == (len(result.free),) * 2


def test_html_is_self_contained(report):
    html = report.html()
    sources = re.findall(r"src=['\"]([^'\"]+)['\"]", html)
    assert len(sources) == len(FIGURES)
    inlined = [base64.b64decode(s.split(",", 1)[1]) for s in sources]
    assert all(s.startswith("data:image/png;base64,") for s in sources)
    assert inlined == [report.figures[n] for n in FIGURES]
    # Nothing fetched from elsewhere: no URL outside the inlined images (whose base64 can spell "http").
    text = re.sub(r"data:image/png;base64,[A-Za-z0-9+/=]+", "", html)
    assert "http" not in text and "<link" not in text and "<script" not in text
    assert "gain_v" in html and "KS D" in html


def test_ks_statistic_matches_scipy():
    scipy_stats = pytest.importorskip("scipy.stats")
    from models.report import ks_2samp
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=40), rng.normal(0.4, 1.2, size=300)
    ours = ks_2samp(a, b)
    ref = scipy_stats.ks_2samp(a, b, method="asymp")
    assert ours[0] == pytest.approx(ref.statistic) and ours[1] == pytest.approx(ref.pvalue, abs=0.02)


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
def test_report_failure_does_not_fail_the_fit(service, settings, simulated_csv, monkeypatch):
    """In-process run_fit with build_report broken: the result stands, with a warning and report.error."""
    from app import jobs as job_rows
    from app.db import session_factory
    from app.store import LocalStore
    import models.report
    from worker.fit import run_fit
    key = new_key(settings, "lab-f")
    ds = upload(service, key, simulated_csv).json()
    fit = service.post("/v1/fits", json={"dataset": ds["id"], "options": {"particles": 4, "max_iterations": 1,
                                                                          "uncertainty": False, "optimizer": "adam",
                                                                          "starts": 1}},
                       headers={"X-API-Key": key}).json()
    sessions = session_factory(settings.resolved_database_url)
    with sessions() as session:
        job = job_rows.claim(session, fit["id"], "test-owner", 60)

    class Lease:
        owner = "test-owner"

        def should_stop(self):
            return False

    def broken(*args, **kwargs):
        kwargs["progress"]("estimates")
        raise RuntimeError("matplotlib exploded")
    monkeypatch.setattr(models.report, "build_report", broken)
    store = LocalStore(settings.resolved_artifact_dir)
    out = run_fit(job, Lease(), sessions, store)
    assert out["estimates"] and out["report"] == {"error": "RuntimeError: matplotlib exploded"}
    assert any("report could not be built" in w for w in out["warnings"])
    assert not store.exists(f"fits/{job.id}/report/report.html")
    assert json.loads(store.get(f"fits/{job.id}/result.json"))["report"]["error"]
    progress = service.get(f"/v1/fits/{job.id}", headers={"X-API-Key": key}).json()["progress"]
    assert progress["stage"] == "report" and progress["section"] == "estimates" and progress["iteration"] == 1


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
def test_report_endpoints_through_the_real_worker(service, settings, tmp_path, simulated_csv, other_key):
    key = new_key(settings, "lab-r")
    h = {"X-API-Key": key}
    ds = upload(service, key, simulated_csv).json()
    r = service.post("/v1/fits", json={"dataset": ds["id"], "options": {"particles": 8, "max_iterations": 1,
                                                                        "seed": 5, "refine_iterations": 0,
                                                                        "optimizer": "adam", "starts": 1}}, headers=h)
    assert r.status_code == 202, r.text
    fit_id = r.json()["id"]
    base = f"/v1/fits/{fit_id}"
    # No worker yet: the fit is queued, its report is not ready.
    for path in ("/report", "/report.json", "/report/surface.png", "/surface"):
        assert_problem(service.get(base + path, headers=h), 409, "report-not-ready")
    worker = Worker(settings, tmp_path / "worker.log")
    try:
        job = wait_for(service, key, fit_id, lambda j: j["status"] in ("succeeded", "failed"),
                       log=tmp_path / "worker.log")
    finally:
        worker.stop()
    assert job["status"] == "succeeded", job["error"]
    assert job["progress"]["stage"] == "report" and job["progress"]["section"] == "identifiability"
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
    for name in FIGURES:
        img = service.get(f"{base}/report/{name}.png", headers=h)
        assert img.status_code == 200 and img.headers["content-type"] == "image/png" and _is_png(img.content)
    assert_problem(service.get(f"{base}/report/secrets.png", headers=h), 404)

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

    for bad, field in (("?x=nope", "x"), ("?x=gain_v&y=gain_v", "y"), ("?n=2", "n"), ("?n=42", "n"),
                       ("?y=../../etc", "y")):
        body = assert_problem(service.get(base + "/surface" + bad, headers=h), 422, "invalid-surface")
        assert body["field"] == field
    assert_problem(service.get(base + "/surface?n=abc", headers=h), 422)

    # Another lab's key sees nothing of this fit.
    other = {"X-API-Key": other_key}
    for path in ("/report", "/report.json", "/report/estimates.png", "/surface" + query):
        assert_problem(service.get(base + path, headers=other), 404, "not-found")
