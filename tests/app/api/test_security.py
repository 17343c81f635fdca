"""The security properties of the API: rate limits, keys compared in constant time, labs isolated
(another lab's ids answer 404 everywhere), admin routes closed to lab keys, store keys that cannot
traverse, nothing that unpickles, bundles loaded only through the sha256-checked loader, every
problem documented in the OpenAPI."""

from __future__ import annotations

import ast
import hashlib
import json
import re
import shutil
from pathlib import Path

import pytest

from tests.app.api.hostile_corpus import hostile_settings
from tests.helpers.api import PROBLEM, new_key, upload

ROOT = Path(__file__).resolve().parents[3]
SQLITE = pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)


@pytest.fixture
def settings(tmp_path, database_url):
    return hostile_settings(tmp_path, database_url)


# -- request rate --------------------------------------------------------------------------------


@SQLITE
def test_rate_limit_per_key_answers_429_with_retry_after(settings, lab_key, other_key):
    from fastapi.testclient import TestClient

    from app.main import create_app

    limited = settings.model_copy(update={"rate_limit_per_minute": 60, "rate_limit_burst": 3})
    with TestClient(create_app(limited, run_reaper=False)) as client:
        key = {"X-API-Key": lab_key}
        assert [client.get("/v1/datasets", headers=key).status_code for _ in range(3)] == [200] * 3
        r = client.get("/v1/datasets", headers=key)
        assert r.status_code == 429 and r.headers["content-type"].startswith(PROBLEM)
        assert int(r.headers["retry-after"]) >= 1
        assert "60 requests a minute" in r.json()["detail"] and r.json()["type"].endswith("/rate-limited")
        # Probes and scrapers are exempt; another key has its own bucket.
        assert all(client.get(p).status_code == 200 for p in ("/healthz", "/readyz", "/metrics") * 3)
        assert client.get("/v1/datasets", headers={"X-API-Key": other_key}).status_code == 200
        # Without a (well-formed) key, the client's address is the bucket: three, then 429.
        statuses = [client.get("/v1/datasets", headers={"X-API-Key": "junk"}).status_code for _ in range(4)]
        assert statuses == [401, 401, 401, 429]


def test_rate_limit_bucket_refills_and_stays_bounded():
    from app.core.limits import RateLimit

    now = [0.0]
    limiter = RateLimit(None, per_minute=60, burst=2, max_buckets=3, clock=lambda: now[0])
    assert [limiter.take(b"a") for _ in range(2)] == [0.0, 0.0]
    assert limiter.take(b"a") == pytest.approx(1.0)  # one token a second
    now[0] += 0.5
    assert limiter.take(b"a") == pytest.approx(0.5)
    now[0] += 0.5
    assert limiter.take(b"a") == 0.0
    now[0] += 3600
    assert [limiter.take(b"a") for _ in range(3)] == [0.0, 0.0, pytest.approx(1.0)]  # the burst, no more
    for who in (b"b", b"c", b"d", b"e"):
        limiter.take(who)
    assert len(limiter.buckets) == 3 and b"a" not in limiter.buckets  # least recently used went first


# -- security ------------------------------------------------------------------------------------


@SQLITE
def test_unknown_key_id_and_wrong_secret_look_the_same(service, lab_key, monkeypatch):
    import app.core.security as security

    compared = []
    real = security.hmac.compare_digest
    monkeypatch.setattr(security.hmac, "compare_digest", lambda a, b: compared.append(1) or real(a, b))
    key_id = lab_key.split("_")[1]
    unknown = service.get("/v1/datasets", headers={"X-API-Key": f"irc_{'0' * 16}_{'s' * 43}"})
    wrong = service.get("/v1/datasets", headers={"X-API-Key": f"irc_{key_id}_{'s' * 43}"})
    assert unknown.status_code == wrong.status_code == 401
    assert unknown.json() == wrong.json() and unknown.headers["www-authenticate"] == wrong.headers["www-authenticate"]
    assert len(compared) == 2  # compared in constant time, even when no key had that id
    assert service.get("/v1/datasets", headers={"X-API-Key": lab_key}).status_code == 200


