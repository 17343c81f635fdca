"""The registry's write side: the shipped ensembles registered on first start (firefly:1 the single
network, firefly:2 the default of K networks, idempotently, an existing deployment keeping its
firefly:1), admin-only training jobs (POST /v1/admin/ensembles) through a real worker, the new
version with its metrics and lineage, aliases that move only when asked (audited, refused for a
version that failed its quality checks unless forced), a training worker killed mid-job that
resumes from its checkpoint, and a tampered bundle refused at load. Trainings of K members (a
parent job and K child jobs): tests/app/services/test_members.py.

The cheap tests run on SQLite and PostgreSQL; those with a real worker process on SQLite (the
embedded setup) to keep the file's runtime short.
"""

from __future__ import annotations

import dataclasses
import time

import pytest
import torch
from sqlalchemy import select

from tests.app.shipped import DEFAULT, DEFAULT_ALIAS, DEFAULT_MANIFEST, NEXT, SINGLE, SINGLE_MANIFEST
from tests.helpers.api import assert_problem, new_key, upload
from tests.helpers.processes import Worker

# A training small enough for a test (a few seconds of updates on one core), still the full path:
# warm start, TD3 updates, evaluations, checkpoints, quality checks, bundle.
SMALL = {
    "n_envs": 32,
    "total_updates": 400,
    "bc_updates": 300,
    "critic_warmup_updates": 100,
    "eval_every": 100,
    "eval_episodes": 64,
    "checkpoint_every": 100,
}
SQLITE = pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)


@pytest.fixture
def admin_key(service, settings):
    return new_key(settings, "lab-admin", admin=True)


@pytest.fixture
def workers(tmp_path):
    started: list[Worker] = []

    def start(settings):
        w = Worker(settings, tmp_path / "worker.log")
        started.append(w)
        return w

    yield start
    for w in started:
        w.stop()


def sessions(settings):
    from app.db.session import session_factory

    return session_factory(settings.resolved_database_url)


def train(client, key, body: dict, **headers):
    return client.post("/v1/admin/ensembles", json=body, headers={"X-API-Key": key, **headers})


