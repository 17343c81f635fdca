"""Prometheus metrics: a registry per app with the request-latency histogram, and the ASGI
middleware that fills it. Collectors of database state (jobs by status, their durations) are the
services' (app/services/jobs.py) and are registered here by the app."""

from __future__ import annotations

import time
from typing import Any

from prometheus_client import CollectorRegistry, Histogram
from prometheus_client.registry import Collector
from starlette.types import ASGIApp, Message, Receive, Scope, Send


class Metrics:
    def __init__(self, *collectors: Collector):
        self.registry = CollectorRegistry()
        self.latency = Histogram(
            "irc_http_request_duration_seconds",
            "HTTP request latency",
            ["method", "route", "status"],
            registry=self.registry,
            buckets=(0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10),
        )
        for collector in collectors:
            self.registry.register(collector)


class RequestMetrics:
    """ASGI middleware recording request latency by method, route template and status (a plain ASGI
    wrapper: cheaper per request than a BaseHTTPMiddleware)."""

    def __init__(self, app: ASGIApp, metrics: Metrics):
        self.app, self.metrics = app, metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        t0 = time.perf_counter()
        status = 500

        async def recording_send(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, recording_send)
        finally:
            route: Any = scope.get("route")
            # The route template, not the raw path: ids must not explode the label space.
            self.metrics.latency.labels(scope["method"], getattr(route, "path", "unmatched"), str(status)).observe(
                time.perf_counter() - t0
            )
