"""Parents and their children (app/services/jobs.py), on SQLite and PostgreSQL, without workers: the
rows alone. A parent waits for its children and is rung when the last succeeds; its progress is
theirs rolled up; a cancel of the parent cancels them; a child that fails, or that the reaper gives
up on, fails the parent with its error and cancels its siblings; children are never resources.
The same through real workers: tests/app/services/test_members.py."""

from __future__ import annotations

import datetime as dt

import pytest
from sqlalchemy import select, update

from app.core.ids import new_id
from app.db.orm import Job, Lab, utcnow
from app.services import jobs as job_rows
from app.services.idempotency import Answer, IdempotentRequest


class Bell:
    """Celery as the jobs see it: what was rung."""

    def __init__(self):
        self.rung: list[str] = []

    def send_task(self, name, args, queue, retry):
        self.rung.append(args[0])


@pytest.fixture
def sessions(settings):
    from app.db.migrate import upgrade
    from app.db.session import session_factory

    upgrade(settings.resolved_database_url)
    return session_factory(settings.resolved_database_url)


def family(sessions, k=2, max_attempts=3):
    """A parent training with k member children, submitted: (parent id, child ids, the bell)."""
    bell = Bell()
    with sessions() as session:
        lab = Lab(name=f"lab-{new_id()[:6]}")
        session.add(lab)
        session.commit()
        parent = Job(
            id=new_id(),
            kind="train",
            lab_id=lab.id,
            options={"members": k},
            max_attempts=max_attempts,
            ensemble_name="firefly",
            ensemble_version=9,
        )
        children = [
            Job(
                id=new_id(),
                kind="train-member",
                parent_id=parent.id,
                lab_id=lab.id,
                options={"member": i, "seed": 10 + i},
                max_attempts=max_attempts,
                progress={"stage": "queued", "updates": 0, "total_updates": 100},
            )
            for i in range(k)
        ]
        job_rows.submit(
            session, bell, [parent, *children], IdempotentRequest(lab.id, "test", None, "x"), lambda: Answer(202, {})
        )
        return parent.id, [c.id for c in children], bell, lab.id


def row(sessions, job_id) -> Job:
    with sessions() as session:
        return session.get(Job, job_id)


def test_a_parent_waits_for_its_children_and_is_rung_when_the_last_succeeds(sessions):
    parent, (a, b), bell, _ = family(sessions)
    assert bell.rung == [a, b]  # the children only: the parent has nothing to do yet
    with sessions() as session:
        assert job_rows.claim(session, parent, "w0", 30) is None  # its children have not succeeded
        assert job_rows.claim(session, a, "w1", 30) is not None
    p = row(sessions, parent)
    assert p.status == "running" and p.started_at is not None and p.lease_owner is None and p.attempts == 0
    with sessions() as session:
        assert job_rows.write_progress(
            session, a, "w1", {"stage": "training", "updates": 40, "total_updates": 100, "eta_s": 12.0}
        )
        assert job_rows.write_rolled_up(session, parent)
    progress = row(sessions, parent).progress
    assert progress["stage"] == "training" and progress["members_total"] == 2 and progress["members_done"] == 0
    assert progress["members_running"] == 1 and progress["updates"] == 40 and progress["total_updates"] == 200
    assert progress["eta_s"] == 12.0
    assert [(m["member"], m["seed"], m["job"], m["status"], m.get("updates")) for m in progress["members"]] == [
        (0, 10, a, "running", 40),
        (1, 11, b, "queued", 0),
    ]
    with sessions() as session:
        assert job_rows.finish(session, a, "w1", "succeeded", result={"ok": 1})
        assert job_rows.settle_family(session, parent) is False  # b has not run
        assert job_rows.claim(session, parent, "w0", 30) is None
        assert job_rows.claim(session, b, "w2", 30) is not None
        assert job_rows.finish(session, b, "w2", "succeeded", result={"ok": 2})
        assert job_rows.settle_family(session, parent) is True
    progress = row(sessions, parent).progress
    assert progress["members_done"] == 2 and progress["stage"] == "assembling"
    # The last child's worker would ring it; a lost ring is rung again by the reaper.
    rung = []
    with sessions() as session:
        session.execute(update(Job).where(Job.id == parent).values(enqueued_at=utcnow() - dt.timedelta(hours=1)))
        session.commit()
        assert job_rows.reap(session, lambda kind, job_id: rung.append((kind, job_id)), 60)["reenqueued"] == 1
        assert rung == [("train", parent)]
        assert job_rows.reap(session, lambda kind, job_id: rung.append((kind, job_id)), 60)["reenqueued"] == 0
        claimed = job_rows.claim(session, parent, "w0", 30)  # the join
    assert claimed is not None and claimed.attempts == 1 and claimed.lease_owner == "w0"
    with sessions() as session:  # while the join holds it, no roll-up overwrites what the join writes
        assert job_rows.write_progress(session, parent, "w0", {"stage": "publishing"})
        assert not job_rows.write_rolled_up(session, parent)
        assert job_rows.finish(session, parent, "w0", "succeeded", result={"joined": True})
    assert row(sessions, parent).progress["stage"] == "publishing" and row(sessions, parent).status == "succeeded"


