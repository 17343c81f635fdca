"""Quotas per lab (app/services/quotas.py) through the API, on SQLite and PostgreSQL: 429 over the
active-jobs quota on every kind of submission (fits, per-subject groups, trainings), with nothing
kept; 507 over the stored-bytes quota on upload, with nothing stored; a lab's own limits and use
(GET /v1/quotas); an admin's overrides per lab (GET/PUT /v1/admin/labs/{lab}/quotas), audited. The
fair share of workers: tests/app/services/test_fair_share.py."""

from __future__ import annotations

import os

import numpy as np
import pytest
from sqlalchemy import func, select

from app.core.security import parse_key
from app.db.orm import AuditEvent, EnsembleVersion, IdempotencyRecord, Job
from app.services import jobs as job_rows
from tests.app.services.test_registry import SMALL
from tests.helpers.api import assert_problem, new_key, snapshot, to_csv, upload
from tests.helpers.processes import FAST

ACTIVE = 2  # this module's active-jobs quota


@pytest.fixture
def settings(tmp_path, database_url):
    from app.core.settings import Settings

    return Settings(
        home=tmp_path / "home",
        database_url=database_url,
        lease_seconds=30,
        heartbeat_seconds=1,
        reaper_interval_seconds=0.5,
        requeue_after_seconds=60,
        quota_active_jobs=ACTIVE,
        quota_retry_after_seconds=17,
    )


@pytest.fixture
def admin_key(service, settings):
    return new_key(settings, "lab-admin", admin=True)


def _sessions(settings):
    from app.db.session import session_factory

    return session_factory(settings.resolved_database_url)


def count(settings, model, *where) -> int:
    with _sessions(settings)() as session:
        return session.scalar(select(func.count()).select_from(model).where(*where))


def fit(service, key, dataset, **extra):
    headers = {"X-API-Key": key, **extra.pop("headers", {})}
    return service.post("/v1/fits", json={"dataset": dataset, "options": FAST, **extra}, headers=headers)


def folder_bytes(path) -> int:
    return sum(os.path.getsize(os.path.join(d, f)) for d, _, files in os.walk(path) for f in files)


def test_over_the_active_jobs_quota_a_fit_is_429_and_nothing_is_kept(service, settings, lab_key, simulated_csv):
    ds = upload(service, lab_key, simulated_csv).json()["id"]
    first = [fit(service, lab_key, ds) for _ in range(ACTIVE)]
    assert all(r.status_code == 202 for r in first)
    jobs, records = count(settings, Job), count(settings, IdempotencyRecord)

    r = fit(service, lab_key, ds, headers={"Idempotency-Key": "third"})
    body = assert_problem(r, 429, "over-quota")
    assert (body["quota"], body["limit"], body["used"], body["requested"]) == ("max_active_jobs", ACTIVE, ACTIVE, 1)
    assert r.headers["Retry-After"] == "17"
    assert "max_active_jobs" in body["detail"] and f"quota is {ACTIVE}" in body["detail"]
    assert count(settings, Job) == jobs and count(settings, IdempotencyRecord) == records  # nothing kept

    # A place frees (a fit cancelled): the same request, with the same key, is accepted (not replayed as 429).
    service.post(f"/v1/fits/{first[0].json()['id']}/cancel", headers={"X-API-Key": lab_key})
    assert fit(service, lab_key, ds, headers={"Idempotency-Key": "third"}).status_code == 202


def test_a_per_subject_group_counts_each_fit(service, settings, lab_key, simulated):
    cols = dict(simulated)
    cols["subject"] = np.where(np.asarray(simulated["trial"]) % 2 == 0, "m2", "m1")
    ds = upload(service, lab_key, to_csv(cols)).json()["id"]
    assert fit(service, lab_key, ds).status_code == 202
    body = assert_problem(fit(service, lab_key, ds, per_subject=True), 429, "over-quota")
    assert (body["used"], body["requested"], body["limit"]) == (1, 2, ACTIVE)
    assert count(settings, Job) == 1


def test_quotas_are_per_lab(service, settings, lab_key, other_key, simulated_csv):
    ds = upload(service, lab_key, simulated_csv).json()["id"]
    for _ in range(ACTIVE):
        assert fit(service, lab_key, ds).status_code == 202
    assert fit(service, lab_key, ds).status_code == 429
    theirs = upload(service, other_key, simulated_csv).json()["id"]
    assert fit(service, other_key, theirs).status_code == 202  # the other lab has its own


