"""The FastAPI application: `create_app(settings)`."""

from __future__ import annotations

import gc
from contextlib import asynccontextmanager
from typing import AsyncIterator, Protocol

from fastapi import FastAPI

from app.api.routes import (
    admin,
    beliefs,
    comparisons,
    cross_validations,
    datasets,
    design,
    ensembles,
    exports,
    fits,
    group_fits,
    health,
    keys,
    quotas,
    recoveries,
    reports,
    ui,
)
from app.core import problems
from app.core.broker import make_celery
from app.core.limits import BodySizeLimit, RateLimit
from app.core.metrics import Metrics, RequestMetrics
from app.core.settings import Settings, get_settings
from app.db.session import session_factory
from app.ingest.offload import IngestPool
from app.services.jobs import JobCollector
from app.services.reaper import Reaper
from app.services.stores import open_store

DESCRIPTION = """Inverse Rational Control for behavioural labs: upload trials of an animal in the
catching-fireflies task, fit the internal model (believed gains, noises, goal radius, action costs)
that makes its behaviour rational, and read estimates with intervals and diagnostics.

Authenticate with your lab's key in `X-API-Key`. Errors are RFC 9457 problem details."""


class Companion(Protocol):
    """Something that lives as long as the app (the embedded worker's supervisor)."""

    def start(self) -> None: ...

    def stop(self) -> None: ...


def create_app(
    settings: Settings | None = None, run_reaper: bool = True, companions: tuple[Companion, ...] = ()
) -> FastAPI:
    """`companions`: objects with start()/stop() that live as long as the app (the embedded worker
    supervisor); stopped in the lifespan, before the server re-raises a termination signal."""
    settings = settings or get_settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        # Everything loaded so far (torch, numpy, the routes) lives as long as the process: keep it out of
        # the garbage collector's full sweeps, which otherwise stall requests for tens of milliseconds.
        gc.freeze()
        app.state.ingest.start()
        reaper = Reaper(app.state, settings.reaper_interval_seconds) if run_reaper else None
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
    app.state.store = open_store(settings)  # IRC_STORE: the artifact folder, or the database
    app.state.celery = make_celery(settings)
    app.state.metrics = Metrics(JobCollector(app.state.sessions))
    app.state.ingest = IngestPool(settings.ingest_processes, settings.ingest_nice)
    problems.install(app)
    for router in (datasets.router, fits.router, comparisons.router, ensembles.router, admin.router, health.router):
        app.include_router(router)
    app.include_router(keys.router)  # admins: API keys and the audit trail
    app.include_router(quotas.router)  # a lab's quotas and use; admins set them per lab
    app.include_router(reports.router)  # fit reports: HTML, JSON, figures, surfaces
    app.include_router(beliefs.router)  # a fit's beliefs per time step, computed by a job and cached
    app.include_router(design.router)  # a fit's experiment design: which trials next, by a job, cached
    app.include_router(exports.router)  # a fit as ArviZ InferenceData (netCDF) and its per-trial table (Parquet)
    app.include_router(recoveries.router)  # recovery checks of a fit's design: replicates as child jobs
    app.include_router(cross_validations.router)  # cross-validations of a fit's model: folds as child jobs
    app.include_router(group_fits.router)  # hierarchical fits of a dataset's subjects: cells as child jobs
    app.include_router(ui.router)  # the results page at /ui (static files, not in the OpenAPI)
    app.add_middleware(RequestMetrics, metrics=app.state.metrics)
    app.add_middleware(BodySizeLimit, upload_bytes=settings.max_upload_bytes, other_bytes=settings.max_request_bytes)
    app.add_middleware(RateLimit, per_minute=settings.rate_limit_per_minute, burst=settings.rate_limit_burst)
    return app
