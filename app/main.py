"""The FastAPI application: `create_app(settings)`."""

from __future__ import annotations

import gc
import logging
import threading
import time
from contextlib import asynccontextmanager

from fastapi import FastAPI

from app import problems
from app.api.routes import admin, datasets, ensembles, fits, health, reports, ui
from app.broker import enqueue, make_celery
from app.cleanup import sweep_orphans
from app.db import session_factory
from app.jobs import reap
from app.limits import BodySizeLimit, RateLimit
from app.metrics import Metrics, RequestMetrics
from app.offload import IngestPool
from app.registry import settle_trainings
from app.settings import Settings, get_settings
from app.store import LocalStore

log = logging.getLogger("irc.api")

DESCRIPTION = """Inverse Rational Control for behavioural labs: upload trials of an animal in the
catching-fireflies task, fit the internal model (believed gains, noises, goal radius, action costs)
that makes its behaviour rational, and read estimates with intervals and diagnostics.

Authenticate with your lab's key in `X-API-Key`. Errors are RFC 9457 problem details."""


class Reaper:
    """Background thread: requeue jobs whose worker died, ring again for unclaimed ones, and now and
    then remove artifact folders whose row never committed."""

    def __init__(self, app: FastAPI, interval: float):
        self.app, self.interval = app, interval
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="irc-reaper", daemon=True)
        self.last_sweep = 0.0

    def _run(self):
        state = self.app.state
        while not self.stop.wait(self.interval):
            try:
                with state.sessions() as session:
                    counts = reap(session, lambda kind, job_id: enqueue(state.celery, kind, job_id),
                                  state.settings.requeue_after_seconds)
                    # A training the reaper gave up on (or any that ended badly) stops showing as
                    # `training` now, not at the next admin request.
                    counts["trainings_settled"] = settle_trainings(session)
                    if time.monotonic() - self.last_sweep > state.settings.orphan_sweep_seconds:
                        self.last_sweep = time.monotonic()
                        counts["orphans_removed"] = len(sweep_orphans(session, state.store,
                                                                      state.settings.orphan_age_seconds))
                if any(counts.values()):
                    log.info("reaper: %s", counts)
            except Exception as e:  # database down: try again next round
                log.warning("reaper round failed: %s", e)


def create_app(settings: Settings | None = None, run_reaper: bool = True, companions: tuple = ()) -> FastAPI:
    """`companions`: objects with start()/stop() that live as long as the app (the embedded worker
    supervisor); stopped in the lifespan, before the server re-raises a termination signal."""
    settings = settings or get_settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        # Everything loaded so far (torch, numpy, the routes) lives as long as the process: keep it out of
        # the garbage collector's full sweeps, which otherwise stall requests for tens of milliseconds.
        gc.freeze()
        app.state.ingest.start()
        reaper = Reaper(app, settings.reaper_interval_seconds) if run_reaper else None
        if reaper:
            reaper.thread.start()
        for companion in companions:
            companion.start()
        try:
            yield
        finally:
            for companion in companions:
                companion.stop()
            if reaper:
                reaper.stop.set()
            app.state.ingest.stop()

    app = FastAPI(title="IRC Lab Service", version="1", description=DESCRIPTION, lifespan=lifespan)
    app.state.settings = settings
    app.state.sessions = session_factory(settings.resolved_database_url)
    app.state.store = LocalStore(settings.resolved_artifact_dir)
    app.state.celery = make_celery(settings)
    app.state.metrics = Metrics(app.state.sessions)
    app.state.ingest = IngestPool(settings.ingest_processes, settings.ingest_nice)
    problems.install(app)
    for router in (datasets.router, fits.router, ensembles.router, admin.router, health.router):
        app.include_router(router)
    app.include_router(reports.router)  # fit reports: HTML, JSON, figures, surfaces
    app.include_router(ui.router)  # the results page at /ui (static files, not in the OpenAPI)
    app.add_middleware(RequestMetrics, metrics=app.state.metrics)
    app.add_middleware(BodySizeLimit, upload_bytes=settings.max_upload_bytes, other_bytes=settings.max_request_bytes)
    app.add_middleware(RateLimit, per_minute=settings.rate_limit_per_minute, burst=settings.rate_limit_burst)
    return app
