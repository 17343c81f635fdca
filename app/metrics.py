"""Prometheus metrics. Job counts and fit durations are read from the database at scrape time, so
they are right whichever process (API or any worker) did the work."""

from __future__ import annotations

import time

from prometheus_client import CollectorRegistry, Histogram
from prometheus_client.core import GaugeMetricFamily, HistogramMetricFamily
from sqlalchemy import func, select

from app.orm import Job

DURATION_BUCKETS = (1, 5, 10, 30, 60, 120, 300, 600, 1800, 3600, float("inf"))


class JobCollector:
    def __init__(self, sessions):
        self.sessions = sessions

    def collect(self):
        jobs = GaugeMetricFamily("irc_jobs", "Jobs by kind and status", labels=["kind", "status"])
        durations = HistogramMetricFamily("irc_job_duration_seconds", "Wall time of finished jobs (started → "
                                          "finished)", labels=["kind"])
        try:
            with self.sessions() as session:
                for kind, status, n in session.execute(select(Job.kind, Job.status, func.count())
                                                       .group_by(Job.kind, Job.status)).all():
                    jobs.add_metric([kind, status], n)
                rows = session.execute(select(Job.kind, Job.started_at, Job.finished_at)
                                       .where(Job.status == "succeeded", Job.started_at.is_not(None))
                                       .order_by(Job.finished_at.desc()).limit(10_000)).all()
        except Exception:  # database down: metrics still answer, without these families
            return
        for kind in sorted({r[0] for r in rows}):
            secs = [(f - s).total_seconds() for k, s, f in rows if k == kind and f is not None]
            buckets = [(str(b), sum(1 for x in secs if x <= b)) for b in DURATION_BUCKETS]
            durations.add_metric([kind], buckets=buckets, sum_value=sum(secs))
        yield jobs
        yield durations


class Metrics:
    def __init__(self, sessions):
        self.registry = CollectorRegistry()
        self.latency = Histogram("irc_http_request_duration_seconds", "HTTP request latency",
                                 ["method", "route", "status"], registry=self.registry,
                                 buckets=(0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10))
        self.registry.register(JobCollector(sessions))



class RequestMetrics:
    """ASGI middleware recording request latency by method, route template and status (a plain ASGI
    wrapper: cheaper per request than a BaseHTTPMiddleware)."""

    def __init__(self, app, metrics: Metrics):
        self.app, self.metrics = app, metrics

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        t0 = time.perf_counter()
        status = 500

        async def recording_send(message):
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, recording_send)
        finally:
            route = scope.get("route")
            # The route template, not the raw path: ids must not explode the label space.
            self.metrics.latency.labels(scope["method"], getattr(route, "path", "unmatched"),
                                        str(status)).observe(time.perf_counter() - t0)
