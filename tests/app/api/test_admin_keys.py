"""The admin key routes (/v1/admin/keys, /v1/admin/audit) over HTTP, on SQLite and PostgreSQL:
admins only (401 without a key, 403 for a lab's key); a revoked key gets 401 on its very next
request; a rotated key works during its grace period and gets 401 after it; a key's secret is in
the answer that creates it and nowhere else; every event is in the audit trail with the admin's key
id as its actor."""

from __future__ import annotations

import datetime as dt

import pytest
from sqlalchemy import update

from app.db.orm import ApiKey, utcnow
from app.db.session import session_factory
from tests.helpers.api import assert_problem, new_key


@pytest.fixture
def admin_key(service, settings):
    return new_key(settings, "lab-admin", admin=True)


def _h(key: str) -> dict[str, str]:
    return {"X-API-Key": key}


def _id(key: str) -> str:
    return key.split("_", 2)[1]


def _expire(settings, key_id: str) -> None:
    """The grace period is over: the key's expiry moved into the past."""
    with session_factory(settings.resolved_database_url)() as s:
        s.execute(update(ApiKey).where(ApiKey.key_id == key_id).values(expires_at=utcnow() - dt.timedelta(seconds=1)))
        s.commit()


ROUTES = [
    ("GET", "/v1/admin/keys", None),
    ("POST", "/v1/admin/keys", {"lab": "lab-z"}),
    ("POST", "/v1/admin/keys/0123456789abcdef/revoke", None),
    ("POST", "/v1/admin/keys/0123456789abcdef/rotate", {"grace_seconds": 60}),
    ("GET", "/v1/admin/audit", None),
]


@pytest.mark.parametrize(("method", "path", "body"), ROUTES, ids=[f"{m} {p}" for m, p, _ in ROUTES])
def test_admin_routes_refuse_a_lab_key_and_no_key(service, lab_key, method, path, body):
    assert_problem(service.request(method, path, json=body), 401, "unauthorized")
    assert_problem(service.request(method, path, json=body, headers=_h(lab_key)), 403, "forbidden")


def test_a_revoked_key_gets_401_on_its_next_request(service, admin_key, lab_key):
    assert service.get("/v1/datasets", headers=_h(lab_key)).status_code == 200
    r = service.post(f"/v1/admin/keys/{_id(lab_key)}/revoke", headers=_h(admin_key))
    assert r.status_code == 200, r.text
    assert r.json()["status"] == "revoked" and r.json()["lab"] == "lab-a"
    assert_problem(service.get("/v1/datasets", headers=_h(lab_key)), 401, "unauthorized")
    again = assert_problem(service.post(f"/v1/admin/keys/{_id(lab_key)}/revoke", headers=_h(admin_key)), 409)
    assert "already revoked" in again["detail"]
    unknown = assert_problem(service.post("/v1/admin/keys/0123456789abcdef/revoke", headers=_h(admin_key)), 404)
    assert "no API key '0123456789abcdef'" in unknown["detail"]


def test_an_admin_creates_a_key_shown_once_that_works(service, admin_key):
    r = service.post("/v1/admin/keys", json={"lab": "  lab-new  "}, headers=_h(admin_key))
    assert r.status_code == 201, r.text
    assert r.headers["cache-control"] == "no-store"
    made = r.json()
    assert made["lab"] == "lab-new" and made["admin"] is False and made["status"] == "active"
    assert made["key"].startswith(f"irc_{made['key_id']}_")
    assert service.get("/v1/datasets", headers=_h(made["key"])).status_code == 200
    assert_problem(service.get("/v1/admin/keys", headers=_h(made["key"])), 403, "forbidden")  # not an admin key
    listed = service.get("/v1/admin/keys", headers=_h(admin_key))
    assert listed.status_code == 200 and made["key"].split("_", 2)[2] not in listed.text
    assert "secret" not in listed.text and "sha256" not in listed.text


def test_a_rotated_key_works_during_its_grace_and_gets_401_after(service, settings, admin_key, lab_key):
    before = utcnow()
    r = service.post(f"/v1/admin/keys/{_id(lab_key)}/rotate", json={"grace_seconds": 3600}, headers=_h(admin_key))
    after = utcnow()
    assert r.status_code == 201, r.text
    assert r.headers["cache-control"] == "no-store"
    new = r.json()
    assert new["lab"] == "lab-a" and new["admin"] is False and new["key_id"] != _id(lab_key)
    old = new["replaces"]
    assert old["key_id"] == _id(lab_key) and old["replaced_by"] == new["key_id"] and old["status"] == "expiring"
    expires = dt.datetime.fromisoformat(old["expires_at"])
    assert before + dt.timedelta(hours=1) <= expires <= after + dt.timedelta(hours=1)
    assert "key" not in old  # the old key's secret is never shown again
    assert service.get("/v1/datasets", headers=_h(lab_key)).status_code == 200  # during the grace
    assert service.get("/v1/datasets", headers=_h(new["key"])).status_code == 200
    _expire(settings, _id(lab_key))
    assert_problem(service.get("/v1/datasets", headers=_h(lab_key)), 401, "unauthorized")
    assert service.get("/v1/datasets", headers=_h(new["key"])).status_code == 200
    statuses = {
        k["key_id"]: k["status"] for k in service.get("/v1/admin/keys?lab=lab-a", headers=_h(admin_key)).json()["items"]
    }
    assert statuses == {_id(lab_key): "expired", new["key_id"]: "active"}


