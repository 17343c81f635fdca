"""Real deletion (app/services/purge.py): DELETE /v1/datasets/{id}?purge=true and
DELETE /v1/fits/{id}?purge=true, on SQLite and PostgreSQL. The artifact store is listed before and
after: everything under the dataset's and its fits' folders goes, nothing else; every route answers
404 for the ids; the idempotency records naming them go; one audit row says who and when, with
counts and no data. A job holding a worker blocks the purge (409, the job cancelled) until it
lets go; a worker that writes after a purge removes what it wrote. The same through a real
worker process: test_a_purge_waits_for_a_running_fit_and_leaves_nothing."""

from __future__ import annotations

import datetime as dt
import json

import pytest
from sqlalchemy import func, select, update

from app.core.security import parse_key
from app.db.orm import AuditEvent, Dataset, IdempotencyRecord, Job
from app.storage import keys
from tests.helpers.api import assert_problem, new_key, to_csv, upload
from tests.helpers.processes import FAST, wait_for


def _sessions(settings):
    from app.db.session import session_factory

    return session_factory(settings.resolved_database_url)


def _store(settings):
    from app.storage.store import LocalStore

    return LocalStore(settings.resolved_artifact_dir)


def stored(settings) -> set[str]:
    """Every file of the artifact store but the shipped ensembles."""
    root = settings.resolved_artifact_dir
    shipped = root / "ensembles"
    return {str(p.relative_to(root)) for p in root.rglob("*") if p.is_file() and not p.is_relative_to(shipped)}


def other_content(simulated, shift: float) -> bytes:
    cols = dict(simulated)
    cols["target_x"] = [float(v) + shift for v in simulated["target_x"]]
    return to_csv(cols)


def finished_fit(service, settings, key, dataset_id, with_files=True, **headers) -> str:
    """A fit of the dataset, claimed and finished in-process (no worker) with the files a worker and
    the API would have stored under its folder: result, report, a surface, a belief table."""
    from app.services import jobs as job_rows

    r = service.post("/v1/fits", json={"dataset": dataset_id, "options": FAST}, headers={"X-API-Key": key, **headers})
    assert r.status_code == 202, r.text
    fit_id = r.json()["id"]
    with _sessions(settings)() as session:
        assert job_rows.claim(session, fit_id, "w-test", 30) is not None
        if with_files:
            store = _store(settings)
            store.put(keys.fit_result_key(fit_id), b'{"estimates": {}}')
            for name in ("report.html", "report.json", "estimates.png"):
                store.put(keys.report_key(fit_id, name), b"report " + name.encode())
            store.put(keys.surface_key(fit_id, "gain_v", "gain_w", 11, "json"), b"{}")
            store.put(keys.beliefs_key(fit_id, "parquet"), b"PAR1 table")
        assert job_rows.finish(session, fit_id, "w-test", "succeeded")
    return fit_id


def beliefs_job(settings, fit_id) -> str:
    """A beliefs job of the fit, as app/services/beliefs.py makes one (its own row, naming the fit)."""
    from app.core.ids import new_id

    with _sessions(settings)() as session:
        fit = session.get(Job, fit_id)
        job = Job(
            id=new_id(),
            kind="beliefs",
            lab_id=fit.lab_id,
            dataset_id=fit.dataset_id,
            options={"fit_id": fit_id, "particles": 8},
            status="succeeded",
        )
        session.add(job)
        session.commit()
        return job.id


def rows(settings, model, *where) -> int:
    with _sessions(settings)() as session:
        return session.scalar(select(func.count()).select_from(model).where(*where))


def audit_rows(settings, action):
    with _sessions(settings)() as session:
        return session.scalars(select(AuditEvent).where(AuditEvent.action == action)).all()


def assert_gone(service, key, dataset_id=None, fit_ids=()):
    h = {"X-API-Key": key}
    if dataset_id:
        assert_problem(service.get(f"/v1/datasets/{dataset_id}", headers=h), 404, "not-found")
        assert_problem(service.delete(f"/v1/datasets/{dataset_id}", headers=h), 404, "not-found")
        assert_problem(service.delete(f"/v1/datasets/{dataset_id}?purge=true", headers=h), 404, "not-found")
        assert service.get(f"/v1/fits?dataset={dataset_id}", headers=h).json()["total"] == 0
        ids = {d["id"] for d in service.get("/v1/datasets", headers=h).json()["items"]}
        assert dataset_id not in ids
    listed = {f["id"] for f in service.get("/v1/fits", headers=h).json()["items"]}
    for fit_id in fit_ids:
        assert fit_id not in listed
        for path in ("", "/report", "/report.json", "/report/estimates.png", "/surface", "/beliefs"):
            assert_problem(service.get(f"/v1/fits/{fit_id}{path}", headers=h), 404)
        assert_problem(service.post(f"/v1/fits/{fit_id}/cancel", headers=h), 404, "not-found")
        assert_problem(service.delete(f"/v1/fits/{fit_id}?purge=true", headers=h), 404, "not-found")
        assert_problem(service.get(f"/v1/fits/compare?ids={fit_id}", headers=h), 404, "not-found")


