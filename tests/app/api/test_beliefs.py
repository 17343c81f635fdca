"""GET /v1/fits/{id}/beliefs (app/services/beliefs.py, worker/beliefs.py): the first request starts
one job per fit and answers 202 with the URL to poll; the job's table is cached under the fit's
folder and served as CSV or Parquet (one row per trial step, filtered to the trials asked for)
and, for a dataset uploaded as NWB, as the upload with the table added; a failed job is a problem
until a request retries it; unknown fits 404, unfinished ones 409, bad queries 422 naming the field.
The job runs in-process (the worker's code without its process: tests/worker/test_fit.py does the
same for fits)."""

from __future__ import annotations

import csv
import io
import json

import httpx
import numpy as np
import pytest

from app.services.beliefs import RETRY_AFTER_S
from models.inference.beliefs import BELIEF_COLUMNS
from tests.helpers.api import assert_problem, upload

PARTICLES = 16  # the service's machinery, not the science: few particles

THETA = {
    "gain_v": 1.6,
    "gain_w": 1.55,
    "proc_noise_v": 0.2,
    "proc_noise_w": 0.2,
    "obs_noise_v": 0.31,
    "obs_noise_w": 0.3,
    "goal_radius": 0.5,
    "action_cost_v": 0.1,
    "action_cost_w": 0.1,
}


@pytest.fixture
def settings(settings):
    return settings.model_copy(update={"beliefs_particles": PARTICLES})


def _fit(service, key: str, dataset: str) -> str:
    r = service.post("/v1/fits", json={"dataset": dataset, "options": {"seed": 3}}, headers={"X-API-Key": key})
    assert r.status_code == 202, r.text
    return r.json()["id"]


def _finish(settings, fit_id: str, estimates: dict | None = None) -> None:
    """Mark the fit succeeded with a result shaped like the worker's (θ̂ and its motor noise)."""
    from app.db.orm import Job
    from app.db.session import session_factory

    with session_factory(settings.resolved_database_url)() as session:
        job = session.get(Job, fit_id)
        job.status = "succeeded"
        job.result = {
            "estimates": estimates or THETA,
            "sigma_a": 0.055,
            "motor_noise": {"action_v": 0.05, "action_w": 0.06},
            "free": list(THETA),
            "fixed": {},
            "dataset": job.dataset_id,
        }
        session.commit()


def _jobs(settings, fit_id: str) -> list:
    from sqlalchemy import select

    from app.db.orm import Job
    from app.db.session import session_factory

    with session_factory(settings.resolved_database_url)() as session:
        rows = session.scalars(select(Job).where(Job.kind == "beliefs").order_by(Job.created_at)).all()
        return [
            (j.id, j.status, j.options, j.progress, j.result, j.error) for j in rows if j.options["fit_id"] == fit_id
        ]


def _run_job(settings, job_id: str) -> str:
    """The beliefs job run as the worker runs it (claim, run, finish), in this process."""
    from app.db.session import session_factory
    from app.services.jobs import claim, finish
    from app.storage.store import LocalStore
    from worker.beliefs import run_beliefs

    sessions = session_factory(settings.resolved_database_url)
    with sessions() as session:
        job = claim(session, job_id, "test-worker", 60)
        assert job is not None
        session.expunge(job)

    class Lease:
        owner = "test-worker"

        @staticmethod
        def should_stop():
            return False

    status, result, error = "succeeded", None, None
    try:
        result = run_beliefs(job, Lease, sessions, LocalStore(settings.resolved_artifact_dir))
    except Exception as e:
        status, error = "failed", {"title": type(e).__name__, "detail": str(e)}
    with sessions() as session:
        assert finish(session, job_id, "test-worker", status, result=result, error=error)
    return status


def _rows(content: bytes) -> list[dict]:
    return list(csv.DictReader(io.StringIO(content.decode())))


def _steps(simulated, *trials) -> int:
    """Rows (recorded steps) of these trials of the simulated dataset (every trial: none named)."""
    ids = np.asarray(simulated["trial"])
    return int(np.isin(ids, trials).sum()) if trials else len(ids)


@pytest.fixture
def dataset(service, lab_key, simulated_csv) -> dict:
    r = upload(service, lab_key, simulated_csv)
    assert r.status_code == 201, r.text
    return r.json()


