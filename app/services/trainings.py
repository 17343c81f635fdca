"""Trainings (admin): a new version of an ensemble trained by jobs on queue `train`.

Training jobs are jobs of kind "train" with the same shape and statuses as fits. Like every job
they belong to the caller's lab: an admin sees the trainings started with keys of their own lab.
The registry they feed (versions, aliases) is global. A request reserves the next version as
`training` together with its job; the worker registers it `ready` (fenced by its lease), and a
training that ends badly leaves it `failed` (settle_trainings).

A training of K ≥ 2 members is one parent job (kind "train", the resource) with K child jobs
(kind "train-member", one network each, seeds seed, seed + 1, …) that run in parallel on any
workers of the queue; the parent's own run is the join: once every member has succeeded it
assembles them into one bundle with the set's checks and registers the version
(app/services/jobs.py has the parent/child machinery, worker/train.py the bodies).
"""

from __future__ import annotations

import hashlib
import json
from typing import Any, Callable

from celery import Celery
from sqlalchemy import CursorResult, func, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.core.ids import new_id
from app.core.problems import Problem
from app.db.orm import EnsembleVersion, Job
from app.db.repositories import Jobs
from app.schemas.trainings import TrainingCreate, TrainingList, TrainingOut
from app.services import jobs as job_rows
from app.services import quotas
from app.services.idempotency import Answer, IdempotentRequest, replay
from app.services.registry import version
from models.agent.td3 import config_to_dict, preset
from models.agent.training import SpecError, build_spec

CREATE_ENDPOINT = "POST /v1/admin/ensembles"
MEMBER_KIND = "train-member"
MAX_SEED = 2**31 - 1


def training_out(job: Job) -> TrainingOut:
    fields = job_rows.job_fields(job, f"/v1/admin/trainings/{job.id}")
    return TrainingOut(**fields, result=job.result)


def create(
    session: Session,
    celery: Celery,
    body: TrainingCreate,
    lab_id: str,
    key_id: str,
    max_attempts: int,
    idempotency_key: str | None,
    rules: quotas.Policy,
) -> Answer:
    """Reserve the next version of body.name as `training` with its job (and, for K ≥ 2 members,
    the members' child jobs); queue the job, or the members. Past the lab's active-jobs quota: 429,
    and the version is not reserved (the same transaction)."""
    # members left out when 1: a one-network request hashes as it did before the field existed.
    dumped = body.model_dump_json(exclude={"members"} if body.members == 1 else None)
    request = IdempotentRequest(lab_id, CREATE_ENDPOINT, idempotency_key, hashlib.sha256(dumped.encode()).hexdigest())
    replayed = replay(session, request)
    if replayed is not None:
        return replayed
    if body.seed + body.members - 1 > MAX_SEED:
        raise Problem(
            422,
            "Invalid training request",
            f"seed {body.seed} + {body.members} members passes the largest seed {MAX_SEED}",
            slug="invalid-training-request",
            field="seed",
        )
    try:
        spec = build_spec(body.world.model_dump(exclude_none=True) if body.world else None, body.prior)
    except SpecError as e:
        raise Problem(422, "Invalid training request", str(e), slug="invalid-training-request", field=e.field) from None
    parent = _parent(session, body)
    config = _training_config(body, parent)
    options: dict[str, Any] = {
        "preset": body.preset,
        "overrides": body.overrides.model_dump(exclude_none=True),
        "prior": body.prior,
        "world": body.world.model_dump(exclude_none=True) if body.world else None,
        "seed": body.seed,
        "parent_version": body.parent_version,
        "members": body.members,
        # Resolved now, so a change of presets or defaults while the job waits changes nothing.
        "config": config,
        "task": spec.to_dict(),
    }
    if body.members > 1:
        options["seeds"] = [body.seed + k for k in range(body.members)]

    def make_job(number: int) -> Job:
        return Job(
            id=new_id(),
            kind="train",
            lab_id=lab_id,
            ensemble_name=body.name,
            ensemble_version=number,
            ensemble_ref=f"{body.name}:{number}",
            options=options,
            max_attempts=max_attempts,
        )

    job, _ = reserve_version(
        session,
        body.name,
        f"{spec.name}/{spec.version}",
        make_job,
        training_config=config,
        seed=body.seed,
        parent_version=body.parent_version,
        created_by=key_id,
    )
    members = [member_job(job, k, max_attempts) for k in range(body.members)] if body.members > 1 else []
    if members:
        job.progress = job_rows.roll_up(members)

    def answer() -> Answer:
        out = training_out(job)
        return Answer(202, json.loads(out.model_dump_json()), out.links["self"])

    return job_rows.submit(session, celery, [job, *members], request, answer, rules)


def member_job(parent: Job, k: int, max_attempts: int) -> Job:
    """Member k of an ensemble training: one network of the parent's recipe, with seed + k."""
    options = parent.options
    seed = options["seed"] + k
    return Job(
        id=new_id(),
        kind=MEMBER_KIND,
        parent_id=parent.id,
        lab_id=parent.lab_id,
        ensemble_name=parent.ensemble_name,
        ensemble_version=parent.ensemble_version,
        ensemble_ref=parent.ensemble_ref,
        status="queued",
        attempts=0,
        max_attempts=max_attempts,
        cancel_requested=False,
        options={
            "member": k,
            "seed": seed,
            "preset": options["preset"],
            "parent_version": options["parent_version"],
            "config": {**options["config"], "seed": seed},
            "task": options["task"],
        },
        progress={"stage": "queued", "updates": 0, "total_updates": options["config"]["total_updates"]},
    )


