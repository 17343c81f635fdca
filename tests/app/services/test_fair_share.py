"""The running-jobs quota as a fair share of the workers (app/services/jobs.py claim, ring_waiting,
reap; app/services/quotas.py), on SQLite and PostgreSQL: a lab at its running quota keeps its
further jobs queued (not failed, no attempt spent) while another lab under its quota has work
waiting, so that lab gets a worker before the first lab's backlog drains; with nobody else waiting
a lab may use every idle worker; a place that frees goes to a job kept waiting, rung by the
worker that freed it or by the reaper. Then the same with two real worker processes."""

from __future__ import annotations

import datetime as dt

import pytest
from sqlalchemy import select, update

from app.db.orm import Job
from app.services import jobs as job_rows
from app.services import quotas
from tests.helpers.api import new_key, upload
from tests.helpers.processes import FAST, Worker, wait_for

RUNNING = 2  # this module's running-jobs quota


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
        quota_running_jobs=RUNNING,
    )


def _sessions(settings):
    from app.db.session import session_factory

    return session_factory(settings.resolved_database_url)


class Bell:
    def __init__(self):
        self.rung: list[str] = []

    def __call__(self, kind, job_id):
        self.rung.append(job_id)


def submit(service, key, dataset, n) -> list[str]:
    ids = []
    for _ in range(n):
        r = service.post("/v1/fits", json={"dataset": dataset, "options": FAST}, headers={"X-API-Key": key})
        assert r.status_code == 202, r.text
        ids.append(r.json()["id"])
    return ids


@pytest.fixture
def two_labs(service, settings, simulated_csv):
    """Lab A with 5 queued fits, then lab B with 1: (A's ids, B's ids, A's key, B's key)."""
    a, b = new_key(settings, "lab-a"), new_key(settings, "lab-b")
    a_ids = submit(service, a, upload(service, a, simulated_csv).json()["id"], 5)
    b_ids = submit(service, b, upload(service, b, simulated_csv).json()["id"], 1)
    return a_ids, b_ids, a, b


def claim(settings, job_id, owner):
    with _sessions(settings)() as session:
        return job_rows.claim(session, job_id, owner, 30, quotas.policy(settings))


def row(settings, job_id) -> Job:
    with _sessions(settings)() as session:
        return session.get(Job, job_id)


def test_a_lab_at_its_quota_waits_while_another_lab_waits_and_that_lab_gets_a_worker_first(settings, two_labs):
    a_ids, (b1,), _, _ = two_labs
    # Workers take the broker's messages in order: A's five, then B's one.
    won = {job_id: claim(settings, job_id, f"w-{i}") is not None for i, job_id in enumerate([*a_ids, b1])}
    assert [won[j] for j in a_ids] == [True] * RUNNING + [False] * (5 - RUNNING)
    assert won[b1]  # B got a worker while three of A's still wait
    for job_id in a_ids[RUNNING:]:
        waiting = row(settings, job_id)
        # Kept queued, not failed; no attempt spent; marked unrung, to be rung when a place frees.
        assert (waiting.status, waiting.attempts, waiting.enqueued_at) == ("queued", 0, None)


def test_nothing_is_rung_for_a_lab_at_its_quota_while_others_wait_and_all_once_nobody_does(settings, two_labs):
    a_ids, (b1,), _, _ = two_labs
    for i, job_id in enumerate(a_ids):
        claim(settings, job_id, f"w-{i}")
    bell = Bell()
    with _sessions(settings)() as session:
        assert job_rows.ring_waiting(session, bell, quotas.policy(settings)) == 0  # B's fit still waits
        counts = job_rows.reap(session, bell, 60, quotas.policy(settings))
    assert bell.rung == [] and counts["reenqueued"] == 0  # the reaper does not ring them round after round
    assert claim(settings, b1, "w-b") is not None
    with _sessions(settings)() as session:  # nobody else waits: idle workers serve lab A
        assert job_rows.ring_waiting(session, bell, quotas.policy(settings)) == 5 - RUNNING
    assert bell.rung == a_ids[RUNNING:]
    assert all(claim(settings, job_id, f"w-{job_id}") is not None for job_id in a_ids[RUNNING:])


def test_with_nobody_else_waiting_a_lab_uses_every_idle_worker(service, settings, simulated_csv):
    key = new_key(settings, "lab-alone")
    ids = submit(service, key, upload(service, key, simulated_csv).json()["id"], RUNNING + 2)
    assert all(claim(settings, job_id, f"w-{i}") is not None for i, job_id in enumerate(ids))


