"""Fit reports: the self-contained HTML page, the JSON of every number plotted, each figure as PNG,
and log-likelihood surfaces over any two parameters on demand (computed once, then served from
the store).

The worker builds the report when a fit succeeds (worker/fit.py) and stores it under
`fits/<id>/report/`; a surface is cached under `fits/<id>/surface/<x>.<y>.<n>.{png,json}`. Every key
is built here from the fit id and validated parameter names, never from raw input.
"""

from __future__ import annotations

import json
from typing import Annotated, Literal

from fastapi import APIRouter, Query, Response
from sqlalchemy import select

from app.deps import CallerDep, SessionDep, StoreDep
from app.orm import EnsembleVersion, Job
from app.problems import Problem
from app.registry import load_ensemble, spec_of
from app.repositories import Jobs
from app.store import LocalStore

router = APIRouter(prefix="/v1/fits", tags=["reports"])
PROBLEM = {"content": {"application/problem+json": {}}}
ERRORS = {404: PROBLEM, 409: PROBLEM}
# The figures of a report (models.report.FIGURES; repeated here so the API starts without matplotlib).
FIGURES = ("estimates", "convergence", "surface", "examples", "ppc", "identifiability")
SURFACE_N = (3, 25)
# On-demand surfaces are computed inside the request: bound the work (grid points × trials) to
# about the cost of an 11×11 grid on 100 trials (~50 s on one core); fewer trials on finer grids.
SURFACE_BUDGET = 11 * 11 * 100
SURFACE_MIN_TRIALS = 10
SURFACE_DEFAULT = ("gain_v", "gain_w", 11)  # the report's own surface: the worker caches it too


def report_key(fit_id: str, name: str) -> str:
    return f"fits/{fit_id}/report/{name}"


def surface_key(fit_id: str, x: str, y: str, n: int, ext: str) -> str:
    return f"fits/{fit_id}/surface/{x}.{y}.{n}.{ext}"


def _fit(session, caller, fit_id: str) -> Job:
    return Jobs(session, caller.lab_id, "fit").get(fit_id)


def _ready(job: Job) -> Job:
    if job.status != "succeeded":
        raise Problem(409, "Report not ready", f"the fit is {job.status}; its report is built once it has "
                      "succeeded", slug="report-not-ready", fit_status=job.status)
    return job


def _stored(store: LocalStore, job: Job, name: str) -> bytes:
    key = report_key(job.id, name)
    if not store.exists(key):
        error = ((job.result or {}).get("report") or {}).get("error")
        raise Problem(404, "Report unavailable", "this fit has no report" + (f": {error}" if error else ""),
                      slug="report-unavailable")
    return store.get(key)


@router.get("/{fit_id}/report", operation_id="get_fit_report", responses={200: {"content": {"text/html": {}}},
            **ERRORS}, response_class=Response, summary="The fit report as one self-contained HTML page")
def get_report(fit_id: str, session: SessionDep, store: StoreDep, caller: CallerDep):
    job = _ready(_fit(session, caller, fit_id))
    return Response(_stored(store, job, "report.html"), media_type="text/html; charset=utf-8")


@router.get("/{fit_id}/report.json", operation_id="get_fit_report_data", response_class=Response,
            responses={200: {"content": {"application/json": {}}}, **ERRORS},
            summary="Every number the report plots, as JSON")
def get_report_data(fit_id: str, session: SessionDep, store: StoreDep, caller: CallerDep):
    job = _ready(_fit(session, caller, fit_id))
    return Response(_stored(store, job, "report.json"), media_type="application/json")


@router.get("/{fit_id}/report/{name}.png", operation_id="get_fit_report_figure", response_class=Response,
            responses={200: {"content": {"image/png": {}}}, **ERRORS},
            summary=f"One figure of the report: {', '.join(FIGURES)}")