def test_a_rotation_without_a_body_takes_the_grace_setting(service, settings, admin_key, lab_key):
    before = utcnow()
    r = service.post(f"/v1/admin/keys/{_id(lab_key)}/rotate", headers=_h(admin_key))
    after = utcnow()
    assert r.status_code == 201, r.text
    grace = dt.timedelta(seconds=settings.key_rotation_grace_seconds)
    assert before + grace <= dt.datetime.fromisoformat(r.json()["replaces"]["expires_at"]) <= after + grace


def test_rotation_refusals(service, admin_key, lab_key, other_key):
    too_long = service.post(
        f"/v1/admin/keys/{_id(lab_key)}/rotate", json={"grace_seconds": 10**9}, headers=_h(admin_key)
    )
    assert "grace_seconds" in assert_problem(too_long, 422)["detail"]
    assert service.post(f"/v1/admin/keys/{_id(lab_key)}/rotate", headers=_h(admin_key)).status_code == 201
    twice = assert_problem(service.post(f"/v1/admin/keys/{_id(lab_key)}/rotate", headers=_h(admin_key)), 409)
    assert "already rotated" in twice["detail"]
    assert service.post(f"/v1/admin/keys/{_id(other_key)}/revoke", headers=_h(admin_key)).status_code == 200
    revoked = assert_problem(service.post(f"/v1/admin/keys/{_id(other_key)}/rotate", headers=_h(admin_key)), 409)
    assert "is revoked" in revoked["detail"]
    assert_problem(service.post("/v1/admin/keys/..%2F..%2Fx/rotate", headers=_h(admin_key)), 404)


def test_an_admin_rotating_its_own_key_gets_an_admin_key(service, admin_key):
    r = service.post(f"/v1/admin/keys/{_id(admin_key)}/rotate", json={"grace_seconds": 0}, headers=_h(admin_key))
    assert r.status_code == 201 and r.json()["admin"] is True
    assert_problem(service.get("/v1/admin/keys", headers=_h(admin_key)), 401)  # no grace: refused at once
    assert service.get("/v1/admin/keys", headers=_h(r.json()["key"])).status_code == 200


def test_the_listing_shows_last_use_and_filters_by_lab(service, admin_key, lab_key, other_key):
    service.get("/v1/datasets", headers=_h(lab_key))
    items = service.get("/v1/admin/keys", headers=_h(admin_key)).json()["items"]
    by_id = {k["key_id"]: k for k in items}
    assert set(by_id) == {_id(admin_key), _id(lab_key), _id(other_key)}
    assert by_id[_id(lab_key)]["last_used_at"] is not None and by_id[_id(other_key)]["last_used_at"] is None
    assert by_id[_id(admin_key)]["admin"] is True and by_id[_id(lab_key)]["admin"] is False
    only_b = service.get("/v1/admin/keys", params={"lab": "lab-b"}, headers=_h(admin_key)).json()["items"]
    assert [k["key_id"] for k in only_b] == [_id(other_key)]
    unknown = assert_problem(service.get("/v1/admin/keys", params={"lab": "lab-nope"}, headers=_h(admin_key)), 404)
    assert "no lab named 'lab-nope'" in unknown["detail"]
    text = service.get("/v1/admin/keys", headers=_h(admin_key)).text
    assert not any(k.split("_", 2)[2] in text for k in (admin_key, lab_key, other_key))


def test_every_key_event_is_in_the_audit_trail(service, admin_key, lab_key):
    made = service.post("/v1/admin/keys", json={"lab": "lab-a", "admin": True}, headers=_h(admin_key)).json()
    rotated = service.post(f"/v1/admin/keys/{made['key_id']}/rotate", headers=_h(admin_key)).json()
    service.post(f"/v1/admin/keys/{_id(lab_key)}/revoke", headers=_h(admin_key))
    r = service.get("/v1/admin/audit", params={"lab": "lab-a"}, headers=_h(admin_key))
    assert r.status_code == 200, r.text
    page = r.json()
    events = [(e["action"], e["actor"], e["subject"]) for e in page["items"]]
    assert events == [
        ("key.revoke", _id(admin_key), _id(lab_key)),
        ("key.rotate", _id(admin_key), made["key_id"]),
        ("key.create", _id(admin_key), made["key_id"]),
        ("key.create", "cli", _id(lab_key)),  # the fixture's key, made as `irc keys create` makes one
    ]
    assert page["total"] == 4 and {e["lab"] for e in page["items"]} == {"lab-a"}
    assert page["items"][1]["detail"]["new_key_id"] == rotated["key_id"]
    for key in (made["key"], rotated["key"], lab_key, admin_key):
        assert key.split("_", 2)[2] not in r.text
    revokes = service.get("/v1/admin/audit?action=key.revoke&limit=1", headers=_h(admin_key)).json()
    assert revokes["total"] == 1 and revokes["limit"] == 1 and revokes["items"][0]["subject"] == _id(lab_key)
    skipped = service.get("/v1/admin/audit?lab=lab-a&offset=3", headers=_h(admin_key)).json()
    assert [e["subject"] for e in skipped["items"]] == [_id(lab_key)] and skipped["offset"] == 3
    assert_problem(service.get("/v1/admin/audit?lab=lab-nope", headers=_h(admin_key)), 404)
    assert_problem(service.get("/v1/admin/audit?action=DROP%20TABLE", headers=_h(admin_key)), 422, "invalid-request")


def test_key_routes_are_in_the_openapi_document(service):
    paths = service.get("/openapi.json").json()["paths"]
    for path, method in (
        ("/v1/admin/keys", "get"),
        ("/v1/admin/keys", "post"),
        ("/v1/admin/keys/{key_id}/revoke", "post"),
        ("/v1/admin/keys/{key_id}/rotate", "post"),
        ("/v1/admin/audit", "get"),
    ):
        responses = paths[path][method]["responses"]
        assert {"401", "403"} <= set(responses), (path, method)
