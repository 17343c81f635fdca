"""The HTTP API against real databases (SQLite and PostgreSQL) and a real broker (filesystem)."""

from __future__ import annotations

import pytest

from tests.app.shipped import DEFAULT, DEFAULT_ALIAS, DEFAULT_MANIFEST, SINGLE, SINGLE_MANIFEST
from tests.helpers.api import assert_problem, to_csv, upload


def test_upload_summarises_and_stores_before_201(service, lab_key, simulated_csv, settings):
    r = upload(service, lab_key, simulated_csv, metadata={"name": "mouse 7"})
    assert r.status_code == 201, r.text
    body = r.json()
    assert r.headers["location"] == f"/v1/datasets/{body['id']}"
    assert body["name"] == "mouse 7" and body["n_trials"] == 24 and body["dt"] == pytest.approx(0.1)
    assert set(body["summary"]["excluded"]) >= {"too_short", "too_long"}
    assert (settings.resolved_artifact_dir / "datasets" / body["id"] / "canonical.csv").is_file()
    got = service.get(f"/v1/datasets/{body['id']}", headers={"X-API-Key": lab_key})
    assert got.status_code == 200 and got.json()["content_hash"] == body["content_hash"]


def test_same_content_twice_returns_the_existing_dataset(service, lab_key, simulated, simulated_csv):
    first = upload(service, lab_key, simulated_csv)
    # The same trials in centimetres are the same content.
    in_cm = {
        k: (v.astype(float) * 100 if k in ("x", "y", "v", "target_x", "target_y") else v) for k, v in simulated.items()
    }
    again = upload(service, lab_key, to_csv(in_cm), metadata={"length_unit": "cm"})
    assert first.status_code == 201 and again.status_code == 200
    assert again.json()["id"] == first.json()["id"]
    listing = service.get("/v1/datasets", headers={"X-API-Key": lab_key}).json()
    assert listing["total"] == 1


def test_bad_upload_names_row_and_column_and_keeps_nothing(service, lab_key, simulated_csv, settings):
    lines = simulated_csv.decode().splitlines()
    header = lines[0].split(",")
    cells = lines[5].split(",")
    cells[header.index("action_v")] = "1.7"
    lines[5] = ",".join(cells)
    r = upload(service, lab_key, ("\n".join(lines) + "\n").encode())
    body = assert_problem(r, 422)
    assert body["row"] == 6 and body["column"] == "action_v" and "1.7" in body["detail"]
    assert service.get("/v1/datasets", headers={"X-API-Key": lab_key}).json()["total"] == 0
    assert not (settings.resolved_artifact_dir / "datasets").exists() or not any(
        (settings.resolved_artifact_dir / "datasets").iterdir()
    )


def test_invalid_metadata_is_a_problem(service, lab_key, simulated_csv):
    body = assert_problem(upload(service, lab_key, simulated_csv, metadata={"length_unit": "furlong"}), 422)
    assert "length_unit" in body["detail"]


def test_upload_over_the_size_limit_is_413_while_streaming(settings, tmp_path, lab_key, simulated_csv):
    from fastapi.testclient import TestClient

    from app.main import create_app

    small = settings.model_copy(update={"max_upload_bytes": 10_000})
    with TestClient(create_app(small, run_reaper=False)) as client:

        def chunks():  # no Content-Length: the limit must bite while the body streams
            for _ in range(100):
                yield b"x" * 1000

        r = client.post(
            "/v1/datasets",
            content=chunks(),
            headers={"X-API-Key": lab_key, "Content-Type": "multipart/form-data; boundary=zz"},
        )
        assert_problem(r, 413, "content-too-large")
        r = upload(client, lab_key, simulated_csv)  # declared length over the limit
        assert_problem(r, 413)


def test_auth_required_and_labs_isolated(service, lab_key, other_key, simulated_csv):
    assert_problem(service.get("/v1/datasets"), 401)
    assert_problem(service.get("/v1/datasets", headers={"X-API-Key": "irc_0123456789abcdef_nope"}), 401)
    ds = upload(service, lab_key, simulated_csv).json()
    other = {"X-API-Key": other_key}
    assert_problem(service.get(f"/v1/datasets/{ds['id']}", headers=other), 404)
    assert_problem(service.delete(f"/v1/datasets/{ds['id']}", headers=other), 404)
    assert service.get("/v1/datasets", headers=other).json()["total"] == 0
    fit = service.post("/v1/fits", json={"dataset": ds["id"]}, headers={"X-API-Key": lab_key}).json()
    assert_problem(service.get(f"/v1/fits/{fit['id']}", headers=other), 404)
    assert_problem(service.post(f"/v1/fits/{fit['id']}/cancel", headers=other), 404)
    assert_problem(service.post("/v1/fits", json={"dataset": ds["id"]}, headers=other), 422, "unknown-dataset")
    assert service.get("/v1/fits", headers=other).json()["total"] == 0


