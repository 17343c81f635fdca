"""Liveness, readiness (database and broker reachable) and Prometheus metrics."""

from __future__ import annotations

from fastapi import APIRouter, Request, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from sqlalchemy import text

from app.problems import problem_response
from app.schemas import Health

router = APIRouter(tags=["operations"])


@router.get("/healthz", response_model=Health, operation_id="healthz", summary="The process is up")
def healthz():
    return Health(status="ok")


def _check_database(request: Request) -> str:
    try:
        with request.app.state.sessions() as session:
            session.execute(text("SELECT 1"))
        return "ok"
    except Exception as e:
        return f"unreachable: {type(e).__name__}"


def _check_broker(request: Request) -> str:
    try:
        with request.app.state.celery.connection_for_write() as conn:
            conn.ensure_connection(max_retries=1, timeout=2)
        return "ok"
    except Exception as e:
        return f"unreachable: {type(e).__name__}"


@router.get("/readyz", response_model=Health, operation_id="readyz", summary="Database and broker reachable",
            responses={503: {"content": {"application/problem+json": {}}}})
def readyz(request: Request):
    checks = {"database": _check_database(request), "broker": _check_broker(request)}
    if all(v == "ok" for v in checks.values()):
        return Health(status="ok", checks=checks)
    failing = ", ".join(f"{k} {v}" for k, v in checks.items() if v != "ok")
    return problem_response(503, "Service unavailable", failing, "not-ready", "/readyz", checks=checks)


@router.get("/metrics", operation_id="metrics", summary="Prometheus metrics", response_class=Response)
def metrics(request: Request):
    return Response(generate_latest(request.app.state.metrics.registry), media_type=CONTENT_TYPE_LATEST)
