"""Liveness, readiness (database and broker reachable) and Prometheus metrics."""

from __future__ import annotations

from fastapi import APIRouter, Request, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from app.core.problems import problem_response
from app.schemas.common import Health
from app.services.health import check_broker, check_database

router = APIRouter(tags=["operations"])


@router.get("/healthz", response_model=Health, operation_id="healthz", summary="The process is up")
def healthz() -> Health:
    return Health(status="ok")


@router.get(
    "/readyz",
    response_model=Health,
    operation_id="readyz",
    summary="Database and broker reachable",
    responses={503: {"content": {"application/problem+json": {}}}},
)
def readyz(request: Request) -> Health | Response:
    state = request.app.state
    checks = {"database": check_database(state.sessions), "broker": check_broker(state.celery)}
    if all(v == "ok" for v in checks.values()):
        return Health(status="ok", checks=checks)
    failing = ", ".join(f"{k} {v}" for k, v in checks.items() if v != "ok")
    return problem_response(503, "Service unavailable", failing, "not-ready", "/readyz", checks=checks)


@router.get("/metrics", operation_id="metrics", summary="Prometheus metrics", response_class=Response)
def metrics(request: Request) -> Response:
    return Response(generate_latest(request.app.state.metrics.registry), media_type=CONTENT_TYPE_LATEST)