def test_a_training_is_one_active_job_and_past_the_quota_reserves_no_version(service, settings, admin_key):
    body = {"name": "firefly", "preset": "quick", "seed": 11, "members": 3, "overrides": SMALL}
    h = {"X-API-Key": admin_key}
    assert service.post("/v1/admin/ensembles", json=body, headers=h).status_code == 202  # 1 parent + 3 members
    assert service.post("/v1/admin/ensembles", json=body, headers=h).status_code == 202
    versions = count(settings, EnsembleVersion)
    refused = assert_problem(service.post("/v1/admin/ensembles", json=body, headers=h), 429, "over-quota")
    assert (refused["used"], refused["requested"]) == (ACTIVE, 1)
    assert count(settings, EnsembleVersion) == versions  # the version reservation went with the rows


def test_a_lab_reads_its_own_limits_and_use(service, settings, lab_key, simulated_csv):
    h = {"X-API-Key": lab_key}
    ds = upload(service, lab_key, simulated_csv).json()["id"]
    queued = fit(service, lab_key, ds).json()["id"]
    with _sessions(settings)() as session:
        assert job_rows.claim(session, queued, "w-1", 30) is not None
    out = service.get("/v1/quotas", headers=h).json()
    quotas = out["quotas"]
    assert out["name"] == "lab-a"
    assert quotas["max_active_jobs"] == {"limit": ACTIVE, "used": 1, "setting": ACTIVE, "override": None}
    assert quotas["max_running_jobs"] == {
        "limit": settings.quota_running_jobs,
        "used": 1,
        "setting": settings.quota_running_jobs,
        "override": None,
    }
    on_disk = folder_bytes(settings.resolved_artifact_dir / "datasets" / ds)
    assert on_disk > len(simulated_csv)  # the upload and its canonical file
    assert quotas["max_stored_bytes"]["used"] == on_disk
    assert quotas["max_stored_bytes"]["limit"] == settings.quota_stored_bytes
    # The other lab's files are not the caller's.
    other = new_key(settings, "lab-c")
    assert service.get("/v1/quotas", headers={"X-API-Key": other}).json()["quotas"]["max_stored_bytes"]["used"] == 0
    assert_problem(service.get("/v1/quotas"), 401, "unauthorized")


def test_an_admin_overrides_a_labs_quotas_and_it_is_audited(service, settings, lab_key, admin_key, simulated_csv):
    admin, h = {"X-API-Key": admin_key}, {"X-API-Key": lab_key}
    lab_id = service.get("/v1/quotas", headers=h).json()["lab"]
    ds = upload(service, lab_key, simulated_csv).json()["id"]
    for _ in range(ACTIVE):
        assert fit(service, lab_key, ds).status_code == 202
    assert fit(service, lab_key, ds).status_code == 429

    r = service.put("/v1/admin/labs/lab-a/quotas", json={"max_active_jobs": 3, "max_running_jobs": 1}, headers=admin)
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["lab"] == lab_id and out["quotas"]["max_active_jobs"] == {
        "limit": 3,
        "used": ACTIVE,
        "setting": ACTIVE,
        "override": 3,
    }
    assert out["quotas"]["max_running_jobs"]["limit"] == 1
    assert out["quotas"]["max_stored_bytes"]["override"] is None
    assert service.get(f"/v1/admin/labs/{lab_id}/quotas", headers=admin).json() == out  # by id or by name
    assert service.get("/v1/quotas", headers=h).json()["quotas"] == out["quotas"]  # the lab sees the same
    assert fit(service, lab_key, ds).status_code == 202  # the third fits now
    assert fit(service, lab_key, ds).status_code == 429

    # PUT replaces: what it leaves out takes its setting again; {} clears every override.
    out = service.put("/v1/admin/labs/lab-a/quotas", json={"max_stored_bytes": 10**9}, headers=admin).json()
    assert out["quotas"]["max_active_jobs"]["override"] is None
    assert out["quotas"]["max_running_jobs"]["limit"] == settings.quota_running_jobs
    out = service.put("/v1/admin/labs/lab-a/quotas", json={}, headers=admin).json()
    assert all(q["override"] is None for q in out["quotas"].values())

    with _sessions(settings)() as session:
        events = session.scalars(select(AuditEvent).where(AuditEvent.action == "lab.quotas").order_by(AuditEvent.id))
        events = list(events)
    assert [(e.actor, e.lab_id, e.subject) for e in events] == [(parse_key(admin_key).key_id, lab_id, lab_id)] * 3
    assert [e.detail for e in events] == [
        {"before": {}, "after": {"max_active_jobs": 3, "max_running_jobs": 1}},
        {"before": {"max_active_jobs": 3, "max_running_jobs": 1}, "after": {"max_stored_bytes": 10**9}},
        {"before": {"max_stored_bytes": 10**9}, "after": {}},
    ]