def test_keys_are_stored_hashed(service, settings, lab_key):
    from sqlalchemy import select

    from app.db.orm import ApiKey
    from app.db.session import session_factory

    with session_factory(settings.resolved_database_url)() as session:
        stored = session.scalars(select(ApiKey)).all()
    secret = lab_key.split("_", 2)[2]
    assert stored and all(secret not in (k.secret_sha256 + k.key_id) for k in stored)


def test_fit_is_queued_with_location_and_the_resolved_ensemble(service, lab_key, simulated_csv):
    ds = upload(service, lab_key, simulated_csv).json()
    r = service.post(
        "/v1/fits",
        json={
            "dataset": ds["id"],
            "ensemble": "firefly@default",
            "options": {"fixed": {"action_cost_w": 0.05}, "max_iterations": 5},
        },
        headers={"X-API-Key": lab_key},
    )
    assert r.status_code == 202, r.text
    job = r.json()
    assert r.headers["location"] == f"/v1/fits/{job['id']}"
    assert job["status"] == "queued" and job["ensemble"]["name"] == "firefly"
    assert job["ensemble"]["version"] == DEFAULT_ALIAS and len(job["ensemble"]["sha256"]) == 64
    listed = service.get(f"/v1/fits?dataset={ds['id']}&status=queued", headers={"X-API-Key": lab_key}).json()
    assert [j["id"] for j in listed["items"]] == [job["id"]]
    cancelled = service.post(f"/v1/fits/{job['id']}/cancel", headers={"X-API-Key": lab_key}).json()
    assert cancelled["status"] == "cancelled"


def test_fit_defaults_are_the_measured_configuration_and_are_stored_as_run(service, lab_key, simulated_csv):
    """No options: scoring after EM capped at 10 on 16 particles, from 3 starts (what
    benchmarks.recovery measures); the prior-samples estimator has nothing to score and gets adam
    with EM's 40 on 32. Either way the stored options say what will run."""
    ds = upload(service, lab_key, simulated_csv).json()
    headers = {"X-API-Key": lab_key}
    plain = service.post("/v1/fits", json={"dataset": ds["id"]}, headers=headers).json()["options"]
    assert (plain["optimizer"], plain["max_iterations"], plain["starts"], plain["particles"]) == ("scoring", 10, 3, 16)
    published = service.post(
        "/v1/fits", json={"dataset": ds["id"], "options": {"estimator": "prior-samples"}}, headers=headers
    ).json()["options"]
    assert (published["optimizer"], published["max_iterations"], published["particles"]) == ("adam", 40, 32)
    told = service.post(
        "/v1/fits", json={"dataset": ds["id"], "options": {"optimizer": "adam", "max_iterations": 7}}, headers=headers
    ).json()["options"]
    assert (told["optimizer"], told["max_iterations"]) == ("adam", 7)


@pytest.mark.parametrize(
    "options, field",
    [
        ({"fixed": {"gain_v": 9.0}}, "options.fixed.gain_v"),
        ({"fixed": {"no_such": 1.0}}, "options.fixed.no_such"),
        ({"start": {"goal_radius": 0.01}}, "options.start.goal_radius"),
    ],
)
def test_fit_options_outside_the_prior_box_are_refused(service, lab_key, simulated_csv, options, field):
    ds = upload(service, lab_key, simulated_csv).json()
    body = assert_problem(
        service.post("/v1/fits", json={"dataset": ds["id"], "options": options}, headers={"X-API-Key": lab_key}),
        422,
        "invalid-fit-options",
    )
    assert body["field"] == field


def test_fit_request_validation_names_the_field(service, lab_key, simulated_csv):
    ds = upload(service, lab_key, simulated_csv).json()
    body = assert_problem(
        service.post(
            "/v1/fits", json={"dataset": ds["id"], "options": {"particles": 1}}, headers={"X-API-Key": lab_key}
        ),
        422,
        "invalid-request",
    )
    assert body["errors"][0]["field"] == "options.particles"
    assert_problem(
        service.post("/v1/fits", json={"dataset": ds["id"], "ensemble": "firefly:99"}, headers={"X-API-Key": lab_key}),
        404,
        "unknown-ensemble",
    )
    assert_problem(
        service.post("/v1/fits", json={"dataset": ds["id"], "ensemble": "../etc"}, headers={"X-API-Key": lab_key}),
        422,
        "invalid-ensemble-ref",
    )