def test_a_dataset_purge_removes_its_rows_files_and_records_and_nothing_else(
    service, settings, lab_key, simulated, simulated_csv
):
    h = {"X-API-Key": lab_key}
    r = upload(service, lab_key, simulated_csv, **{"Idempotency-Key": "upload-1"})
    assert r.status_code == 201, r.text
    doomed = r.json()["id"]
    kept = upload(service, lab_key, other_content(simulated, 0.25)).json()["id"]
    fits = [finished_fit(service, settings, lab_key, doomed, **{"Idempotency-Key": "fit-1"})]
    fits.append(finished_fit(service, settings, lab_key, doomed, with_files=False))
    kept_fit = finished_fit(service, settings, lab_key, kept)
    derived = beliefs_job(settings, fits[0])
    before = stored(settings)
    mine = {k for k in before if k.startswith((f"datasets/{doomed}/", *(f"fits/{f}/" for f in fits)))}
    assert f"datasets/{doomed}/upload" in mine and f"datasets/{doomed}/canonical.csv" in mine
    assert f"fits/{fits[0]}/report/report.html" in mine and f"fits/{fits[0]}/beliefs.parquet" in mine
    assert rows(settings, IdempotencyRecord) == 2

    r = service.delete(f"/v1/datasets/{doomed}?purge=true", headers=h)
    assert r.status_code == 204, r.text

    assert stored(settings) == before - mine  # the other dataset's files and its fit's stay
    assert any(k.startswith(f"fits/{kept_fit}/") for k in stored(settings))
    assert not (settings.resolved_artifact_dir / "datasets" / doomed).exists()
    assert_gone(service, lab_key, doomed, fits)
    assert rows(settings, Dataset, Dataset.id == doomed) == 0
    assert rows(settings, Job, Job.dataset_id == doomed) == 0
    assert rows(settings, Job, Job.id == derived) == 0
    assert rows(settings, IdempotencyRecord) == 0  # both answers named the dataset
    assert service.get(f"/v1/datasets/{kept}", headers=h).status_code == 200
    assert service.get(f"/v1/fits/{kept_fit}", headers=h).status_code == 200
    (event,) = audit_rows(settings, "dataset.purge")
    assert (event.actor, event.subject) == (parse_key(lab_key).key_id, doomed)
    assert event.lab_id == service.get("/v1/quotas", headers=h).json()["lab"]
    assert event.detail["rows"] == {"datasets": 1, "jobs": 3, "idempotency_records": 2}
    assert event.detail["store_keys"] == len(mine)
    assert event.detail["store_bytes"] > 0
    text = json.dumps(event.detail)
    assert "trials.csv" not in text and "canonical" not in text  # counts, never the data
    # The upload's Idempotency-Key no longer replays the purged answer: the same request uploads anew.
    again = upload(service, lab_key, simulated_csv, **{"Idempotency-Key": "upload-1"})
    assert again.status_code == 201 and again.json()["id"] != doomed


def test_the_audit_row_holds_counts_only(service, settings, simulated_csv):
    key = new_key(settings, "lab-audit")
    ds = upload(service, key, simulated_csv).json()["id"]
    assert service.delete(f"/v1/datasets/{ds}?purge=true", headers={"X-API-Key": key}).status_code == 204
    (event,) = audit_rows(settings, "dataset.purge")
    assert event.actor == parse_key(key).key_id and event.subject == ds
    assert event.detail == {
        "rows": {"datasets": 1, "jobs": 0, "idempotency_records": 0},
        "store_keys": 2,
        "store_bytes": event.detail["store_bytes"],
    }


