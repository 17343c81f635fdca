"""Every job kind the service queues has a task the worker registers, on a queue the worker reads:
a kind without one would wait in the queue for ever (app/core/broker.py, worker/tasks.py)."""

from app.core.broker import QUEUES, TASKS


def test_every_kind_has_a_registered_task_on_a_known_queue():
    import worker.tasks  # noqa: F401  # registers the tasks on the app
    from worker.celery_app import app

    assert {"crossval", "crossval-fold", "bootstrap-rep", "recovery-rep", "group-cell"} <= set(TASKS)
    for kind, task in TASKS.items():
        assert task in app.tasks, f"{kind}: {task} is not registered"
        assert QUEUES[task] in ("fit", "train"), f"{kind}: {task} on an unknown queue"
