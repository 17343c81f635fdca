"""Admin routes (admin keys only): train a new ensemble version, follow and cancel trainings, move
aliases.

Training jobs are jobs of kind "train" with the same shape and statuses as fits. Like every job
they belong to the caller's lab: an admin sees the trainings started with keys of their own lab.
The registry they feed (versions, aliases) is global.
"""

from __future__ import annotations

import hashlib
from typing import Annotated

from fastapi import APIRouter, Header, Path, Request, Response
from sqlalchemy import select

from app import jobs as job_rows
from app.api.routes.fits import PROBLEM, job_out, submit
from app.deps import AdminDep, Limit, Offset, SessionDep, SettingsDep
from app.idempotency import replay
from app.orm import EnsembleVersion, Job, new_id
from app.problems import Problem
from app.registry import move_alias, reserve_version, settle_trainings
from app.repositories import Jobs
from app.schemas import AliasMove, AliasOut, JobList, JobOut, JobStatus, TrainingCreate
from models.agent.td3 import config_to_dict, preset
from models.agent.training import SpecError, build_spec

router = APIRouter(prefix="/v1/admin", tags=["admin"])
CREATE_ENDPOINT = "POST /v1/admin/ensembles"
NAME = r"^[a-z][a-z0-9-]{0,99}$"


def _parent(session, body: TrainingCreate) -> EnsembleVersion | None:
    if body.parent_version is None:
        return None
    row = session.scalar(select(EnsembleVersion).where(EnsembleVersion.name == body.name,
                                                       EnsembleVersion.version == body.parent_version))
    if row is None:
        raise Problem(404, "Unknown ensemble", f"no ensemble version {body.name}:{body.parent_version} to "
                      "fine-tune from", slug="unknown-ensemble", field="parent_version")
    if row.status != "ready":
        raise Problem(409, "Ensemble not ready", f"{body.name}:{body.parent_version} is {row.status}",
                      slug="ensemble-not-ready", field="parent_version")
    return row


def _training_config(body: TrainingCreate, parent: EnsembleVersion | None) -> dict:
    """The preset with the overrides; a fine-tune keeps the parent's actor architecture."""
    overrides = body.overrides.given()
    if parent is not None:
        hidden = tuple(parent.manifest["architecture"]["actor"]["hidden"])
        if overrides.setdefault("actor_hidden", hidden) != hidden:
            raise Problem(422, "Invalid training request", f"overrides.actor_hidden {list(overrides['actor_hidden'])} "
                          f"differs from the parent's {list(hidden)}; fine-tuning keeps the parent's architecture",
                          slug="invalid-training-request", field="overrides.actor_hidden")
    return config_to_dict(preset(body.preset, seed=body.seed, **overrides))


def _training(session, admin, training_id: str) -> Job:
    return Jobs(session, admin.lab_id, "train").get(training_id)


@router.post("/ensembles", status_code=202, response_model=JobOut, operation_id="create_training",
             summary="Train a new version of an ensemble (a job on queue train)",
             responses={403: PROBLEM, 404: PROBLEM, 409: PROBLEM, 422: PROBLEM})
def create_training(body: TrainingCreate, request: Request, response: Response, session: SessionDep,
                    settings: SettingsDep, admin: AdminDep,
                    idempotency_key: Annotated[str | None, Header()] = None):
    request_sha = hashlib.sha256(body.model_dump_json().encode()).hexdigest()
    replayed = replay(session, admin.lab_id, CREATE_ENDPOINT, idempotency_key, request_sha)
    if replayed is not None:
        return replayed
    try:
        spec = build_spec(body.world.model_dump(exclude_none=True) if body.world else None, body.prior)
    except SpecError as e:
        raise Problem(422, "Invalid training request", str(e), slug="invalid-training-request", field=e.field) from None
    parent = _parent(session, body)
    config = _training_config(body, parent)
    options = {"preset": body.preset, "overrides": body.overrides.model_dump(exclude_none=True),
               "prior": body.prior, "world": body.world.model_dump(exclude_none=True) if body.world else None,
               "seed": body.seed, "parent_version": body.parent_version,
               # Resolved now, so a change of presets or defaults while the job waits changes nothing.
               "config": config, "task": spec.to_dict()}

    def make_job(version: int) -> Job:
        return Job(id=new_id(), kind="train", lab_id=admin.lab_id, ensemble_name=body.name,
                   ensemble_version=version, ensemble_ref=f"{body.name}:{version}", options=options,
                   max_attempts=settings.max_attempts)

    job, _ = reserve_version(session, body.name, f"{spec.name}/{spec.version}", make_job,
                             training_config=config, seed=body.seed, parent_version=body.parent_version,
                             created_by=admin.key_id)
    return submit(request, session, settings, job, admin.lab_id, CREATE_ENDPOINT, idempotency_key, request_sha,
                  response)


@router.get("/trainings", response_model=JobList, operation_id="list_trainings",
            summary="Your lab's training jobs, newest first", responses={403: PROBLEM})
def list_trainings(session: SessionDep, admin: AdminDep, status: JobStatus | None = None,
                   limit: Limit = 50, offset: Offset = 0):
    settle_trainings(session)
    rows, total = Jobs(session, admin.lab_id, "train").page(limit, offset, status=status)
    return JobList(items=[job_out(r, listing=True) for r in rows], total=total, limit=limit, offset=offset)


@router.get("/trainings/{training_id}", response_model=JobOut, operation_id="get_training",
            summary="A training job: status, progress (updates, episodes, return, success, ETA), result",
            responses={403: PROBLEM, 404: PROBLEM})
def get_training(training_id: str, session: SessionDep, admin: AdminDep):
    settle_trainings(session)
    return job_out(_training(session, admin, training_id))


@router.post("/trainings/{training_id}/cancel", response_model=JobOut, operation_id="cancel_training",
             summary="Cancel a training: a queued one at once, a running one at its next step; its version "
                     "becomes failed", responses={403: PROBLEM, 404: PROBLEM})
def cancel_training(training_id: str, session: SessionDep, admin: AdminDep):
    job = job_rows.cancel(session, _training(session, admin, training_id))
    settle_trainings(session)
    return job_out(job)


@router.post("/ensembles/{name}/aliases/{alias}", response_model=AliasOut, operation_id="move_alias",
             summary="Point an alias (e.g. default) at a version; audited",
             responses={403: PROBLEM, 404: PROBLEM, 409: PROBLEM, 422: PROBLEM})
def move_ensemble_alias(name: Annotated[str, Path(pattern=NAME)], alias: Annotated[str, Path(pattern=NAME)],
                        body: AliasMove, session: SessionDep, admin: AdminDep):
    moved = move_alias(session, name, alias, body.version, body.force, actor=admin.key_id)
    return AliasOut(name=moved.name, alias=moved.alias, version=moved.version,
                    previous_version=moved.previous_version, forced=moved.forced, moved=moved.moved,
                    actor=moved.actor, at=moved.at)