def test_a_fit_purge_removes_the_fit_its_children_and_derived_jobs_and_its_folder_only(
    service, settings, lab_key, simulated_csv
):
    from app.core.ids import new_id

    h = {"X-API-Key": lab_key}
    ds = upload(service, lab_key, simulated_csv).json()["id"]
    doomed = finished_fit(service, settings, lab_key, ds, **{"Idempotency-Key": "f"})
    kept = finished_fit(service, settings, lab_key, ds)
    derived = beliefs_job(settings, doomed)
    with _sessions(settings)() as session:  # a child job (a bootstrap replicate, say)
        fit = session.get(Job, doomed)
        child = Job(id=new_id(), kind="fit-child", parent_id=doomed, lab_id=fit.lab_id, options={}, status="succeeded")
        session.add(child)
        session.commit()
        child_id = child.id
    before = stored(settings)
    mine = {k for k in before if k.startswith(f"fits/{doomed}/")}
    assert len(mine) == 6

    assert service.delete(f"/v1/fits/{doomed}?purge=true", headers=h).status_code == 204

    assert stored(settings) == before - mine
    assert_gone(service, lab_key, None, [doomed])
    assert rows(settings, Job, Job.id.in_([doomed, derived, child_id])) == 0
    assert rows(settings, IdempotencyRecord) == 0
    assert service.get(f"/v1/datasets/{ds}", headers=h).status_code == 200  # the dataset stays
    assert service.get(f"/v1/fits/{kept}", headers=h).status_code == 200
    assert any(k.startswith(f"fits/{kept}/") for k in stored(settings))
    (event,) = audit_rows(settings, "fit.purge")
    assert event.subject == doomed
    assert event.detail["rows"] == {"datasets": 0, "jobs": 3, "idempotency_records": 1}
    assert event.detail["store_keys"] == 6


def test_another_labs_purge_is_a_404_that_removes_nothing(service, settings, lab_key, other_key, simulated_csv):
    ds = upload(service, lab_key, simulated_csv).json()["id"]
    fit = finished_fit(service, settings, lab_key, ds)
    before = stored(settings)
    for path in (f"/v1/datasets/{ds}?purge=true", f"/v1/fits/{fit}?purge=true"):
        assert_problem(service.delete(path, headers={"X-API-Key": other_key}), 404, "not-found")
    assert stored(settings) == before
    assert not audit_rows(settings, "dataset.purge") and not audit_rows(settings, "fit.purge")


def test_soft_delete_stays_the_default_and_a_soft_deleted_dataset_can_be_purged(
    service, settings, lab_key, simulated_csv
):
    h = {"X-API-Key": lab_key}
    ds = upload(service, lab_key, simulated_csv).json()["id"]
    fit = finished_fit(service, settings, lab_key, ds)
    before = stored(settings)
    assert service.delete(f"/v1/datasets/{ds}", headers=h).status_code == 204
    assert service.get(f"/v1/datasets/{ds}", headers=h).status_code == 404
    assert stored(settings) == before and rows(settings, Dataset, Dataset.id == ds) == 1  # soft: kept
    assert service.delete(f"/v1/datasets/{ds}?purge=false", headers=h).status_code == 404  # already deleted
    assert service.delete(f"/v1/datasets/{ds}?purge=true", headers=h).status_code == 204
    assert not any(ds in k or fit in k for k in stored(settings))
    assert rows(settings, Dataset, Dataset.id == ds) == 0 and rows(settings, Job, Job.id == fit) == 0


def test_a_soft_deleted_fit_is_hidden_and_can_then_be_purged(service, settings, lab_key, simulated_csv):
    h = {"X-API-Key": lab_key}
    ds = upload(service, lab_key, simulated_csv).json()["id"]
    fit = finished_fit(service, settings, lab_key, ds)
    queued = service.post("/v1/fits", json={"dataset": ds, "options": FAST}, headers=h).json()["id"]
    assert service.delete(f"/v1/fits/{fit}", headers=h).status_code == 204
    assert service.delete(f"/v1/fits/{queued}", headers=h).status_code == 204
    for fit_id in (fit, queued):
        assert_problem(service.get(f"/v1/fits/{fit_id}", headers=h), 404, "not-found")
    with _sessions(settings)() as session:
        assert session.get(Job, queued).status == "cancelled"  # a queued fit is cancelled by the delete
    assert any(k.startswith(f"fits/{fit}/") for k in stored(settings))  # soft: the files stay
    assert service.delete(f"/v1/fits/{fit}?purge=true", headers=h).status_code == 204
    assert not any(k.startswith(f"fits/{fit}/") for k in stored(settings))


