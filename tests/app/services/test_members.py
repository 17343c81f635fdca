"""Trainings of K members (POST /v1/admin/ensembles with `members`): one parent job, the resource
the admin polls, and K child jobs that train in parallel on the `train` queue with seeds seed,
seed + 1, …; the parent joins them into one ensemble version of format irc-ensemble/2 and
registers it (aliases never move by themselves). Through real worker processes (SQLite and the
filesystem broker, the embedded setup): both members show in the progress, a cancel stops both, a
member's failure fails the training; a worker killed mid-member resumes from that member's
checkpoint; a member whose bundle is stored already is not trained again. The rows alone:
tests/app/services/test_jobs.py."""

from __future__ import annotations

import time

import pytest
from sqlalchemy import select, update

from tests.app.services.test_registry import SMALL, sessions, train, wait_training
from tests.app.shipped import DEFAULT_ALIAS, NEXT, SINGLE_MANIFEST
from tests.helpers.api import assert_problem, new_key
from tests.helpers.processes import Worker

SQLITE = pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)


@pytest.fixture
def admin_key(service, settings):
    return new_key(settings, "lab-admin", admin=True)


@pytest.fixture
def workers(tmp_path):
    started: list[Worker] = []

    def start(settings, n=1):
        for _ in range(n):
            started.append(Worker(settings, tmp_path / "worker.log"))
        return started[-n:]

    yield start
    for w in started:
        w.stop()


def member_rows(settings, parent_id):
    from app.db.orm import Job

    with sessions(settings)() as session:
        return sorted(
            session.scalars(select(Job).where(Job.parent_id == parent_id)).all(), key=lambda j: j.options["member"]
        )


def wait_until(predicate, timeout, what, log):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.25)
    raise AssertionError(f"timed out waiting for {what}\n{log.read_text()[-3000:] if log.exists() else ''}")


# -- cheap: the request ----------------------------------------------------------------------------


def test_a_training_of_k_members_is_one_parent_and_k_children(service, settings, admin_key):
    admin = {"X-API-Key": admin_key}
    r = train(service, admin_key, {"name": "firefly", "preset": "quick", "seed": 11, "overrides": SMALL})
    assert r.status_code == 202, r.text
    job = r.json()
    assert job["kind"] == "train" and job["status"] == "queued" and job["ensemble"]["version"] == NEXT
    assert job["options"]["members"] == 4 and job["options"]["seeds"] == [11, 12, 13, 14]  # the default: 4
    progress = job["progress"]
    assert (progress["members_total"], progress["members_done"], progress["stage"]) == (4, 0, "training")
    assert progress["updates"] == 0 and progress["total_updates"] == 4 * SMALL["total_updates"]
    assert [(m["member"], m["seed"], m["status"]) for m in progress["members"]] == [
        (k, 11 + k, "queued") for k in range(4)
    ]
    members = member_rows(settings, job["id"])
    assert [m.kind for m in members] == ["train-member"] * 4
    assert [m.options["config"]["seed"] for m in members] == [11, 12, 13, 14]
    assert all(m.ensemble_version == NEXT and m.lab_id == members[0].lab_id for m in members)
    # The children are not resources: the list has the training only, and a child's id is unknown.
    listed = service.get("/v1/admin/trainings", headers=admin).json()
    assert [j["id"] for j in listed["items"]] == [job["id"]]
    assert_problem(service.get(f"/v1/admin/trainings/{members[0].id}", headers=admin), 404)
    # One network keeps today's training: no children.
    single = train(service, admin_key, {"name": "firefly", "preset": "quick", "members": 1}).json()
    assert single["options"]["members"] == 1 and not member_rows(settings, single["id"])
    assert "members_total" not in (single["progress"] or {})
    # Cancelled while queued: the training and its members at once, the version failed.
    cancelled = service.post(f"/v1/admin/trainings/{job['id']}/cancel", headers=admin).json()
    assert cancelled["status"] == "cancelled"
    assert {m.status for m in member_rows(settings, job["id"])} == {"cancelled"}
    assert service.get(f"/v1/ensembles/firefly/versions/{NEXT}", headers=admin).json()["status"] == "failed"


