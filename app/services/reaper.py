"""The reaper: a background thread of the API that requeues jobs whose worker died, rings again
for queued jobs nobody claimed (and those the fair share kept waiting, as places free), settles
trainings that ended badly, fails the fit reports whose worker died while building them
(app.services.reports.reap_reports: the fit stays succeeded), and now and then removes artifact
folders whose row never committed (or that a worker wrote after a purge)."""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

from app.core.broker import enqueue
from app.services import quotas
from app.services.cleanup import sweep_orphans
from app.services.jobs import reap
from app.services.reports import reap_reports
from app.services.trainings import settle_trainings

log = logging.getLogger("irc.api")


class Reaper:
    """`state`: the app's state (settings, sessions, celery, store); one round every `interval` s."""

    def __init__(self, state: Any, interval: float):
        self.state, self.interval = state, interval
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="irc-reaper", daemon=True)
        self.last_sweep = 0.0

    def _run(self) -> None:
        while not self.stop.wait(self.interval):
            try:
                self.round()
            except Exception as e:  # database down: try again next round
                log.warning("reaper round failed: %s", e)

    def round(self) -> dict[str, int]:
        state = self.state
        with state.sessions() as session:
            counts = reap(
                session,
                lambda kind, job_id: enqueue(state.celery, kind, job_id),
                state.settings.requeue_after_seconds,
                quotas.policy(state.settings),  # jobs the fair share kept waiting are rung as places free
            )
            # A training the reaper gave up on (or any that ended badly) stops showing as
            # `training` now, not at the next admin request.
            counts["trainings_settled"] = settle_trainings(session)
            counts["reports_failed"] = reap_reports(session)
            if time.monotonic() - self.last_sweep > state.settings.orphan_sweep_seconds:
                self.last_sweep = time.monotonic()
                counts["orphans_removed"] = len(sweep_orphans(session, state.store, state.settings.orphan_age_seconds))
        if any(counts.values()):
            log.info("reaper: %s", counts)
        return counts