def get_report_figure(fit_id: str, name: str, session: SessionDep, store: StoreDep, caller: CallerDep):
    job = _fit(session, caller, fit_id)
    if name not in FIGURES:
        raise Problem(404, "Not found", f"no figure {name!r}; the report's figures are {', '.join(FIGURES)}",
                      slug="not-found")
    _ready(job)
    return Response(_stored(store, job, f"{name}.png"), media_type="image/png")


def _check_surface_request(job: Job, session, x: str, y: str, n: int) -> None:
    row = _ensemble_row(session, job)
    names = spec_of(row).theta_names
    for field, value in (("x", x), ("y", y)):
        if value not in names:
            raise Problem(422, "Invalid surface request", f"{field}={value!r} is not a parameter of the fit's "
                          f"ensemble; use one of {', '.join(names)}", slug="invalid-surface", field=field)
    if x == y:
        raise Problem(422, "Invalid surface request", "x and y must be two different parameters",
                      slug="invalid-surface", field="y")
    if not SURFACE_N[0] <= n <= SURFACE_N[1]:
        raise Problem(422, "Invalid surface request", f"n={n} grid points per axis: use {SURFACE_N[0]} to "
                      f"{SURFACE_N[1]}", slug="invalid-surface", field="n")


def _ensemble_row(session, job: Job) -> EnsembleVersion:
    return session.scalar(select(EnsembleVersion).where(EnsembleVersion.name == job.ensemble_name,
                                                        EnsembleVersion.version == job.ensemble_version))


def compute_surface(session, store: LocalStore, job: Job, x: str, y: str, n: int) -> tuple[dict, bytes]:
    """Load the fit's dataset and ensemble as the worker does and compute the surface on a
    deterministic subset of trials sized by SURFACE_BUDGET (the JSON says how many were used)."""
    from app.ingest import load_canonical, subject_rows
    from models.report import surface
    from models.data.trials import from_columns
    ensemble = load_ensemble(store, _ensemble_row(session, job).location, job.ensemble_sha256)
    columns = load_canonical(store.get(f"datasets/{job.dataset_id}/canonical.csv"))
    trials = from_columns(subject_rows(columns, (job.options or {}).get("subject")))  # a per-subject fit
    options = job.options or {}
    max_trials = max(SURFACE_MIN_TRIALS, SURFACE_BUDGET // (n * n))
    return surface(ensemble, trials, job.result, x, y, n, seed=int(options.get("seed", 0)),
                   proposal=options.get("proposal"), max_trials=max_trials)


@router.get("/{fit_id}/surface", operation_id="get_fit_surface", response_class=Response,
            responses={200: {"content": {"image/png": {}, "application/json": {}}}, 422: PROBLEM, **ERRORS},
            summary="The marginal log-likelihood over two parameters (the others at θ̂), with the EM path")
def get_surface(fit_id: str, session: SessionDep, store: StoreDep, caller: CallerDep,
                x: str = SURFACE_DEFAULT[0], y: str = SURFACE_DEFAULT[1],
                n: Annotated[int, Query(description=f"grid points per axis, {SURFACE_N[0]}–{SURFACE_N[1]}")]
                = SURFACE_DEFAULT[2], format: Literal["png", "json"] = "png"):
    job = _fit(session, caller, fit_id)
    _check_surface_request(job, session, x, y, n)
    _ready(job)
    png_key, json_key = surface_key(job.id, x, y, n, "png"), surface_key(job.id, x, y, n, "json")
    cache = "hit"
    if not (store.exists(png_key) and store.exists(json_key)):
        cache = "miss"
        data, png = compute_surface(session, store, job, x, y, n)
        store.put(json_key, json.dumps(data, allow_nan=False).encode())
        store.put(png_key, png)
    headers = {"X-Cache": cache}
    if format == "json":
        return Response(store.get(json_key), media_type="application/json", headers=headers)
    return Response(store.get(png_key), media_type="image/png", headers=headers)