def test_a_purge_waits_while_a_job_holds_a_worker_and_cancels_it(service, settings, lab_key, simulated_csv):
    """A running fit: 409 with Retry-After, the fit asked to stop, nothing deleted; a queued fit of
    the same dataset is cancelled at once. Once the worker let go the same request purges."""
    from app.services import jobs as job_rows

    h = {"X-API-Key": lab_key}
    ds = upload(service, lab_key, simulated_csv).json()["id"]
    running = service.post("/v1/fits", json={"dataset": ds, "options": FAST}, headers=h).json()["id"]
    queued = service.post("/v1/fits", json={"dataset": ds, "options": FAST}, headers=h).json()["id"]
    with _sessions(settings)() as session:
        assert job_rows.claim(session, running, "w-1", 30) is not None
    _store(settings).put(keys.fit_result_key(running), b"{}")  # a worker writes before it finishes
    before = stored(settings)

    body = assert_problem(service.delete(f"/v1/datasets/{ds}?purge=true", headers=h), 409, "purge-waits")
    assert body["jobs"] == [running] and "send the same request again" in body["detail"]
    r = service.delete(f"/v1/datasets/{ds}?purge=true", headers=h)
    assert int(r.headers["Retry-After"]) >= 1
    assert stored(settings) == before and rows(settings, Dataset, Dataset.id == ds) == 1
    with _sessions(settings)() as session:
        assert session.get(Job, running).cancel_requested and session.get(Job, running).status == "running"
        assert session.get(Job, queued).status == "cancelled"
    assert not audit_rows(settings, "dataset.purge")
    assert_problem(service.delete(f"/v1/fits/{running}?purge=true", headers=h), 409, "purge-waits")

    with _sessions(settings)() as session:  # the worker sees the flag and stops
        assert job_rows.finish(session, running, "w-1", "cancelled")
    assert service.delete(f"/v1/datasets/{ds}?purge=true", headers=h).status_code == 204
    assert not any(ds in k or running in k for k in stored(settings))
    assert_gone(service, lab_key, ds, [running, queued])


def test_a_report_being_built_blocks_the_purge_until_its_lease_ends(service, settings, lab_key, simulated_csv):
    from app.services import jobs as job_rows
    from app.services import reports

    h = {"X-API-Key": lab_key}
    ds = upload(service, lab_key, simulated_csv).json()["id"]
    fit = service.post("/v1/fits", json={"dataset": ds, "options": FAST}, headers=h).json()["id"]
    with _sessions(settings)() as session:
        assert job_rows.claim(session, fit, "w-1", 30) is not None
        assert reports.finish_with_report(session, fit, "w-1", {"report": {"state": "pending"}}, 30)
    assert_problem(service.delete(f"/v1/fits/{fit}?purge=true", headers=h), 409, "purge-waits")
    with _sessions(settings)() as session:  # the report is done: its lease given up
        assert reports.finish_report(session, fit, "w-1", {"report": {"state": "failed", "error": "x"}})
    assert service.delete(f"/v1/fits/{fit}?purge=true", headers=h).status_code == 204


def test_a_worker_that_writes_after_the_purge_removes_what_it_wrote(service, settings, lab_key, simulated_csv):
    """The one worker a purge cannot wait for: it stalled past its lease, the reaper requeued its
    job and the purge cancelled and deleted it. The worker (worker/tasks.py) then writes its result
    and finds no row to finish: it removes the fit's folder, so the purge stays a purge."""
    from app.services import jobs as job_rows
    from worker.tasks import _run_claimed

    h = {"X-API-Key": lab_key}
    ds = upload(service, lab_key, simulated_csv).json()["id"]
    fit = service.post("/v1/fits", json={"dataset": ds, "options": FAST}, headers=h).json()["id"]
    sessions, store = _sessions(settings), _store(settings)
    with sessions() as session:
        job = job_rows.claim(session, fit, "w-stalled", 30)
        session.expunge(job)

    def body(job, lease, sessions, store):
        with sessions() as session:  # the lease expires; the reaper requeues the job
            past = dt.datetime.now(dt.timezone.utc) - dt.timedelta(seconds=5)
            session.execute(update(Job).where(Job.id == job.id).values(lease_expires_at=past))
            session.commit()
            assert job_rows.reap(session, lambda kind, job_id: None, 60)["requeued"] == 1
        assert service.delete(f"/v1/datasets/{ds}?purge=true", headers=h).status_code == 204
        store.put(keys.fit_result_key(job.id), b'{"late": true}')  # the stalled worker carries on
        store.put(keys.report_key(job.id, "report.html"), b"late")
        return {"estimates": {}}

    assert _run_claimed(job, body, sessions, store, "w-stalled", 30, 1) == "lease-lost"
    assert not (settings.resolved_artifact_dir / "fits" / fit).exists()
    assert not any(fit in k or ds in k for k in stored(settings))


