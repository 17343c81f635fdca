"""Fit reports: the files the worker stored after the fit succeeded (worker/fit.py: the HTML page,
the JSON of every number plotted, each figure), their state, and log-likelihood surfaces over any
two parameters, computed on demand once and then served from the store.

The report's state (`report_state`): a fit is `succeeded` as soon as its result exists; its report
is built after, by the same worker, and its state lives in the result's `report` entry: `pending`
(being built), `ready` (its links), `failed` (with `error`), or `skipped` (`"report": false`).
While it is pending, the worker holds the succeeded row's lease (`lease_expires_at`, renewed by a
heartbeat: `finish_with_report`, `renew_report_lease`); only such rows have a lease once finished.
A report whose worker died (its lease expired) is failed by the reaper (`reap_reports`), and shows
as failed at once to any reader before that (`report_state`); it is not built again (a new fit is).
"""

from __future__ import annotations

import datetime as dt
import json
import logging
from dataclasses import dataclass
from typing import Any

from sqlalchemy import CursorResult, Executable, select, update
from sqlalchemy.orm import Session

from app.core.problems import Problem, not_found
from app.db.orm import Job, utcnow
from app.db.repositories import Jobs
from app.ingest.canonical import load_canonical, subject_rows
from app.services.registry import load_ensemble, spec_of, version_of_fit
from app.storage import keys
from app.storage.store import Store

# The figures of a report (models.report.FIGURES; repeated here so the API starts without matplotlib).
FIGURES = ("estimates", "model_check", "convergence", "surface", "examples", "ppc", "identifiability")
SURFACE_N = (3, 25)
# On-demand surfaces are computed inside the request: bound the work (grid points × trials) to
# about the cost of an 11×11 grid on 100 trials (~50 s on one core); fewer trials on finer grids.
SURFACE_BUDGET = 11 * 11 * 100
SURFACE_MIN_TRIALS = 10
SURFACE_DEFAULT = ("gain_v", "gain_w", 11)  # the report's own surface: the worker caches it too
REPORT_STATES = ("pending", "ready", "failed", "skipped")
WORKER_LOST = "the worker building the report stopped before it was done (its lease expired)"

log = logging.getLogger("irc.reports")


# -- the report's state ----------------------------------------------------------------------------


def _aware(when: dt.datetime) -> dt.datetime:
    return when if when.tzinfo is not None else when.replace(tzinfo=dt.timezone.utc)  # SQLite drops it


def report_state(job: Job, now: dt.datetime | None = None) -> tuple[str | None, str | None]:
    """(state, error) of the fit's report: None before the fit succeeded; a pending report whose
    worker's lease expired reads as failed (the reaper writes that down on its next round). A
    result stored before reports had a state: ready with its links, failed with its error, skipped
    without an entry."""
    if job.status != "succeeded":
        return None, None
    entry = (job.result or {}).get("report")
    if not isinstance(entry, dict):
        return "skipped", None
    state = entry.get("state") or ("failed" if entry.get("error") else "ready")
    if state == "pending" and (job.lease_expires_at is None or _aware(job.lease_expires_at) < (now or utcnow())):
        return "failed", WORKER_LOST
    return state, entry.get("error") if state == "failed" else None


def _changed(session: Session, statement: Executable) -> int:
    result = session.execute(statement)
    assert isinstance(result, CursorResult)
    return result.rowcount


def _holding(job_id: str, owner: str) -> Any:
    """The succeeded row whose report this owner builds (its lease not given up, nor taken)."""
    return (Job.id == job_id, Job.lease_owner == owner, Job.status == "succeeded", Job.lease_expires_at.is_not(None))


def finish_with_report(session: Session, job_id: str, owner: str, result: dict[str, Any], lease_seconds: float) -> bool:
    """The running fit finished as succeeded with its result (report pending) and, in the same
    UPDATE, its lease kept for the report (app.services.jobs.finish, but for the lease)."""
    now = utcnow()
    rc = _changed(
        session,
        update(Job)
        .where(Job.id == job_id, Job.lease_owner == owner, Job.status == "running")
        .values(
            status="succeeded",
            result=result,
            error=None,
            finished_at=now,
            updated_at=now,
            lease_expires_at=now + dt.timedelta(seconds=lease_seconds),
        ),
    )
    session.commit()
    return rc == 1


def renew_report_lease(session: Session, job_id: str, owner: str, lease_seconds: float) -> bool:
    """The report's heartbeat. False once the lease is gone (the reaper failed the report)."""
    now = utcnow()
    rc = _changed(
        session,
        update(Job).where(*_holding(job_id, owner)).values(lease_expires_at=now + dt.timedelta(seconds=lease_seconds)),
    )
    session.commit()
    return rc == 1


def write_report_progress(session: Session, job_id: str, owner: str, progress: dict[str, Any]) -> bool:
    now = utcnow()
    rc = _changed(
        session,
        update(Job)
        .where(*_holding(job_id, owner))
        .values(progress={**progress, "updated_at": now.isoformat()}, updated_at=now),
    )
    session.commit()
    return rc == 1


def finish_report(session: Session, job_id: str, owner: str, result: dict[str, Any]) -> bool:
    """The result with its report ready or failed, and the lease given up. False (nothing written)
    when the lease was gone."""
    rc = _changed(
        session,
        update(Job).where(*_holding(job_id, owner)).values(result=result, lease_expires_at=None, updated_at=utcnow()),
    )
    session.commit()
    return rc == 1


