"""The Celery configuration shared by the API (which only sends) and the workers.

The broker is a doorbell: a lost message costs latency, never a job, because the reaper rings
again for any queued job nobody claimed and for any running job whose lease expired.
"""

from __future__ import annotations

from celery import Celery

from app.core.settings import Settings

FIT_TASK, TRAIN_TASK, TRAIN_MEMBER_TASK = "irc.fit", "irc.train", "irc.train_member"
BELIEFS_TASK = "irc.beliefs"  # a fit's belief table: on the fits' queue, so every fit worker runs it
DESIGN_TASK = "irc.design"  # a fit's experiment design: on the fits' queue too
# A recovery check of a fit: its replicates (fits of simulated data) and their join, on the fits' queue.
RECOVERY_TASK, RECOVERY_REPLICATE_TASK = "irc.recovery", "irc.recovery_replicate"
# A fit's parametric-bootstrap replicates: child jobs of the fit, whose own task joins them.
BOOTSTRAP_REPLICATE_TASK = "irc.bootstrap_replicate"
# A cross-validation of a fit's model: its folds (fits of the other folds' trials) and their join.
CROSSVAL_TASK, CROSSVAL_FOLD_TASK = "irc.crossval", "irc.crossval_fold"
# A group fit: its cells (a fit per subject, or per subject and condition) and their join, on the fits' queue.
GROUP_FIT_TASK, GROUP_CELL_TASK = "irc.group_fit", "irc.group_cell"
QUEUES = {
    FIT_TASK: "fit",
    TRAIN_TASK: "train",
    TRAIN_MEMBER_TASK: "train",
    BELIEFS_TASK: "fit",
    DESIGN_TASK: "fit",
    RECOVERY_TASK: "fit",
    RECOVERY_REPLICATE_TASK: "fit",
    CROSSVAL_TASK: "fit",
    BOOTSTRAP_REPLICATE_TASK: "fit",
    CROSSVAL_FOLD_TASK: "fit",
    GROUP_FIT_TASK: "fit",
    GROUP_CELL_TASK: "fit",
}
# a job's kind → its task
TASKS = {
    "fit": FIT_TASK,
    "train": TRAIN_TASK,
    "train-member": TRAIN_MEMBER_TASK,
    "beliefs": BELIEFS_TASK,
    "design": DESIGN_TASK,
    "recovery": RECOVERY_TASK,
    "recovery-rep": RECOVERY_REPLICATE_TASK,
    "crossval": CROSSVAL_TASK,
    "bootstrap-rep": BOOTSTRAP_REPLICATE_TASK,
    "crossval-fold": CROSSVAL_FOLD_TASK,
    "group-fit": GROUP_FIT_TASK,
    "group-cell": GROUP_CELL_TASK,
}


def make_celery(settings: Settings) -> Celery:
    celery = Celery("irc", broker=settings.resolved_broker_url)
    transport_options: dict[str, object]
    if settings.embedded:
        folder = settings.broker_folder
        for sub in ("queue", "processed", "control"):
            (folder / sub).mkdir(parents=True, exist_ok=True)
        transport_options = {
            "data_folder_in": str(folder / "queue"),
            "data_folder_out": str(folder / "queue"),
            "processed_folder": str(folder / "processed"),
            "store_processed": False,
            "control_folder": str(folder / "control"),
        }
    else:
        # Unacked messages come back after this long; leases and the reaper do the fast recovery.
        transport_options = {"visibility_timeout": 4 * 3600}
    celery.conf.update(
        broker_transport_options=transport_options,
        broker_connection_retry_on_startup=True,
        broker_connection_timeout=3,
        task_routes={name: {"queue": queue} for name, queue in QUEUES.items()},
        task_default_queue="fit",
        task_acks_late=True,  # a task's message is acknowledged when it ends, so a dead worker's comes back
        task_reject_on_worker_lost=True,
        task_ignore_result=True,  # results live in the database
        worker_prefetch_multiplier=1,  # long jobs: never hoard messages
        worker_max_tasks_per_child=20,
        worker_max_memory_per_child=settings.worker_max_memory_mb * 1024,
        worker_concurrency=settings.worker_concurrency,
        worker_hijack_root_logger=False,
        task_serializer="json",
        accept_content=["json"],  # never pickle
    )
    return celery


def enqueue(celery: Celery, kind: str, job_id: str) -> None:
    name = TASKS[kind]
    celery.send_task(name, args=[job_id], queue=QUEUES[name], retry=False)
