"""The key lifecycle in app/services/keys.py, on SQLite and PostgreSQL: a revoked key is refused at
once; a rotated key works during its grace period and is refused after it (the clock is moved by
setting expires_at in the past); last use is recorded at most once a minute; listings never show a
secret or a hash; every create, rotate and revoke leaves an audit row (app/services/audit.py)."""

from __future__ import annotations

import datetime as dt

import pytest
from sqlalchemy import select, update

from app.core.problems import Problem
from app.core.security import parse_key, secret_sha256
from app.db.orm import ApiKey, AuditEvent, utcnow
from app.db.session import session_factory
from app.services import audit, keys

DAY = dt.timedelta(days=1)


@pytest.fixture
def sessions(database_url):
    return session_factory(database_url)


def _key_id(presented: str) -> str:
    parsed = parse_key(presented)
    assert parsed is not None
    return parsed.key_id


def _set(sessions, key_id: str, **values):
    """Move a key's clock: write its columns directly, as time passing would leave them."""
    with sessions() as s:
        s.execute(update(ApiKey).where(ApiKey.key_id == key_id).values(**values))
        s.commit()


def _row(sessions, key_id: str) -> ApiKey:
    with sessions() as s:
        row = s.scalar(select(ApiKey).where(ApiKey.key_id == key_id))
        assert row is not None
        return row


def _events(sessions, subject: str) -> list[AuditEvent]:
    with sessions() as s:
        return list(s.scalars(select(AuditEvent).where(AuditEvent.subject == subject).order_by(AuditEvent.id)))


def test_a_revoked_key_is_refused_from_the_next_authentication(sessions):
    with sessions() as s:
        presented = keys.create_key(s, "lab-a")
    key_id = _key_id(presented)
    with sessions() as s:
        assert keys.authenticate(s, presented) is not None
    with sessions() as s:
        out = keys.revoke(s, key_id, actor="admin-key")
    assert out.status == "revoked" and out.revoked_at is not None
    with sessions() as s:
        assert keys.authenticate(s, presented) is None
    [created, revoked] = _events(sessions, key_id)
    assert (created.action, created.actor, created.detail) == ("key.create", "cli", {"admin": False, "new_lab": True})
    assert (revoked.action, revoked.actor, revoked.lab_id) == ("key.revoke", "admin-key", out.lab_id)


def test_revoking_twice_or_an_unknown_key_is_a_clear_error(sessions):
    with sessions() as s:
        key_id = _key_id(keys.create_key(s, "lab-a"))
        keys.revoke(s, key_id, actor="cli")
    with sessions() as s, pytest.raises(Problem) as again:
        keys.revoke(s, key_id, actor="cli")
    assert again.value.status == 409 and "already revoked" in (again.value.detail or "")
    for unknown in ("0123456789abcdef", "not-a-key-id", "\x00", "a" * 5000):
        with sessions() as s, pytest.raises(Problem) as missing:
            keys.revoke(s, unknown, actor="cli")
        assert missing.value.status == 404
    assert [e.action for e in _events(sessions, key_id)] == ["key.create", "key.revoke"]  # the refusals: none


def test_a_rotated_key_works_during_its_grace_and_is_refused_after(sessions):
    with sessions() as s:
        old = keys.create_key(s, "lab-a", admin=True)
    old_id = _key_id(old)
    before = utcnow()
    with sessions() as s:
        rotated = keys.rotate(s, old_id, actor="cli", grace=DAY)
    after = utcnow()
    assert rotated.admin and rotated.lab == "lab-a" and rotated.status == "active" and rotated.key_id != old_id
    assert rotated.replaces.key_id == old_id and rotated.replaces.replaced_by == rotated.key_id
    assert rotated.replaces.status == "expiring"
    assert rotated.replaces.expires_at is not None and before + DAY <= rotated.replaces.expires_at <= after + DAY
    with sessions() as s:
        old_row, new_row = keys.authenticate(s, old), keys.authenticate(s, rotated.key)
        assert old_row is not None and new_row is not None
        assert (new_row.lab_id, new_row.is_admin) == (old_row.lab_id, True)
    _set(sessions, old_id, expires_at=utcnow() - dt.timedelta(seconds=1))  # the grace period is over
    with sessions() as s:
        assert keys.authenticate(s, old) is None
        assert keys.authenticate(s, rotated.key) is not None
        assert {k.key_id: k.status for k in keys.list_keys(s).items} == {old_id: "expired", rotated.key_id: "active"}
    [_, event] = _events(sessions, old_id)
    assert event.action == "key.rotate" and event.detail is not None
    assert event.detail["new_key_id"] == rotated.key_id and event.detail["grace_seconds"] == DAY.total_seconds()
    assert rotated.key not in str(event.detail) and old not in str(event.detail)


def test_a_zero_grace_refuses_the_old_key_at_once(sessions):
    with sessions() as s:
        old = keys.create_key(s, "lab-a")
        rotated = keys.rotate(s, _key_id(old), actor="cli", grace=dt.timedelta(0))
    with sessions() as s:
        assert keys.authenticate(s, old) is None and keys.authenticate(s, rotated.key) is not None