def test_idempotency_key_makes_retries_safe(service, lab_key, simulated_csv):
    ds = upload(service, lab_key, simulated_csv).json()
    headers = {"X-API-Key": lab_key, "Idempotency-Key": "retry-1"}
    first = service.post("/v1/fits", json={"dataset": ds["id"]}, headers=headers)
    second = service.post("/v1/fits", json={"dataset": ds["id"]}, headers=headers)
    assert first.status_code == second.status_code == 202
    assert first.json()["id"] == second.json()["id"] and second.headers["location"] == first.headers["location"]
    assert service.get("/v1/fits", headers={"X-API-Key": lab_key}).json()["total"] == 1
    assert_problem(
        service.post("/v1/fits", json={"dataset": ds["id"], "options": {"seed": 2}}, headers=headers),
        422,
        "idempotency-key-reused",
    )


def test_delete_is_soft_and_takes_the_fits(service, lab_key, simulated_csv, settings):
    key = {"X-API-Key": lab_key}
    ds = upload(service, lab_key, simulated_csv).json()
    fit = service.post("/v1/fits", json={"dataset": ds["id"]}, headers=key).json()
    assert service.delete(f"/v1/datasets/{ds['id']}", headers=key).status_code == 204
    assert_problem(service.get(f"/v1/datasets/{ds['id']}", headers=key), 404)
    assert_problem(service.get(f"/v1/fits/{fit['id']}", headers=key), 404)
    from app.db.orm import Job
    from app.db.session import session_factory

    with session_factory(settings.resolved_database_url)() as session:
        assert session.get(Job, fit["id"]).status == "cancelled"
    # Uploading the same content again makes a new dataset.
    again = upload(service, lab_key, simulated_csv)
    assert again.status_code == 201 and again.json()["id"] != ds["id"]


def test_pagination(service, lab_key, simulated):
    key = {"X-API-Key": lab_key}
    for k in range(3):
        cols = {name: v[simulated["trial"] <= 5 + k] for name, v in simulated.items()}
        assert upload(service, lab_key, to_csv(cols)).status_code == 201
    page = service.get("/v1/datasets?limit=2&offset=0", headers=key).json()
    rest = service.get("/v1/datasets?limit=2&offset=2", headers=key).json()
    assert page["total"] == 3 and len(page["items"]) == 2 and len(rest["items"]) == 1
    assert {d["id"] for d in page["items"]}.isdisjoint(d["id"] for d in rest["items"])


def test_ensembles_registry_read_side(service, lab_key):
    """The shipped ensembles: firefly:1 the single network, firefly:2 the default of K networks (the
    registry's sha256 is the set's digest), firefly@default at 2 since its checks passed."""
    key = {"X-API-Key": lab_key}
    assert service.get("/v1/ensembles", headers=key).json() == [
        {"name": "firefly", "versions": 2, "aliases": {"default": DEFAULT_ALIAS}}
    ]
    alias = service.get("/v1/ensembles/firefly@default", headers=key).json()
    assert alias["version"] == DEFAULT_ALIAS and alias["aliases"] == ["default"]
    single = service.get(f"/v1/ensembles/firefly/versions/{SINGLE}", headers=key).json()
    assert single["manifest"]["format"] == "irc-ensemble/1" and single["created_by"] == "shipped"
    assert single["sha256"] == single["manifest"]["weights_sha256"] == SINGLE_MANIFEST["weights_sha256"]
    full = service.get(f"/v1/ensembles/firefly/versions/{DEFAULT}", headers=key).json()
    assert full["manifest"]["format"] == "irc-ensemble/2" and len(full["manifest"]["members"]) >= 2
    assert full["sha256"] == full["manifest"]["weights_sha256"] == DEFAULT_MANIFEST["weights_sha256"]
    assert full["passed_quality"] is full["metrics"]["passed"] is DEFAULT_MANIFEST["metrics"]["passed"]
    assert full["manifest"]["world_support"]["gain_v"] == [1.0, 3.0]  # trained under θ: the θ box
    assert_problem(service.get("/v1/ensembles/nope/versions", headers=key), 404)