def test_the_admin_quota_routes_refuse_bad_requests(service, settings, lab_key, admin_key):
    admin = {"X-API-Key": admin_key}
    assert_problem(service.get("/v1/admin/labs/lab-a/quotas", headers={"X-API-Key": lab_key}), 403, "forbidden")
    assert_problem(
        service.put("/v1/admin/labs/lab-a/quotas", json={"max_active_jobs": 1}, headers={"X-API-Key": lab_key}),
        403,
        "forbidden",
    )
    assert_problem(service.get("/v1/admin/labs/no-such-lab/quotas", headers=admin), 404, "not-found")
    assert_problem(service.put("/v1/admin/labs/no-such-lab/quotas", json={}, headers=admin), 404, "not-found")
    for body, field in (
        ({"max_active_jobs": -1}, "max_active_jobs"),
        ({"max_running_jobs": "many"}, "max_running_jobs"),
        ({"max_stored_bytes": 2**60}, "max_stored_bytes"),
        ({"max_jobs": 3}, "max_jobs"),
    ):
        problem = assert_problem(service.put("/v1/admin/labs/lab-a/quotas", json=body, headers=admin), 422)
        assert field in problem["detail"]
    assert count(settings, AuditEvent, AuditEvent.action == "lab.quotas") == 0


def test_an_upload_past_the_stored_bytes_quota_is_507_and_stores_nothing(
    service, settings, lab_key, admin_key, simulated, simulated_csv
):
    h = {"X-API-Key": lab_key}
    ds = upload(service, lab_key, simulated_csv).json()["id"]
    used = service.get("/v1/quotas", headers=h).json()["quotas"]["max_stored_bytes"]["used"]
    service.put("/v1/admin/labs/lab-a/quotas", json={"max_stored_bytes": used + 10}, headers={"X-API-Key": admin_key})
    cols = dict(simulated)
    cols["target_x"] = [float(v) + 0.25 for v in simulated["target_x"]]
    before = snapshot(settings)
    body = assert_problem(upload(service, lab_key, to_csv(cols)), 507, "over-quota")
    assert (body["quota"], body["limit"], body["used"]) == ("max_stored_bytes", used + 10, used)
    assert body["requested"] > len(to_csv(cols))  # the upload and its canonical file
    assert "purge=true" in body["detail"]
    assert snapshot(settings) == before
    # The same content again stores nothing: it is the existing dataset, quota or not.
    again = upload(service, lab_key, simulated_csv)
    assert again.status_code == 200 and again.json()["id"] == ds
    # Purging frees the space.
    assert service.delete(f"/v1/datasets/{ds}?purge=true", headers=h).status_code == 204
    assert upload(service, lab_key, to_csv(cols)).status_code == 201


def test_soft_deleted_data_counts_until_purged(service, settings, lab_key, simulated_csv):
    h = {"X-API-Key": lab_key}
    ds = upload(service, lab_key, simulated_csv).json()["id"]
    used = service.get("/v1/quotas", headers=h).json()["quotas"]["max_stored_bytes"]["used"]
    assert service.delete(f"/v1/datasets/{ds}", headers=h).status_code == 204
    assert service.get("/v1/quotas", headers=h).json()["quotas"]["max_stored_bytes"]["used"] == used
    assert service.delete(f"/v1/datasets/{ds}?purge=true", headers=h).status_code == 204
    assert service.get("/v1/quotas", headers=h).json()["quotas"]["max_stored_bytes"]["used"] == 0


def test_stored_bytes_counts_every_file_of_a_labs_folders():
    """The quota's sum over a synthetic lab of 10 datasets and 50 fits (benchmarks/stored_bytes.py)
    is every byte written there."""
    from benchmarks.stored_bytes import main

    report = main(["--quick", "--repeats", "1"])
    assert report["files"] == 10 * 2 + 50 * 12
    assert report["bytes_counted"] == report["bytes_written"] > 0
