"""The training jobs: the reserved version's config → models.agent.training (train, quality checks,
bundle) → the bundle in the artifact store → the version registered `ready`.

One network (`members: 1`): the training job does it all (run_train). K members: each member is a
child job (run_member) that trains one network with its seed into a member bundle stored under
keys.member_bundle_key; the training job itself is the join (run_join), claimed once every member
has succeeded: it assembles the members (models.agent.training.assemble_ensemble: one bundle of
format 2 with the set's checks) and registers the version.

Checkpoints live in the artifact store under keys derived from the version (and the member), so a
job redelivered after its worker died resumes from the last checkpoint instead of from zero, and a
member whose bundle is already stored is not trained again. The trainer writes them into the
store's working folder for the key (the folder store's own; the database store's local copy, stored
back each time the trainer has written a new one: `CheckpointUpload`). The registration is fenced
by the training job's lease: a worker that lost its lease registers nothing.
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path
from typing import Any

from sqlalchemy.orm import Session, sessionmaker

from app.core.settings import get_settings
from app.db.orm import EnsembleVersion, Job
from app.db.session import session_factory
from app.services import jobs as job_rows
from app.services.registry import load_ensemble, load_stored_bundle, version
from app.services.stores import open_store
from app.services.trainings import register_trained, settle_trainings, version_of_job
from app.storage.keys import bundle_key, checkpoint_key, member_bundle_key, member_checkpoint_key, members_prefix
from app.storage.store import Store
from models.inference.result import json_safe
from worker.lease import JobLease, LeaseLost, renew, write_progress

PROGRESS_INTERVAL_S = 1.0  # the trainer reports every vector step; the row needs far fewer writes


class Progress:
    """The training's progress on its job row, written at most once per interval."""

    def __init__(
        self,
        sessions: sessionmaker[Session],
        job: Job,
        lease: JobLease,
        resumed_from: int | None,
        interval: float = PROGRESS_INTERVAL_S,
        **initial: Any,
    ):
        self.sessions, self.job_id, self.lease, self.interval = sessions, job.id, lease, interval
        self.parent_id = job.parent_id  # a member's progress is rolled up into its training's
        self.state: dict[str, Any] = {
            "stage": "starting",
            "attempt": job.attempts,
            "resumed_from": resumed_from,
            **initial,
        }
        self.last = float("-inf")

    def write(self, force: bool = False, **changes: Any) -> None:
        self.state.update(changes)
        now = time.monotonic()
        if not force and now - self.last < self.interval:
            return
        self.last = now
        write_progress(self.sessions, self.lease, self.job_id, json_safe(self.state), parent_id=self.parent_id)

    def training(self, p: Any) -> None:
        self.write(
            stage="training",
            updates=p.updates,
            total_updates=p.total_updates,
            episodes=p.episodes,
            env_steps=p.env_steps,
            mean_return=p.mean_return,
            success_rate=p.success_rate,
            eval_return=p.eval_return,
            best_eval_return=p.best_eval_return,
            elapsed_s=round(p.elapsed_s, 1),
            eta_s=None if p.eta_s is None else round(p.eta_s, 1),
            force=p.updates >= p.total_updates,
        )

    def stage(self, name: str, result: Any = None) -> None:
        self.write(force=True, stage=name, eta_s=None)


