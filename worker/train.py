"""The training job: the reserved version's config → models.agent.training (train, quality checks,
bundle) → the bundle in the artifact store → the version registered `ready`.

The checkpoint lives in the artifact store under a key derived from the version, so a job
redelivered after its worker died resumes from the last checkpoint instead of from zero. The
registration is fenced by the job's lease: a worker that lost its lease registers nothing.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any

from sqlalchemy.orm import Session, sessionmaker

from app.core.settings import get_settings
from app.db.orm import EnsembleVersion, Job
from app.db.session import session_factory
from app.services import jobs as job_rows
from app.services.registry import load_ensemble, version
from app.services.trainings import register_trained, settle_trainings, version_of_job
from app.storage.keys import bundle_key, checkpoint_key
from app.storage.store import LocalStore
from models.inference.result import json_safe
from worker.lease import JobLease, LeaseLost, renew, write_progress

PROGRESS_INTERVAL_S = 1.0  # the trainer reports every vector step; the row needs far fewer writes


class Progress:
    """The training's progress on its job row, written at most once per interval."""

    def __init__(self, sessions: sessionmaker[Session], job: Job, lease: JobLease, resumed_from: int | None,
                 interval: float = PROGRESS_INTERVAL_S):
        self.sessions, self.job_id, self.lease, self.interval = sessions, job.id, lease, interval
        self.state: dict[str, Any] = {"stage": "starting", "attempt": job.attempts, "resumed_from": resumed_from}
        self.last = float("-inf")

    def write(self, force: bool = False, **changes: Any) -> None:
        self.state.update(changes)
        now = time.monotonic()
        if not force and now - self.last < self.interval:
            return
        self.last = now
        write_progress(self.sessions, self.lease, self.job_id, json_safe(self.state))

    def training(self, p: Any) -> None:
        self.write(stage="training", updates=p.updates, total_updates=p.total_updates, episodes=p.episodes,
                   env_steps=p.env_steps, mean_return=p.mean_return, success_rate=p.success_rate,
                   eval_return=p.eval_return, best_eval_return=p.best_eval_return, elapsed_s=round(p.elapsed_s, 1),
                   eta_s=None if p.eta_s is None else round(p.eta_s, 1),
                   force=p.updates >= p.total_updates)

    def stage(self, name: str, result: Any = None) -> None:
        self.write(force=True, stage=name, eta_s=None)


def training_result(row: EnsembleVersion) -> dict[str, Any]:
    """The job's result: what was registered."""
    training = (row.metrics or {}).get("training", {})
    return {"ensemble": {"name": row.name, "version": row.version, "sha256": row.sha256, "location": row.location,
                         "parent_version": row.parent_version},
            "passed_quality": row.passed_quality, "checks": (row.metrics or {}).get("checks"),
            "training": {k: training.get(k) for k in ("wall_s", "updates", "env_steps", "episodes",
                                                      "resumed_from_updates")}}


def _publish(store: LocalStore, bundle_dir: Path, key: str, sessions: sessionmaker[Session], job: Job,
             lease: JobLease) -> None:
    """Copy the bundle into the store at the version's key, while this worker still holds the lease
    (a worker that lost it may be finishing a stale run and must not touch the folder)."""
    renew(sessions, lease, job.id, get_settings().lease_seconds)
    if store.exists(key):  # published by an attempt that died before registering it
        store.delete_prefix(key)
    store.copy_tree(bundle_dir, key)  # staged, then renamed: readers never see half a bundle


def run_train(job: Job, lease: JobLease, sessions: sessionmaker[Session], store: LocalStore) -> dict[str, Any]:
    from models.agent.td3 import config_from_dict
    from models.agent.training import TrainingCancelled, resume_point, run_training
    from models.task.spec import TaskSpec

    name, number, options = job.ensemble_name, job.ensemble_version, job.options
    assert name is not None and number is not None  # a training reserves its version when it is created
    with sessions() as session:
        row = version_of_job(session, job.id)
        parent_row = None if options.get("parent_version") is None else version(session, name,
                                                                                 options["parent_version"])
    if row is None:
        raise RuntimeError(f"no ensemble version is reserved for training job {job.id}")
    if row.status == "ready":  # an earlier attempt registered it and died before finishing the job
        return training_result(row)
    if row.status != "training":
        raise RuntimeError(f"{name}:{number} is {row.status}, not training")
    spec, cfg = TaskSpec.from_dict(options["task"]), config_from_dict(options["config"])
    parent, lineage = None, None
    if parent_row is not None:
        parent = load_ensemble(store, parent_row.location, parent_row.sha256)  # sha256-checked
        lineage = {"parent": {"name": parent_row.name, "version": parent_row.version, "sha256": parent_row.sha256}}
    checkpoint = store.path(checkpoint_key(name, number))
    progress = Progress(sessions, job, lease, resume_point(checkpoint))
    progress.stage("starting")
    key = bundle_key(name, number)
    with tempfile.TemporaryDirectory(prefix="irc-train-") as scratch:
        run = run_training(spec, cfg, Path(scratch) / "bundle", checkpoint, name=name,
                           quick_quality=options["preset"] == "quick", callback=progress.training,
                           should_stop=lease.should_stop, on_stage=progress.stage, parent=parent, lineage=lineage)
        if lease.should_stop():  # cancelled during the quality checks: register nothing
            raise TrainingCancelled("training cancelled before its version was registered")
        progress.stage("publishing")
        _publish(store, Path(scratch) / "bundle", key, sessions, job, lease)
    manifest = run.manifest
    with sessions() as session:
        registered = register_trained(
            session, job.id, lease.owner, sha256=manifest["weights_sha256"], manifest=json_safe(manifest),
            metrics=json_safe(manifest["metrics"]), training_config=options["config"], seed=cfg.seed,
            parent_version=options.get("parent_version"), code_version=manifest["code_version"],
            passed_quality=bool(manifest["metrics"]["passed"]), location=key)
        if not registered:
            raise LeaseLost(job.id)
        row = version_of_job(session, job.id)
    assert row is not None
    store.delete_prefix(checkpoint_key(name, number))  # registered: nothing will resume from it
    progress.stage("registered")
    return training_result(row)


def after_training(job_id: str) -> None:
    """Once the task is over: a version whose job ended badly becomes `failed`, and a job that will
    not run again needs its checkpoint no more."""
    cfg = get_settings()
    with session_factory(cfg.resolved_database_url)() as session:
        settle_trainings(session)
        job = session.get(Job, job_id)
    if job is not None and job.status in job_rows.TERMINAL and job.ensemble_name and job.ensemble_version:
        store = LocalStore(cfg.resolved_artifact_dir)
        store.delete_prefix(checkpoint_key(job.ensemble_name, job.ensemble_version))
