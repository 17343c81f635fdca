"""Fits through a real Celery worker process: embedded (SQLite + filesystem broker) and production
(PostgreSQL + Redis, with a bootstrap run as replicate jobs); cancellation; a worker killed mid-fit
(the job finishes exactly once)."""

from __future__ import annotations

import os

import pytest

from tests.app.shipped import DEFAULT_ALIAS
from tests.helpers.api import new_key, to_csv, upload
from tests.helpers.processes import FAST, Worker, wait_for

pytestmark = pytest.mark.integration  # real worker processes


def _fit_once(service, settings, worker, tmp_path, simulated_csv, options=FAST):
    key = new_key(settings, "lab-w")
    ds = upload(service, key, simulated_csv).json()
    worker(settings)
    r = service.post("/v1/fits", json={"dataset": ds["id"], "options": options}, headers={"X-API-Key": key})
    assert r.status_code == 202, r.text
    job = wait_for(
        service, key, r.json()["id"], lambda j: j["status"] in ("succeeded", "failed"), log=tmp_path / "worker.log"
    )
    assert job["status"] == "succeeded", job["error"]
    result = job["result"]
    assert set(result["estimates"]) == {
        "gain_v",
        "gain_w",
        "proc_noise_v",
        "proc_noise_w",
        "obs_noise_v",
        "obs_noise_w",
        "goal_radius",
        "action_cost_v",
        "action_cost_w",
    }
    # 3 EM iterations, then the refinement's steps where the intervals' score puts θ̂ off the maximum
    if options["refine_iterations"]:
        steps = result["refinement"]["steps"]  # 3 iterations of 8 particles leave it far off
        assert steps >= 1
        # The intervals' refinement, then the goodness of fit: each phase's step of its own cap.
        assert job["progress"]["phase"] == "goodness of fit", job["progress"]
        assert 0 <= job["progress"]["step"] <= job["progress"]["steps"]
    else:
        steps = 0
        assert result["refinement"] is None and job["progress"]["phase"] == "goodness of fit"
    assert job["report"] == "skipped"  # "report": false
    assert result["iterations"] == 3 + steps and len(result["trace"]) == 3 + steps
    assert [e["phase"] for e in result["trace"]] == ["em"] * 3 + ["refine"] * steps
    assert result["ensemble"] == {"name": "firefly", "version": DEFAULT_ALIAS, "sha256": job["ensemble"]["sha256"]}
    assert job["progress"]["stage"] == "em" and job["progress"]["iteration"] == 3 + steps
    assert job["attempts"] == 1
    assert (settings.resolved_artifact_dir / "fits" / job["id"] / "result.json").is_file()
    # Lists carry the result without what grows with iterations and trials.
    item = next(i for i in service.get("/v1/fits", headers={"X-API-Key": key}).json()["items"] if i["id"] == job["id"])
    assert "trace" not in item["result"] and item["result"]["estimates"] == result["estimates"]
    return job


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)  # embedded: SQLite + filesystem broker
def test_fit_runs_in_a_real_worker_embedded(service, settings, worker, tmp_path, simulated_csv):
    _fit_once(service, settings, worker, tmp_path, simulated_csv, {**FAST, "refine_iterations": 3})


@pytest.fixture
def redis_settings(settings, redis_url):
    return settings.model_copy(update={"broker_url": redis_url})


@pytest.mark.parametrize("database_url", ["postgresql"], indirect=True)  # production: PostgreSQL + Redis
def test_fit_runs_in_a_real_worker_with_postgres_and_redis(redis_settings, worker, tmp_path, simulated_csv):
    from fastapi.testclient import TestClient

    from app.cli import setup_database
    from app.main import create_app

    setup_database(redis_settings)
    with TestClient(create_app(redis_settings, run_reaper=False)) as client:
        assert client.get("/readyz").json()["checks"] == {"database": "ok", "broker": "ok"}
        first = _fit_once(client, redis_settings, worker, tmp_path, simulated_csv)
        # Same dataset, ensemble version, options and seed: the same numbers, bit for bit; with a
        # bootstrap, whose replicates the fit hands off to jobs of their own and then joins.
        key = new_key(redis_settings, "lab-w")
        again = client.post(
            "/v1/fits",
            json={"dataset": first["dataset"], "options": {**FAST, "bootstrap": 2}},
            headers={"X-API-Key": key},
        )
        assert again.status_code == 202
        second = wait_for(client, key, again.json()["id"], lambda j: j["status"] in ("succeeded", "failed"))
        assert second["status"] == "succeeded", second["error"]
        assert second["result"]["estimates"] == first["result"]["estimates"]
        assert second["result"]["log_likelihood"] == first["result"]["log_likelihood"]
        boot = second["result"]["bootstrap"]
        assert boot["replicates"] == 2 and sorted(boot["intervals"]) == sorted(second["result"]["free"])
        assert second["progress"]["replicates_done"] == 2 and second["attempts"] == 1  # the join's own attempt


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
def test_a_rig_at_another_gain_is_fitted_by_the_default_ensemble(service, settings, worker, tmp_path):
    """G_v = 1.6 m/s, inside the θ box the default was trained under: uploaded with its world, fitted
    end to end in a real worker, with the ensemble's fields in the result."""
    from models.agent.bundle import load_bundle
    from models.data.simulate import simulate_dataset

    key = new_key(settings, "lab-g")
    data = simulate_dataset(load_bundle("default"), theta={"gain_v": 1.4}, world={"gain_v": 1.6}, trials=16, seed=4)
    ds = upload(service, key, to_csv(data.columns), metadata={"world": {"gain_v": 1.6}})
    assert ds.status_code == 201, ds.text
    assert ds.json()["world"]["gain_v"] == 1.6
    worker()
    r = service.post("/v1/fits", json={"dataset": ds.json()["id"], "options": FAST}, headers={"X-API-Key": key})
    assert r.status_code == 202, r.text
    job = wait_for(
        service, key, r.json()["id"], lambda j: j["status"] in ("succeeded", "failed"), log=tmp_path / "worker.log"
    )
    assert job["status"] == "succeeded", job["error"]
    result = job["result"]
    assert result["ensemble"]["version"] == DEFAULT_ALIAS and result["n_trials"] == 16
    assert set(result["motor_noise"]) == {"action_v", "action_w"}
    assert result["between_network"]["members"] >= 2 and set(result["between_network"]["share"]) == set(result["free"])
    assert result["goodness_of_fit"]["z"] is not None