def test_beliefs_are_computed_once_by_a_job_then_served_from_the_store(
    service, settings, lab_key, other_key, dataset, simulated
):
    import pyarrow.parquet as pq

    h = {"X-API-Key": lab_key}
    fit_id = _fit(service, lab_key, dataset["id"])
    base = f"/v1/fits/{fit_id}/beliefs"
    body = assert_problem(service.get(base + "?format=csv", headers=h), 409, "fit-not-succeeded")
    assert body["fit_status"] == "queued" and _jobs(settings, fit_id) == []
    _finish(settings, fit_id)

    first = service.get(base + "?format=csv", headers=h)
    assert first.status_code == 202, first.text
    assert first.headers["location"] == base + "?format=csv" and int(first.headers["retry-after"]) > 0
    pending = first.json()
    assert pending["status"] == "queued" and pending["fit"] == fit_id and pending["progress"] is None
    # Polled again, and in the other format: the same job, not a second one.
    again = service.get(base + "?format=parquet&trials=2", headers=h)
    assert again.status_code == 202 and again.json()["job"] == pending["job"]
    assert again.headers["location"] == base + "?format=parquet&trials=2"
    jobs = _jobs(settings, fit_id)
    assert [(j[0], j[1]) for j in jobs] == [(pending["job"], "queued")]
    assert jobs[0][2] == {"fit_id": fit_id, "particles": PARTICLES}

    assert _run_job(settings, pending["job"]) == "succeeded"
    [(_, status, _, progress, result, _)] = _jobs(settings, fit_id)
    assert status == "succeeded" and progress["phase"] == "beliefs" and progress["step"] == progress["steps"] >= 1
    assert progress["trials_done"] == progress["trials"] == dataset["n_trials"]
    assert result["rows"] == dataset["n_steps"] == _steps(simulated) and result["nwb_error"] is None
    assert (settings.resolved_artifact_dir / "fits" / fit_id / "beliefs.parquet").is_file()

    table = service.get(base + "?format=csv", headers=h)
    assert table.status_code == 200 and table.headers["content-type"].startswith("text/csv")
    assert f"fit-{fit_id}-beliefs.csv" in table.headers["content-disposition"]
    rows = _rows(table.content)
    assert list(rows[0]) == list(BELIEF_COLUMNS) and len(rows) == _steps(simulated)
    assert {int(r["trial"]) for r in rows} == set(np.unique(simulated["trial"]).tolist())
    first_steps = [float(r["spread_px"]) for r in rows if r["step"] == "0"]
    assert len(first_steps) == dataset["n_trials"] and max(first_steps) < 1e-6  # b_0: the start, no spread
    assert all(float(r["var_px"]) >= 0 and float(r["spread_v"]) >= 0 for r in rows)

    parquet = service.get(base + "?format=parquet", headers=h)
    assert parquet.status_code == 200 and parquet.headers["content-type"] == "application/vnd.apache.parquet"
    assert parquet.content[:4] == b"PAR1"
    frame = pq.read_table(io.BytesIO(parquet.content))
    assert frame.column_names == list(BELIEF_COLUMNS) and frame.num_rows == len(rows)
    assert frame.column("believed_px").to_pylist() == [float(r["believed_px"]) for r in rows]

    # Filtered: only the trials named (in the table's order), as text or Parquet.
    some = _rows(service.get(base + "?format=csv&trials=3,%201,3", headers=h).content)
    assert [int(r["trial"]) for r in some] == [1] * _steps(simulated, 1) + [3] * _steps(simulated, 3)
    assert some == [r for r in rows if r["trial"] in ("1", "3")]
    one = pq.read_table(io.BytesIO(service.get(base + "?format=parquet&trials=7", headers=h).content))
    assert set(one.column("trial").to_pylist()) == {7} and one.num_rows == _steps(simulated, 7)
    assert len(_jobs(settings, fit_id)) == 1  # cached: no request after the first made a job

    for query, field, says in (
        ("?format=csv&trials=1,,2", "trials", "without empty items"),
        ("?format=csv&trials=", "trials", "without empty items"),
        ("?format=csv&trials=999", "trials", "no trial 999"),
        ("?format=csv&trials=1,x%00y", "trials", "printable"),
        ("?format=nwb", "format", "nwb not offered"),
    ):
        bad = assert_problem(service.get(base + query, headers=h), 422, "invalid-beliefs-request")
        assert bad["field"] == field and says in bad["detail"], bad
    bad = assert_problem(service.get(base + "?format=xlsx", headers=h), 422, "invalid-request")
    assert bad["errors"][0]["field"] == "query.format"
    # Another lab's key, or a made-up id: 404 alike.
    assert_problem(service.get(base + "?format=csv", headers={"X-API-Key": other_key}), 404, "not-found")
    assert_problem(service.get("/v1/fits/" + "0" * 32 + "/beliefs", headers=h), 404, "not-found")
    assert len(_jobs(settings, fit_id)) == 1