def wait_training(client, key, job_id, predicate, timeout=180, log=None, seen: list | None = None):
    """Poll the training job until predicate(job); every snapshot goes into `seen`."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = client.get(f"/v1/admin/trainings/{job_id}", headers={"X-API-Key": key}).json()
        if seen is not None:
            seen.append(job)
        if predicate(job):
            return job
        time.sleep(0.25)
    text = log.read_text()[-3000:] if log is not None and log.exists() else ""
    raise AssertionError(
        f"training {job_id} never reached the state; last: {job['status']} {job.get('progress')} "
        f"{job.get('error')}\n{text}"
    )


def register_copy_of_shipped(settings, version: int, shipped: str = "single", **fields) -> None:
    """firefly:<version> as a copy of a shipped bundle, registered directly (no training)."""
    from app.db.orm import EnsembleVersion
    from app.storage.keys import bundle_key
    from app.storage.store import LocalStore
    from models.agent.bundle import read_manifest, shipped_path

    manifest = read_manifest(shipped_path(shipped))
    key = bundle_key("firefly", version)
    LocalStore(settings.resolved_artifact_dir).copy_tree(shipped_path(shipped), key)
    values = dict(
        name="firefly",
        version=version,
        task="firefly/1",
        status="ready",
        sha256=manifest["weights_sha256"],
        manifest=manifest,
        metrics=manifest["metrics"],
        location=key,
        passed_quality=True,
        created_by="test",
    )
    with sessions(settings)() as session:
        session.add(EnsembleVersion(**{**values, **fields}))
        session.commit()


def audit_rows(settings, alias="default"):
    from app.db.orm import AliasAudit

    with sessions(settings)() as session:
        return session.scalars(select(AliasAudit).where(AliasAudit.alias == alias).order_by(AliasAudit.id)).all()


# -- cheap: both databases ----------------------------------------------------------------------


def test_admin_routes_refuse_lab_keys(service, lab_key, admin_key):
    routes = [
        ("post", "/v1/admin/ensembles", {"name": "firefly", "preset": "quick"}),
        ("get", "/v1/admin/trainings", None),
        ("get", "/v1/admin/trainings/0123456789abcdef0123456789abcdef", None),
        ("post", "/v1/admin/trainings/0123456789abcdef0123456789abcdef/cancel", None),
        ("post", "/v1/admin/ensembles/firefly/aliases/default", {"version": 1}),
    ]
    for method, path, body in routes:
        kwargs = {"json": body} if body is not None else {}
        assert_problem(getattr(service, method)(path, **kwargs), 401)
        assert_problem(getattr(service, method)(path, headers={"X-API-Key": lab_key}, **kwargs), 403, "forbidden")
    # Nothing was created by the refused calls, and the admin key passes the same gate.
    assert service.get("/v1/admin/trainings", headers={"X-API-Key": admin_key}).json()["total"] == 0
    assert (
        service.get("/v1/ensembles/firefly@default", headers={"X-API-Key": lab_key}).json()["version"] == DEFAULT_ALIAS
    )


# -- the shipped ensembles ------------------------------------------------------------------------


def _registry(settings):
    from app.db.orm import AliasAudit, EnsembleAlias, EnsembleVersion

    with sessions(settings)() as session:
        versions = [
            (v.version, v.sha256, v.created_by, v.location)
            for v in session.scalars(select(EnsembleVersion).order_by(EnsembleVersion.version))
        ]
        aliases = {a.alias: a.version for a in session.scalars(select(EnsembleAlias))}
        audit = [
            (a.from_version, a.to_version, a.forced, a.actor)
            for a in session.scalars(select(AliasAudit).order_by(AliasAudit.id))
        ]
    return versions, aliases, audit


def test_first_start_registers_the_single_network_and_the_default_ensemble(service, settings):
    """firefly:1 the single network, firefly:2 the K networks (its sha256 the set's digest), the
    alias at 2 only because its checks passed; starting again changes nothing."""
    from app.cli import setup_database
    from app.services.registry import load_ensemble
    from app.storage.store import LocalStore

    versions, aliases, audit = _registry(settings)
    assert [(v, sha, by) for v, sha, by, _ in versions] == [
        (SINGLE, SINGLE_MANIFEST["weights_sha256"], "shipped"),
        (DEFAULT, DEFAULT_MANIFEST["weights_sha256"], "shipped"),
    ]
    assert aliases == {"default": DEFAULT_ALIAS}
    moved = [(SINGLE, DEFAULT, False, "shipped")] if DEFAULT_ALIAS == DEFAULT else []
    assert audit == [(None, SINGLE, False, "shipped"), *moved]
    store = LocalStore(settings.resolved_artifact_dir)
    ensemble = load_ensemble(store, versions[1][3], versions[1][1])  # every member sha256-checked
    assert ensemble.size == len(DEFAULT_MANIFEST["members"]) >= 2
    assert "registered; firefly@default is firefly:" in setup_database(settings)
    assert _registry(settings) == (versions, aliases, audit)


def _fresh(settings, tmp_path, name):
    """A database migrated but with nothing registered, and its store."""
    from app.db.migrate import upgrade
    from app.storage.store import LocalStore

    if settings.resolved_database_url.startswith("sqlite"):
        s = settings.model_copy(
            update={
                "database_url": f"sqlite:///{tmp_path / (name + '.db')}",
                "artifact_dir": tmp_path / f"{name}-artifacts",
            }
        )
    else:  # the session's PostgreSQL database, emptied
        from sqlalchemy import text

        from app.db.session import engine_for

        with engine_for(settings.resolved_database_url).begin() as conn:
            conn.execute(
                text(
                    "TRUNCATE ensemble_alias_audit, ensemble_aliases, ensemble_versions, idempotency_keys, "
                    "jobs, datasets, api_keys, labs CASCADE"
                )
            )
        s = settings.model_copy(update={"artifact_dir": tmp_path / f"{name}-artifacts"})
    upgrade(s.resolved_database_url)
    return s, LocalStore(s.resolved_artifact_dir)


def _failing_copy(tmp_path):
    """The shipped default with its checks marked failed (a copy: the weights are the same)."""
    import json
    import shutil

    from models.agent.bundle import shipped_path

    folder = tmp_path / "failing-default"
    shutil.copytree(shipped_path("default"), folder)
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["metrics"]["passed"] = False
    (folder / "manifest.json").write_text(json.dumps(manifest))
    return folder


def test_an_existing_deployment_keeps_firefly_1_and_gets_the_default_next(settings, tmp_path):
    """A deployment that registered the single network as firefly:1 (and trained firefly:2 since)
    gets the default as the next number, the alias moving to it because its checks passed; a
    default that failed its checks is registered without moving the alias."""
    from app.services.registry import register_shipped
    from models.agent.bundle import shipped_path

    for passed in (True, False):
        s, store = _fresh(settings, tmp_path, f"old-{passed}")
        with sessions(s)() as session:  # what the old service registered on its first start
            register_shipped(session, store, [shipped_path("single")])
        register_copy_of_shipped(s, 2, status="failed", sha256=None, manifest=None, location=None)  # a training
        default = shipped_path("default") if passed else _failing_copy(tmp_path)
        with sessions(s)() as session:
            rows = register_shipped(session, store, [shipped_path("single"), default])
            again = register_shipped(session, store, [shipped_path("single"), default])
        assert [r.version for r in rows] == [r.version for r in again] == [1, 3]
        versions, aliases, audit = _registry(s)
        assert [v for v, *_ in versions] == [1, 2, 3] and versions[2][2] == "shipped"
        assert aliases == {"default": 3 if passed else 1}
        assert audit == [(None, 1, False, "shipped")] + ([(1, 3, False, "shipped")] if passed else [])


def test_the_shipped_default_does_not_take_an_alias_an_admin_moved(settings, tmp_path):
    from app.services import registry
    from models.agent.bundle import shipped_path

    s, store = _fresh(settings, tmp_path, "moved")
    with sessions(s)() as session:
        registry.register_shipped(session, store, [shipped_path("single")])
    register_copy_of_shipped(s, 2)  # an admin's trained version, and the alias moved to it
    with sessions(s)() as session:
        registry.move_alias(session, "firefly", "default", 2, force=False, actor="admin")
        registry.register_shipped(session, store, [shipped_path("single"), shipped_path("default")])
    _, aliases, audit = _registry(s)
    assert aliases == {"default": 2} and audit[-1] == (1, 2, False, "admin")


def test_a_fresh_deployment_whose_default_failed_its_checks_points_at_the_single_network(settings, tmp_path):
    from app.services.registry import register_shipped
    from models.agent.bundle import shipped_path

    s, store = _fresh(settings, tmp_path, "failing")
    with sessions(s)() as session:
        register_shipped(session, store, [shipped_path("single"), _failing_copy(tmp_path)])
    versions, aliases, audit = _registry(s)
    assert [v for v, *_ in versions] == [1, 2] and aliases == {"default": 1}
    assert audit == [(None, 1, False, "shipped")]


@pytest.mark.parametrize(
    "body, status, field",
    [
        ({"preset": "huge"}, 422, "preset"),
        ({"overrides": {"total_updates": 0}}, 422, "overrides.total_updates"),
        ({"overrides": {"gamma": 0.5}}, 422, "overrides.gamma"),  # the discount belongs to the task
        ({"overrides": {"actor_hidden": [4096]}}, 422, "overrides.actor_hidden.0"),
        ({"prior": {"gain_v": [2.0, 1.0]}}, 422, "prior.gain_v"),
        ({"prior": {"obs_noise_v": [0.0, 1.0]}}, 422, "prior.obs_noise_v"),  # log-uniform: must stay positive
        ({"prior": {"no_such": [0.0, 1.0]}}, 422, "prior.no_such"),
        ({"world": {"dt": 0}}, 422, "world.dt"),
        ({"world": {"friction": 1.0}}, 422, "world.friction"),
        ({"name": "Not A Name"}, 422, "name"),
        ({"parent_version": 99}, 404, "parent_version"),
        ({"parent_version": 1, "overrides": {"actor_hidden": [64, 64]}}, 422, "overrides.actor_hidden"),
    ],
)
def test_training_requests_are_validated(service, admin_key, body, status, field):
    problem = assert_problem(train(service, admin_key, {"name": "firefly", **body}), status)
    fields = [e["field"] for e in problem.get("errors", [])] + [problem.get("field")]
    assert field in fields, problem
    assert service.get("/v1/admin/trainings", headers={"X-API-Key": admin_key}).json()["total"] == 0


def test_overrides_are_real_train_config_fields():
    from app.schemas.trainings import TrainOverridesIn
    from models.agent.td3 import PRESETS, TrainConfig

    assert set(TrainOverridesIn.model_fields) <= {f.name for f in dataclasses.fields(TrainConfig)}
    assert {"gamma", "seed", "device", "threads"}.isdisjoint(TrainOverridesIn.model_fields)
    from app.schemas.trainings import TrainingCreate

    assert set(TrainingCreate.model_fields["preset"].annotation.__args__) == set(PRESETS)


def test_training_reserves_the_next_version_with_its_job(service, settings, admin_key, lab_key):
    admin = {"X-API-Key": admin_key}
    body = {
        "name": "firefly",
        "preset": "quick",
        "overrides": {"total_updates": 500},
        "seed": 7,
        "prior": {"goal_radius": [0.4, 0.9]},
        "world": {"gain_v": 2.5},
        "members": 1,
    }
    r = train(service, admin_key, body, **{"Idempotency-Key": "t-1"})
    assert r.status_code == 202, r.text
    job = r.json()
    assert r.headers["location"] == f"/v1/admin/trainings/{job['id']}" == job["links"]["self"]
    assert job["kind"] == "train" and job["status"] == "queued" and job["attempts"] == 0
    assert job["ensemble"] == {"ref": f"firefly:{NEXT}", "name": "firefly", "version": NEXT, "sha256": None}
    assert job["options"]["members"] == 1 and "seeds" not in job["options"]
    config, task = job["options"]["config"], job["options"]["task"]
    assert config["total_updates"] == 500 and config["seed"] == 7 and config["n_envs"] == 64  # quick preset
    assert task["world"]["gain_v"] == 2.5
    radius = next(c for c in task["theta"] if c["name"] == "goal_radius")
    assert (radius["low"], radius["high"]) == (0.4, 0.9)
    # A retry with the same Idempotency-Key answers the same job and reserves nothing more.
    again = train(service, admin_key, body, **{"Idempotency-Key": "t-1"})
    assert again.status_code == 202 and again.json()["id"] == job["id"]
    # The version is reserved in the registry for everyone to see, as "training", and not usable.
    versions = service.get("/v1/ensembles/firefly/versions", headers={"X-API-Key": lab_key}).json()
    assert [(v["version"], v["status"]) for v in versions] == [(1, "ready"), (2, "ready"), (NEXT, "training")]
    assert versions[-1]["seed"] == 7 and versions[-1]["created_by"] == admin_key.split("_")[1]
    from app.db.orm import EnsembleVersion, Job

    with sessions(settings)() as session:
        row = session.scalar(select(EnsembleVersion).where(EnsembleVersion.version == NEXT))
        assert row.job_id == job["id"] and row.training_config == config
        assert session.get(Job, job["id"]).kind == "train"
        assert not session.scalars(select(Job).where(Job.parent_id == job["id"])).all()  # one network: no members
    # The next request gets the next number; the list shows both, newest first.
    second = train(service, admin_key, {"name": "firefly", "preset": "quick", "parent_version": SINGLE}).json()
    assert second["ensemble"]["version"] == NEXT + 1
    assert second["options"]["config"]["actor_hidden"] == [256, 256]  # a fine-tune keeps the parent's architecture
    listed = service.get("/v1/admin/trainings", headers=admin).json()
    assert [j["id"] for j in listed["items"]] == [second["id"], job["id"]] and listed["total"] == 2
    # Cancelled while queued: the job at once, its version becomes failed with the reason.
    cancelled = service.post(f"/v1/admin/trainings/{job['id']}/cancel", headers=admin).json()
    assert cancelled["status"] == "cancelled"
    reserved = service.get(f"/v1/ensembles/firefly/versions/{NEXT}", headers=admin).json()
    assert reserved["status"] == "failed" and reserved["metrics"]["failure"]["reason"] == "cancelled"
    # Another lab's admin does not see this lab's trainings.
    other_admin = {"X-API-Key": new_key(settings, "lab-other", admin=True)}
    assert_problem(service.get(f"/v1/admin/trainings/{job['id']}", headers=other_admin), 404)


def test_alias_moves_only_when_asked_with_an_audit_row(service, settings, admin_key, lab_key):
    admin, lab = {"X-API-Key": admin_key}, {"X-API-Key": lab_key}
    good, bad, busy = NEXT, NEXT + 1, NEXT + 2
    shipped_trail = [(a.from_version, a.to_version, a.forced, a.actor) for a in audit_rows(settings)]
    register_copy_of_shipped(settings, good)
    register_copy_of_shipped(settings, bad, passed_quality=False)
    register_copy_of_shipped(settings, busy, status="training", sha256=None, manifest=None, metrics=None)
    url = "/v1/admin/ensembles/firefly/aliases/default"
    # registering moves nothing
    assert service.get("/v1/ensembles/firefly@default", headers=lab).json()["version"] == DEFAULT_ALIAS
    moved = service.post(url, json={"version": good}, headers=admin)
    assert moved.status_code == 200, moved.text
    assert moved.json() | {"at": None} == {
        "name": "firefly",
        "alias": "default",
        "version": good,
        "previous_version": DEFAULT_ALIAS,
        "forced": False,
        "moved": True,
        "actor": admin_key.split("_")[1],
        "at": None,
    }
    assert service.get("/v1/ensembles/firefly@default", headers=lab).json()["version"] == good
    # A version that failed its quality checks: refused, unless forced (and the audit says so).
    refused = assert_problem(service.post(url, json={"version": bad}, headers=admin), 409, "quality-checks-failed")
    assert "force" in refused["detail"]
    assert service.get("/v1/ensembles/firefly@default", headers=lab).json()["version"] == good
    assert service.post(url, json={"version": bad, "force": True}, headers=admin).json()["forced"] is True
    assert_problem(service.post(url, json={"version": busy}, headers=admin), 409, "ensemble-not-ready")
    assert_problem(service.post(url, json={"version": 99}, headers=admin), 404, "unknown-ensemble")
    assert_problem(service.post("/v1/admin/ensembles/firefly/aliases/Bad!", json={"version": good}, headers=admin), 422)
    # Moving to where it already points changes nothing and audits nothing.
    same = service.post(url, json={"version": bad, "force": True}, headers=admin).json()
    assert same["moved"] is False and same["version"] == bad
    trail = [(a.from_version, a.to_version, a.forced, a.actor) for a in audit_rows(settings)]
    key_id = admin_key.split("_")[1]
    assert trail == shipped_trail + [(DEFAULT_ALIAS, good, False, key_id), (good, bad, True, key_id)]
    # A new alias is created by the same call; versions themselves never change.
    assert (
        service.post("/v1/admin/ensembles/firefly/aliases/candidate", json={"version": good}, headers=admin).json()[
            "previous_version"
        ]
        is None
    )
    assert service.get("/v1/ensembles/firefly@candidate", headers=lab).json()["version"] == good
    assert service.get("/v1/ensembles", headers=lab).json()[0]["aliases"] == {"default": bad, "candidate": good}


# -- models: the shared training path -------------------------------------------------------------


@pytest.mark.integration  # a training
def test_fine_tuning_starts_from_the_parent_actor(tmp_path):
    from models.agent.bundle import load_bundle
    from models.agent.td3 import preset
    from models.agent.training import run_training

    parent = load_bundle("single")
    # The actor moves only after the critic warm-up, so with fewer updates than that the new
    # bundle's actor is the parent's exactly: proof that it started there and skipped the
    # behaviour-cloning warm start (which would have changed it).
    cfg = preset(
        "quick",
        **{**SMALL, "total_updates": 20, "critic_warmup_updates": 1000, "eval_every": 1000},
        actor_hidden=(256, 256),
        seed=4,
    )
    run = run_training(
        parent.spec,
        cfg,
        tmp_path / "child",
        quick_quality=True,
        parent=parent,
        lineage={"parent": {"name": "firefly", "version": 1, "sha256": parent.sha256}},
    )
    child = load_bundle(tmp_path / "child")
    x = torch.randn(16, child.actor.net[0].in_features)
    assert torch.equal(child.actor(x), parent.actor(x))
    assert child.manifest["lineage"] == {
        "parent": {"name": "firefly", "version": 1, "sha256": parent.sha256},
        "warm_start": "actor",
    }
    assert run.metrics["training"]["updates"] == 20 and run.resumed_from is None
    with pytest.raises(ValueError, match="differs from the parent"):
        run_training(parent.spec, dataclasses.replace(cfg, actor_hidden=(64, 64)), tmp_path / "x", parent=parent)


# -- real worker processes (SQLite + the filesystem broker) ----------------------------------------


@SQLITE
@pytest.mark.integration  # a real worker
def test_quick_training_through_a_real_worker_registers_a_new_version(
    service, settings, admin_key, lab_key, workers, tmp_path
):
    from app.storage.keys import bundle_key, checkpoint_key
    from models.agent.bundle import load_bundle

    admin, lab = {"X-API-Key": admin_key}, {"X-API-Key": lab_key}
    workers(settings)
    t0 = time.monotonic()
    job = train(
        service, admin_key, {"name": "firefly", "preset": "quick", "seed": 1, "overrides": SMALL, "members": 1}
    ).json()
    seen: list[dict] = []
    done = wait_training(
        service,
        admin_key,
        job["id"],
        lambda j: j["status"] not in ("queued", "running"),
        log=tmp_path / "worker.log",
        seen=seen,
    )
    print(f"quick training through the worker: {time.monotonic() - t0:.1f} s")
    assert done["status"] == "succeeded", done["error"]
    assert done["attempts"] == 1 and done["progress"]["stage"] == "registered"
    # Progress was pollable while it ran: updates, episodes, return, success, ETA.
    running = [j["progress"] for j in seen if (j["progress"] or {}).get("stage") == "training"]
    assert running
    assert {"updates", "total_updates", "episodes", "mean_return", "success_rate", "eta_s"} <= set(running[0])
    assert running[-1]["updates"] <= running[-1]["total_updates"] == SMALL["total_updates"]
    # The new version: ready, its bundle loads (sha256-checked) from the store, metrics and lineage in the registry.
    new = service.get(f"/v1/ensembles/firefly/versions/{NEXT}", headers=lab).json()
    assert new["status"] == "ready" and new["seed"] == 1 and new["parent_version"] is None
    assert done["result"]["ensemble"]["sha256"] == new["sha256"] == new["manifest"]["weights_sha256"]
    assert new["manifest"]["format"] == "irc-ensemble/1" and "members" not in done["result"]
    ens = load_bundle(settings.resolved_artifact_dir / bundle_key("firefly", NEXT))
    assert ens.sha256 == new["sha256"] and ens.manifest["training"]["total_updates"] == SMALL["total_updates"]
    assert set(new["metrics"]["sensitivity"]) == set(ens.spec.theta_names)
    assert new["metrics"]["training"]["updates"] == SMALL["total_updates"]
    assert new["passed_quality"] == new["metrics"]["passed"]
    assert new["manifest"]["world_support"]["gain_v"] == [1.0, 3.0]  # trained under θ
    assert not (settings.resolved_artifact_dir / checkpoint_key("firefly", NEXT)).exists()  # registered: not needed
    # Aliases are left alone until an admin moves one.
    assert service.get("/v1/ensembles/firefly@default", headers=lab).json()["version"] == DEFAULT_ALIAS
    url = "/v1/admin/ensembles/firefly/aliases/default"
    if not new["passed_quality"]:
        assert_problem(service.post(url, json={"version": NEXT}, headers=admin), 409, "quality-checks-failed")
    moved = service.post(url, json={"version": NEXT, "force": not new["passed_quality"]}, headers=admin).json()
    assert moved["version"] == NEXT and moved["previous_version"] == DEFAULT_ALIAS
    assert service.get("/v1/ensembles/firefly@default", headers=lab).json()["version"] == NEXT
    assert [(a.from_version, a.to_version) for a in audit_rows(settings)][-1] == (DEFAULT_ALIAS, NEXT)


@SQLITE
def test_the_reaper_settles_a_training_whose_job_ended_without_success(settings):
    """No admin request needed: the API's reaper marks the version failed with the job's reason."""
    from fastapi.testclient import TestClient
    from sqlalchemy import update

    from app.cli import setup_database
    from app.db.orm import EnsembleVersion, Job
    from app.main import create_app

    setup_database(settings)
    key = new_key(settings, "lab-admin", admin=True)
    with TestClient(create_app(settings, run_reaper=True)) as client:  # no worker: the job stays queued
        job = train(client, key, {"name": "firefly", "preset": "quick", "members": 1}).json()
        with sessions(settings)() as session:  # what the reaper does past the attempts cap
            session.execute(
                update(Job)
                .where(Job.id == job["id"])
                .values(status="failed", error={"title": "WorkerLost", "detail": "the worker died on every attempt"})
            )
            session.commit()
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            with sessions(settings)() as session:
                version = session.scalar(select(EnsembleVersion).where(EnsembleVersion.job_id == job["id"]))
            if version.status != "training":
                break
            time.sleep(0.2)
    assert version.status == "failed"
    assert version.metrics["failure"] == {
        "reason": "failed",
        "detail": "the worker died on every attempt",
        "job": job["id"],
    }


@SQLITE
@pytest.mark.integration
@pytest.mark.fault  # a real worker, killed
def test_training_worker_killed_mid_job_resumes_from_its_checkpoint(settings, workers, tmp_path):
    from fastapi.testclient import TestClient

    from app.cli import setup_database
    from app.main import create_app
    from app.storage.keys import checkpoint_key

    short = settings.model_copy(update={"lease_seconds": 4.0, "heartbeat_seconds": 1.0, "reaper_interval_seconds": 0.5})
    setup_database(short)
    key = new_key(short, "lab-admin", admin=True)
    checkpoint = short.resolved_artifact_dir / checkpoint_key("firefly", NEXT) / "checkpoint.safetensors"
    log = tmp_path / "worker.log"
    with TestClient(create_app(short, run_reaper=True)) as client:  # the API's reaper requeues
        first = workers(short)
        job = train(
            client,
            key,
            {"name": "firefly", "preset": "quick", "members": 1, "overrides": {**SMALL, "total_updates": 1500}},
        ).json()
        wait_training(
            client,
            key,
            job["id"],
            lambda j: (j["progress"] or {}).get("updates", 0) >= 300 and checkpoint.exists(),
            log=log,
        )
        first.kill()
        seen: list[dict] = []
        workers(short)
        done = wait_training(
            client, key, job["id"], lambda j: j["status"] not in ("queued", "running"), log=log, seen=seen
        )
    assert done["status"] == "succeeded" and done["attempts"] == 2, done["error"]
    second = [j["progress"] for j in seen if (j["progress"] or {}).get("attempt") == 2]
    resumed_from = second[-1]["resumed_from"]
    assert resumed_from is not None and resumed_from >= 300
    # The second attempt reported no update count below its checkpoint: it did not start from zero.
    assert min(p["updates"] for p in second if "updates" in p) >= resumed_from
    assert done["result"]["training"]["resumed_from_updates"] == resumed_from
    assert done["result"]["training"]["updates"] == 1500
    print(f"killed after the checkpoint at {resumed_from} updates; the redelivered job resumed there")


@SQLITE
@pytest.mark.integration  # a real worker
def test_a_tampered_bundle_is_refused_at_load(service, settings, lab_key, workers, tmp_path, simulated_csv):
    from app.storage.keys import bundle_key

    register_copy_of_shipped(settings, NEXT)
    weights = settings.resolved_artifact_dir / bundle_key("firefly", NEXT) / "weights.safetensors"
    data = bytearray(weights.read_bytes())
    data[-1] ^= 0x01  # one changed bit in the last weight
    weights.write_bytes(bytes(data))
    ds = upload(service, lab_key, simulated_csv).json()
    workers(settings)
    r = service.post(
        "/v1/fits",
        json={
            "dataset": ds["id"],
            "ensemble": f"firefly:{NEXT}",
            "options": {"particles": 8, "max_iterations": 2, "refine_iterations": 0, "optimizer": "adam", "starts": 1},
        },
        headers={"X-API-Key": lab_key},
    )
    assert r.status_code == 202, r.text
    deadline = time.monotonic() + 120
    while (fit := service.get(f"/v1/fits/{r.json()['id']}", headers={"X-API-Key": lab_key}).json())["status"] in (
        "queued",
        "running",
    ) and time.monotonic() < deadline:
        time.sleep(0.25)
    assert fit["status"] == "failed" and fit["result"] is None
    assert fit["error"]["title"] == "BundleError" and "sha256" in fit["error"]["detail"], fit["error"]
    assert "refusing to load" in fit["error"]["detail"]


@SQLITE
@pytest.mark.integration  # a real worker
def test_running_training_can_be_cancelled_and_its_version_fails(service, settings, admin_key, workers, tmp_path):
    from app.storage.keys import checkpoint_key

    admin = {"X-API-Key": admin_key}
    workers(settings)
    job = train(
        service,
        admin_key,
        {"name": "firefly", "preset": "quick", "members": 1, "overrides": {**SMALL, "total_updates": 50_000}},
    ).json()
    wait_training(
        service,
        admin_key,
        job["id"],
        lambda j: (j["progress"] or {}).get("updates", 0) >= 100,
        log=tmp_path / "worker.log",
    )
    assert service.post(f"/v1/admin/trainings/{job['id']}/cancel", headers=admin).json()["cancel_requested"]
    done = wait_training(service, admin_key, job["id"], lambda j: j["status"] != "running", timeout=60)
    assert done["status"] == "cancelled" and done["result"] is None and done["progress"]["updates"] < 50_000
    reserved = service.get(f"/v1/ensembles/firefly/versions/{NEXT}", headers=admin).json()
    assert reserved["status"] == "failed" and reserved["metrics"]["failure"]["reason"] == "cancelled"
    assert reserved["sha256"] is None
    # The job reads cancelled as soon as the worker records it; the checkpoint goes once its task is
    # over (worker.train.after_training), a moment later.
    checkpoint = settings.resolved_artifact_dir / checkpoint_key("firefly", NEXT)
    deadline = time.monotonic() + 30
    while checkpoint.exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not checkpoint.exists()


def test_a_worker_that_lost_its_lease_registers_nothing(service, settings, admin_key):
    from app.db.orm import EnsembleVersion
    from app.services import jobs as job_rows
    from app.services.trainings import register_trained

    job = train(service, admin_key, {"name": "firefly", "preset": "quick", "members": 1}).json()
    with sessions(settings)() as session:
        assert job_rows.claim(session, job["id"], "worker-a", lease_seconds=30) is not None
        assert not register_trained(session, job["id"], "worker-b", sha256="0" * 64, location="x")
        assert session.scalar(select(EnsembleVersion.status).where(EnsembleVersion.version == NEXT)) == "training"
        assert register_trained(session, job["id"], "worker-a", sha256="0" * 64, location="x")
        assert session.scalar(select(EnsembleVersion.status).where(EnsembleVersion.version == NEXT)) == "ready"


def test_a_version_number_taken_meanwhile_is_retried_with_the_next(service, settings, monkeypatch):
    """Two requests racing for a number: the loser's insert violates (name, version) and retries."""
    from app.db.orm import EnsembleVersion, Job, Lab, new_id
    from app.services import trainings

    # "the other request" took 2 (the shipped default here) after this one read the maximum
    answers = iter([2, 3])
    monkeypatch.setattr(trainings, "next_version", lambda session, name: next(answers))
    with sessions(settings)() as session:
        lab = Lab(name="lab-race")
        session.add(lab)
        session.commit()
        job, row = trainings.reserve_version(
            session,
            "firefly",
            "firefly/1",
            lambda v: Job(
                id=new_id(), kind="train", lab_id=lab.id, options={}, ensemble_name="firefly", ensemble_version=v
            ),
        )
        session.commit()
        assert row.version == job.ensemble_version == 3 and row.job_id == job.id and row.status == "training"
        assert session.scalar(select(EnsembleVersion.status).where(EnsembleVersion.version == 2)) == "ready"