@pytest.mark.parametrize(
    "body, field",
    [
        ({"members": 0}, "members"),
        ({"members": 17}, "members"),
        ({"members": "four"}, "members"),
        ({"members": 4, "seed": 2**31 - 2}, "seed"),  # member 3's seed would pass the largest
    ],
)
def test_members_are_validated(service, admin_key, body, field):
    problem = assert_problem(train(service, admin_key, {"name": "firefly", "preset": "quick", **body}), 422)
    assert field in [e["field"] for e in problem.get("errors", [])] + [problem.get("field")], problem
    assert service.get("/v1/admin/trainings", headers={"X-API-Key": admin_key}).json()["total"] == 0


@SQLITE
def test_a_member_whose_bundle_is_stored_is_not_trained_again(service, settings, admin_key):
    """A redelivered member (its worker died after storing its bundle) finds the bundle and is done."""
    from app.storage.keys import member_bundle_key
    from app.storage.store import LocalStore
    from models.agent.bundle import shipped_path
    from worker.train import run_member

    job = train(service, admin_key, {"name": "firefly", "preset": "quick", "members": 2, "overrides": SMALL}).json()
    store = LocalStore(settings.resolved_artifact_dir)
    key = member_bundle_key("firefly", NEXT, 0)
    store.copy_tree(shipped_path("single"), key)  # stands for the bundle the first attempt stored

    class Lease:
        owner = "nobody"

        def should_stop(self):
            raise AssertionError("a stored member must not train")

    t0 = time.monotonic()
    result = run_member(member_rows(settings, job["id"])[0], Lease(), sessions(settings), store)
    assert time.monotonic() - t0 < 5
    assert result["reused"] is True and result["bundle"] == key and result["member"] == 0
    assert result["sha256"] == SINGLE_MANIFEST["weights_sha256"]


# -- real worker processes (SQLite + the filesystem broker) ----------------------------------------


@SQLITE
@pytest.mark.integration  # real workers
def test_quick_training_of_two_members_registers_an_ensemble_version(
    service, settings, admin_key, lab_key, workers, tmp_path
):
    from app.services.registry import load_ensemble
    from app.storage.keys import members_prefix
    from app.storage.store import LocalStore

    admin, lab = {"X-API-Key": admin_key}, {"X-API-Key": lab_key}
    log = tmp_path / "worker.log"
    workers(settings, n=2)  # two workers: the members train side by side
    t0 = time.monotonic()
    job = train(
        service, admin_key, {"name": "firefly", "preset": "quick", "seed": 5, "members": 2, "overrides": SMALL}
    ).json()
    seen: list[dict] = []
    done = wait_training(
        service,
        admin_key,
        job["id"],
        lambda j: j["status"] not in ("queued", "running"),
        timeout=300,
        log=log,
        seen=seen,
    )
    print(f"two quick members and their join through two workers: {time.monotonic() - t0:.1f} s")
    assert done["status"] == "succeeded", done["error"]
    assert done["attempts"] == 1 and done["progress"]["stage"] == "registered"
    # Progress while it ran: the members' sums and each member's own progress.
    training = [j["progress"] for j in seen if j["status"] == "running" and j["progress"]["stage"] == "training"]
    assert training, [j["progress"] for j in seen]
    assert max(p["members_running"] for p in training) == 2  # in parallel
    for p in training:
        assert p["members_total"] == 2 and len(p["members"]) == 2
        assert [m["seed"] for m in p["members"]] == [5, 6]
        assert p["total_updates"] == 2 * SMALL["total_updates"]
        assert p["updates"] == sum(m.get("updates") or 0 for m in p["members"])
    stages = {m.get("stage") for p in training for m in p["members"]}
    assert "training" in stages, stages
    assert any(p["updates"] > 0 for p in training)
    assert done["progress"]["members_done"] == 2
    # The version: format 2 with both members, the set's checks, loadable with every member checked.
    new = service.get(f"/v1/ensembles/firefly/versions/{NEXT}", headers=lab).json()
    manifest = new["manifest"]
    assert new["status"] == "ready" and new["seed"] == 5 and manifest["format"] == "irc-ensemble/2"
    assert [m["seed"] for m in manifest["members"]] == manifest["training"]["seeds"] == [5, 6]
    assert done["result"]["ensemble"]["sha256"] == new["sha256"] == manifest["weights_sha256"]
    assert [m["seed"] for m in done["result"]["members"]] == [5, 6]
    assert done["result"]["training"]["updates"] == 2 * SMALL["total_updates"]
    assert {"every_member_performs", "every_component_visible"} <= set(new["metrics"]["checks"])
    assert new["passed_quality"] == new["metrics"]["passed"]
    assert manifest["world_support"]["gain_v"] == [1.0, 3.0]
    store = LocalStore(settings.resolved_artifact_dir)
    assert load_ensemble(store, new["manifest"] and f"ensembles/firefly/{NEXT}", new["sha256"]).size == 2
    assert not store.exists(members_prefix("firefly", NEXT))  # registered: the members are in the bundle
    members = member_rows(settings, job["id"])
    assert [(m.status, m.attempts, m.result["reused"]) for m in members] == [("succeeded", 1, False)] * 2
    # Aliases never move by themselves.
    assert service.get("/v1/ensembles/firefly@default", headers=lab).json()["version"] == DEFAULT_ALIAS
    assert admin  # the alias moves only when asked (tests/app/services/test_registry.py)


