"""A fit's experiment design (GET /v1/fits/{id}/design and /design.png): which trials to run next,
at the fit's estimate (models/inference/design.py; the method and its limits:
docs/design/experiment-design.md).

A design is computed once per fit and grid (the candidate target distances × bearings, the trials
simulated per candidate, the particles) by a job of kind `design` (worker/design.py) and cached in
the artifact store under the fit's folder (`fits/<id>/design/<digest>.json` and its figure
`.png`, the digest naming the grid), so a purge of the fit removes it too. It is served exactly as
a fit's beliefs are (app/services/beliefs.py): until the design is there a request answers 202
with the job's status and progress (the same URL to poll); each fit and grid has at most one such
job queued or running, whoever asks; a failed job is answered as a problem with its error, until a
request with `retry=true` starts another.

The grid is checked against the fit's task before anything else: every distance within the task's
target distances (spec.target_distance), every bearing within ±spec.target_angle, at most
MAX_CELLS cells. Without a list, five evenly spaced values over the task's range are taken.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from typing import Any

from celery import Celery
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.core.problems import Problem
from app.db.orm import Job
from app.db.repositories import Jobs
from app.schemas.design import DesignOut
from app.services import jobs as job_rows
from app.services import quotas
from app.services.registry import spec_of, version_of_fit
from app.storage import keys
from app.storage.store import Store
from models.task.spec import TaskSpec

KIND = "design"
RETRY_AFTER_S = 2  # what a 202 asks the client to wait before it polls again
MAX_CELLS = 64  # distances × bearings of one grid: each cell is per_candidate simulated trials to filter
DEFAULT_VALUES = 5  # values per axis of the default grid, evenly spaced over the task's range
PER_CANDIDATE = (4, 64)  # trials simulated per candidate type: the least and the most one may ask for
DEFAULT_PER_CANDIDATE = 16
MAX_LIST_QUERY = 1000  # characters of one of the distances / bearings lists
TOLERANCE = 1e-9  # a value this close past the task's range is on its edge
ENDPOINT = "GET /v1/fits/{id}/design"


@dataclass(frozen=True)
class Grid:
    """The candidate grid of one design, as checked: sorted, each value once."""

    distances: tuple[float, ...]
    bearings_deg: tuple[float, ...]
    per_candidate: int
    particles: int

    @property
    def digest(self) -> str:
        """Names the design in the store and among the fit's design jobs."""
        text = json.dumps(
            [list(self.distances), list(self.bearings_deg), self.per_candidate, self.particles], separators=(",", ":")
        )
        return hashlib.sha256(text.encode()).hexdigest()[:24]

    def query(self) -> str:
        """The query string that asks for this grid (for the design's links)."""
        return (
            f"distances={','.join(_number(d) for d in self.distances)}"
            f"&bearings={','.join(_number(b) for b in self.bearings_deg)}&per_candidate={self.per_candidate}"
        )

    def options(self, fit_id: str) -> dict[str, Any]:
        """The job's options: what the worker computes, and the fit it is of."""
        return {
            "fit_id": fit_id,
            "digest": self.digest,
            "distances": list(self.distances),
            "bearings_deg": list(self.bearings_deg),
            "per_candidate": self.per_candidate,
            "particles": self.particles,
        }


@dataclass(frozen=True)
class Figure:
    """The design's figure (PNG) to send."""

    content: bytes
    filename: str


@dataclass(frozen=True)
class Pending:
    """The job computing the design: its status (queued or running) and progress."""

    job_id: str
    status: str
    progress: dict[str, Any] | None


def design(
    session: Session,
    store: Store,
    celery: Celery,
    lab_id: str,
    fit_id: str,
    distances: str | None,
    bearings: str | None,
    per_candidate: int,
    retry: bool,
    particles: int,
    max_attempts: int,
    rules: quotas.Policy | None = None,
    figure: bool = False,
) -> DesignOut | Figure | Pending:
    """The fit's design for the grid asked for (its figure with `figure`), or the job computing it
    (started here when there is none, or, with `retry`, when it failed; a new job counts against
    the lab's active-jobs quota under `rules`, as a fit does). 404: another lab's fit; 422: a grid
    that is not a list of numbers, lies outside the task's targets or has too many cells; 409: a
    fit that has not succeeded, or has no intervals."""
    fit = Jobs(session, lab_id, "fit").get(fit_id)  # another lab's id, or a made-up one: 404
    grid = checked_grid(
        spec_of(version_of_fit(session, fit)),
        parse_values(distances, "distances"),
        parse_values(bearings, "bearings"),
        per_candidate,
        particles,
    )
    job_rows.require_succeeded(fit, "its design is computed once it has succeeded")
    assert fit.result is not None
    if not any(v is not None for v in (fit.result.get("intervals_90") or {}).values()):
        raise Problem(
            409,
            "Fit without intervals",
            "the fit has no intervals (it was run with options.uncertainty false): the design weighs more "
            "trials against the interval the data give now; fit again with intervals",
            slug="fit-without-intervals",
            fit=fit.id,
        )
    if store.exists(keys.design_key(fit.id, grid.digest, "json")):
        return _serve(store, fit, grid, figure)
    job = _job_for(session, store, celery, fit, grid, retry, max_attempts, rules)
    if job.status == "succeeded":  # it finished since the look at the store above
        return _serve(store, fit, grid, figure)
    if job.status == "failed":
        raise job_rows.failed_job_problem(
            job, "Design", "design-failed", "send the request again with retry=true to compute it again"
        )
    return Pending(job.id, job.status, job.progress)