def test_operations_endpoints(service, lab_key, simulated_csv):
    assert service.get("/healthz").json() == {"status": "ok", "checks": {}}
    ready = service.get("/readyz")
    assert ready.status_code == 200 and ready.json()["checks"] == {"database": "ok", "broker": "ok"}
    ds = upload(service, lab_key, simulated_csv).json()
    service.post("/v1/fits", json={"dataset": ds["id"]}, headers={"X-API-Key": lab_key})
    text = service.get("/metrics").text
    assert 'irc_jobs{kind="fit",status="queued"} 1.0' in text
    assert 'route="/v1/datasets"' in text


def test_every_error_is_problem_json(service, lab_key):
    assert_problem(service.get("/v1/nowhere"), 404)
    assert_problem(service.put("/healthz"), 405)
    assert_problem(service.get("/v1/datasets?limit=0", headers={"X-API-Key": lab_key}), 422)


def test_openapi_has_clean_operation_ids(service):
    spec = service.get("/openapi.json").json()
    ids = {op["operationId"] for path in spec["paths"].values() for op in path.values()}
    assert {
        "create_dataset",
        "list_datasets",
        "get_dataset",
        "delete_dataset",
        "create_fit",
        "get_fit",
        "list_fits",
        "cancel_fit",
        "list_ensembles",
        "get_fit_design",
        "get_fit_design_plot",
        "healthz",
        "readyz",
    } <= ids


def _rig(gain_v: float, trials: int = 6):
    from models.agent.bundle import load_bundle
    from models.data.simulate import simulate_dataset

    return simulate_dataset(load_bundle("default"), world={"gain_v": gain_v}, trials=trials, seed=2).columns


def test_a_rig_within_the_default_world_support_is_accepted(service, lab_key):
    """The default was trained under θ: it serves every world whose gains lie in the θ box."""
    ds = upload(service, lab_key, to_csv(_rig(1.6)), metadata={"world": {"gain_v": 1.6}})
    assert ds.status_code == 201, ds.text
    r = service.post("/v1/fits", json={"dataset": ds.json()["id"]}, headers={"X-API-Key": lab_key})
    assert r.status_code == 202, r.text
    assert r.json()["ensemble"]["version"] == DEFAULT_ALIAS


@pytest.mark.parametrize(
    "gain_v, ensemble, support",
    [
        (3.5, "firefly@default", "[1, 3]"),  # beyond the θ box
        (1.6, f"firefly:{SINGLE}", "[2, 2]"),  # the single network was trained in one rig
    ],
)
def test_fit_refuses_an_ensemble_not_trained_for_the_dataset_world(service, lab_key, gain_v, ensemble, support):
    ds = upload(service, lab_key, to_csv(_rig(gain_v)), metadata={"world": {"gain_v": gain_v}})
    assert ds.status_code == 201, ds.text
    assert ds.json()["world"]["gain_v"] == gain_v
    body = assert_problem(
        service.post(
            "/v1/fits", json={"dataset": ds.json()["id"], "ensemble": ensemble}, headers={"X-API-Key": lab_key}
        ),
        422,
        "ensemble-mismatch",
    )
    assert body["field"] == "world.gain_v" and "train an ensemble for that world" in body["detail"]
    assert f"gain_v={gain_v:g}" in body["detail"] and support in body["detail"]


def test_fit_refuses_an_ensemble_at_another_time_step(service, settings, lab_key, simulated_csv):
    """A version trained at Δt = 0.05 s is refused for the 0.1 s dataset, naming the field."""
    from app.db.orm import EnsembleVersion
    from app.db.session import session_factory

    manifest = {**DEFAULT_MANIFEST, "dt": 0.05, "world_support": {**DEFAULT_MANIFEST["world_support"], "dt": 0.05}}
    with session_factory(settings.resolved_database_url)() as session:
        session.add(
            EnsembleVersion(
                name="firefly",
                version=7,
                task="firefly/1",
                status="ready",
                sha256="0" * 64,
                manifest=manifest,
                metrics=manifest["metrics"],
                location="ensembles/firefly/7",
                passed_quality=True,
                created_by="test",
            )
        )
        session.commit()
    ds = upload(service, lab_key, simulated_csv).json()
    body = assert_problem(
        service.post("/v1/fits", json={"dataset": ds["id"], "ensemble": "firefly:7"}, headers={"X-API-Key": lab_key}),
        422,
        "ensemble-mismatch",
    )
    assert body["field"] == "dt" and "0.05" in body["detail"]
