"""Fit reports: the files the worker stored when the fit succeeded (worker/fit.py: the HTML page,
the JSON of every number plotted, each figure), and log-likelihood surfaces over any two
parameters, computed on demand once and then served from the store."""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

from sqlalchemy.orm import Session

from app.core.problems import Problem
from app.db.orm import Job
from app.db.repositories import Jobs
from app.ingest.canonical import load_canonical, subject_rows
from app.services.registry import load_ensemble, spec_of, version_of_fit
from app.storage import keys
from app.storage.store import LocalStore

# The figures of a report (models.report.FIGURES; repeated here so the API starts without matplotlib).
FIGURES = ("estimates", "model_check", "convergence", "surface", "examples", "ppc", "identifiability")
SURFACE_N = (3, 25)
# On-demand surfaces are computed inside the request: bound the work (grid points × trials) to
# about the cost of an 11×11 grid on 100 trials (~50 s on one core); fewer trials on finer grids.
SURFACE_BUDGET = 11 * 11 * 100
SURFACE_MIN_TRIALS = 10
SURFACE_DEFAULT = ("gain_v", "gain_w", 11)  # the report's own surface: the worker caches it too


def report_file(session: Session, store: LocalStore, lab_id: str, fit_id: str, name: str) -> bytes:
    """A file of the fit's report: report.html, report.json or <figure>.png."""
    return _stored(store, _ready(_fit(session, lab_id, fit_id)), name)


def report_figure(session: Session, store: LocalStore, lab_id: str, fit_id: str, name: str) -> bytes:
    job = _fit(session, lab_id, fit_id)
    if name not in FIGURES:
        raise Problem(404, "Not found", f"no figure {name!r}; the report's figures are {', '.join(FIGURES)}",
                      slug="not-found")
    job = _ready(job)
    figure, page = keys.report_key(job.id, f"{name}.png"), keys.report_key(job.id, "report.html")
    if not store.exists(figure) and store.exists(page):
        # model_check is drawn only for a fit with a between-network share or a goodness of fit
        raise Problem(404, "Not found", f"this fit's report has no {name} figure; its figures are listed in the "
                      "result's report.figures", slug="not-found")
    return _stored(store, job, f"{name}.png")


def _fit(session: Session, lab_id: str, fit_id: str) -> Job:
    return Jobs(session, lab_id, "fit").get(fit_id)


def _ready(job: Job) -> Job:
    if job.status != "succeeded":
        raise Problem(409, "Report not ready", f"the fit is {job.status}; its report is built once it has "
                      "succeeded", slug="report-not-ready", fit_status=job.status)
    return job


def _stored(store: LocalStore, job: Job, name: str) -> bytes:
    key = keys.report_key(job.id, name)
    if not store.exists(key):
        error = ((job.result or {}).get("report") or {}).get("error")
        raise Problem(404, "Report unavailable", "this fit has no report" + (f": {error}" if error else ""),
                      slug="report-unavailable")
    return store.get(key)


@dataclass(frozen=True)
class Surface:
    content: bytes
    cached: bool  # served from the store (else computed by this request)


def surface(session: Session, store: LocalStore, lab_id: str, fit_id: str, x: str, y: str, n: int,
            fmt: str) -> Surface:
    """The surface over x × y on an n × n grid, as PNG or JSON (`fmt`), from the cache or computed."""
    job = _fit(session, lab_id, fit_id)
    _check_surface_request(session, job, x, y, n)
    _ready(job)
    png_key, json_key = keys.surface_key(job.id, x, y, n, "png"), keys.surface_key(job.id, x, y, n, "json")
    cached = store.exists(png_key) and store.exists(json_key)
    if not cached:
        data, png = compute_surface(session, store, job, x, y, n)
        store.put(json_key, json.dumps(data, allow_nan=False).encode())
        store.put(png_key, png)
    return Surface(store.get(json_key if fmt == "json" else png_key), cached)


def _check_surface_request(session: Session, job: Job, x: str, y: str, n: int) -> None:
    names = spec_of(version_of_fit(session, job)).theta_names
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


def compute_surface(session: Session, store: LocalStore, job: Job, x: str, y: str,
                    n: int) -> tuple[dict[str, Any], bytes]:
    """Load the fit's dataset and ensemble as the worker does and compute the surface on a
    deterministic subset of trials sized by SURFACE_BUDGET (the JSON says how many were used)."""
    from models.data.trials import from_columns
    from models.report import surface as likelihood_surface  # matplotlib: only when a surface is asked for
    assert job.dataset_id is not None and job.result is not None
    ensemble = load_ensemble(store, version_of_fit(session, job).location, job.ensemble_sha256)
    columns = load_canonical(store.get(keys.dataset_canonical_key(job.dataset_id)))
    options = job.options or {}
    trials = from_columns(subject_rows(columns, options.get("subject")))  # a per-subject fit: its subject's
    max_trials = max(SURFACE_MIN_TRIALS, SURFACE_BUDGET // (n * n))
    return likelihood_surface(ensemble, trials, job.result, x, y, n, seed=int(options.get("seed", 0)),
                              proposal=options.get("proposal"), max_trials=max_trials)
