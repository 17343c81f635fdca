"""Fit reports: the self-contained HTML page, the JSON of every number plotted, each figure as PNG,
and log-likelihood surfaces over any two parameters on demand (app/services/reports.py; the keys
they are stored under are app/storage/keys.py's)."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, Query, Response

from app.api.deps import CallerDep, SessionDep, StoreDep
from app.core.problems import PROBLEM_RESPONSE as PROBLEM
from app.services import reports
from app.services.reports import FIGURES, SURFACE_DEFAULT, SURFACE_N

router = APIRouter(prefix="/v1/fits", tags=["reports"])
ERRORS: dict[int | str, dict[str, Any]] = {404: PROBLEM, 409: PROBLEM}


@router.get(
    "/{fit_id}/report",
    operation_id="get_fit_report",
    responses={200: {"content": {"text/html": {}}}, **ERRORS},
    response_class=Response,
    summary="The fit report as one self-contained HTML page",
)
def get_report(fit_id: str, session: SessionDep, store: StoreDep, caller: CallerDep) -> Response:
    return Response(
        reports.report_file(session, store, caller.lab_id, fit_id, "report.html"), media_type="text/html; charset=utf-8"
    )


@router.get(
    "/{fit_id}/report.json",
    operation_id="get_fit_report_data",
    response_class=Response,
    responses={200: {"content": {"application/json": {}}}, **ERRORS},
    summary="Every number the report plots, as JSON",
)
def get_report_data(fit_id: str, session: SessionDep, store: StoreDep, caller: CallerDep) -> Response:
    return Response(
        reports.report_file(session, store, caller.lab_id, fit_id, "report.json"), media_type="application/json"
    )


@router.get(
    "/{fit_id}/report/{name}.png",
    operation_id="get_fit_report_figure",
    response_class=Response,
    responses={200: {"content": {"image/png": {}}}, **ERRORS},
    summary=f"One figure of the report: {', '.join(FIGURES)}",
)
def get_report_figure(fit_id: str, name: str, session: SessionDep, store: StoreDep, caller: CallerDep) -> Response:
    return Response(reports.report_figure(session, store, caller.lab_id, fit_id, name), media_type="image/png")


@router.get(
    "/{fit_id}/surface",
    operation_id="get_fit_surface",
    response_class=Response,
    responses={200: {"content": {"image/png": {}, "application/json": {}}}, 422: PROBLEM, **ERRORS},
    summary="The marginal log-likelihood over two parameters (the others at θ̂), with the EM path",
)
def get_surface(
    fit_id: str,
    session: SessionDep,
    store: StoreDep,
    caller: CallerDep,
    x: str = SURFACE_DEFAULT[0],
    y: str = SURFACE_DEFAULT[1],
    n: Annotated[int, Query(description=f"grid points per axis, {SURFACE_N[0]}–{SURFACE_N[1]}")] = SURFACE_DEFAULT[2],
    format: Literal["png", "json"] = "png",
) -> Response:
    surface = reports.surface(session, store, caller.lab_id, fit_id, x, y, n, format)
    return Response(
        surface.content,
        media_type="application/json" if format == "json" else "image/png",
        headers={"X-Cache": "hit" if surface.cached else "miss"},
    )