def _operations(client, prefix: str = "/") -> list[tuple[str, str]]:
    """(METHOD, path template) of every operation the app publishes."""
    paths = client.get("/openapi.json").json()["paths"]
    return [(method.upper(), path) for path, ops in paths.items() if path.startswith(prefix) for method in ops]


@SQLITE
def test_another_labs_ids_answer_404_on_every_route(service, settings, lab_key, simulated_csv):
    """Every route with a lab-owned id: another lab gets exactly the answer a made-up id gets."""
    from app.core.ids import new_id
    from app.db.orm import Job
    from app.db.session import session_factory

    ds = upload(service, lab_key, simulated_csv).json()["id"]
    fit = service.post("/v1/fits", json={"dataset": ds}, headers={"X-API-Key": lab_key}).json()["id"]
    with session_factory(settings.resolved_database_url)() as session:  # a training of lab A (admin work)
        lab_a = session.get(Job, fit).lab_id
        training, recovery, cross_validation, group_fit = new_id(), new_id(), new_id(), new_id()
        session.add(Job(id=training, kind="train", lab_id=lab_a, options={}, ensemble_name="firefly"))
        session.add(Job(id=recovery, kind="recovery", lab_id=lab_a, dataset_id=ds, options={"fit_id": fit}))
        session.add(Job(id=cross_validation, kind="crossval", lab_id=lab_a, dataset_id=ds, options={"fit_id": fit}))
        session.add(Job(id=group_fit, kind="group-fit", lab_id=lab_a, dataset_id=ds, options={}))
        session.commit()
    owned = {
        "dataset_id": ds,
        "fit_id": fit,
        "training_id": training,
        "recovery_id": recovery,
        "cross_validation_id": cross_validation,
        "group_fit_id": group_fit,
    }
    # The ensemble registry is shared by all labs; keys and labs are the operator's, whichever lab
    # the admin key belongs to (docs/operations/keys.md).
    global_names = {"ref", "name", "version", "alias", "key_id", "lab"}
    within = {"name": "estimates"}  # a part of a lab's resource (a report figure)
    other = new_key(settings, "lab-b", admin=True)  # an admin of another lab: admin routes are in reach too
    checked = []
    for method, path in _operations(service):
        if "{" not in path:
            continue
        params = set(re.findall(r"\{(\w+)\}", path))
        if params <= global_names:
            continue
        unknown = params - owned.keys() - within.keys()
        assert not unknown, f"{method} {path}: new id parameter(s) {unknown}; add them to this test"
        theirs = path.format(**owned, **within)
        made_up = path.format(**{k: new_id() for k in owned}, **within)
        r = service.request(method, theirs, headers={"X-API-Key": other})
        r_made_up = service.request(method, made_up, headers={"X-API-Key": other})
        assert r.status_code == 404 and r.headers["content-type"].startswith(PROBLEM), f"{method} {theirs}: {r.text}"
        assert {k: v for k, v in r.json().items() if k != "instance"} == {
            k: v for k, v in r_made_up.json().items() if k != "instance"
        }
        checked.append(f"{method} {path}")
    assert {
        "GET /v1/datasets/{dataset_id}",
        "DELETE /v1/datasets/{dataset_id}",
        "GET /v1/fits/{fit_id}",
        "POST /v1/fits/{fit_id}/cancel",
        "GET /v1/recoveries/{recovery_id}",
        "POST /v1/fits/{fit_id}/recovery",
        "GET /v1/cross-validations/{cross_validation_id}",
        "POST /v1/fits/{fit_id}/cross-validation",
        "GET /v1/fits/{fit_id}/design",
        "GET /v1/fits/{fit_id}/design.png",
        "GET /v1/group-fits/{group_fit_id}",
        "POST /v1/group-fits/{group_fit_id}/cancel",
        "GET /v1/group-fits/{group_fit_id}/plot",
    } <= set(checked)
    other_h = {"X-API-Key": other}
    assert service.get(f"/v1/fits?dataset={ds}", headers=other_h).json()["total"] == 0
    assert (
        service.post("/v1/fits", json={"dataset": ds}, headers=other_h).json()["detail"]
        == f"no dataset {ds!r} in your lab"
    )
    # Lab A's things are untouched by all that.
    mine = {"X-API-Key": lab_key}
    assert service.get(f"/v1/datasets/{ds}", headers=mine).status_code == 200
    assert service.get(f"/v1/fits/{fit}", headers=mine).json()["status"] == "queued"