def test_a_surface_computed_while_its_fit_is_purged_is_not_kept(service, settings, lab_key, simulated_csv, monkeypatch):
    """GET /v1/fits/{id}/surface computes in the request and stores its result: if the fit was
    purged meanwhile, the request removes what it stored and answers 404."""
    from app.services import reports

    h = {"X-API-Key": lab_key}
    ds = upload(service, lab_key, simulated_csv).json()["id"]
    fit = finished_fit(service, settings, lab_key, ds, with_files=False)
    with _sessions(settings)() as session:  # a succeeded fit with a result the surface can read
        session.execute(update(Job).where(Job.id == fit).values(result={"estimates": {}}))
        session.commit()

    def purge_then_compute(session, store, job, x, y, n):
        assert service.delete(f"/v1/fits/{fit}?purge=true", headers=h).status_code == 204
        return {"grid": []}, b"png"

    monkeypatch.setattr(reports, "compute_surface", purge_then_compute)
    assert_problem(service.get(f"/v1/fits/{fit}/surface?format=json", headers=h), 404, "not-found")
    assert not (settings.resolved_artifact_dir / "fits" / fit).exists()


def test_purge_takes_only_a_boolean(service, lab_key, simulated_csv):
    ds = upload(service, lab_key, simulated_csv).json()["id"]
    body = assert_problem(
        service.delete(f"/v1/datasets/{ds}?purge=soon", headers={"X-API-Key": lab_key}), 422, "invalid-request"
    )
    assert "query.purge" in body["detail"]
    assert service.get(f"/v1/datasets/{ds}", headers={"X-API-Key": lab_key}).status_code == 200


# -- through a real worker process -----------------------------------------------------------------


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
@pytest.mark.integration  # a real worker process
def test_a_purge_waits_for_a_running_fit_and_leaves_nothing(service, settings, worker, tmp_path, simulated_csv):
    """A fit running in a real worker: the purge answers 409 and cancels it; the worker stops at its
    next EM iteration; the purge then removes everything, and nothing reappears after the worker
    has finished its task."""
    key = new_key(settings, "lab-p")
    h = {"X-API-Key": key}
    ds = upload(service, key, simulated_csv).json()["id"]
    slow = {**FAST, "max_iterations": 200}  # long enough to be caught running
    fit = service.post("/v1/fits", json={"dataset": ds, "options": slow}, headers=h).json()["id"]
    w = worker(settings)
    log = tmp_path / "worker.log"
    wait_for(service, key, fit, lambda j: j["status"] == "running" and j["progress"], log=log)
    assert_problem(service.delete(f"/v1/datasets/{ds}?purge=true", headers=h), 409, "purge-waits")
    wait_for(service, key, fit, lambda j: j["status"] == "cancelled", log=log)
    assert service.delete(f"/v1/datasets/{ds}?purge=true", headers=h).status_code == 204
    w.stop()  # the worker's task is over, whatever it still did
    assert not any(ds in k or fit in k for k in stored(settings))
    assert_gone(service, key, ds, [fit])


def test_a_family_of_jobs_of_the_dataset_goes_children_first(service, settings, lab_key, simulated_csv):
    """A job derived from a fit with children of its own (a recovery check and its replicates), all
    of the dataset: one purge of the dataset removes the three generations and their files."""
    from app.core.ids import new_id

    h = {"X-API-Key": lab_key}
    ds = upload(service, lab_key, simulated_csv).json()["id"]
    fit = finished_fit(service, settings, lab_key, ds)
    with _sessions(settings)() as session:
        lab_id = session.get(Job, fit).lab_id
        check = Job(id=new_id(), kind="recovery", lab_id=lab_id, dataset_id=ds, options={"fit_id": fit})
        session.add(check)
        session.flush()
        replicates = [
            Job(id=new_id(), kind="replicate", parent_id=check.id, lab_id=lab_id, dataset_id=ds, options={})
            for _ in range(2)
        ]
        session.add_all(replicates)
        session.flush()
        grandchild = Job(id=new_id(), kind="x", parent_id=replicates[0].id, lab_id=lab_id, options={})
        session.add(grandchild)
        session.commit()
        family = [check.id, *(r.id for r in replicates), grandchild.id]
    _store(settings).put(f"fits/{fit}/recoveries/{check.id}/plot.png", b"png")
    assert service.delete(f"/v1/datasets/{ds}?purge=true", headers=h).status_code == 204
    assert rows(settings, Job, Job.id.in_([fit, *family])) == 0
    assert not any(fit in k or ds in k for k in stored(settings))
    (event,) = audit_rows(settings, "dataset.purge")
    assert event.detail["rows"]["jobs"] == 5