def _parent(session: Session, body: TrainingCreate) -> EnsembleVersion | None:
    if body.parent_version is None:
        return None
    row = version(session, body.name, body.parent_version)
    if row is None:
        raise Problem(
            404,
            "Unknown ensemble",
            f"no ensemble version {body.name}:{body.parent_version} to fine-tune from",
            slug="unknown-ensemble",
            field="parent_version",
        )
    if row.status != "ready":
        raise Problem(
            409,
            "Ensemble not ready",
            f"{body.name}:{body.parent_version} is {row.status}",
            slug="ensemble-not-ready",
            field="parent_version",
        )
    return row


def _training_config(body: TrainingCreate, parent: EnsembleVersion | None) -> dict[str, Any]:
    """The preset with the overrides; a fine-tune keeps the parent's actor architecture."""
    overrides = body.overrides.given()
    if parent is not None:
        assert parent.manifest is not None
        hidden = tuple(parent.manifest["architecture"]["actor"]["hidden"])
        if overrides.setdefault("actor_hidden", hidden) != hidden:
            raise Problem(
                422,
                "Invalid training request",
                f"overrides.actor_hidden {list(overrides['actor_hidden'])} "
                f"differs from the parent's {list(hidden)}; fine-tuning keeps the parent's architecture",
                slug="invalid-training-request",
                field="overrides.actor_hidden",
            )
    return config_to_dict(preset(body.preset, seed=body.seed, **overrides))


def page(session: Session, lab_id: str, limit: int, offset: int, status: str | None) -> TrainingList:
    settle(session)
    rows, total = Jobs(session, lab_id, "train").page(limit, offset, status=status)
    return TrainingList(items=[training_out(r) for r in rows], total=total, limit=limit, offset=offset)


def get(session: Session, lab_id: str, training_id: str) -> TrainingOut:
    settle(session)
    return training_out(Jobs(session, lab_id, "train").get(training_id))


def cancel(session: Session, lab_id: str, training_id: str) -> TrainingOut:
    """The training and its members: queued ones at once, running ones at their next step."""
    job = job_rows.cancel(session, Jobs(session, lab_id, "train").get(training_id))
    settle_trainings(session)
    return training_out(session.get(Job, job.id, populate_existing=True) or job)


def settle(session: Session) -> None:
    """Parents up to date with their members (a member's failure fails its training), then the
    versions of trainings that ended badly failed."""
    job_rows.settle_parents(session)
    settle_trainings(session)


# -- the version a training reserves, registers or fails -------------------------------------------


def next_version(session: Session, name: str) -> int:
    return (
        int(
            session.scalar(
                select(func.coalesce(func.max(EnsembleVersion.version), 0)).where(EnsembleVersion.name == name)
            )
            or 0
        )
        + 1
    )


def reserve_version(
    session: Session, name: str, task: str, make_job: Callable[[int], Job], **fields: Any
) -> tuple[Job, EnsembleVersion]:
    """Reserve the next version number of `name`: a row in status `training`, linked to the job
    `make_job(version)` builds, both flushed in the session's transaction (the caller commits them
    together). Two requests racing for one number: the loser's insert violates the unique
    (name, version), and it retries with the next number."""
    for _ in range(5):
        number = next_version(session, name)
        job = make_job(number)
        session.add(job)
        session.flush()
        row = EnsembleVersion(name=name, version=number, task=task, status="training", job_id=job.id, **fields)
        session.add(row)
        try:
            session.flush()
            return job, row
        except IntegrityError:
            session.rollback()
    raise Problem(
        409, "Version conflict", f"could not reserve a version number for {name!r}; retry", slug="version-conflict"
    )


def version_of_job(session: Session, job_id: str) -> EnsembleVersion | None:
    return session.scalar(select(EnsembleVersion).where(EnsembleVersion.job_id == job_id))


def register_trained(session: Session, job_id: str, lease_owner: str, **values: Any) -> bool:
    """Mark the version a training job reserved `ready`, only while that job is still running
    under this lease owner: a worker that lost its lease registers nothing. Returns whether it did."""
    held = (Job.id == job_id, Job.lease_owner == lease_owner, Job.status == "running")
    session.execute(select(Job.id).where(*held).with_for_update())  # PostgreSQL: the reaper waits for us
    result = session.execute(
        update(EnsembleVersion)
        .where(
            EnsembleVersion.job_id == job_id, EnsembleVersion.status == "training", select(Job.id).where(*held).exists()
        )
        .values(status="ready", **values)
    )
    assert isinstance(result, CursorResult)
    session.commit()
    return result.rowcount == 1


def settle_trainings(session: Session) -> int:
    """Versions still `training` whose job ended without success become `failed`, with the reason
    in their metrics. Covers every way a training ends badly: an error or a cancel in the worker,
    a cancel while queued, the reaper giving up on a job whose workers kept dying."""
    rows = session.execute(
        select(EnsembleVersion.id, EnsembleVersion.job_id, Job.status, Job.error)
        .join(Job, Job.id == EnsembleVersion.job_id)
        .where(EnsembleVersion.status == "training", Job.status.in_(("failed", "cancelled")))
    ).all()
    for version_id, job_id, status, error in rows:
        detail = (error or {}).get("detail") or (
            "the training job was cancelled" if status == "cancelled" else "the training job failed"
        )
        session.execute(
            update(EnsembleVersion)
            .where(EnsembleVersion.id == version_id, EnsembleVersion.status == "training")
            .values(status="failed", metrics={"failure": {"reason": status, "detail": detail, "job": job_id}})
        )
    session.commit()
    return len(rows)