@SQLITE
def test_admin_routes_refuse_lab_keys(service, lab_key):
    admin_routes = _operations(service, "/v1/admin")
    assert admin_routes, "no admin routes are mounted"
    values = {"name": "firefly", "alias": "default", "version": "1"}
    for method, path in admin_routes:
        params = set(re.findall(r"\{(\w+)\}", path))
        url = path.format(**{p: values.get(p, "0" * 32) for p in params})
        r = service.request(method, url, json={} if method == "POST" else None, headers={"X-API-Key": lab_key})
        assert r.status_code == 403 and r.headers["content-type"].startswith(PROBLEM), f"{method} {url}: {r.text}"
        assert r.json()["detail"] == "this route needs an admin key"


@pytest.mark.parametrize(
    "key",
    ["../x", "/abs", "a//b", "a/../b", "a/./b", "", ".", "..", "a\\b", "x\x00", "datasets/", "~/x", "a/b/../../../etc"],
)
def test_store_keys_refuse_traversal(tmp_path, key):
    from app.storage.store import LocalStore

    store = LocalStore(tmp_path / "store")
    with pytest.raises(ValueError, match="invalid artifact key"):
        store._path(key)
    with pytest.raises(ValueError):
        store.put(key, b"x")
    assert not any((tmp_path / "store").iterdir()) and sorted(p.name for p in tmp_path.iterdir()) == ["store"]


@SQLITE
def test_a_path_like_file_name_is_only_a_label(service, lab_key, settings, simulated_csv, tmp_path):
    before = sorted(p.name for p in tmp_path.iterdir())
    r = upload(service, lab_key, simulated_csv, filename="../../../../../../tmp/..\\evil.csv")
    assert r.status_code == 201, r.text
    body = r.json()
    assert body["filename"] == "evil.csv"
    root = settings.resolved_artifact_dir
    stored = sorted(str(p.relative_to(root / "datasets")) for p in (root / "datasets").rglob("*"))
    assert stored == [body["id"], f"{body['id']}/canonical.csv", f"{body['id']}/upload"]
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_nothing_unpickles(tmp_path):
    """No module of the service, the worker or the science core can unpickle: no pickle-family import,
    no torch.load; the broker speaks JSON only."""
    forbidden_modules = {"pickle", "cPickle", "_pickle", "dill", "cloudpickle", "joblib", "shelve", "marshal"}
    offenders = []
    for path in sorted(p for d in ("app", "worker", "models") for p in (ROOT / d).rglob("*.py")):
        tree = ast.parse(path.read_text(), str(path))
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name.split(".")[0] for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module.split(".")[0]]
            if forbidden_modules & set(names):
                offenders.append(f"{path.relative_to(ROOT)}:{node.lineno} imports {names}")
            if (
                isinstance(node, ast.Attribute)
                and node.attr == "load"
                and isinstance(node.value, ast.Name)
                and node.value.id == "torch"
            ):
                offenders.append(f"{path.relative_to(ROOT)}:{node.lineno} calls torch.load")
    assert not offenders, offenders
    from app.core.broker import make_celery
    from app.core.settings import Settings

    conf = make_celery(Settings(home=tmp_path)).conf
    assert list(conf.accept_content) == ["json"] and conf.task_serializer == "json"
    assert conf.result_serializer in (None, "json")