def test_a_failed_child_fails_the_parent_with_its_error_and_cancels_the_others(sessions):
    parent, (a, b, c), _, _ = family(sessions, k=3)
    with sessions() as session:
        assert job_rows.claim(session, a, "w1", 30) and job_rows.claim(session, b, "w2", 30)
        assert job_rows.finish(session, b, "w2", "failed", error={"title": "ValueError", "detail": "boom"})
        assert job_rows.settle_family(session, parent) is False
    p = row(sessions, parent)
    assert p.status == "failed" and p.finished_at is not None
    assert p.error == {"title": "ValueError", "detail": "member 1 failed: boom", "child": b}
    assert row(sessions, c).status == "cancelled"  # queued: at once
    assert row(sessions, a).status == "running" and row(sessions, a).cancel_requested  # running: at its next step
    with sessions() as session:
        assert job_rows.heartbeat(session, a, "w1", 30) == (True, True)
        assert job_rows.finish(session, a, "w1", "cancelled")
        job_rows.settle_family(session, parent)
    assert row(sessions, parent).error["child"] == b  # settled once: the first failure stands


def test_cancelling_a_parent_cancels_its_children(sessions):
    parent, (a, b), _, lab = family(sessions)
    with sessions() as session:
        assert job_rows.claim(session, a, "w1", 30) is not None
        job_rows.cancel(session, session.get(Job, parent))
    assert row(sessions, b).status == "cancelled"
    assert row(sessions, a).status == "running" and row(sessions, a).cancel_requested
    p = row(sessions, parent)
    assert p.status == "running" and p.cancel_requested  # until its running child has stopped
    with sessions() as session:
        assert job_rows.finish(session, a, "w1", "cancelled")
        assert job_rows.settle_family(session, parent) is False
    assert row(sessions, parent).status == "cancelled"
    # A parent none of whose children had started: everything at once.
    queued, children, _, _ = family(sessions)
    with sessions() as session:
        assert job_rows.cancel(session, session.get(Job, queued)).status == "cancelled"
    assert {row(sessions, c).status for c in children} == {"cancelled"}


def test_the_reaper_fails_a_child_past_its_attempts_and_its_parent_in_the_same_round(sessions):
    parent, (a, b), _, _ = family(sessions, max_attempts=1)
    with sessions() as session:
        assert job_rows.claim(session, a, "w1", 30) is not None
        session.execute(update(Job).where(Job.id == a).values(lease_expires_at=utcnow() - dt.timedelta(seconds=1)))
        session.commit()
        counts = job_rows.reap(session, lambda kind, job_id: None, 60)
    assert counts["failed"] == 1 and counts["parents_settled"] == 1
    assert row(sessions, a).status == "failed" and row(sessions, b).status == "cancelled"
    p = row(sessions, parent)
    assert p.status == "failed" and p.error["title"] == "Worker lost" and p.error["detail"].startswith("member 0 ")


def test_a_child_whose_worker_died_is_requeued_and_its_parent_keeps_waiting(sessions):
    parent, (a, _), _, _ = family(sessions)
    rung = []
    with sessions() as session:
        assert job_rows.claim(session, a, "w1", 30) is not None
        session.execute(update(Job).where(Job.id == a).values(lease_expires_at=utcnow() - dt.timedelta(seconds=1)))
        session.commit()
        counts = job_rows.reap(session, lambda kind, job_id: rung.append((kind, job_id)), 60)
    assert counts["requeued"] == 1 and rung == [("train-member", a)]
    assert row(sessions, a).status == "queued" and row(sessions, parent).status == "running"
    with sessions() as session:
        again = job_rows.claim(session, a, "w2", 30)
    assert again is not None and again.attempts == 2


def test_children_are_not_resources(sessions):
    from app.core.problems import Problem
    from app.db.repositories import Jobs

    parent, children, _, lab = family(sessions)
    with sessions() as session:
        rows, total = Jobs(session, lab, "train").page(50, 0)
        assert [r.id for r in rows] == [parent] and total == 1
        assert Jobs(session, lab, "train-member").page(50, 0) == ([], 0)
        with pytest.raises(Problem):
            Jobs(session, lab, "train-member").get(children[0])
        assert [c.id for c in job_rows.children(session, parent)] == children
        assert session.scalars(select(Job.id).where(Job.parent_id == parent)).all()