def test_a_freed_place_goes_to_the_oldest_job_kept_waiting(service, settings, two_labs, simulated_csv):
    a_ids, (b1,), _, b_key = two_labs
    for i, job_id in enumerate(a_ids):
        claim(settings, job_id, f"w-{i}")
    b2 = submit(service, b_key, row(settings, b1).dataset_id, 1)[0]  # B keeps work waiting
    assert claim(settings, b1, "w-b") is not None
    with _sessions(settings)() as session:
        assert job_rows.finish(session, a_ids[0], "w-0", "succeeded")  # one of A's places frees
        bell = Bell()
        assert job_rows.ring_waiting(session, bell, quotas.policy(settings)) == 1
    assert bell.rung == [a_ids[RUNNING]]  # one place: A's oldest waiting job, not all of them
    assert claim(settings, a_ids[RUNNING], "w-a") is not None
    assert claim(settings, a_ids[RUNNING + 1], "w-a2") is None  # A is at its quota again, B2 waits
    assert claim(settings, b2, "w-b2") is not None


def test_the_reaper_rings_a_waiting_job_once_a_place_frees(settings, two_labs):
    a_ids, (b1,), _, _ = two_labs
    for i, job_id in enumerate(a_ids):
        claim(settings, job_id, f"w-{i}")
    with _sessions(settings)() as session:
        assert job_rows.finish(session, a_ids[1], "w-1", "failed")
        bell = Bell()
        counts = job_rows.reap(session, bell, 60, quotas.policy(settings))
    # One of A's waiting jobs, for the one free place (B's fit was rung at submit, not long ago).
    assert bell.rung == [a_ids[RUNNING]] and counts["reenqueued"] == 1
    assert row(settings, b1).status == "queued"


def test_an_admins_override_is_the_labs_share(service, settings, two_labs, simulated_csv):
    a_ids, (b1,), a_key, _ = two_labs
    admin = new_key(settings, "lab-admin", admin=True)
    r = service.put("/v1/admin/labs/lab-a/quotas", json={"max_running_jobs": 1}, headers={"X-API-Key": admin})
    assert r.status_code == 200, r.text
    won = [claim(settings, job_id, f"w-{i}") is not None for i, job_id in enumerate(a_ids)]
    assert won == [True, False, False, False, False]
    used = service.get("/v1/quotas", headers={"X-API-Key": a_key}).json()["quotas"]["max_running_jobs"]
    assert (used["limit"], used["used"]) == (1, 1)


def test_a_dead_workers_lease_holds_no_place(settings, two_labs):
    """A running job whose lease expired holds no worker: its lab's place counts as free."""
    a_ids, _, _, _ = two_labs
    claim(settings, a_ids[0], "w-0")
    claim(settings, a_ids[1], "w-1")
    with _sessions(settings)() as session:
        past = dt.datetime.now(dt.timezone.utc) - dt.timedelta(seconds=1)
        session.execute(update(Job).where(Job.id == a_ids[0]).values(lease_expires_at=past))
        session.commit()
    assert claim(settings, a_ids[2], "w-2") is not None


# -- two real worker processes -----------------------------------------------------------------


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
@pytest.mark.integration  # real worker processes
def test_two_labs_submitting_at_once_both_make_progress_with_real_workers(service, settings, tmp_path, simulated_csv):
    """Two worker processes; lab A (running quota 1) submits three fits, then lab B one. Without
    the share B's fit would start only once A's third had (first in, first out); with it B's starts
    while A's backlog waits, A's waiting fits run as places free (rung by the worker that freed
    one), and every fit succeeds on its first attempt (waiting spends none)."""
    a, b = new_key(settings, "lab-a"), new_key(settings, "lab-b")
    admin = new_key(settings, "lab-admin", admin=True)
    r = service.put("/v1/admin/labs/lab-a/quotas", json={"max_running_jobs": 1}, headers={"X-API-Key": admin})
    assert r.status_code == 200
    a_ids = submit(service, a, upload(service, a, simulated_csv).json()["id"], 3)
    (b1,) = submit(service, b, upload(service, b, simulated_csv).json()["id"], 1)
    log = tmp_path / "worker.log"
    workers = [Worker(settings, log), Worker(settings, log)]
    try:
        done = {
            job_id: wait_for(service, key, job_id, lambda j: j["status"] in ("succeeded", "failed"), 300, log)
            for key, job_id in [(a, i) for i in a_ids] + [(b, b1)]
        }
    finally:
        for w in workers:
            w.stop()
    assert {j["status"] for j in done.values()} == {"succeeded"}, [j["error"] for j in done.values()]
    assert all(j["attempts"] == 1 for j in done.values())
    started = {job_id: dt.datetime.fromisoformat(j["started_at"]) for job_id, j in done.items()}
    assert started[b1] < max(started[i] for i in a_ids)  # B got a worker before A's backlog drained
    with _sessions(settings)() as session:
        assert session.scalar(select(Job.status).where(Job.id == b1)) == "succeeded"