def test_bundles_load_only_through_the_checked_loader():
    """The service and the worker load bundles only with app.services.registry.load_ensemble, which checks the
    weights against the manifest's sha256 and that against the registry's (next test)."""
    callers = [
        f"{path.relative_to(ROOT)}:{node.lineno}"
        for path in sorted(p for d in ("app", "worker") for p in (ROOT / d).rglob("*.py"))
        for node in ast.walk(ast.parse(path.read_text()))
        if isinstance(node, ast.Call)
        and getattr(node.func, "id", getattr(node.func, "attr", None)) in ("load_bundle", "load_file")
    ]
    assert callers and all(c.startswith("app/services/registry.py:") for c in callers), callers


def test_bundle_sha256_is_checked_at_load(tmp_path):
    from app.services.registry import load_ensemble
    from app.storage.store import LocalStore
    from models.agent.bundle import BundleError, read_manifest, shipped_path

    store = LocalStore(tmp_path / "store")
    store.copy_tree(shipped_path("single"), "ensembles/firefly/1")
    folder = store.path("ensembles/firefly/1")
    sha = read_manifest(folder)["weights_sha256"]
    assert load_ensemble(store, "ensembles/firefly/1", sha).sha256 == sha
    with pytest.raises(BundleError):  # the registry recorded another digest: a swapped bundle
        load_ensemble(store, "ensembles/firefly/1", "0" * 64)
    weights = folder / "weights.safetensors"
    data = bytearray(weights.read_bytes())
    data[-1] ^= 0xFF
    weights.write_bytes(bytes(data))
    with pytest.raises(BundleError):  # weights changed on disk
        load_ensemble(store, "ensembles/firefly/1", sha)
    # ... and a manifest rewritten to match them is still not the registry's.
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["weights_sha256"] = hashlib.sha256(bytes(data)).hexdigest()
    (folder / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(BundleError):
        load_ensemble(store, "ensembles/firefly/1", sha)
    shutil.rmtree(folder)


def test_every_member_of_an_ensemble_bundle_is_checked_at_load(tmp_path):
    """The registry's sha256 of a K-network version is the set's digest; a member altered or missing
    refuses the whole bundle."""
    from app.services.registry import load_ensemble
    from app.storage.store import LocalStore
    from models.agent.bundle import BundleError, read_manifest, shipped_path

    store = LocalStore(tmp_path / "store")
    store.copy_tree(shipped_path("default"), "ensembles/firefly/2")
    folder = store.path("ensembles/firefly/2")
    manifest = read_manifest(folder)
    sha, members = manifest["weights_sha256"], [m["weights"] for m in manifest["members"]]
    assert len(members) >= 2 and sha not in {m["weights_sha256"] for m in manifest["members"]}
    assert load_ensemble(store, "ensembles/firefly/2", sha).size == len(members)
    last = folder / members[-1]
    original = last.read_bytes()
    data = bytearray(original)
    data[-1] ^= 0x01
    last.write_bytes(bytes(data))
    with pytest.raises(BundleError, match="member"):
        load_ensemble(store, "ensembles/firefly/2", sha)
    last.unlink()
    with pytest.raises(BundleError, match="missing"):
        load_ensemble(store, "ensembles/firefly/2", sha)
    last.write_bytes(original)
    assert load_ensemble(store, "ensembles/firefly/2", sha).sha256 == sha


@SQLITE
def test_openapi_documents_every_problem(service):
    """Every error an operation can answer is in its OpenAPI responses, as problem+json with the
    Problem schema (what schemathesis checks the live answers against)."""
    spec = service.get("/openapi.json").json()
    assert "HTTPValidationError" not in spec["components"]["schemas"]  # FastAPI's 422 body is never sent
    for path, operations in spec["paths"].items():
        for method, op in operations.items():
            errors = {code: r for code, r in op["responses"].items() if int(code) >= 400}
            for code, r in errors.items():
                assert r["content"] == {PROBLEM: {"schema": {"$ref": "#/components/schemas/Problem"}}}, (path, code)
            if path not in ("/healthz", "/readyz", "/metrics"):
                assert {"401", "429"} <= set(errors), (method, path, sorted(errors))
                assert "Retry-After" in errors["429"]["headers"]
