"""The fit job's code in-process (worker/fit.py, without the worker's process): a per-subject fit
fits only its subject's trials; the fit is succeeded before its report is built, and a report that
cannot be built (or whose worker died) does not fail it; each phase's progress has its own cap."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from app import ingest as I
from models.agent.bundle import load_bundle
from models.data.trials import from_columns
from tests.helpers.api import assert_problem, new_key, upload
from tests.helpers.trials import to_csv


@pytest.fixture(scope="module")
def spec():
    return load_bundle("default").spec


def test_the_worker_fits_only_its_subjects_trials(spec, simulated):
    cols = {k: np.asarray(v) for k, v in simulated.items()}
    cols["subject"] = np.where(cols["trial"] % 2 == 0, "m2", "m1").astype(object)
    prepared = I.prepare(I.read_table(to_csv(cols), "a.csv"), I.DatasetMetadata(), spec)
    columns = I.load_canonical(I.canonical_csv(prepared))
    m2 = from_columns(I.subject_rows(columns, "m2"))
    assert m2.ids == [i for i in prepared.trials.ids if i % 2 == 0] and m2.n > 0
    assert from_columns(I.subject_rows(columns, None)).n == prepared.trials.n
    with pytest.raises(ValueError, match="no trials of subject 'm3'"):
        I.subject_rows(columns, "m3")
    assert math.isfinite(float(m2.states.sum()))


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
@pytest.mark.integration  # a whole (tiny) fit
def test_a_per_subject_fit_fits_its_subjects_trials_only(service, settings, lab_key, two_subjects):
    """run_fit in-process on one fit of a group (the worker's code, without its process)."""
    from app.db.session import session_factory
    from app.services.jobs import claim
    from app.storage.store import LocalStore
    from worker.fit import run_fit

    options = {
        "particles": 4,
        "max_iterations": 1,
        "seed": 1,
        "report": False,
        "uncertainty": False,
        "optimizer": "adam",
        "starts": 1,
    }
    group = service.post(
        "/v1/fits",
        json={"dataset": two_subjects["id"], "per_subject": True, "options": options},
        headers={"X-API-Key": lab_key},
    ).json()
    m2 = group["fits"][1]
    sessions = session_factory(settings.resolved_database_url)
    with sessions() as session:
        job = claim(session, m2["id"], "test-worker", 60)
        session.expunge(job)

    class Lease:
        owner = "test-worker"

        @staticmethod
        def should_stop():
            return False

    result = run_fit(job, Lease, sessions, LocalStore(settings.resolved_artifact_dir))
    n_m2 = sum(1 for t in range(1, 25) if t % 2 == 0)  # the simulated dataset's even trials
    assert result["subject"] == "m2" and result["n_trials"] == n_m2 < two_subjects["n_trials"]


class _Lease:
    def __init__(self, owner):
        self.owner = owner

    def should_stop(self):
        return False


def _claimed_fit(service, settings, simulated_csv, lab, options=None, claimed=True):
    """A queued fit of the simulated dataset, claimed in-process (unless `claimed` is false):
    (key, job, sessions, store)."""
    from app.db.orm import Job
    from app.db.session import session_factory
    from app.services import jobs as job_rows
    from app.storage.store import LocalStore

    key = new_key(settings, lab)
    ds = upload(service, key, simulated_csv).json()
    fit = service.post(
        "/v1/fits", json={"dataset": ds["id"], "options": options or TINY}, headers={"X-API-Key": key}
    ).json()
    sessions = session_factory(settings.resolved_database_url)
    with sessions() as session:
        job = job_rows.claim(session, fit["id"], "test-owner", 60) if claimed else session.get(Job, fit["id"])
        session.expunge(job)
    return key, job, sessions, LocalStore(settings.resolved_artifact_dir)


TINY = {"particles": 4, "max_iterations": 1, "uncertainty": False, "optimizer": "adam", "starts": 1}


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
@pytest.mark.integration  # a whole (tiny) fit
def test_the_fit_succeeds_before_its_report_and_a_failing_report_leaves_it_succeeded(
    service, settings, simulated_csv, monkeypatch
):
    """The result is written as succeeded with the report pending; then build_report breaks: the
    fit stays succeeded, its report `failed` with the error and a warning; the routes say so."""
    import models.report
    from app.services import reports
    from worker.fit import run_fit
    from worker.lease import Followed

    key, job, sessions, store = _claimed_fit(service, settings, simulated_csv, "lab-f")
    h = {"X-API-Key": key}
    out = run_fit(job, _Lease("test-owner"), sessions, store)
    assert isinstance(out, Followed) and out.result["estimates"] and out.result["report"] == {"state": "pending"}
    with sessions() as session:
        assert reports.finish_with_report(session, job.id, "test-owner", out.result, 60)
    # (a) succeeded with its result while the report is pending; the report routes answer 409.
    fit = service.get(f"/v1/fits/{job.id}", headers=h).json()
    assert fit["status"] == "succeeded" and fit["result"]["estimates"] and fit["report"] == "pending"
    assert fit["report_error"] is None
    listed = next(i for i in service.get("/v1/fits", headers=h).json()["items"] if i["id"] == job.id)
    assert listed["report"] == "pending"
    for path in ("/report", "/report.json", "/report/estimates.png"):
        problem = assert_problem(service.get(f"/v1/fits/{job.id}{path}", headers=h), 409, "report-not-ready")
        assert problem["report"] == "pending" and problem["fit_status"] == "succeeded"

    def broken(*args, **kwargs):
        kwargs["progress"]("estimates")
        raise RuntimeError("matplotlib exploded")

    monkeypatch.setattr(models.report, "build_report", broken)
    out.after(60, 1)
    # (b) the failure: the fit still succeeded, with the report's state and error.
    fit = service.get(f"/v1/fits/{job.id}", headers=h).json()
    assert fit["status"] == "succeeded" and fit["result"]["estimates"] == out.result["estimates"]
    assert fit["report"] == "failed" and fit["report_error"] == "RuntimeError: matplotlib exploded"
    assert fit["result"]["report"] == {"state": "failed", "error": "RuntimeError: matplotlib exploded"}
    assert any("report could not be built" in w for w in fit["result"]["warnings"])
    assert not store.exists(f"fits/{job.id}/report/report.html")
    assert json.loads(store.get(f"fits/{job.id}/result.json"))["report"]["state"] == "failed"
    progress = fit["progress"]
    assert progress["stage"] == "report" and progress["section"] == "estimates" and progress["iteration"] == 1
    assert (progress["phase"], progress["step"]) == ("report", 1) and progress["step"] <= progress["steps"]
    problem = assert_problem(service.get(f"/v1/fits/{job.id}/report", headers=h), 404, "report-unavailable")
    assert problem["report"] == "failed" and "matplotlib exploded" in problem["detail"]
    with sessions() as session:  # the lease was given up with the report's outcome
        assert not reports.renew_report_lease(session, job.id, "test-owner", 60)


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
@pytest.mark.integration  # a whole (tiny) fit
def test_the_report_follows_the_finished_row_in_the_task(service, settings, simulated_csv, monkeypatch):
    """Through the task's own code (worker.tasks._run_claimed): while build_report blocks, the fit
    reads succeeded with its result and `report: pending`; released, the report is ready."""
    import threading
    import time

    import models.report
    from worker.fit import run_fit
    from worker.tasks import _run_claimed

    key, job, sessions, store = _claimed_fit(service, settings, simulated_csv, "lab-t")
    h = {"X-API-Key": key}
    entered, release = threading.Event(), threading.Event()
    real = models.report.build_report

    def blocking(*args, **kwargs):
        entered.set()
        assert release.wait(60)
        return real(*args, **kwargs)

    monkeypatch.setattr(models.report, "build_report", blocking)
    outcome = []
    thread = threading.Thread(
        target=lambda: outcome.append(_run_claimed(job, run_fit, sessions, store, "test-owner", 60, 0.5))
    )
    thread.start()
    try:
        assert entered.wait(120)
        fit = service.get(f"/v1/fits/{job.id}", headers=h).json()
        assert fit["status"] == "succeeded" and fit["result"]["estimates"] and fit["report"] == "pending"
        time.sleep(1.2)  # the report's heartbeat keeps its lease: still pending, not failed
        assert service.get(f"/v1/fits/{job.id}", headers=h).json()["report"] == "pending"
    finally:
        release.set()
        thread.join(300)
    assert outcome == ["succeeded"]
    fit = service.get(f"/v1/fits/{job.id}", headers=h).json()
    assert fit["report"] == "ready" and fit["result"]["report"]["state"] == "ready", fit["report_error"]
    assert fit["result"]["report"]["html"] == f"/v1/fits/{job.id}/report"
    assert service.get(f"/v1/fits/{job.id}/report", headers=h).status_code == 200
    p = fit["progress"]
    assert p["phase"] == "report" and 1 <= p["step"] <= p["steps"]


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
@pytest.mark.integration  # a whole (tiny) fit
def test_a_report_whose_worker_died_is_failed_not_pending_forever(service, settings, simulated_csv):
    """The worker finished the row (report pending) and died: once the report's lease expired the
    fit reads `report: failed`, the reaper writes that down, and the dead worker can write nothing."""
    import time

    from app.services import reports
    from worker.fit import run_fit

    key, job, sessions, store = _claimed_fit(service, settings, simulated_csv, "lab-d")
    h = {"X-API-Key": key}
    out = run_fit(job, _Lease("test-owner"), sessions, store)
    with sessions() as session:
        assert reports.finish_with_report(session, job.id, "test-owner", out.result, 0.2)
    time.sleep(0.4)
    fit = service.get(f"/v1/fits/{job.id}", headers=h).json()
    assert fit["status"] == "succeeded" and fit["report"] == "failed" and fit["report_error"] == reports.WORKER_LOST
    problem = assert_problem(service.get(f"/v1/fits/{job.id}/report", headers=h), 404, "report-unavailable")
    assert problem["report"] == "failed"
    with sessions() as session:
        assert reports.reap_reports(session) == 1
        assert reports.reap_reports(session) == 0
        assert not reports.finish_report(session, job.id, "test-owner", {**out.result, "report": {"state": "ready"}})
    fit = service.get(f"/v1/fits/{job.id}", headers=h).json()
    assert fit["result"]["report"] == {"state": "failed", "error": reports.WORKER_LOST}
    assert fit["status"] == "succeeded" and fit["result"]["estimates"] == out.result["estimates"]


def test_each_phase_reports_its_own_step_of_its_own_cap():
    """(c) FitProgress on the entries a multi-start fit with a sensory check makes: step ≤ steps in
    every phase, though the fit's iteration counts on past EM's cap."""
    from models.inference import FitOptions
    from worker.fit import FitProgress

    options = FitOptions(max_iterations=3, starts=2, refine_iterations=2).resolved()
    t = options.tuning
    written = []
    p = FitProgress(options, written.append)
    base = {"log_likelihood": -1.0, "theta": {}, "sigma_a": 0.1, "trials": 10}
    entries = [{"phase": "em", "start": k, "iteration": i} for k in range(2) for i in range(1, t.start_iterations + 1)]
    entries += [{"phase": "em", "start": None, "iteration": i} for i in range(1, 4)]
    entries += [
        {"phase": "sensory check", "start": None, "hypothesis": j}
        for j in range(2)
        for _ in range(t.sensory_check_iterations)
    ]
    entries += [{"phase": "sensory check", "start": None} for _ in range(3)]  # continued, reported as it runs
    entries += [{"phase": "scoring", "start": None, "step": j, "approach": j <= 2} for j in range(1, 6)]
    n = len(entries)
    for i, e in enumerate(entries):
        p.iteration({**base, "iteration": e.get("iteration", i + 1), **e})
    p.begin({"phase": "intervals", "step": 0, "steps": 2})
    for j in (1, 2):
        p.iteration({**base, "phase": "refine", "start": None, "step": j, "iteration": n + j})
    p.begin({"phase": "goodness of fit", "step": 0, "steps": 1})
    reported = [*written, *(p.report(name) for name in ("estimates", "convergence", "surface"))]
    assert all(0 <= w["step"] <= w["steps"] for w in reported), [(w["phase"], w["step"], w["steps"]) for w in reported]
    phases = [w["phase"] for w in reported]
    assert set(phases) == {"em", "sensory check", "scoring", "intervals", "goodness of fit", "report"}
    em = [(w["step"], w["steps"]) for w in reported if w["phase"] == "em" and w["start"] is None]
    assert em == [(1, 3), (2, 3), (3, 3)]
    starts = [(w["start"], w["step"], w["steps"]) for w in reported if w["phase"] == "em" and w["start"] is not None]
    assert starts[0] == (0, 1, t.start_iterations) and starts[-1] == (1, t.start_iterations, t.start_iterations)
    sensory = [(w["step"], w["steps"]) for w in reported if w["phase"] == "sensory check"]
    assert sensory[: t.sensory_check_iterations] == [
        (i, t.sensory_check_iterations) for i in range(1, t.sensory_check_iterations + 1)
    ]
    assert sensory[-3:] == [(1, 3), (2, 3), (3, 3)]  # the continued run: EM's cap
    assert [w["steps"] for w in reported if w["phase"] == "scoring"] == [t.scoring_iterations] * 5
    # The fields older readers use stay: the fit's iteration (past EM's cap) and the caps.
    last_em = next(w for w in reversed(reported) if w["phase"] == "scoring")
    assert last_em["iteration"] > last_em["max_iterations"] == 3 and last_em["stage"] == "em"
    assert reported[-1]["stage"] == "report" and reported[-1]["section"] == "surface"


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
@pytest.mark.integration  # a whole (tiny) fit and its replicates
def test_a_bootstrap_runs_as_replicate_jobs_joined_by_the_fit(service, settings, simulated_csv):
    """A fit with `bootstrap` B hands off to B replicate jobs once its estimates exist (its row
    running without a lease, its result so far kept, its progress the replicates'); each replicate
    is claimed like any job; once all have succeeded the fit runs again as their join, and its
    intervals are the replicates' refits' percentiles, the same refits as in one process (every
    replicate has its own seed)."""
    import torch

    from app.db.orm import Job
    from app.services import jobs as job_rows
    from models.inference.bootstrap import bootstrap_replicate
    from tests.helpers.jobs import run_here
    from worker.fit import fit_inputs, fit_options, run_bootstrap_replicate, run_fit

    options = {**TINY, "bootstrap": 2, "report": False, "seed": 4}
    key, job, sessions, store = _claimed_fit(service, settings, simulated_csv, "lab-b", options, claimed=False)
    h = {"X-API-Key": key}
    assert run_here(settings, job.id, run_fit) == "handed-off"
    waiting = service.get(f"/v1/fits/{job.id}", headers=h).json()
    assert waiting["status"] == "running" and waiting["result"]["estimates"] and waiting["result"]["bootstrap"] is None
    p = waiting["progress"]
    assert (p["stage"], p["phase"], p["step"], p["steps"], p["replicates_total"]) == ("bootstrap", "bootstrap", 0, 2, 2)
    with sessions() as session:
        row = session.get(Job, job.id)
        assert row.lease_owner is None and row.attempts == 0  # the join has attempts of its own
        replicates = job_rows.children(session, job.id)
    assert [(r.kind, r.options["replicate"], r.status) for r in replicates] == [
        ("bootstrap-rep", b, "queued") for b in range(2)
    ]
    assert [i["id"] for i in service.get("/v1/fits", headers=h).json()["items"]] == [job.id]  # no fits of their own
    for r in replicates:
        assert run_here(settings, r.id, run_bootstrap_replicate) == "succeeded"
    assert service.get(f"/v1/fits/{job.id}", headers=h).json()["progress"]["stage"] == "summarising"
    assert run_here(settings, job.id, run_fit) == "succeeded"
    done = service.get(f"/v1/fits/{job.id}", headers=h).json()
    result = done["result"]
    assert done["status"] == "succeeded" and result["estimates"] == waiting["result"]["estimates"]
    boot = result["bootstrap"]
    assert boot["replicates"] == 2 and sorted(boot["intervals"]) == sorted(result["free"])

    with sessions() as session:
        fit_row = session.get(Job, job.id)
    ensemble, trials = fit_inputs(fit_row, sessions, store)
    refits = [bootstrap_replicate(ensemble, trials, result, b, fit_options(fit_row.options)) for b in range(2)]
    for name in result["free"]:
        estimates = torch.tensor([r["theta"][name] for r in refits], dtype=torch.float64)
        assert boot["intervals"][name] == pytest.approx(
            [float(estimates.quantile(0.05)), float(estimates.quantile(0.95))]
        )