def test_unknown_trials_are_refused_before_anything_is_computed(service, settings, lab_key, dataset):
    h = {"X-API-Key": lab_key}
    fit_id = _fit(service, lab_key, dataset["id"])
    _finish(settings, fit_id)
    bad = assert_problem(service.get(f"/v1/fits/{fit_id}/beliefs?trials=2,404", headers=h), 422)
    assert bad["field"] == "trials" and "no trial 404 among the fit's trials" in bad["detail"]
    assert _jobs(settings, fit_id) == []
    ok = service.get(f"/v1/fits/{fit_id}/beliefs?trials=2,24", headers=h)  # known ones: the job starts
    assert ok.status_code == 202 and len(_jobs(settings, fit_id)) == 1


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
def test_a_failed_job_is_a_problem_until_a_request_retries_it(service, settings, lab_key, dataset):
    h = {"X-API-Key": lab_key}
    fit_id = _fit(service, lab_key, dataset["id"])
    _finish(settings, fit_id, estimates={**THETA, "not_a_parameter": 1.0})  # θ̂ the ensemble cannot take
    base = f"/v1/fits/{fit_id}/beliefs"
    job = service.get(base + "?format=csv", headers=h).json()["job"]
    assert _run_job(settings, job) == "failed"
    [(_, _, _, _, _, error)] = _jobs(settings, fit_id)
    failed = assert_problem(service.get(base + "?format=csv", headers=h), 500, "beliefs-failed")
    assert failed["title"] == error["title"] and failed["detail"] == error["detail"] and failed["job"] == job
    assert "retry=true" in failed["retry"]
    assert_problem(service.get(base + "?format=csv", headers=h), 500)  # still the failure: no new job
    assert len(_jobs(settings, fit_id)) == 1

    retried = service.get(base + "?format=csv&retry=true", headers=h)
    assert retried.status_code == 202, retried.text
    assert retried.json()["job"] != job and retried.json()["status"] == "queued"
    assert retried.headers["location"] == base + "?format=csv"  # polling it does not retry again
    assert [j[1] for j in _jobs(settings, fit_id)] == ["failed", "queued"]
    again = service.get(base + "?format=csv&retry=true", headers=h)  # while queued: the same job
    assert again.status_code == 202 and again.json()["job"] == retried.json()["job"]


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
def test_the_client_polls_until_the_table_is_there(service, settings, lab_key, dataset, simulated):
    """Client.beliefs against the app: 202, poll (the job runs while the client waits), 200."""
    from app.client import Client

    pd = pytest.importorskip("pandas")
    fit_id = _fit(service, lab_key, dataset["id"])
    _finish(settings, fit_id)

    def forward(request: httpx.Request) -> httpx.Response:
        r = service.request(request.method, request.url.raw_path.decode(), headers=request.headers)
        return httpx.Response(r.status_code, headers=r.headers, content=r.content)

    waits = []

    def sleep(seconds: float) -> None:  # the client's wait between polls: the worker runs then
        waits.append(seconds)
        for job_id, status, *_ in _jobs(settings, fit_id):
            if status == "queued":
                _run_job(settings, job_id)

    with Client("http://irc.test", lab_key, transport=httpx.MockTransport(forward), sleep=sleep) as client:
        table = client.beliefs(fit_id)  # Parquet: pyarrow is installed
        text = client.beliefs(fit_id, format="csv")
        some = client.beliefs(fit_id, format="csv", trials=[3, 1])
    assert isinstance(table, pd.DataFrame) and list(table.columns) == list(BELIEF_COLUMNS)
    assert len(table) == _steps(simulated) and waits == [RETRY_AFTER_S]  # one wait: the server's Retry-After
    assert text.shape == table.shape and np.allclose(text["believed_px"], table["believed_px"])
    assert some["trial"].tolist() == [1] * _steps(simulated, 1) + [3] * _steps(simulated, 3)


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
def test_an_nwb_dataset_gets_its_file_back_with_the_beliefs_added(service, settings, lab_key, tmp_path):
    import h5py
    import pyarrow.parquet as pq

    from tests.app.ingest.test_nwb import NWB_METADATA, _pynwb, nwb_file
    from tests.helpers.trials import smooth_trial

    pynwb = _pynwb()
    h = {"X-API-Key": lab_key}
    content = nwb_file(tmp_path / "session.nwb", [smooth_trial(k + 1, duration=3.0, phase=k) for k in range(3)])
    r = service.post(
        "/v1/datasets",
        files={"file": ("session.nwb", content, "application/octet-stream")},
        data={"metadata": json.dumps(NWB_METADATA)},
        headers=h,
    )
    assert r.status_code == 201, r.text
    ds = r.json()
    fit_id = _fit(service, lab_key, ds["id"])
    _finish(settings, fit_id)
    base = f"/v1/fits/{fit_id}/beliefs"
    job = service.get(base + "?format=nwb", headers=h)
    assert job.status_code == 202, job.text
    assert _run_job(settings, job.json()["job"]) == "succeeded"
    assert _jobs(settings, fit_id)[0][4]["formats"] == ["csv", "parquet", "nwb"]

    got = service.get(base + "?format=nwb", headers=h)
    assert got.status_code == 200 and got.headers["content-type"] == "application/x-nwb"
    table = pq.read_table(io.BytesIO(service.get(base + "?format=parquet", headers=h).content))
    with h5py.File(io.BytesIO(got.content), "r") as f, pynwb.NWBHDF5IO(file=f, mode="r", load_namespaces=True) as nio:
        nwb = nio.read()
        assert set(nwb.processing) == {"behavior", "irc_beliefs"}  # the upload's own, and ours
        beliefs = nwb.processing["irc_beliefs"]["beliefs"]
        assert list(beliefs.colnames) == list(BELIEF_COLUMNS) and len(beliefs) == ds["n_steps"] == table.num_rows
        assert beliefs["trial"][:].tolist() == table.column("trial").to_pylist()
        assert np.allclose(beliefs["believed_px"][:], table.column("believed_px").to_numpy())
        assert "forward speed" in beliefs["believed_v"].description
        assert len(nwb.trials) == 3  # the upload's trials table is still there
    bad = assert_problem(service.get(base + "?format=nwb&trials=0", headers=h), 422, "invalid-beliefs-request")
    assert bad["field"] == "trials"