@SQLITE
@pytest.mark.integration  # real workers
def test_cancelling_a_running_training_stops_both_members(service, settings, admin_key, workers, tmp_path):
    from app.storage.keys import members_prefix

    admin = {"X-API-Key": admin_key}
    log = tmp_path / "worker.log"
    workers(settings, n=2)
    job = train(
        service,
        admin_key,
        {"name": "firefly", "preset": "quick", "members": 2, "overrides": {**SMALL, "total_updates": 50_000}},
    ).json()
    wait_training(
        service,
        admin_key,
        job["id"],
        lambda j: (
            j["progress"]["members_running"] == 2
            and all((m.get("updates") or 0) >= 100 for m in j["progress"]["members"])
        ),
        timeout=180,
        log=log,
    )
    assert service.post(f"/v1/admin/trainings/{job['id']}/cancel", headers=admin).json()["cancel_requested"]
    done = wait_training(service, admin_key, job["id"], lambda j: j["status"] != "running", timeout=90, log=log)
    assert done["status"] == "cancelled" and done["result"] is None
    members = member_rows(settings, job["id"])
    assert [m.status for m in members] == ["cancelled", "cancelled"]
    assert all(m.progress["updates"] < 50_000 for m in members)
    reserved = service.get(f"/v1/ensembles/firefly/versions/{NEXT}", headers=admin).json()
    assert reserved["status"] == "failed" and reserved["metrics"]["failure"]["reason"] == "cancelled"
    folder = settings.resolved_artifact_dir / members_prefix("firefly", NEXT)
    wait_until(lambda: not folder.exists(), 30, "the members' checkpoints to go", log)