# -- the request ------------------------------------------------------------------------------------


def _invalid(detail: str, field: str) -> Problem:
    return Problem(422, "Invalid design request", detail, slug="invalid-design-request", field=field)


def _number(value: float) -> str:
    return f"{value:.15g}"


def parse_values(text: str | None, field: str) -> tuple[float, ...] | None:
    """The numbers of `distances=1,2.5,4` sorted, each once (None: not given)."""
    if text is None:
        return None
    items = [item.strip() for item in text.split(",")]
    if len(items) > MAX_CELLS:
        raise _invalid(f"{field}: at most {MAX_CELLS} values", field)
    values = set()
    for item in items:
        if not item:
            raise _invalid(f"{field} is a comma-separated list of numbers, without empty items", field)
        try:
            value = float(item)
        except ValueError:
            raise _invalid(f"{field}: {item[:20]!r} is not a number", field) from None
        if not math.isfinite(value):
            raise _invalid(f"{field}: {item[:20]!r} is not a finite number", field)
        values.add(value + 0.0)  # -0 is 0
    return tuple(sorted(values))


def _evenly(low: float, high: float) -> tuple[float, ...]:
    return tuple(round(low + (high - low) * k / (DEFAULT_VALUES - 1), 6) + 0.0 for k in range(DEFAULT_VALUES))


def checked_grid(
    spec: TaskSpec,
    distances: tuple[float, ...] | None,
    bearings: tuple[float, ...] | None,
    per_candidate: int,
    particles: int,
) -> Grid:
    """The grid within the task's targets (the defaults where a list is not given), at most
    MAX_CELLS cells; 422 naming the field otherwise."""
    low, high = (float(v) for v in spec.target_distance)
    angle = math.degrees(spec.target_angle)
    if not PER_CANDIDATE[0] <= per_candidate <= PER_CANDIDATE[1]:  # the route's type says so already
        raise _invalid(f"per_candidate is {PER_CANDIDATE[0]}–{PER_CANDIDATE[1]} trials", "per_candidate")
    for field, values, lo, hi, unit in (
        ("distances", distances, low, high, " m"),
        ("bearings", bearings, -angle, angle, "°"),
    ):
        outside = [v for v in values or () if v < lo - TOLERANCE or v > hi + TOLERANCE]
        if outside:
            raise _invalid(
                f"{field}: {_number(outside[0])}{unit} is outside the task's targets, "
                f"{_number(lo)}{unit} to {_number(hi)}{unit}",
                field,
            )
    grid = Grid(distances or _evenly(low, high), bearings or _evenly(-angle, angle), int(per_candidate), int(particles))
    cells = len(grid.distances) * len(grid.bearings_deg)
    if cells > MAX_CELLS:
        field = (
            "bearings"
            if bearings is not None and (distances is None or len(bearings) > len(distances))
            else "distances"
        )
        raise _invalid(
            f"the grid has {len(grid.distances)} distances × {len(grid.bearings_deg)} bearings = {cells} cells; "
            f"at most {MAX_CELLS}",
            field,
        )
    return grid


# -- the design -------------------------------------------------------------------------------------


def _serve(store: Store, fit: Job, grid: Grid, figure: bool) -> DesignOut | Figure:
    if figure:
        return Figure(store.get(keys.design_key(fit.id, grid.digest, "png")), f"fit-{fit.id}-design.png")
    stored = json.loads(store.get(keys.design_key(fit.id, grid.digest, "json")))
    base = f"/v1/fits/{fit.id}/design"
    links = {"self": f"{base}?{grid.query()}", "plot": f"{base}.png?{grid.query()}", "fit": f"/v1/fits/{fit.id}"}
    return DesignOut.model_validate({**stored, "fit": fit.id, "links": links})


# -- the job ----------------------------------------------------------------------------------------


def _of_fit(fit: Job, digest: str) -> Any:
    """The design jobs of the fit for one grid (kept with its dataset and lab: scoped like every query)."""
    return select(Job).where(
        Job.kind == KIND,
        Job.lab_id == fit.lab_id,
        Job.dataset_id == fit.dataset_id,
        Job.options["fit_id"].as_string() == fit.id,
        Job.options["digest"].as_string() == digest,
    )


def latest_job(session: Session, fit: Job, digest: str) -> Job | None:
    return session.scalar(
        _of_fit(fit, digest)
        .order_by(Job.created_at.desc(), Job.id.desc())
        .limit(1)
        .execution_options(populate_existing=True)
    )


def _job_for(
    session: Session,
    store: Store,
    celery: Celery,
    fit: Job,
    grid: Grid,
    retry: bool,
    max_attempts: int,
    rules: quotas.Policy | None,
) -> Job:
    """The fit's design job for the grid (app.services.jobs.job_of_fit), the design stored where it
    succeeded."""
    digest = grid.digest
    earlier = session.scalar(select(func.count()).select_from(_of_fit(fit, digest).subquery())) or 0
    return job_rows.job_of_fit(
        session,
        celery,
        fit,
        kind=KIND,
        endpoint=ENDPOINT,
        identity=f"{digest}:",
        options=grid.options(fit.id),
        latest=latest_job(session, fit, digest),
        stored=lambda: store.exists(keys.design_key(fit.id, digest, "json")),
        earlier=earlier,
        retry=retry,
        max_attempts=max_attempts,
        rules=rules,
    )