def test_two_requests_racing_to_start_the_job_share_one(service, settings, lab_key, dataset, monkeypatch):
    """Both read "no job yet"; the one that inserts second gets the first one's row (the job's id
    follows from the fit), so the fit still has one job."""
    from app.services import beliefs as service_beliefs

    fit_id = _fit(service, lab_key, dataset["id"])
    _finish(settings, fit_id)
    from app.db.orm import Job

    state = service.app.state
    with state.sessions() as session:
        lab_id = session.get(Job, fit_id).lab_id
    real_submit = service_beliefs.job_rows.submit
    first: list = []

    def ask(session):
        return service_beliefs.beliefs(
            session, state.store, state.celery, lab_id, fit_id, "csv", None, False, PARTICLES, 3
        )

    def submit_after_another(*args, **kwargs):
        monkeypatch.setattr(service_beliefs.job_rows, "submit", real_submit)
        with state.sessions() as other:  # another request gets there first, between our read and write
            first.append(ask(other))
        return real_submit(*args, **kwargs)

    monkeypatch.setattr(service_beliefs.job_rows, "submit", submit_after_another)
    with state.sessions() as session:
        second = ask(session)
    assert isinstance(second, service_beliefs.Pending) and second.job_id == first[0].job_id
    assert [j[0] for j in _jobs(settings, fit_id)] == [second.job_id]


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
def test_a_job_asked_to_stop_stops_before_it_stores_anything(service, settings, lab_key, dataset):
    from app.db.session import session_factory
    from app.services.jobs import claim
    from app.storage.store import LocalStore
    from worker.beliefs import BeliefsCancelled, run_beliefs

    fit_id = _fit(service, lab_key, dataset["id"])
    _finish(settings, fit_id)
    job_id = service.get(f"/v1/fits/{fit_id}/beliefs", headers={"X-API-Key": lab_key}).json()["job"]
    sessions = session_factory(settings.resolved_database_url)
    with sessions() as session:
        job = claim(session, job_id, "test-worker", 60)
        session.expunge(job)

    class Cancelled:
        owner = "test-worker"

        @staticmethod
        def should_stop():
            return True

    with pytest.raises(BeliefsCancelled):
        run_beliefs(job, Cancelled, sessions, LocalStore(settings.resolved_artifact_dir))
    assert not (settings.resolved_artifact_dir / "fits" / fit_id / "beliefs.parquet").exists()