def test_rotation_is_refused_for_a_revoked_an_expired_or_an_already_rotated_key(sessions):
    with sessions() as s:
        revoked, rotated, expired = (_key_id(keys.create_key(s, "lab-a")) for _ in range(3))
        keys.revoke(s, revoked, actor="cli")
        keys.rotate(s, rotated, actor="cli", grace=DAY)
    _set(sessions, expired, expires_at=utcnow() - dt.timedelta(minutes=1))
    for key_id, says in ((revoked, "is revoked"), (rotated, "already rotated"), (expired, "has expired")):
        with sessions() as s, pytest.raises(Problem) as refused:
            keys.rotate(s, key_id, actor="cli", grace=DAY)
        assert refused.value.status == 409 and says in (refused.value.detail or ""), refused.value.detail
    with sessions() as s:
        assert len(keys.list_keys(s, "lab-a").items) == 4  # the three, and the one rotation made


def test_last_use_is_recorded_at_most_once_a_minute(sessions):
    with sessions() as s:
        presented = keys.create_key(s, "lab-a")
    key_id = _key_id(presented)
    assert _row(sessions, key_id).last_used_at is None
    with sessions() as s:
        row = keys.authenticate(s, presented)
        assert row is not None and row not in s.dirty  # the route's own commit writes nothing more
    first = _row(sessions, key_id).last_used_at
    assert first is not None
    with sessions() as s:
        assert keys.authenticate(s, presented) is not None
    assert _row(sessions, key_id).last_used_at == first  # within the minute: no write
    earlier = utcnow() - dt.timedelta(minutes=2)
    _set(sessions, key_id, last_used_at=earlier)
    with sessions() as s:
        assert keys.authenticate(s, presented) is not None
    latest = _row(sessions, key_id).last_used_at
    assert latest is not None and latest > earlier + dt.timedelta(minutes=1)
    with sessions() as s:
        [listed] = keys.list_keys(s).items
    assert listed.last_used_at == latest


def test_a_wrong_secret_records_no_use(sessions):
    with sessions() as s:
        key_id = _key_id(keys.create_key(s, "lab-a"))
        assert keys.authenticate(s, f"irc_{key_id}_{'x' * 43}") is None
    assert _row(sessions, key_id).last_used_at is None


def test_the_listing_shows_no_secret_and_no_hash_and_filters_by_lab(sessions):
    with sessions() as s:
        a = keys.create_key(s, "lab-a")
        b = keys.create_key(s, "lab-b", admin=True)
        rotated = keys.rotate(s, _key_id(a), actor="cli", grace=DAY)
    with sessions() as s:
        everything = keys.list_keys(s)
        only_b = keys.list_keys(s, "lab-b")
        with pytest.raises(Problem) as unknown:
            keys.list_keys(s, "lab-nope")
    assert unknown.value.status == 404
    text = everything.model_dump_json()
    for presented in (a, b, rotated.key):
        parsed = parse_key(presented)
        assert parsed is not None
        assert parsed.secret not in text and secret_sha256(parsed.secret) not in text
    assert [(k.lab, k.key_id) for k in everything.items] == [
        ("lab-a", _key_id(a)),
        ("lab-a", rotated.key_id),
        ("lab-b", _key_id(b)),
    ]
    assert [(k.key_id, k.admin) for k in only_b.items] == [(_key_id(b), True)]


def test_the_audit_listing_pages_and_filters(sessions):
    with sessions() as s:
        a = _key_id(keys.create_key(s, "lab-a"))
        b = _key_id(keys.create_key(s, "lab-b"))
        keys.rotate(s, a, actor="admin-1", grace=DAY)
        keys.revoke(s, b, actor="admin-2")
    with sessions() as s:
        everything = audit.page(s, limit=50, offset=0)
        lab_a = audit.page(s, limit=50, offset=0, lab="lab-a")
        revokes = audit.page(s, limit=50, offset=0, action="key.revoke")
        second = audit.page(s, limit=1, offset=1)
        with pytest.raises(Problem) as unknown:
            audit.page(s, limit=50, offset=0, lab="lab-nope")
    assert unknown.value.status == 404
    assert [(e.action, e.subject) for e in everything.items] == [
        ("key.revoke", b),
        ("key.rotate", a),
        ("key.create", b),
        ("key.create", a),
    ]
    assert everything.total == 4 and [e.lab for e in everything.items] == ["lab-b", "lab-a", "lab-b", "lab-a"]
    assert [e.action for e in lab_a.items] == ["key.rotate", "key.create"] and lab_a.total == 2
    assert [(e.actor, e.subject) for e in revokes.items] == [("admin-2", b)]
    assert second.total == 4 and [e.action for e in second.items] == ["key.rotate"]


def test_an_event_recorded_with_a_change_that_rolls_back_is_gone(sessions):
    """record() adds to the caller's transaction: no audit row claims what did not happen."""
    with sessions() as s:
        audit.record(s, "test.event", "cli", None, "x", {"n": 1})
        s.rollback()
    with sessions() as s:
        assert audit.page(s, limit=50, offset=0, action="test.event").total == 0
        audit.record(s, "test.event", "cli", None, "x", {"n": 1})
        s.commit()
    with sessions() as s:
        [event] = audit.page(s, limit=50, offset=0, action="test.event").items
    assert (event.actor, event.lab_id, event.lab, event.subject, event.detail) == ("cli", None, None, "x", {"n": 1})