def reap_reports(session: Session, now: dt.datetime | None = None) -> int:
    """Fail the reports whose worker died while building them (a succeeded fit whose lease expired).
    Returns how many."""
    now = now or utcnow()
    rows = session.execute(
        select(Job.id, Job.result, Job.lease_expires_at).where(
            Job.kind == "fit", Job.status == "succeeded", Job.lease_expires_at < now
        )
    ).all()
    failed = 0
    for job_id, result, expires in rows:
        result = dict(result or {})
        result["report"] = {"state": "failed", "error": WORKER_LOST}
        result["warnings"] = [*result.get("warnings", []), f"the fit report could not be built ({WORKER_LOST})"]
        failed += _changed(
            session,
            update(Job)
            .where(Job.id == job_id, Job.status == "succeeded", Job.lease_expires_at == expires)
            .values(result=result, lease_expires_at=None, updated_at=now),
        )
    session.commit()
    if failed:
        log.warning("failed %d fit report(s) whose worker stopped", failed)
    return failed


def report_file(session: Session, store: Store, lab_id: str, fit_id: str, name: str) -> bytes:
    """A file of the fit's report: report.html, report.json or <figure>.png."""
    return _stored(store, _ready(_fit(session, lab_id, fit_id)), name)


def report_figure(session: Session, store: Store, lab_id: str, fit_id: str, name: str) -> bytes:
    job = _fit(session, lab_id, fit_id)
    if name not in FIGURES:
        raise Problem(
            404, "Not found", f"no figure {name!r}; the report's figures are {', '.join(FIGURES)}", slug="not-found"
        )
    job = _ready(job)
    figure, page = keys.report_key(job.id, f"{name}.png"), keys.report_key(job.id, "report.html")
    if not store.exists(figure) and store.exists(page):
        # model_check is drawn only for a fit with a between-network share or a goodness of fit
        raise Problem(
            404,
            "Not found",
            f"this fit's report has no {name} figure; its figures are listed in the result's report.figures",
            slug="not-found",
        )
    return _stored(store, job, f"{name}.png")


def _fit(session: Session, lab_id: str, fit_id: str) -> Job:
    return Jobs(session, lab_id, "fit").get(fit_id)


def _succeeded(job: Job) -> Job:
    if job.status != "succeeded":
        raise Problem(
            409,
            "Report not ready",
            f"the fit is {job.status}; its report is built once it has succeeded",
            slug="report-not-ready",
            fit_status=job.status,
            report=None,
        )
    return job


def _ready(job: Job) -> Job:
    """The fit, with its report built: 409 before (the fit not succeeded, or the report pending); a
    failed or skipped report: 404 with the stored failure."""
    state, error = report_state(_succeeded(job))
    if state == "pending":
        raise Problem(
            409,
            "Report not ready",
            "the fit has succeeded; its report is being built",
            slug="report-not-ready",
            fit_status=job.status,
            report=state,
        )
    if state in ("failed", "skipped"):
        raise _unavailable(state, error)
    return job


def _unavailable(state: str | None, error: str | None) -> Problem:
    return Problem(
        404,
        "Report unavailable",
        "this fit has no report" + (f": {error}" if error else ""),
        slug="report-unavailable",
        report=state,
        report_error=error,
    )


def _stored(store: Store, job: Job, name: str) -> bytes:
    key = keys.report_key(job.id, name)
    if not store.exists(key):
        raise _unavailable(*report_state(job))
    return store.get(key)


@dataclass(frozen=True)
class Surface:
    content: bytes
    cached: bool  # served from the store (else computed by this request)


def surface(session: Session, store: Store, lab_id: str, fit_id: str, x: str, y: str, n: int, fmt: str) -> Surface:
    """The surface over x × y on an n × n grid, as PNG or JSON (`fmt`), from the cache or computed."""
    job = _fit(session, lab_id, fit_id)
    _check_surface_request(session, job, x, y, n)
    _succeeded(job)  # the surface needs the result only, not the report
    png_key, json_key = keys.surface_key(job.id, x, y, n, "png"), keys.surface_key(job.id, x, y, n, "json")
    cached = store.exists(png_key) and store.exists(json_key)
    if not cached:
        data, png = compute_surface(session, store, job, x, y, n)
        store.put(json_key, json.dumps(data, allow_nan=False).encode())
        store.put(png_key, png)
        if session.scalar(select(Job.id).where(Job.id == job.id)) is None:
            # purged while this request computed (app.services.purge): what it wrote goes too
            store.delete_prefix(keys.fit_prefix(job.id))
            raise not_found("fit")
    return Surface(store.get(json_key if fmt == "json" else png_key), cached)


def _check_surface_request(session: Session, job: Job, x: str, y: str, n: int) -> None:
    names = spec_of(version_of_fit(session, job)).theta_names
    for field, value in (("x", x), ("y", y)):
        if value not in names:
            raise Problem(
                422,
                "Invalid surface request",
                f"{field}={value!r} is not a parameter of the fit's ensemble; use one of {', '.join(names)}",
                slug="invalid-surface",
                field=field,
            )
    if x == y:
        raise Problem(
            422,
            "Invalid surface request",
            "x and y must be two different parameters",
            slug="invalid-surface",
            field="y",
        )
    if not SURFACE_N[0] <= n <= SURFACE_N[1]:
        raise Problem(
            422,
            "Invalid surface request",
            f"n={n} grid points per axis: use {SURFACE_N[0]} to {SURFACE_N[1]}",
            slug="invalid-surface",
            field="n",
        )


def compute_surface(session: Session, store: Store, job: Job, x: str, y: str, n: int) -> tuple[dict[str, Any], bytes]:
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
    return likelihood_surface(
        ensemble,
        trials,
        job.result,
        x,
        y,
        n,
        seed=int(options.get("seed", 0)),
        proposal=options.get("proposal"),
        max_trials=max_trials,
    )