@SQLITE
@pytest.mark.integration  # a real worker
def test_a_members_failure_fails_the_training_with_its_error(service, settings, admin_key, workers, tmp_path):
    from app.db.orm import Job
    from app.storage.keys import members_prefix

    admin = {"X-API-Key": admin_key}
    log = tmp_path / "worker.log"
    job = train(
        service,
        admin_key,
        {"name": "firefly", "preset": "quick", "members": 2, "overrides": {**SMALL, "total_updates": 50_000}},
    ).json()
    broken = member_rows(settings, job["id"])[1]
    with sessions(settings)() as session:  # member 1 cannot build its task: it fails on its first step
        session.execute(
            update(Job).where(Job.id == broken.id).values(options={**broken.options, "task": {"theta": "not a task"}})
        )
        session.commit()
    workers(settings, n=2)
    done = wait_training(
        service, admin_key, job["id"], lambda j: j["status"] not in ("queued", "running"), timeout=180, log=log
    )
    assert done["status"] == "failed" and done["result"] is None
    assert done["error"]["child"] == broken.id and done["error"]["detail"].startswith("member 1 failed: ")
    members = member_rows(settings, job["id"])
    assert members[1].status == "failed" and members[1].error["title"] == done["error"]["title"]
    wait_until(lambda: member_rows(settings, job["id"])[0].status == "cancelled", 60, "member 0 to stop", log)
    reserved = service.get(f"/v1/ensembles/firefly/versions/{NEXT}", headers=admin).json()
    assert reserved["status"] == "failed" and reserved["metrics"]["failure"]["reason"] == "failed"
    assert reserved["metrics"]["failure"]["detail"].startswith("member 1 failed: ")
    folder = settings.resolved_artifact_dir / members_prefix("firefly", NEXT)
    wait_until(lambda: not folder.exists(), 30, "the members' checkpoints to go", log)


@SQLITE
@pytest.mark.integration
@pytest.mark.fault  # a real worker, killed
def test_a_member_whose_worker_was_killed_resumes_from_its_checkpoint(settings, workers, tmp_path):
    from fastapi.testclient import TestClient

    from app.cli import setup_database
    from app.main import create_app
    from app.storage.keys import member_checkpoint_key

    short = settings.model_copy(update={"lease_seconds": 4.0, "heartbeat_seconds": 1.0, "reaper_interval_seconds": 0.5})
    setup_database(short)
    key = new_key(short, "lab-admin", admin=True)
    checkpoint = short.resolved_artifact_dir / member_checkpoint_key("firefly", NEXT, 0) / "checkpoint.safetensors"
    log = tmp_path / "worker.log"
    with TestClient(create_app(short, run_reaper=True)) as client:  # the API's reaper requeues
        (first,) = workers(short)
        job = train(
            client,
            key,
            {"name": "firefly", "preset": "quick", "members": 2, "overrides": {**SMALL, "total_updates": 1200}},
        ).json()
        wait_until(checkpoint.exists, 180, "member 0's first checkpoint", log)
        first.kill()
        workers(short)
        done = wait_training(
            client, key, job["id"], lambda j: j["status"] not in ("queued", "running"), timeout=400, log=log
        )
    assert done["status"] == "succeeded", done["error"]
    members = member_rows(short, job["id"])
    killed = next(m for m in members if m.attempts == 2)
    assert killed.options["member"] == 0 and killed.progress["resumed_from"] >= SMALL["checkpoint_every"]
    assert killed.result["training"]["resumed_from_updates"] == killed.progress["resumed_from"]
    assert done["result"]["training"]["updates"] == 2 * 1200


@SQLITE
def test_a_fine_tune_of_an_ensemble_starts_each_member_from_the_parents_member(service, settings):
    """Member k starts from the parent version's member k (modulo its size): the default's members."""
    import torch

    from app.storage.store import LocalStore
    from models.agent.bundle import load_bundle, shipped_path
    from tests.app.shipped import DEFAULT, DEFAULT_MANIFEST
    from worker.train import _fine_tune

    size = len(DEFAULT_MANIFEST["members"])
    store = LocalStore(settings.resolved_artifact_dir)
    network, lineage = _fine_tune(store, sessions(settings), "firefly", {"parent_version": DEFAULT}, size + 1)
    assert lineage == {
        "parent": {"name": "firefly", "version": DEFAULT, "sha256": DEFAULT_MANIFEST["weights_sha256"], "member": 1}
    }
    x = torch.randn(4, network.actor.net[0].in_features)
    assert torch.equal(network.actor(x), load_bundle(shipped_path("default")).member(1).actor(x))
    assert _fine_tune(store, sessions(settings), "firefly", {"parent_version": None}, 0) == (None, None)