class CheckpointUpload:
    """Stores the checkpoint folder the trainer writes in (Store.working_tree) back at its key each
    time it holds a new checkpoint: looked at once per `interval`, and at every stage (the last
    checkpoint is written when training ends). Nothing to store for the folder store, whose working
    folder is its own. A worker that lost its lease stores nothing (LeaseLost)."""

    def __init__(self, store: Store, folder: Path, key: str, lease: JobLease, interval: float = PROGRESS_INTERVAL_S):
        self.store, self.folder, self.key, self.lease, self.interval = store, folder, key, lease, interval
        self.stored = self._state()  # as fetched: stored already
        self.looked = time.monotonic()

    def _state(self) -> tuple[tuple[str, int, int], ...]:
        if not self.folder.is_dir():
            return ()
        return tuple(
            sorted(
                (p.relative_to(self.folder).as_posix(), p.stat().st_size, p.stat().st_mtime_ns)
                for p in self.folder.rglob("*")
                if p.is_file()
            )
        )

    def __call__(self, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self.looked < self.interval:
            return
        self.looked = now
        state = self._state()
        if state == self.stored:
            return
        self.lease.should_stop()  # LeaseLost once another worker owns the job: its checkpoint, not ours
        self.store.upload_tree(self.folder, self.key)
        self.stored = state


TRAINING_FIELDS = ("wall_s", "updates", "env_steps", "episodes", "resumed_from_updates")


def training_result(row: EnsembleVersion) -> dict[str, Any]:
    """The job's result: what was registered. For K members, with each member's seed, sha256, checks
    and training, and their training summed (wall_s: the longest member's; they ran in parallel)."""
    training = (row.metrics or {}).get("training", {})
    out: dict[str, Any] = {
        "ensemble": {
            "name": row.name,
            "version": row.version,
            "sha256": row.sha256,
            "location": row.location,
            "parent_version": row.parent_version,
        },
        "passed_quality": row.passed_quality,
        "checks": (row.metrics or {}).get("checks"),
        "training": {k: training.get(k) for k in TRAINING_FIELDS},
    }
    members = (row.manifest or {}).get("members")
    if members:
        out["members"] = [
            {
                "member": k,
                "seed": m.get("seed"),
                "sha256": m.get("weights_sha256"),
                "passed_quality": (m.get("metrics") or {}).get("passed"),
                "checks": (m.get("metrics") or {}).get("checks"),
                "training": {f: (m.get("training") or {}).get(f) for f in TRAINING_FIELDS},
            }
            for k, m in enumerate(members)
        ]
        records = [m["training"] for m in out["members"]]
        out["training"] = {f: _total(f, [r[f] for r in records]) for f in TRAINING_FIELDS}
    return out


def _total(field: str, values: list[Any]) -> Any:
    numbers = [v for v in values if isinstance(v, (int, float))]
    if not numbers:
        return None
    return max(numbers) if field == "wall_s" else sum(numbers)


def _publish(
    store: Store, bundle_dir: Path, key: str, sessions: sessionmaker[Session], job: Job, lease: JobLease
) -> None:
    """Copy the bundle into the store at the version's key, while this worker still holds the lease
    (a worker that lost it may be finishing a stale run and must not touch the folder)."""
    renew(sessions, lease, job.id, get_settings().lease_seconds)
    if store.exists(key):  # published by an attempt that died before registering it
        store.delete_prefix(key)
    store.copy_tree(bundle_dir, key)  # staged, then renamed: readers never see half a bundle


def _reserved(sessions: sessionmaker[Session], version_job_id: str) -> EnsembleVersion:
    """The version the training (job `version_job_id`) reserved: `training`, or `ready` when an earlier
    attempt registered it and died before finishing its job."""
    with sessions() as session:
        row = version_of_job(session, version_job_id)
    if row is None:
        raise RuntimeError(f"no ensemble version is reserved for training job {version_job_id}")
    if row.status not in ("training", "ready"):
        raise RuntimeError(f"{row.name}:{row.version} is {row.status}, not training")
    return row


def _fine_tune(
    store: Store, sessions: sessionmaker[Session], name: str, options: dict[str, Any], member: int
) -> tuple[Any, dict | None]:
    """The network to start from (the parent version's member `member`, modulo its size; its only
    network for one) and the lineage to record, or (None, None)."""
    if options.get("parent_version") is None:
        return None, None
    with sessions() as session:
        parent_row = version(session, name, options["parent_version"])
    if parent_row is None:
        raise RuntimeError(f"the parent version {name}:{options['parent_version']} is gone")
    parent = load_ensemble(store, parent_row.location, parent_row.sha256)  # sha256-checked, every member
    lineage = {"parent": {"name": parent_row.name, "version": parent_row.version, "sha256": parent_row.sha256}}
    if parent.size > 1:
        lineage["parent"]["member"] = member % parent.size
    return parent.member(member % parent.size), lineage


def _train_one(
    job: Job,
    lease: JobLease,
    sessions: sessionmaker[Session],
    store: Store,
    progress: Progress,
    *,
    member: int,
    key: str,
    checkpoint: str,
    folder: Path,
) -> dict[str, Any]:
    """Train one network of the job's recipe (resuming from the store's `checkpoint`, fetched into
    `folder`, if there is one; each new checkpoint stored back) and publish its bundle at `key` under
    the lease; returns the bundle's manifest. The caller drops the checkpoint once nothing will
    resume from it."""
    from models.agent.td3 import config_from_dict
    from models.agent.training import TrainingCancelled, run_training
    from models.task.spec import TaskSpec

    name, options = job.ensemble_name, job.options
    assert name is not None
    spec, cfg = TaskSpec.from_dict(options["task"]), config_from_dict(options["config"])
    parent, lineage = _fine_tune(store, sessions, name, options, member)
    progress.stage("starting")
    saved = CheckpointUpload(store, folder, checkpoint, lease)

    def training(p: Any) -> None:
        progress.training(p)
        saved()

    def stage(name_: str, result: Any = None) -> None:
        saved(force=True)
        progress.stage(name_, result)

    with tempfile.TemporaryDirectory(prefix="irc-train-") as scratch:
        run = run_training(
            spec,
            cfg,
            Path(scratch) / "bundle",
            folder,
            name=name,
            quick_quality=options["preset"] == "quick",
            callback=training,
            should_stop=lease.should_stop,
            on_stage=stage,
            parent=parent,
            lineage=lineage,
        )
        if lease.should_stop():  # cancelled during the quality checks: publish and register nothing
            raise TrainingCancelled(f"training of {name} cancelled before its network was published")
        progress.stage("publishing")
        _publish(store, Path(scratch) / "bundle", key, sessions, job, lease)
    return run.manifest


def run_train(job: Job, lease: JobLease, sessions: sessionmaker[Session], store: Store) -> dict[str, Any]:
    """A training job: one network trained here, or (with members) the join of its members."""
    with sessions() as session:
        members = job_rows.children(session, job.id)
    if members:
        return run_join(job, members, lease, sessions, store)
    from models.agent.td3 import config_from_dict
    from models.agent.training import resume_point

    name, number, options = job.ensemble_name, job.ensemble_version, job.options
    assert name is not None and number is not None  # a training reserves its version when it is created
    row = _reserved(sessions, job.id)
    if row.status == "ready":
        return training_result(row)
    checkpoint = checkpoint_key(name, number)
    key = bundle_key(name, number)
    with store.working_tree(checkpoint) as folder:
        progress = Progress(sessions, job, lease, resume_point(folder))
        manifest = _train_one(
            job, lease, sessions, store, progress, member=0, key=key, checkpoint=checkpoint, folder=folder
        )
    row = _register(job, lease, sessions, manifest, seed=config_from_dict(options["config"]).seed, location=key)
    store.delete_prefix(checkpoint)  # registered: nothing will resume from it
    progress.stage("registered")
    return training_result(row)


def _register(
    job: Job, lease: JobLease, sessions: sessionmaker[Session], manifest: dict[str, Any], *, seed: int, location: str
) -> EnsembleVersion:
    """The reserved version `ready` with the bundle's manifest, fenced by the job's lease."""
    options = job.options
    with sessions() as session:
        registered = register_trained(
            session,
            job.id,
            lease.owner,
            sha256=manifest["weights_sha256"],
            manifest=json_safe(manifest),
            metrics=json_safe(manifest["metrics"]),
            training_config=options["config"],
            seed=seed,
            parent_version=options.get("parent_version"),
            code_version=manifest["code_version"],
            passed_quality=bool(manifest["metrics"]["passed"]),
            location=location,
        )
        if not registered:
            raise LeaseLost(job.id)
        row = version_of_job(session, job.id)
    assert row is not None
    return row


# -- an ensemble training: its members (child jobs), and their join ----------------------------------


def member_result(manifest: dict[str, Any], key: str, member: int, reused: bool) -> dict[str, Any]:
    """A member job's result: its bundle (where, sha256), checks and training."""
    metrics = manifest.get("metrics") or {}
    training = metrics.get("training") or {}
    return {
        "member": member,
        "seed": manifest.get("seed"),
        "bundle": key,
        "sha256": manifest["weights_sha256"],
        "passed_quality": metrics.get("passed"),
        "checks": metrics.get("checks"),
        "training": {k: training.get(k) for k in TRAINING_FIELDS},
        "reused": reused,
    }


def run_member(job: Job, lease: JobLease, sessions: sessionmaker[Session], store: Store) -> dict[str, Any]:
    """Member k of an ensemble training: one network of the training's recipe with its own seed,
    into a member bundle in the store (a member whose bundle is there already is done)."""
    from models.agent.td3 import config_from_dict
    from models.agent.training import resume_point

    name, number, options = job.ensemble_name, job.ensemble_version, job.options
    assert name is not None and number is not None and job.parent_id is not None
    member = int(options["member"])
    row = _reserved(sessions, job.parent_id)
    key = member_bundle_key(name, number, member)
    stored = f"{key}/manifest.json"
    if store.exists(stored):  # trained by an attempt that died before finishing its job (or the job's message came
        # again): published whole (staged, then renamed), so it is complete; the join checks its sha256
        return member_result(json.loads(store.get(stored)), key, member, reused=True)
    if row.status == "ready":
        raise RuntimeError(f"{name}:{number} is registered already; member {member} has nothing to do")
    checkpoint = member_checkpoint_key(name, number, member)
    with store.working_tree(checkpoint) as folder:
        resumed_from, cfg = resume_point(folder), config_from_dict(options["config"])
        progress = Progress(
            sessions,
            job,
            lease,
            resumed_from,
            member=member,
            seed=cfg.seed,
            updates=resumed_from or 0,
            total_updates=cfg.total_updates,
        )
        manifest = _train_one(
            job, lease, sessions, store, progress, member=member, key=key, checkpoint=checkpoint, folder=folder
        )
    store.delete_prefix(checkpoint)  # its bundle is stored: nothing resumes from it
    progress.stage("trained")
    return member_result(manifest, key, member, reused=False)


def run_join(
    job: Job, members: list[Job], lease: JobLease, sessions: sessionmaker[Session], store: Store
) -> dict[str, Any]:
    """The training of K members, once every member has succeeded: their bundles (each sha256-checked,
    and against what its job recorded) assembled into one bundle with the set's checks, stored and
    registered."""
    from models.agent.training import TrainingCancelled, assemble_ensemble

    name, number, options = job.ensemble_name, job.ensemble_version, job.options
    assert name is not None and number is not None
    row = _reserved(sessions, job.id)
    if row.status == "ready":
        return training_result(row)
    state = {**job_rows.roll_up(members), "attempt": job.attempts}

    def stage(name_: str) -> None:
        write_progress(sessions, lease, job.id, json_safe({**state, "stage": name_}))

    stage("assembling")
    bundles = []
    for m in members:
        key = member_bundle_key(name, number, int(m.options["member"]))
        bundle = load_stored_bundle(store, key)  # refused if a weights file does not match its manifest
        recorded = (m.result or {}).get("sha256")
        if recorded is not None and bundle.sha256 != recorded:
            raise RuntimeError(
                f"member {m.options['member']}'s stored bundle has weights {bundle.sha256[:12]}…, "
                f"its job recorded {recorded[:12]}…"
            )
        bundles.append(bundle)
    if lease.should_stop():
        raise TrainingCancelled("training cancelled before its members were assembled")
    key = bundle_key(name, number)
    extra = None
    if options.get("parent_version") is not None:  # each member's own lineage names its parent member
        parent = dict((bundles[0].manifest.get("lineage") or {}).get("parent") or {})
        parent.pop("member", None)
        extra = {"lineage": {"parent": parent, "warm_start": "actor"}}
    with tempfile.TemporaryDirectory(prefix="irc-join-") as scratch:
        manifest = assemble_ensemble(
            bundles, Path(scratch) / "bundle", name=name, quick_quality=options["preset"] == "quick", extra=extra
        )
        if lease.should_stop():  # cancelled during the set's checks: register nothing
            raise TrainingCancelled("training cancelled before its version was registered")
        stage("publishing")
        _publish(store, Path(scratch) / "bundle", key, sessions, job, lease)
    row = _register(job, lease, sessions, manifest, seed=int(options["seed"]), location=key)
    store.delete_prefix(members_prefix(name, number))  # registered: the members are in the bundle now
    stage("registered")
    return training_result(row)


def after_training(job_id: str) -> None:
    """Once the task (a training's, or a member's) is over: a version whose training ended badly
    becomes `failed`, and a training that will not run again, nor any of its members, needs its
    checkpoints and member bundles no more."""
    cfg = get_settings()
    with session_factory(cfg.resolved_database_url)() as session:
        settle_trainings(session)
        job = session.get(Job, job_id)
        training = session.get(Job, job.parent_id) if job is not None and job.parent_id else job
        members = job_rows.children(session, training.id) if training is not None else []
    if (
        training is None
        or training.status not in job_rows.TERMINAL
        or not training.ensemble_name
        or not training.ensemble_version
    ):
        return
    if any(m.status not in job_rows.TERMINAL for m in members):
        return  # a member still stopping: the last one to stop cleans up
    store = open_store(cfg)
    store.delete_prefix(checkpoint_key(training.ensemble_name, training.ensemble_version))
    store.delete_prefix(members_prefix(training.ensemble_name, training.ensemble_version))
