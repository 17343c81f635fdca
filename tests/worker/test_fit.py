"""The fit job's code in-process (worker/fit.py, without the worker's process): a per-subject fit
fits only its subject's trials; a report that cannot be built does not fail the fit."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from app import ingest as I
from models.agent.bundle import load_bundle
from models.data.trials import from_columns
from tests.helpers.api import new_key, upload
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
    options = {"particles": 4, "max_iterations": 1, "seed": 1, "report": False, "uncertainty": False,
               "optimizer": "adam", "starts": 1}
    group = service.post("/v1/fits", json={"dataset": two_subjects["id"], "per_subject": True, "options": options},
                         headers={"X-API-Key": lab_key}).json()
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


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
@pytest.mark.integration  # a whole (tiny) fit
def test_report_failure_does_not_fail_the_fit(service, settings, simulated_csv, monkeypatch):
    """In-process run_fit with build_report broken: the result stands, with a warning and report.error."""
    import models.report
    from app.db.session import session_factory
    from app.services import jobs as job_rows
    from app.storage.store import LocalStore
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