def test_running_fit_can_be_cancelled(service, settings, worker, tmp_path, simulated_csv):
    key = new_key(settings, "lab-c")
    ds = upload(service, key, simulated_csv).json()
    worker()
    fit = service.post(
        "/v1/fits",
        json={"dataset": ds["id"], "options": {**FAST, "max_iterations": 200, "uncertainty": False}},
        headers={"X-API-Key": key},
    ).json()
    wait_for(
        service, key, fit["id"], lambda j: (j["progress"] or {}).get("iteration", 0) >= 1, log=tmp_path / "worker.log"
    )
    assert service.post(f"/v1/fits/{fit['id']}/cancel", headers={"X-API-Key": key}).json()["cancel_requested"]
    job = wait_for(service, key, fit["id"], lambda j: j["status"] != "running", timeout=60)
    assert job["status"] == "cancelled" and job["result"] is None and job["progress"]["iteration"] < 200


@pytest.mark.fault
def test_worker_killed_mid_fit_the_job_completes_exactly_once(tmp_path, settings, worker, simulated_csv):
    from fastapi.testclient import TestClient

    from app.cli import setup_database
    from app.main import create_app

    # On PostgreSQL the artifacts are kept there too (IRC_STORE=postgres): the killed worker's
    # successor reads the dataset and writes the result through the database's store.
    store = "postgres" if settings.resolved_database_url.startswith("postgresql") else "local"
    short = settings.model_copy(
        update={"lease_seconds": 4.0, "heartbeat_seconds": 1.0, "reaper_interval_seconds": 0.5, "store": store}
    )
    setup_database(short)
    key = new_key(short, "lab-k")
    with TestClient(create_app(short, run_reaper=True)) as client:  # the API's reaper requeues
        ds = upload(client, key, simulated_csv).json()
        first = Worker(short, tmp_path / "worker.log")
        try:
            fit = client.post(
                "/v1/fits",
                json={"dataset": ds["id"], "options": {**FAST, "max_iterations": 6}},
                headers={"X-API-Key": key},
            ).json()
            wait_for(
                client,
                key,
                fit["id"],
                lambda j: (j["progress"] or {}).get("iteration", 0) >= 1,
                log=tmp_path / "worker.log",
            )
        finally:
            first.kill()
        second = Worker(short, tmp_path / "worker.log")
        try:
            job = wait_for(
                client, key, fit["id"], lambda j: j["status"] in ("succeeded", "failed"), log=tmp_path / "worker.log"
            )
        finally:
            second.stop()
    assert job["status"] == "succeeded" and job["attempts"] == 2
    from sqlalchemy import func, select

    from app.db.orm import Job
    from app.db.session import session_factory

    with session_factory(short.resolved_database_url)() as session:
        assert session.scalar(select(func.count()).select_from(Job)) == 1
    if store == "postgres":  # the result is in the database's store; no host wrote a fit's folder
        from app.services.stores import open_store

        assert open_store(short).exists(f"fits/{fit['id']}/result.json")
        assert not (short.resolved_artifact_dir / "fits").exists()


def test_worker_threads_default_to_the_cores_shared_among_its_processes(monkeypatch):
    from app.core.settings import Settings

    monkeypatch.delenv("IRC_TORCH_THREADS", raising=False)
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(8)))
    assert Settings().resolved_torch_threads == 8
    assert Settings(worker_concurrency=3).resolved_torch_threads == 2
    assert Settings(worker_concurrency=16).resolved_torch_threads == 1
    assert Settings(torch_threads=3, worker_concurrency=2).resolved_torch_threads == 3
