"""The Celery worker application: `celery -A worker.celery_app worker -Q fit,train`."""

from __future__ import annotations

import os

from celery.signals import worker_process_init

from app.core.broker import make_celery
from app.core.settings import get_settings

settings = get_settings()
app = make_celery(settings)
app.conf.update(include=["worker.tasks"])


@worker_process_init.connect
def _configure_pool_process(**_: object) -> None:
    # One torch thread count per worker process, chosen by settings: a fit uses that many threads.
    import torch

    torch.set_num_threads(settings.resolved_torch_threads)
    os.nice(settings.worker_nice)
